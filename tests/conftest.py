"""Shared helpers for the petscdeform test suite.

* PETSc is initialised once, here, in-process (tests/mpi/run.py has already done
  it when the suite runs under mpiexec; calling init again is harmless).
* `run(args, nranks=1, cwd=..., check=True)` runs the real program,
  ``[mpiexec -n k] python -m petscdeform ARGS -quiet``, and returns the
  CompletedProcess (stdout/stderr as text).
* `read_h5(path)` returns the datasets and root attributes of a results file.
"""
import os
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


def run(args, nranks=1, cwd=None, check=True, quiet=True, timeout=120):
    """Run the program; with check=True a non-zero exit fails the test with its stderr."""
    proc = run_program(args, nranks=nranks, cwd=cwd, quiet=quiet, timeout=timeout)
    if check and proc.returncode != 0:
        pytest.fail(f"petscdeform {' '.join(map(str, args))} on {nranks} rank(s) exited with "
                    f"{proc.returncode}\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr}")
    return proc


def read_h5(path):
    """{'position', 'velocity', 'time': numpy arrays, 'attrs': dict} of a results file."""
    import h5py
    with h5py.File(path, "r") as f:
        out = {k: f[k][()] for k in ("position", "velocity", "time") if k in f}
        out["dtypes"] = {k: f[k].dtype for k in ("position", "velocity", "time") if k in f}
        out["attrs"] = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        out["mesh_points"] = f["mesh/points"][()] if "mesh/points" in f else None
        out["mesh_quads"] = f["mesh/quadrilaterals"][()] if "mesh/quadrilaterals" in f else None
    return out


def size_of(positions):
    """Bounding-box diagonal of all frames: the length scale for tolerances."""
    p = np.asarray(positions).reshape(-1, 3)
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


@pytest.fixture(scope="session")
def petsc():
    return PETSc
