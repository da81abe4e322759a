"""The contact barrier on 2 ranks (run under `mpiexec -n 2 python tests/mpi/run.py`):
a drop onto a tilted plane and onto a bumpy point cloud (tests/contact_scenes.py),
in-process through run_case on every rank, against a serial reference that
rank 0 runs as a separate 1-rank program (conftest.run: its environment is
stripped of this job's MPI variables).  The barrier's energy, its max_step and
the start check are collective (allreduce), so a rank that used its own bound
or its own energy would move the sheet differently from the serial run.

Tolerance: 1e-6 of the sheet's size (Newton stops at ~1e-8 grid spacings, and the
2-rank MUMPS factorisation and reductions differ from the serial ones at
roundoff).  Every rank asserts on the same data (files read after a barrier,
stats gathered).
"""
import os
import shutil

import numpy as np
import pytest

import petscdeform
from conftest import PETSc, serial_reference, shared_tmpdir, size_of          # tests/conftest.py (loaded by both runs)
from contact_scenes import parallel_scene, write_cloud
from petscdeform.app import run_case

NRANKS = PETSc.COMM_WORLD.getSize()


def comm():
    return PETSc.COMM_WORLD.tompi4py()


@pytest.fixture(scope="module")
def workdir():
    d = shared_tmpdir("contact_par_")
    if comm().Get_rank() == 0:
        write_cloud(os.path.join(d, "floor.ply"))
    comm().Barrier()
    yield d
    comm().Barrier()
    if comm().Get_rank() == 0:
        shutil.rmtree(d, ignore_errors=True)


@pytest.mark.parametrize("kind", ["plane", "points"])
def test_contact_drop_on_two_ranks_matches_one(workdir, kind):
    args = parallel_scene(kind, os.path.join(workdir, "floor.ply"))
    ref = os.path.join(workdir, f"{kind}_one.h5")
    code, err = serial_reference(args, ref, workdir)
    assert code == 0, f"the serial reference failed ({code}):\n{err}"
    two = os.path.join(workdir, f"{kind}_two.h5")
    stats = run_case(PETSc, args, output=two)
    seen = comm().allgather((stats.status, stats.steps, stats.newton_its, stats.linear_its))
    assert len(set(seen)) == 1, f"the ranks disagree on the run: {seen}"
    assert stats.status == "ok", stats.status
    comm().Barrier()
    a, b = petscdeform.load(ref), petscdeform.load(two)
    assert a.attrs["mpi_ranks"] == 1 and b.attrs["mpi_ranks"] == NRANKS
    assert a.status == b.status == "completed"
    assert a.position.shape == b.position.shape and a.frames == stats.steps + 1
    L = size_of(a.position)
    err = float(np.abs(a.position - b.position).max()) / L
    assert err <= 1e-6, f"{kind}: {NRANKS} ranks and 1 differ by {err:.3e} of the size"
    np.testing.assert_array_equal(a.fields["nodes_inside"], b.fields["nodes_inside"])
    np.testing.assert_allclose(a.fields["min_clearance"], b.fields["min_clearance"], atol=1e-6 * L)
    assert np.all(b.fields["nodes_inside"] == 0) and b.fields["min_clearance"].min() > 0
    assert b.fields["min_clearance"].min() < float(b.attrs["contact_distance"])     # contact happened
    assert a.attrs["contact_stiffness"] == b.attrs["contact_stiffness"]
    # the contact is uneven: the rank that touches first is not the rank that touches last
    assert np.ptp(b.position[-1][..., 1]) > 1e-3 * L
