"""Command-line entry: `python -m petscdeform -options_file F [options]`.

Exit status: 0 success, 2 bad input, 3 a run that failed (frames already
written stay readable).  Errors are one line on stderr, without a traceback.
"""
import os
import sys

from . import __version__, _petsc

EXIT_INPUT = 2
EXIT_FAILED = 3


def _options_files(argv):
    return [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "-options_file"]


# options whose value is a file: in an options file, a path that does not exist
# relative to the working directory is taken relative to the options file
FILE_OPTIONS = ("-obstacle_file",)


def _resolve_beside(value, options_path):
    """`value` if it exists from the working directory, else the first of the
    options file's directory and its ancestors that holds it (so that
    `options/data/x.ply` in options/F.opts works from any directory)."""
    if os.path.exists(value) or os.path.isabs(value):
        return value
    d = os.path.dirname(os.path.abspath(options_path))
    for _ in range(4):
        alt = os.path.join(d, value)
        if os.path.exists(alt):
            return alt
        d = os.path.dirname(d)
    return value


class _BadOptionsFile(Exception):
    pass


def _expand_file(path, seen):
    """Tokens of a PETSc options file, with nested -options_file lines expanded in
    place.  A nested path is taken relative to the working directory, else to the
    including file's directory, so layered files work from any directory."""
    real = os.path.realpath(path)
    if real in seen:
        raise _BadOptionsFile(f"-options_file: '{path}' includes itself")
    tokens = []
    with open(path) as f:
        for line in f:
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.split(None, 1)
            if parts[0] == "-options_file":
                if len(parts) < 2:
                    raise _BadOptionsFile(f"-options_file: a file name is required (in '{path}')")
                inc = parts[1].strip()
                if not os.path.isfile(inc):
                    alt = os.path.join(os.path.dirname(path), inc)
                    if not os.path.isfile(alt):
                        alt = os.path.join(os.path.dirname(path), os.path.basename(inc))
                    if not os.path.isfile(alt):
                        raise _BadOptionsFile(f"-options_file: cannot read '{inc}' (included from "
                                              f"'{path}'); accepted: an existing, readable PETSc options file")
                    inc = alt
                tokens += _expand_file(inc, seen | {real})
            elif parts[0] in FILE_OPTIONS and len(parts) == 2:
                tokens += [parts[0], _resolve_beside(parts[1].strip(), path)]
            else:
                tokens += parts
    return tokens


def _expand_options_files(argv):
    out = [argv[0]] if argv else []
    i = 1
    while i < len(argv):
        if argv[i] == "-options_file":
            if i + 1 >= len(argv):
                raise _BadOptionsFile("-options_file: a file name is required")
            f = argv[i + 1]
            if not os.path.isfile(f) or not os.access(f, os.R_OK):
                raise _BadOptionsFile(f"-options_file: cannot read '{f}'; accepted: an existing, "
                                      "readable PETSc options file")
            out += _expand_file(f, frozenset())
            i += 2
        else:
            out.append(argv[i])
            i += 1
    return out


def _fail(code, msg, rank=0):
    if rank == 0:
        sys.stderr.write(f"petscdeform: error: {msg}\n")
        sys.stderr.flush()
    sys.exit(code)


def main(argv=None):
    argv = list(sys.argv if argv is None else argv)
    want_help = any(a in ("-help", "--help", "-h") for a in argv[1:])
    argv = [a for a in argv if a not in ("-help", "--help", "-h")]
    files = _options_files(argv)
    try:
        argv = _expand_options_files(argv)
    except (_BadOptionsFile, OSError, UnicodeDecodeError) as exc:
        _fail(EXIT_INPUT, str(exc))
    try:
        PETSc = _petsc.init(argv)
    except Exception as exc:    # e.g. an options file that includes a missing file
        _fail(EXIT_INPUT, f"PETSc could not start with these options: {exc}")
    rank = PETSc.COMM_WORLD.getRank()
    if want_help:
        if rank == 0:
            from .io.options import help_text
            print(help_text())
        return 0
    from .errors import InputError, RunFailed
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
        from .errors import InputError
        raise InputError(f"PETSc rejected the options while setting up the run (PETSc error {exc.ierr}); "
                         "accepted: valid -da_*, -ksp_*, -pc_*, -snes_* options (see -help and the "
                         "PETSc manual)") from None


def _is_key(token):
    if not token.startswith("-") or len(token) < 2:
        return False
    try:
        float(token.split(",")[0])
        return False            # a negative number (-1, -1,-1, -9.8)
    except ValueError:
        return True


def option_pairs(tokens):
    """[(name without '-', value or '')] of argv-like tokens (options files expanded)."""
    tokens = _expand_options_files([""] + list(tokens))[1:]
    pairs = []
    i = 0
    while i < len(tokens):
        tok = tokens[i]
        if not _is_key(tok):
            raise ValueError(f"'{tok}' is not an option name (options start with '-')")
        if i + 1 < len(tokens) and not _is_key(tokens[i + 1]):
            pairs.append((tok[1:], tokens[i + 1]))
            i += 2
        else:
            pairs.append((tok[1:], ""))
            i += 1
    return pairs


def run_case(PETSc, tokens, output=None):
    """Run one simulation in-process (collective) with the options `tokens`
    (argv-like; -options_file is expanded) on top of an otherwise untouched
    options database; every option it set is removed afterwards.  Returns the
    RunStats (status 'ok' or 'failed: ...').  Raises InputError for bad input."""
    from .errors import InputError, RunFailed
    opts = PETSc.Options()
    try:
        pairs = option_pairs(tokens)
    except (_BadOptionsFile, OSError, ValueError) as exc:
        raise InputError(str(exc))
    if output is not None:
        pairs.append(("output", str(output)))
    before = dict(opts.getAll())
    for k, v in pairs:
        opts.setValue(k, v)
    try:
        sim = build(PETSc, "petscdeform.h5")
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
