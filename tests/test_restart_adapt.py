"""Divergence handling, -adapt, checkpoint/restart and a SIGKILL'd run (issue 5,
items 3 and 4), through the real program."""
import os
import re
import signal
import subprocess
import time

import numpy as np
import pytest

from conftest import DIRECT, FIG1, input_error, read_h5, run, run_inprocess
from runner import child_env, command, session_groups

# the paper's Figure 1 sheet at h = 1/20: the semi-implicit scheme blows up (docs/model.md 9)
FINE = ["-sheet_size", "1,1", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "0.3", "-dt", "0.03",
        "-pin", "0,-1,-1,-1", "-gravity", "0,0,-9.8", "-damping", "0"]


@pytest.mark.parametrize("nranks", [1, 2])
def test_restart_equals_uninterrupted(tmp_path, nranks):
    """40 steps in one go against 20 steps, then -restart to 40 (appending to the
    same file): the same final state to 1e-10 with a direct solver, the same
    output times, and the velocity carried over (eq. 24 needs V_t).  (1 rank
    in-process, 2 ranks through the real program.)"""
    common = ["-options_file", FIG1, "-output_every", "7"] + DIRECT
    for args in (["-steps", "40", "-output", "a.h5"], ["-steps", "20", "-output", "b.h5"],
                 ["-steps", "40", "-restart", "b.h5"]):
        if nranks == 1:
            run_inprocess(common + args, cwd=tmp_path, check=True)
        else:
            run(common + args, nranks=nranks, cwd=tmp_path)
    a = read_h5(tmp_path / "a.h5")
    b = read_h5(tmp_path / "b.h5")
    ba = b["attrs"]
    scale = np.ptp(a["position"][0].reshape(-1, 3), axis=0).max()
    assert np.abs(a["position"][-1] - b["position"][-1]).max() <= 1e-10 * scale
    assert np.abs(a["velocity"][-1] - b["velocity"][-1]).max() <= 1e-10 * np.abs(a["velocity"][-1]).max()
    # b holds 0, 7, 14, 20 (the first run's last frame), then 21, 28, 35, 40
    assert np.allclose(b["time"], 0.03 * np.array([0, 7, 14, 20, 21, 28, 35, 40]))
    assert list(b["step"]) == [0, 7, 14, 20, 21, 28, 35, 40]
    assert b["position"].shape[0] == len(b["time"]) == b["velocity"].shape[0]
    # every common frame agrees
    for k, t in enumerate(a["time"]):
        j = int(np.argmin(np.abs(b["time"] - t)))
        assert abs(b["time"][j] - t) < 1e-12
        assert np.abs(a["position"][k] - b["position"][j]).max() <= 1e-10 * scale
    assert ba["status"] == "completed" and int(ba["restarts"]) == 1
    assert ba["restart1:frame"] == 4
    # the XDMF sidecar lists every frame, old and new
    xmf = (tmp_path / "b.xmf").read_text()
    assert xmf.count("<Grid Name=\"frame") == 8


def test_restart_to_another_file(tmp_path):
    """-restart F -output G leaves F alone and starts G with F's last frame."""
    common = ["-options_file", FIG1, "-output_every", "1"] + DIRECT
    run(common + ["-steps", "10", "-output", "f.h5"], cwd=tmp_path)
    before = read_h5(tmp_path / "f.h5")
    run(common + ["-steps", "15", "-restart", "f.h5", "-output", "g.h5"], cwd=tmp_path)
    after = read_h5(tmp_path / "f.h5")
    g = read_h5(tmp_path / "g.h5")
    ga = g["attrs"]
    assert after["position"].shape == before["position"].shape
    assert np.array_equal(g["position"][0], before["position"][-1])
    assert np.allclose(g["time"], 0.03 * np.arange(10, 16))
    assert ga["status"] == "completed"


def test_restart_bad_inputs(in_tmp):
    """A -restart file that is missing, not HDF5, without frames, without velocity
    or of another grid is refused before anything runs: one line naming -restart
    and what is wrong (in-process; exit status and stderr: test_runs.py)."""
    import h5py
    common = ["-options_file", FIG1, "-steps", "3"]
    input_error(common + ["-restart", "missing.h5"], ["-restart"], ["missing.h5", "does not exist"])
    (in_tmp / "junk.h5").write_text("not hdf5")
    input_error(common + ["-restart", "junk.h5"], ["-restart"], ["junk.h5", "cannot read"])
    with h5py.File(in_tmp / "empty.h5", "w") as f:
        f.create_dataset("time", shape=(0,), maxshape=(None,))
        f.create_dataset("position", shape=(0, 21, 21, 3), maxshape=(None, 21, 21, 3))
        f.create_dataset("velocity", shape=(0, 21, 21, 3), maxshape=(None, 21, 21, 3))
    input_error(common + ["-restart", "empty.h5"], ["-restart"], ["empty.h5", "no frames"])
    assert run_inprocess(common + ["-output", "novel.h5"]).status == "ok"
    with h5py.File(in_tmp / "novel.h5", "r+") as f:
        del f["velocity"]
    input_error(common + ["-restart", "novel.h5"], ["-restart"], ["novel.h5", "no velocity"])
    assert run_inprocess(common + ["-output", "g21.h5"]).status == "ok"
    input_error(common + ["-restart", "g21.h5", "-da_grid_x", "11"], ["-restart"], ["21 x 21", "11 x 21"])


def test_dt_min_larger_than_dt(in_tmp):
    input_error(["-options_file", FIG1, "-dt_min", "0.1"], ["-dt_min"], ["0.1", "0.03", "dt_min <= dt"])
    input_error(["-options_file", FIG1, "-max_stretch", "1"], ["-max_stretch"], ["'1'", "> 1"])


def test_blow_up_stops_with_one_message_and_finite_frames(tmp_path):
    """The semi-implicit scheme on the h = 1/20 sheet: the run stops (exit 3) with
    one message naming the step, the time and the cause; every frame is finite."""
    proc = run(FINE + ["-steps", "40", "-output", "blow.h5"], cwd=tmp_path, check=False)
    assert proc.returncode == 3, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr
    m = re.search(r"step (\d+) \(t = ([0-9.e+-]+), dt = 0.03\): (.*)", lines[0])
    assert m, lines[0]
    step, t = int(m.group(1)), float(m.group(2))
    assert abs(t - 0.03 * step) < 1e-9
    assert "-max_stretch" in m.group(3) or "not finite" in m.group(3) or "did not converge" in m.group(3)
    d = read_h5(tmp_path / "blow.h5")
    assert d["position"].shape[0] == step and np.isfinite(d["position"]).all()
    assert np.isfinite(d["velocity"]).all()
    assert d["attrs"]["status"].startswith("failed: step %d" % step)


def test_adapt_recovers_a_failing_case(tmp_path):
    """The same case with -adapt completes and is *right*: steps are halved
    (reported), output times follow the actual steps, every frame is finite, and
    the final state matches a fixed small-dt run of the same scheme (stable at
    dt = 0.03/32) to 2% of the sheet size, not a state held at the blow-up bound."""
    common = FINE[:FINE.index("-dt")] + FINE[FINE.index("-dt") + 2:] + ["-t_final", "0.9"]
    proc = run(common + ["-dt", "0.03", "-adapt", "-dt_min", "1e-4", "-output", "ad.h5"],
               cwd=tmp_path, quiet=False)
    m = re.search(r"(\d+) dt reduction\(s\)", proc.stdout)
    assert m and int(m.group(1)) > 0, proc.stdout
    run(common + ["-dt", "0.0009375", "-output_every", "1000", "-output", "ref.h5"], cwd=tmp_path)
    f = read_h5(tmp_path / "ad.h5")
    attrs = f["attrs"]
    ref = read_h5(tmp_path / "ref.h5")
    assert attrs["status"] == "completed"
    t = f["time"]
    assert abs(t[-1] - 0.9) < 1e-12 and abs(ref["time"][-1] - 0.9) < 1e-12
    assert np.all(np.diff(t) > 0) and np.all(np.diff(t) <= 0.03 + 1e-12)
    assert f["dt"].min() < 0.03 / 4 and f["dt"].min() >= 1e-4
    assert np.isfinite(f["position"]).all()
    err = np.abs(f["position"][-1] - ref["position"][-1]).max()
    assert err < 0.02, err              # the sheet is 1 x 1
    edge = np.linalg.norm(np.diff(f["position"][-1], axis=1), axis=-1).max()
    assert edge < 3 * (1.0 / 20)


def _kill_run(proc):
    """SIGKILL the process group of the launcher and of each rank at once."""
    groups = session_groups(proc.pid) | {proc.pid}
    for g in groups:
        try:
            os.killpg(g, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return groups


def _frames_in_xmf(path):
    try:
        return open(path).read().count('<Grid Name="frame')
    except OSError:
        return 0


def test_sigkill_leaves_readable_frames(tmp_path):
    """Kill a real 2-rank run with SIGKILL mid-run (the process groups of the
    launcher and of both ranks, which Open MPI puts in groups of their own): the
    file opens, holds every frame flushed before the kill (finite, in order), and
    can be restarted from."""
    import h5py
    scene = ["-options_file", FIG1, "-da_grid_x", "65", "-da_grid_y", "65", "-output_every", "1"] + DIRECT
    args = scene + ["-steps", "100000", "-output", "k.h5"]
    proc = subprocess.Popen(command(args, nranks=2), cwd=tmp_path, env=child_env(),
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        deadline = time.monotonic() + 120
        while _frames_in_xmf(tmp_path / "k.xmf") < 5 and time.monotonic() < deadline:
            assert proc.poll() is None, "the run ended before it could be killed"
            time.sleep(0.05)
        assert _frames_in_xmf(tmp_path / "k.xmf") >= 5
        time.sleep(0.37)            # land somewhere inside a later frame
        groups = session_groups(proc.pid)
        assert len(groups) >= 3, groups      # the launcher and its two ranks
    finally:
        _kill_run(proc)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 10
    while session_groups(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not session_groups(proc.pid), "a rank survived the kill"
    seen = _frames_in_xmf(tmp_path / "k.xmf")
    with h5py.File(tmp_path / "k.h5", "r") as f:
        T = int(f.attrs["frames"])          # complete frames; a partial one may follow
        assert T >= seen >= 5
        assert f["time"].shape[0] in (T, T + 1) and f["position"].shape[0] in (T, T + 1)
        pos = f["position"][:T]
        vel = f["velocity"][:T]
        assert f.attrs["status"] == "running"
        assert np.all(np.diff(f["time"][:T]) > 0)
    assert np.isfinite(pos).all() and np.isfinite(vel).all()
    # a killed run continues from its last complete frame
    run(scene + ["-steps", str(T + 2), "-restart", "k.h5"], nranks=2, cwd=tmp_path)
    d = read_h5(tmp_path / "k.h5")
    attrs = d["attrs"]
    assert attrs["status"] == "completed" and np.isfinite(d["position"]).all()
    assert d["time"].shape[0] == d["position"].shape[0] == T + 3
    assert np.allclose(d["time"], 0.03 * np.arange(T + 3))
