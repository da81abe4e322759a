"""Self-collision on 2 ranks (run under `mpiexec -n 2 python tests/mpi/run.py`): the
folding sheet of tests/selfcontact_scenes.py in-process on every rank, with the same
checks as the serial suite (no crossing in any frame by the independent test,
nothing inside the floor, the energy does not grow), against a serial reference that
rank 0 runs as a separate 1-rank program.  The pairs that span the two ranks are
found only through the bounding-box and point-to-point exchange, and are computed on
both ranks with their energy counted once: a missed pair, a pair counted twice or a
rank-local step bound would move the sheet differently from the serial run.
Tolerance: 1e-6 of the size (Newton's tolerance is ~1e-8 grid spacings)."""
import os
import shutil

import numpy as np
import pytest

import petscdeform
from conftest import PETSc, shared_tmpdir, size_of
from petscdeform.app import run_case
from selfcontact_scenes import COMMON, SCENES, check_frames, energy_recorder
from test_contact_parallel import comm, serial_reference

NRANKS = PETSc.COMM_WORLD.getSize()


@pytest.fixture(scope="module")
def workdir():
    d = shared_tmpdir("selfcontact_par_")
    yield d
    comm().Barrier()
    if comm().Get_rank() == 0:
        shutil.rmtree(d, ignore_errors=True)


def test_folding_sheet_on_two_ranks_matches_one(workdir):
    args = SCENES["folds"] + COMMON + ["-quiet"]
    ref = os.path.join(workdir, "one.h5")
    code, err = serial_reference(args, ref, workdir)
    assert code == 0, f"the serial reference failed ({code}):\n{err}"
    two = os.path.join(workdir, "two.h5")
    records = []
    stats = run_case(PETSc, args, output=two, prepare=energy_recorder(records))
    seen = comm().allgather((stats.status, stats.steps, stats.newton_its))
    assert len(set(seen)) == 1, f"the ranks disagree on the run: {seen}"
    assert stats.status == "ok", stats.status
    comm().Barrier()
    a, b = petscdeform.load(ref), petscdeform.load(two)
    assert b.attrs["mpi_ranks"] == NRANKS
    check_frames(b, records, "folds, 2 ranks")
    L = size_of(a.position)
    err = float(np.abs(a.position - b.position).max()) / L
    assert err <= 1e-6, f"{NRANKS} ranks and 1 differ by {err:.3e} of the size"
    np.testing.assert_allclose(a.fields["min_self_distance"], b.fields["min_self_distance"], atol=1e-6 * L)
