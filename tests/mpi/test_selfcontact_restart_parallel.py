"""-restart with -self_collision on 2 ranks (run under `mpiexec -n 2 python tests/mpi/run.py`):
the open-seam cylinder of tests/selfcontact_scenes.seam_restart_scene, whose seam
columns 0 and M-1 lie on different ranks, so that the held pairs span the ranks.
Interrupted after 9 steps and restarted, it equals the uninterrupted 2-rank run;
and a file written by 1 rank restarts on 2 to the 2-rank run's state (the held set
is made of natural node ids: independent of the rank count).  Tolerances: 1e-10
of the size on the same ranks (a direct solver), 1e-6 across rank counts."""
import os
import shutil

import h5py
import numpy as np
import pytest

import petscdeform
from conftest import DIRECT, PETSc, serial_reference, shared_tmpdir, size_of
from petscdeform.app import run_case
from selfcontact_scenes import seam_restart_scene

AT, STEPS = 9, 12


def comm():
    return PETSc.COMM_WORLD.tompi4py()


@pytest.fixture(scope="module")
def workdir():
    d = shared_tmpdir("selfrestart_par_")
    yield d
    comm().Barrier()
    if comm().Get_rank() == 0:
        shutil.rmtree(d, ignore_errors=True)


def held_sets(path):
    with h5py.File(path, "r") as f:
        return [tuple(np.asarray(h, np.int64)) for h in f["self_contact/held"]]


def run(args):
    stats = run_case(PETSc, args + ["-quiet"])
    seen = comm().allgather(stats.status)
    assert set(seen) == {"ok"}, seen
    comm().Barrier()


def test_open_seam_restart_on_two_ranks(workdir):
    if comm().Get_rank() == 0:
        args = seam_restart_scene(workdir) + DIRECT
    args = comm().bcast(args if comm().Get_rank() == 0 else None, root=0)
    one = os.path.join(workdir, "one.h5")
    code, err = serial_reference(args + ["-steps", str(AT)], one, workdir)
    assert code == 0, f"the serial run failed ({code}):\n{err}"
    a = os.path.join(workdir, "a.h5")
    b = os.path.join(workdir, "b.h5")
    c = os.path.join(workdir, "c.h5")
    run(args + ["-steps", str(STEPS), "-output", a])
    run(args + ["-steps", str(AT), "-output", b])
    run(args + ["-steps", str(STEPS), "-restart", b])
    run(args + ["-steps", str(STEPS), "-restart", one, "-output", c])
    A, B, C = petscdeform.load(a), petscdeform.load(b), petscdeform.load(c)
    assert A.attrs["mpi_ranks"] == B.attrs["mpi_ranks"] == comm().Get_size()
    L = size_of(A.position)
    assert np.abs(A.position - B.position).max() <= 1e-10 * L
    assert held_sets(a) == held_sets(b)
    assert len(held_sets(a)[0]) > 0
    # the 1-rank file restarted on 2 ranks: its frames after the restart frame
    assert np.abs(A.position[AT:] - C.position).max() <= 1e-6 * L
    assert held_sets(c) == held_sets(a)[AT:]
