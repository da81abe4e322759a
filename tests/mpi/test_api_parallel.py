"""petscdeform.run under mpiexec: every rank calls it, one file is written."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
import numpy as np  # noqa: E402

import petscdeform  # noqa: E402
from petscdeform import _petsc  # noqa: E402
from conftest import shared_tmpdir  # noqa: E402  (tests/conftest.py)

PETSc = _petsc.init([sys.argv[0]])
OPTS = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "options")


def test_run_on_every_rank():
    comm = PETSc.COMM_WORLD.tompi4py()
    d = shared_tmpdir("api_")
    stats = petscdeform.run(options_file=os.path.join(OPTS, "fig1_two_pins.opts"), output=os.path.join(d, "a.h5"),
                            steps=6, quiet=True, solver="mumps")
    assert stats.status == "ok" and stats.steps == 6
    r = petscdeform.load(stats.output)
    # frames at steps 0, 5 (-output_every 5) and 6
    assert r.frames == 3 and int(r.attrs["mpi_ranks"]) == comm.size and np.all(np.isfinite(r.position))
