"""-restart: the last complete frame of a results file (position, velocity, time, dt, step,
and with -self_collision the open seam's held pairs)."""
import os

import numpy as np

from ..errors import OutputError


class RestartState:
    """The last frame of a results file: natural-order position and velocity
    (N, M, 3), its time and dt, the number of frames."""

    def __init__(self, position, velocity, t, dt, frames, step=None, dt_next=None, history=(), self_held=None):
        self.position, self.velocity, self.t, self.dt, self.frames = position, velocity, t, dt, frames
        self.step = step
        self.dt_next = dt_next          # -integrator ts: TSAdapt's proposal for the next step
        # -integrator ts: the frames of the steps just before the last one, oldest first,
        # [(position, velocity, t), ...], as many as were asked for and are consecutive steps
        self.history = list(history)
        self.status = None              # the stored run's status attribute
        self.self_held = self_held      # -self_collision: the open seam's held pairs (int64 keys) or None


def read_restart(path, grid, history=0):
    """Read the state to continue from (collective; rank 0 reads, all get it).
    Raises OutputError naming -restart for a missing/unreadable file, no frames,
    no velocity, or a grid that does not match.  history: up to that many frames
    before the last one, if they are the steps just before it (RestartState.history):
    from the frames themselves or else from /restart_history, if that belongs to the
    last frame."""
    comm = grid.comm.tompi4py()
    state = error = None
    if grid.rank == 0:
        try:
            state = _read_last_frame(path, grid.M, grid.N, history)
        except OutputError as exc:
            error = str(exc)
    error = comm.bcast(error, root=0)
    if error is not None:
        raise OutputError(error)
    return comm.bcast(state, root=0)


def _read_last_frame(path, M, N, history=0):
    import h5py
    accepted = "accepted: a petscdeform results file with at least one frame of position and velocity"
    if not os.path.isfile(path):
        raise OutputError(f"-restart: '{path}' does not exist; {accepted}")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise OutputError(f"-restart: cannot read '{path}' as HDF5 ({exc}); {accepted}")
    with f:
        if "position" not in f or "time" not in f:
            raise OutputError(f"-restart: '{path}' has no frames (no position/time dataset); {accepted}")
        if "velocity" not in f:
            raise OutputError(f"-restart: '{path}' has no velocity dataset; {accepted}")
        T = min(f["time"].shape[0], f["position"].shape[0], f["velocity"].shape[0])
        if "frames" in f.attrs:          # frames complete on disk (a killed run may leave a partial one)
            T = min(T, int(f.attrs["frames"]))
        if T == 0:
            raise OutputError(f"-restart: '{path}' has no frames; {accepted}")
        shape = f["position"].shape[1:]
        if tuple(shape) != (N, M, 3):
            raise OutputError(f"-restart: '{path}' holds a {shape[1]} x {shape[0]} grid but this run has "
                              f"{M} x {N}; accepted: the same scene and grid as the stored run")
        k = T - 1
        pos = f["position"][k]
        vel = f["velocity"][k]
        t = float(f["time"][k])
        dt = float(f["dt"][k]) if "dt" in f and f["dt"].shape[0] > k else None
        dt_next = float(f["dt_next"][k]) if "dt_next" in f and f["dt_next"].shape[0] > k else None
        if dt_next is not None and not np.isfinite(dt_next):
            dt_next = None
        step = int(f["step"][k]) if "step" in f and f["step"].shape[0] > k and f["step"][k] >= 0 else None
        held = f.get("self_contact/held")
        self_held = np.asarray(held[k], np.int64) if held is not None and held.shape[0] > k else None
        status = f.attrs.get("status")
        status = status.decode() if isinstance(status, bytes) else (str(status) if status is not None else None)
        past = []
        if history and step is not None:
            for j in range(1, min(history, k) + 1):
                if int(f["step"][k - j]) != step - j:
                    break
                past.insert(0, (f["position"][k - j], f["velocity"][k - j], float(f["time"][k - j])))
            if len(past) < min(history, step):
                past = _stored_history(f, k, step, history) or past
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(vel))):
        raise OutputError(f"-restart: the last frame of '{path}' is not finite; {accepted}")
    state = RestartState(pos, vel, t, dt, T, step, dt_next, past, self_held)
    state.status = status
    return state


def _stored_history(f, k, step, history):
    """Up to `history` states of the steps just before frame k (step `step`) from
    /restart_history (written with every frame, docs/interface.md), oldest first, or
    None when it is absent, belongs to another frame (a run killed after writing it and
    before completing its frame) or is not the consecutive steps before `step`."""
    g = f.get("restart_history")
    if g is None or int(g.attrs.get("frame", -1)) != k or int(g.attrs.get("step", -1)) != step:
        return None
    steps = np.asarray(g["step"][:], np.int64)
    n = min(history, len(steps))
    if n == 0 or not np.array_equal(steps[len(steps) - n:], np.arange(step - n, step)):
        return None
    i = len(steps) - n
    return [(g["position"][j], g["velocity"][j], float(g["time"][j])) for j in range(i, len(steps))]
