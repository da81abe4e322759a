"""Shared helpers for the petscdeform test suite (one definition each).

* `pytest tests` runs the serial suite only: tests/mpi is collected by
  `mpiexec -n 2 python tests/mpi/run.py` (collect_ignore below), which runs
  those collective tests once, on 2 ranks.  This conftest is loaded by that run
  too, so tests/mpi may import the helpers below.
* PETSc is initialised once, here, in-process (tests/mpi/run.py has already done
  it when the suite runs under mpiexec; calling init again is harmless).
* `run(args, nranks=1, cwd=..., check=True)` runs the real program,
  ``[mpiexec -n k] python -m petscdeform ARGS -quiet``, and returns the
  CompletedProcess (stdout/stderr as text).
* `run_inprocess(tokens)` runs one case in this process (petscdeform.app.run_case)
  and `input_error(tokens, names)` checks that a case is refused with a one-line
  InputError naming the options: bad input whose handling does not depend on the
  process is tested this way (no process start per case); `check_exit_2(proc, ...)`
  checks what only a real process shows (exit 2, one stderr line, no traceback).
* `read_h5(path)` returns every dataset and the root attributes of a results
  file; `size_of`, `rest_shape` and the argument lists SMALL, DIRECT, FIG1 are
  shared by the test files.
"""
import glob
import os
import re
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
for _p in (ROOT, os.path.dirname(os.path.abspath(__file__))):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])

from runner import DATA_DIR, DIRECT, OPTIONS_DIR, run_program  # noqa: E402,F401
from petscdeform.errors import InputError  # noqa: E402

# tests/mpi runs once, on 2 ranks (Makefile: test-mpi); `pytest tests` skips it.
# Its only 1-rank-specific coverage, the serial solver presets, runs serially
# from tests/test_presets.py.
collect_ignore = ["mpi"]

# the small sheet most end-to-end tests use (9 x 7 nodes)
SMALL = ["-da_grid_x", "9", "-da_grid_y", "7"]
# the paper's Figure 1 scene (21 x 21 two-pin sheet)
FIG1 = os.path.join(OPTIONS_DIR, "fig1_two_pins.opts")


def run(args, nranks=1, cwd=None, check=True, quiet=True, timeout=120):
    """Run the program; with check=True a non-zero exit fails the test with its stderr."""
    proc = run_program(args, nranks=nranks, cwd=cwd, quiet=quiet, timeout=timeout)
    if check and proc.returncode != 0:
        pytest.fail(f"petscdeform {' '.join(map(str, args))} on {nranks} rank(s) exited with "
                    f"{proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc


def run_inprocess(tokens, output=None, quiet=True, cwd=None, check=False):
    """petscdeform.app.run_case on this process's options database (1 rank in the
    serial suite, every rank under tests/mpi/run.py): the RunStats, or InputError.
    Relative paths are taken from `cwd` if given, else from the current directory
    (see the `in_tmp` fixture).  With check=True a run that did not complete
    fails the test.  The serial reference runs of the parallel-equality tests
    use this: the program's own code, without a process start per run."""
    import contextlib
    from petscdeform.app import run_case
    tokens = [str(t) for t in tokens] + (["-quiet"] if quiet else [])
    with contextlib.chdir(cwd) if cwd is not None else contextlib.nullcontext():
        stats = run_case(PETSc, tokens, output=None if output is None else str(output))
    if check and stats.status != "ok":
        pytest.fail(f"petscdeform {' '.join(tokens)} in-process: {stats.status}")
    return stats


def made_files(cwd):
    return glob.glob(os.path.join(str(cwd), "*.h5")) + glob.glob(os.path.join(str(cwd), "*.xmf"))


def names_option(message, name):
    """True if `message` names the option `name` (as a whole word)."""
    return re.search(re.escape(name) + r"(?![\w-])", message) is not None


def input_error(tokens, names=(), contains=(), cwd=None):
    """Run `tokens` in-process and check that the case is refused: InputError
    (never another exception), a one-line message naming each option of `names`
    and containing each string of `contains`, and (with cwd) no file written
    there.  Returns the message (run_case's, without main()'s prefix)."""
    with pytest.raises(InputError) as info:
        run_inprocess(tokens)
    msg = str(info.value)
    assert msg and "\n" not in msg, f"the message is not one line: {msg!r}"
    assert not msg.startswith("petscdeform: error:"), msg
    for name in names:
        assert names_option(msg, name), f"{name} not named in {msg!r}"
    for text in contains:
        assert text in msg, f"{text!r} not in {msg!r}"
    if cwd is not None:
        made = made_files(cwd)
        assert not made, f"bad input created {made}"
    return msg


def error_lines(stderr):
    return [ln for ln in stderr.splitlines() if "petscdeform: error:" in ln]


def check_exit_2(proc, names=(), cwd=None, only_line=True, contains=()):
    """What a refused run shows outside the process: exit 2, exactly one
    'petscdeform: error:' line naming each option of `names` (and, on 1 rank,
    nothing else on stderr: mpiexec adds its own notice), no traceback, and no
    output file in cwd.  Returns the error line."""
    assert proc.returncode == 2, f"exit {proc.returncode}, stderr:\n{proc.stderr}"
    errs = error_lines(proc.stderr)
    assert len(errs) == 1, f"want one error line, stderr:\n{proc.stderr}"
    assert errs[0].startswith("petscdeform: error: "), errs[0]
    if only_line:
        assert proc.stderr.strip().splitlines() == errs, f"stderr is not just the error line:\n{proc.stderr}"
    for name in names:
        assert names_option(errs[0], name), f"{name} not named in {errs[0]!r}"
    for text in contains:
        assert text in errs[0], f"{text!r} not in {errs[0]!r}"
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    if cwd is not None:
        made = made_files(cwd)
        assert not made, f"bad input created {made}"
    return errs[0]


def read_h5(path):
    """Every top-level dataset of a results file as a numpy array ('position',
    'velocity', 'time', 'dt', 'step', 'min_clearance', ... as written), plus
    'attrs' (root attributes, bytes decoded), 'dtypes' (of the datasets) and
    'mesh_points' / 'mesh_quads' (None if absent)."""
    import h5py
    with h5py.File(path, "r") as f:
        out = {k: f[k][()] for k in f if isinstance(f[k], h5py.Dataset)}
        out["dtypes"] = {k: f[k].dtype for k in f if isinstance(f[k], h5py.Dataset)}
        out["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        out["mesh_points"] = f["mesh/points"][()] if "mesh/points" in f else None
        out["mesh_quads"] = f["mesh/quadrilaterals"][()] if "mesh/quadrilaterals" in f else None
    return out


def shared_tmpdir(prefix="petscdeform_"):
    """A temporary directory made on rank 0 and known to every rank (collective)."""
    import tempfile
    c = PETSc.COMM_WORLD.tompi4py()
    return c.bcast(tempfile.mkdtemp(prefix=prefix) if c.Get_rank() == 0 else None, root=0)


def serial_reference(args, path, cwd):
    """Collective: rank 0 runs the program on 1 rank into `path`; every rank gets
    (returncode, stderr).  The other ranks wait in a sleeping poll, not in a busy MPI
    wait that would take a core from the serial run."""
    import time
    c = PETSc.COMM_WORLD.tompi4py()
    out = None
    if c.Get_rank() == 0:
        proc = run(args + ["-output", path], nranks=1, cwd=cwd, check=False)
        out = (proc.returncode, proc.stderr)
    req = c.Ibarrier()
    while not req.Test():
        time.sleep(0.02)
    return c.bcast(out, root=0)


def size_of(positions):
    """Bounding-box diagonal of all frames: the length scale for tolerances."""
    p = np.asarray(positions).reshape(-1, 3)
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


def rest_shape(M, N, size=(1.0, 1.0), plane="xy", origin=(0.0, 0.0, 0.0)):
    """docs/interface.md: node (m, n) at origin + (m h1, n h2, 0) ('xy') or (m h1, 0, n h2)."""
    h1, h2 = size[0] / (M - 1), size[1] / (N - 1)
    r = np.zeros((N, M, 3))
    m, n = np.meshgrid(np.arange(M), np.arange(N))
    r[..., 0] = m * h1
    r[..., 1 if plane == "xy" else 2] = n * h2
    return r + np.asarray(origin)


@pytest.fixture(scope="session")
def petsc():
    return PETSc


@pytest.fixture
def in_tmp(tmp_path, monkeypatch):
    """Run the test from its tmp_path (in-process cases resolve relative paths there)."""
    monkeypatch.chdir(tmp_path)
    return tmp_path
