"""Report options that nothing read, so a typo never passes silently.

PETSc's own -options_left also prints the whole option table; this asks the
options database directly (PetscOptionsLeftGet) and prints only the leftovers.
It runs just before PetscFinalize, so options that PETSc itself reads at
finalisation (-log_view, -malloc_*, ...) are excused.
"""
import ctypes

FINALIZE_PREFIXES = ("log_", "malloc", "memory_view", "options_", "objects_dump", "on_error",
                     "checkstack", "viewer_", "nox", "no_signal_handler", "fp_trap", "mpi_")


def unused_options(PETSc):
    lib = ctypes.CDLL(PETSc.__file__)
    f = lib.PetscOptionsLeftGet
    int_t = ctypes.c_int64 if PETSc.IntType().itemsize == 8 else ctypes.c_int32
    n = int_t(0)
    names = ctypes.POINTER(ctypes.c_char_p)()
    values = ctypes.POINTER(ctypes.c_char_p)()
    f.argtypes = [ctypes.c_void_p, ctypes.POINTER(int_t), ctypes.POINTER(ctypes.POINTER(ctypes.c_char_p)),
                  ctypes.POINTER(ctypes.POINTER(ctypes.c_char_p))]
    if f(None, ctypes.byref(n), ctypes.byref(names), ctypes.byref(values)) != 0:
        return []
    out = []
    for i in range(n.value):
        name = names[i].decode()
        value = values[i].decode() if values[i] else ""
        if not name.startswith(FINALIZE_PREFIXES):
            out.append((name, value))
    r = lib.PetscOptionsLeftRestore
    r.argtypes = f.argtypes
    r(None, ctypes.byref(n), ctypes.byref(names), ctypes.byref(values))
    return out


def report_unused(PETSc):
    import sys
    try:
        left = unused_options(PETSc)
    except (OSError, AttributeError):
        return
    if left and PETSc.COMM_WORLD.getRank() == 0:
        items = ", ".join(f"-{k}" + (f" {v}" if v else "") for k, v in left)
        sys.stderr.write(f"petscdeform: warning: {len(left)} option(s) were set but never used "
                         f"(a typo, or not applicable to this scene/solver): {items}\n")
        sys.stderr.flush()
