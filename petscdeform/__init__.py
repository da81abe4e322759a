"""petscdeform: physically based deformation of non-rigid surfaces on PETSc.

Terzopoulos et al. (1987) "Elastically deformable models", as extended by
Horta & Wu (fixed points, seams, collisions).  The exact discrete model is
docs/model.md; the options and the results file are docs/interface.md.

From Python (a notebook, a study script; collective under mpiexec):

    import petscdeform
    stats = petscdeform.run(options_file="options/fig1_two_pins.opts", steps=50,
                            output="fig1.h5", quiet=True)
    r = petscdeform.load(stats.output)      # frames, times and fields as numpy arrays
"""
__version__ = "0.1.0"


def load(path, frames=None):
    """The frames, times and fields of a results file (petscdeform.io.results.load)."""
    from .io.results import load as _load
    return _load(path, frames)


def _token(name, value):
    """The command-line tokens of one keyword option: steps=50 -> ['-steps', '50'],
    monitor=True -> ['-monitor'], gravity=(0, -9.8, 0) -> ['-gravity', '0,-9.8,0']."""
    key = "-" + name
    if value is True:
        return [key]
    if value is False:
        return [key, "false"]
    if isinstance(value, (list, tuple)):
        return [key, ",".join(repr(v) if isinstance(v, float) else str(v) for v in value)]
    return [key, repr(value) if isinstance(value, float) else str(value)]


def run(options_file=None, output=None, **options):
    """Run one simulation in this process and return its RunStats (status 'ok'
    or 'failed: ...', steps, t, wall_loop, linear_its, newton_its, failure,
    timers, output: the results file).  Options are the program's (-help),
    given as keywords without the dash (`steps=50`, `solver="mumps"`,
    `monitor=True`, `gravity=(0, -9.8, 0)`); they override the options file's.
    Collective: under mpiexec every rank calls it.  Bad input raises
    petscdeform.errors.InputError with the program's one-line message; a run
    that fails returns its stats (stats.failure says where and why)."""
    import sys
    from . import _petsc
    from .app import run_case
    PETSc = _petsc.init([sys.argv[0] if sys.argv and sys.argv[0] else "petscdeform"])
    tokens = ["-options_file", str(options_file)] if options_file is not None else []
    for name, value in options.items():
        tokens += _token(name, value)
    return run_case(PETSc, tokens, output=output)
