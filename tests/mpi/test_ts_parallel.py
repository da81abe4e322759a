"""-integrator ts on 2 ranks (run under `mpiexec -n 2 python tests/mpi/run.py`):
alpha2 with error control and bdf2 at fixed dt (moving pins, wind), in-process through run_case
on every rank, against a serial reference that rank 0 runs as a separate 1-rank
program (conftest.run: its environment is stripped of this job's MPI variables).
The TS's norms (error estimate, Newton) are collective; a rank that used its own
would pick another dt or stop Newton elsewhere.  With MUMPS the runs agree to
roundoff (measured 3e-15 at fixed dt; with error control the same steps are
taken and the states agree to 1e-13)."""
import os
import shutil

import numpy as np
import pytest

import petscdeform
from conftest import DIRECT, PETSc, serial_reference, shared_tmpdir          # tests/conftest.py
from petscdeform.app import run_case

SCENE = ["-da_grid_x", "9", "-da_grid_y", "8", "-sheet_plane", "xz", "-pin", "0,-1,-1,-1", "-mass", "1",
         "-damping", "0.2", "-eta", "0.3", "-integrator", "ts", "-t_final", "0.3", "-quiet"] + DIRECT


def comm():
    return PETSc.COMM_WORLD.tompi4py()


@pytest.fixture
def workdir():
    d = shared_tmpdir("ts_")
    yield d
    comm().Barrier()
    if comm().Get_rank() == 0:
        shutil.rmtree(d, ignore_errors=True)


def _one_and_two(workdir, args, agree):
    """The run of args on 1 rank (a subprocess) and on this job's ranks: (stats, the
    1-rank results, these ranks' results); the ranks agree on the status, the steps and
    agree(stats), and the run is ok."""
    ref = os.path.join(workdir, "one.h5")
    code, err = serial_reference(args, ref, workdir)
    assert code == 0, f"the serial reference failed ({code}):\n{err}"
    two = os.path.join(workdir, "two.h5")
    stats = run_case(PETSc, args, output=two)
    seen = comm().allgather((stats.status, stats.steps, agree(stats)))
    assert len(set(seen)) == 1, f"the ranks disagree on the run: {seen}"
    assert stats.status == "ok", stats.status
    comm().Barrier()
    return stats, petscdeform.load(ref), petscdeform.load(two)


@pytest.mark.parametrize("ts", [["-ts_type", "alpha2", "-ts_rtol", "1e-3", "-ts_atol", "1e-3"],
                                ["-ts_type", "bdf", "-ts_adapt_type", "none", "-dt", "0.01",
                                 "-pin_velocity", "0.3,0,0", "-wind", "0,0,2"]],
                         ids=["alpha2-adapt", "bdf2-moving-pins-wind"])
def test_ts_on_two_ranks_matches_one(workdir, ts):
    args = SCENE + ts + ["-output_every", "10"]
    stats, a, b = _one_and_two(workdir, args, lambda s: s.rejected_steps)
    assert a.attrs["mpi_ranks"] == 1 and b.attrs["mpi_ranks"] == comm().Get_size()
    assert a.position.shape == b.position.shape
    assert np.abs(a.time - b.time).max() < 1e-12 and b.time[-1] == 0.3
    assert np.abs(a.position - b.position).max() < 1e-10
    assert np.abs(a.velocity - b.velocity).max() < 1e-9


def test_ts_barrier_on_two_ranks_matches_one(workdir):
    """-contact barrier (the ts default) on a sphere: the CCD cut of each Newton
    update is a minimum over the ranks, the barrier's force and Hessian rank-local."""
    args = ["-da_grid_x", "7", "-da_grid_y", "7", "-sheet_plane", "xz", "-mass", "1", "-damping", "0.2",
            "-eta", "1", "-obstacle", "sphere", "-obstacle_center", "0.5,-0.3,0.5", "-obstacle_radius", "0.25",
            "-contact_distance", "0.08", "-contact_stiffness", "300", "-pin", "0,0,-1,0", "-integrator", "ts",
            "-t_final", "0.3", "-quiet", "-ts_rtol", "1e-3", "-ts_atol", "1e-3", "-output_every", "10"] + DIRECT
    ref = os.path.join(workdir, "one.h5")
    code, err = serial_reference(args, ref, workdir)
    assert code == 0, f"the serial reference failed ({code}):\n{err}"
    two = os.path.join(workdir, "two.h5")
    stats = run_case(PETSc, args, output=two)
    assert stats.status == "ok" and stats.inside_steps == 0, stats.status
    comm().Barrier()
    a, b = petscdeform.load(ref), petscdeform.load(two)
    assert a.position.shape == b.position.shape and b.time[-1] == 0.3
    assert np.abs(a.position - b.position).max() < 1e-10


def test_error_estimate_on_two_ranks_matches_one(workdir):
    """-ts_error_estimate (the companion run at -ts_rtol x 0.1, its collective max
    norm): 1 and 2 ranks give the same estimate per frame (to 1e-10 of it) and the
    same companion steps."""
    args = SCENE + ["-ts_type", "alpha2", "-ts_rtol", "1e-2", "-ts_atol", "1e-2", "-ts_error_estimate",
                    "-output_every", "10"]
    stats, a, b = _one_and_two(workdir, args, lambda s: s.error_estimate)
    ea, eb = a.fields["error_estimate"], b.fields["error_estimate"]
    assert len(ea) == len(eb) == len(a.time) and ea[-1] > 0
    assert np.abs(ea - eb).max() <= 1e-10 * ea.max()
    assert a.attrs["error_estimate_companion_steps"] == b.attrs["error_estimate_companion_steps"] > stats.steps


def test_ts_restart_replay_on_two_ranks(workdir):
    """-restart of bdf2 with error control (-ts_error_per unit_step, written every
    step) on 2 ranks, from a copy of the run cut at half its frames as a kill leaves
    it: the replayed history (each rank its own patch of the stored frames) makes the
    continuation take the same steps to the same state as the uninterrupted 2-rank
    run (measured 0.0), and that run agrees with 1 rank (measured 4e-15)."""
    args = SCENE + ["-ts_type", "bdf", "-dt", "0.01", "-ts_rtol", "1e-3", "-ts_atol", "1e-3", "-output_every", "1",
                    "-t_final", "0.15"]
    one, two, cut = (os.path.join(workdir, f) for f in ("one.h5", "two.h5", "cut.h5"))
    code, err = serial_reference(args, one, workdir)
    assert code == 0, f"the serial reference failed ({code}):\n{err}"
    run_case(PETSc, args, output=two)
    comm().Barrier()
    if comm().Get_rank() == 0:
        import h5py
        shutil.copy(two, cut)
        with h5py.File(cut, "r+") as f:
            f.attrs["frames"] = f["time"].shape[0] // 2
            f.attrs["status"] = "running"                   # as a killed run leaves it
    comm().Barrier()
    run_case(PETSc, args + ["-restart", cut], output=cut)
    comm().Barrier()
    a, b, c = petscdeform.load(one), petscdeform.load(two), petscdeform.load(cut)
    assert c.attrs["restart1:exact"] == "yes"
    assert b.time.shape == c.time.shape and np.abs(b.time - c.time).max() <= 1e-12
    assert np.abs(b.position - c.position).max() <= 1e-12
    assert a.time.shape == b.time.shape and np.abs(a.position - b.position).max() < 1e-10


class _Killed(Exception):
    pass


def test_ts_restart_history_on_two_ranks(workdir):
    """bdf2 with error control written every 3 steps on 2 ranks: a run stopped right
    after half its frames (as a kill there leaves the file: status 'running') holds
    its /restart_history (each rank's patch gathered to natural order); restarted on
    2 ranks it takes the same steps to the same state as the uninterrupted 2-rank run
    (measured 0.0), and restarted on 1 rank from a copy (the history is rank-count
    independent) it is exact too and agrees with the 1-rank run to roundoff."""
    import h5py
    args = SCENE + ["-ts_type", "bdf", "-dt", "0.01", "-ts_rtol", "1e-3", "-ts_atol", "1e-3", "-output_every", "3",
                    "-t_final", "0.2"]
    one, two, cut, cut1 = (os.path.join(workdir, f) for f in ("one.h5", "two.h5", "cut.h5", "cut1.h5"))
    code, err = serial_reference(args, one, workdir)
    assert code == 0, f"the serial reference failed ({code}):\n{err}"
    run_case(PETSc, args, output=two)
    comm().Barrier()
    n = petscdeform.load(two).time.shape[0]

    def prepare(sim):
        frame = sim._frame

        def stop_after(*a):
            frame(*a)
            if sim.writer.frames >= n // 2:
                raise _Killed()
        sim._frame = stop_after
    with pytest.raises(_Killed):
        run_case(PETSc, args, output=cut, prepare=prepare)
    comm().Barrier()
    if comm().Get_rank() == 0:
        shutil.copy(cut, cut1)
        with h5py.File(cut, "r") as f:
            assert int(f.attrs["frames"]) == n // 2 and f["restart_history"].attrs["frame"] == n // 2 - 1
            assert len(f["restart_history/step"]) == 2
    comm().Barrier()
    run_case(PETSc, args + ["-restart", cut], output=cut)
    comm().Barrier()
    code, err = serial_reference(args + ["-restart", cut1], cut1, workdir)
    assert code == 0, f"the serial restart failed ({code}):\n{err}"
    a, b, c, d = (petscdeform.load(p) for p in (one, two, cut, cut1))
    assert c.attrs["restart1:exact"] == "yes" and d.attrs["restart1:exact"] == "yes"
    assert b.time.shape == c.time.shape and np.abs(b.time - c.time).max() <= 1e-12
    assert np.abs(b.position - c.position).max() <= 1e-12
    assert a.time.shape == d.time.shape and np.abs(a.position[-1] - d.position[-1]).max() < 1e-10
