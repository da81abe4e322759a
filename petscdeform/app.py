"""Command-line entry: `python -m petscdeform -options_file F [options]`.

Exit status: 0 success, 2 bad input, 3 a run that failed (frames already
written stay readable).  Errors are one line on stderr, without a traceback.
An unexpected error (a defect) gives Python's traceback and status 1; on several
ranks it aborts the whole job (abort_on_uncaught) instead of leaving it hanging.
"""
import os
import sys

from . import __version__, _petsc
from .errors import InputError, OptionsFileError, RunFailed
from .io.argv import expand_options_files, option_pairs, options_files  # noqa: F401  (option_pairs: public)

EXIT_INPUT = 2
EXIT_FAILED = 3


def _fail(code, msg, rank=0):
    if rank == 0:
        sys.stderr.write(f"petscdeform: error: {msg}\n")
        sys.stderr.flush()
    sys.exit(code)


def abort_on_uncaught(PETSc):
    """On several ranks, an exception that reaches the top on one rank would leave the
    others waiting in a collective, and its own MPI_Finalize (at exit) waiting for
    them: the run would hang instead of failing.  Print it as Python does, then abort
    the whole job (MPI_Abort, exit status 1).  The program's own errors (bad input,
    a failed run) are caught before this and end every rank alike."""
    comm = PETSc.COMM_WORLD
    if comm.getSize() == 1 or getattr(sys.excepthook, "_petscdeform_abort", False):
        return
    previous = sys.excepthook

    def hook(kind, value, tb):
        try:
            previous(kind, value, tb)
            sys.stderr.write(f"petscdeform: rank {comm.getRank()}: an unexpected error: aborting every rank\n")
            sys.stderr.flush()
        finally:
            comm.tompi4py().Abort(1)

    hook._petscdeform_abort = True
    sys.excepthook = hook


def main(argv=None):
    argv = list(sys.argv if argv is None else argv)
    want_help = any(a in ("-help", "--help", "-h") for a in argv[1:])
    argv = [a for a in argv if a not in ("-help", "--help", "-h")]
    files = options_files(argv)
    try:
        argv = expand_options_files(argv)
    except (OptionsFileError, OSError, UnicodeDecodeError) as exc:
        _fail(EXIT_INPUT, str(exc))
    try:
        PETSc = _petsc.init(argv)
    except Exception as exc:    # e.g. an options file that includes a missing file
        _fail(EXIT_INPUT, f"PETSc could not start with these options: {exc}")
    rank = PETSc.COMM_WORLD.getRank()
    abort_on_uncaught(PETSc)
    if want_help:
        if rank == 0:
            from .io.options import help_text
            print(help_text())
        return 0
    stem = os.path.splitext(os.path.basename(files[-1]))[0] if files else "petscdeform"
    try:
        sim = build(PETSc, stem + ".h5")
    except InputError as exc:
        _fail(EXIT_INPUT, str(exc), rank)
    try:
        sim.run()
    except RunFailed as exc:
        _fail(EXIT_FAILED, str(exc), rank)
    # after a successful run only, so that an error stays one line; atexit runs
    # before petsc4py's PetscFinalize, which reads -log_view and friends
    import atexit
    from .io.unused import report_unused
    atexit.register(report_unused, PETSc)
    return 0


def build(PETSc, default_output):
    """Config from the options database and the Simulation.  Raises InputError
    (GridError and OutputError are kinds of it)."""
    from .io.options import read_config
    from .simulation import Simulation
    opts = PETSc.Options()
    cfg = read_config(opts, default_output=default_output, nranks=PETSc.COMM_WORLD.getSize(), PETSc=PETSc)
    attrs = {
        "program": "petscdeform",
        "version": __version__,
        "petsc_version": ".".join(str(v) for v in PETSc.Sys.getVersion()),
        "mpi_ranks": PETSc.COMM_WORLD.getSize(),
        "options": "\n".join(f"-{k}" if v is None or str(v) == "" else f"-{k} {v}"
                              for k, v in sorted(opts.getAll().items())),
    }
    for k, v in cfg.effective.items():
        attrs["option:" + k] = v
    try:
        return Simulation(PETSc, cfg, attrs)
    except PETSc.Error as exc:       # an option PETSc parses itself that read_config does not check
        raise InputError(f"PETSc rejected the options while setting up the run (PETSc error {exc.ierr}); "
                         "accepted: valid -da_*, -ksp_*, -pc_*, -snes_* options (see -help and the "
                         "PETSc manual)") from None


def run_case(PETSc, tokens, output=None, prepare=None):
    """Run one simulation in-process (collective) with the options `tokens`
    (argv-like; -options_file is expanded) on top of an otherwise untouched
    options database; every option it set is removed afterwards.  Returns the
    RunStats (status 'ok' or 'failed: ...').  Raises InputError for bad input.
    `prepare(sim)`, if given, sees the built Simulation before it runs (studies
    that set something no option sets, e.g. the Newton initial guess)."""
    opts = PETSc.Options()
    try:
        pairs = option_pairs(tokens)
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"-options_file: {exc}") from None
    if output is not None:
        pairs.append(("output", str(output)))
    before = dict(opts.getAll())
    for k, v in pairs:
        opts.setValue(k, v)
    try:
        sim = build(PETSc, "petscdeform.h5")
        if prepare is not None:
            prepare(sim)
        try:
            stats = sim.run()
        except RunFailed as exc:
            stats = exc.stats
        sim.destroy()
        return stats
    finally:
        for k, v in opts.getAll().items():
            if k not in before:
                opts.delValue(k)
            elif before[k] != v:            # restore what the case overrode
                opts.setValue(k, before[k])
