"""Reading a results file back: `load(path)` for scripts, studies, tests and
notebooks (h5py only: no PETSc or MPI needed).

    r = petscdeform.load("run.h5")
    r.position        # (T, N, M, 3) float64, the complete frames only
    r.velocity, r.time, r.dt, r.step       # (T, N, M, 3), (T,), (T,), (T,) or None
    r.fields          # other per-frame datasets: min_clearance, nodes_inside, ...
    r.attrs           # root attributes (str values decoded)
    r.mesh_points, r.mesh_quads, r.frames (selected), r.frames_total, r.status

A frame counts when the root attribute `frames` (written after each frame's
data) includes it, so a file of a killed run gives its complete frames.
"""
import os
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

FRAME_DATASETS = ("position", "velocity", "time", "dt", "step")


class ResultsError(ValueError):
    """A file that is not a readable petscdeform results file (the message says why)."""


@dataclass
class Results:
    path: str
    position: np.ndarray
    time: np.ndarray
    velocity: Optional[np.ndarray] = None
    dt: Optional[np.ndarray] = None
    step: Optional[np.ndarray] = None
    fields: dict = field(default_factory=dict)
    attrs: dict = field(default_factory=dict)
    mesh_points: Optional[np.ndarray] = None
    mesh_quads: Optional[np.ndarray] = None
    frames_total: int = 0                     # complete frames in the file (before `frames` selects)

    @property
    def frames(self):
        return self.position.shape[0]

    @property
    def status(self):
        return self.attrs.get("status")

    @property
    def rest(self):
        """Frame 0's geometry (N*M, 3): /mesh/points, or the first position."""
        return self.mesh_points if self.mesh_points is not None else self.position[0].reshape(-1, 3)


def _decode(v):
    return v.decode() if isinstance(v, bytes) else v


def load(path, frames=None):
    """The results in `path`; `frames` (a slice or index array) selects frames
    among the complete ones.  Raises ResultsError."""
    import h5py
    if not os.path.isfile(path):
        raise ResultsError(f"{path}: no such file")
    try:
        f = h5py.File(path, "r")
    except OSError as exc:
        raise ResultsError(f"{path}: not a readable HDF5 file ({exc})") from None
    with f:
        if "position" not in f or "time" not in f:
            raise ResultsError(f"{path}: not a petscdeform results file (no position/time dataset)")
        pos = f["position"]
        if pos.ndim != 4 or pos.shape[-1] != 3:
            raise ResultsError(f"{path}: 'position' has shape {pos.shape}, expected (T, N, M, 3)")
        n = min(pos.shape[0], f["time"].shape[0])
        if "frames" in f.attrs:
            n = min(n, int(f.attrs["frames"]))
        sel = np.arange(n)
        if frames is not None:
            sel = sel[frames]
        sel = np.atleast_1d(sel)
        if frames is not None and np.any(np.diff(sel) <= 0):
            raise ResultsError(f"{path}: frames must be selected in increasing order")

        def take(name):
            if name not in f or f[name].shape[0] < n:
                return None
            if frames is None:
                return f[name][:n]
            return f[name][sorted(set(sel.tolist()))] if sel.size else f[name][:0]
        attrs = {k: _decode(v) for k, v in f.attrs.items()}
        out = Results(path=path, position=take("position"), time=take("time"), velocity=take("velocity"),
                      dt=take("dt"), step=take("step"), attrs=attrs,
                      mesh_points=f["mesh/points"][()] if "mesh/points" in f else None,
                      mesh_quads=f["mesh/quadrilaterals"][()] if "mesh/quadrilaterals" in f else None,
                      frames_total=n)
        for name, ds in f.items():
            if isinstance(ds, h5py.Dataset) and name not in FRAME_DATASETS and ds.ndim >= 1 \
                    and ds.shape[0] >= n:
                out.fields[name] = take(name)
    return out
