"""Find the system PETSc and initialise petsc4py once (at the entry point).

Debian installs petsc4py under $PETSC_DIR/lib/python3/dist-packages and only
puts it on sys.path when PETSC_DIR is set (or petsc-dev provides
/usr/lib/petsc).  We discover the directory instead of hard-coding a version:
Debian 12 ships 3.18, Debian 13 ships 3.22.
"""
import glob
import os
import sys


def _version_key(path):
    digits = []
    for part in os.path.basename(os.path.dirname(path)).replace("petsc", "").split("."):
        digits.append(int(part) if part.isdigit() else 0)
    return digits


def discover_petsc_dir():
    """Return a PETSC_DIR whose petsc4py can be imported, or None."""
    candidates = []
    env = os.environ.get("PETSC_DIR")
    if env:
        candidates.append(env)
    candidates.append("/usr/lib/petsc")
    found = glob.glob("/usr/lib/petscdir/petsc*/*-real")
    candidates.extend(sorted(found, key=_version_key, reverse=True))
    for c in candidates:
        if os.path.isdir(os.path.join(c, "lib", "python3", "dist-packages", "petsc4py")):
            return c
    return None


def ensure_petsc4py_importable():
    try:
        import petsc4py  # noqa: F401
        return
    except ImportError:
        pass
    petsc_dir = discover_petsc_dir()
    if petsc_dir is None:
        sys.stderr.write(
            "petscdeform: cannot find petsc4py. Install Debian's python3-petsc4py "
            "(make setup does it) or set PETSC_DIR.\n")
        raise SystemExit(1)
    os.environ.setdefault("PETSC_DIR", petsc_dir)
    path = os.path.join(petsc_dir, "lib", "python3", "dist-packages")
    if path not in sys.path:
        sys.path.append(path)


def init(argv=None):
    """Initialise petsc4py with argv (once) and return the PETSc module."""
    ensure_petsc4py_importable()
    import petsc4py
    if argv is not None:
        petsc4py.init(argv)
    else:
        petsc4py.init()
    from petsc4py import PETSc
    return PETSc
