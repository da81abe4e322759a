"""Rest shapes and their parametrisation (MODEL.md section 1, INTERFACE.md 'Scene').

A rest shape maps grid indices (m, n) to exact node positions and sets the
parameter spacings h1, h2 and which directions are periodic (welded seams).
"""
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RestShape:
    name: str
    h1: float
    h2: float
    periodic: tuple

    def positions(self, m, n):
        raise NotImplementedError


@dataclass(frozen=True)
class Sheet(RestShape):
    size: tuple = (1.0, 1.0)
    plane: str = "xy"
    origin: tuple = (0.0, 0.0, 0.0)

    def positions(self, m, n):
        """Node (m, n) at origin + (m h1, n h2, 0) ('xy') or (m h1, 0, n h2) ('xz')."""
        mm, nn = np.meshgrid(np.asarray(m, float), np.asarray(n, float))
        r = np.zeros(mm.shape + (3,))
        r[..., 0] = mm * self.h1
        if self.plane == "xy":
            r[..., 1] = nn * self.h2
        else:
            r[..., 2] = nn * self.h2
        return r + np.asarray(self.origin)


def make_rest_shape(cfg, M, N):
    if cfg.scene == "sheet":
        W, H = cfg.sheet_size
        return Sheet(name="sheet", h1=W / (M - 1), h2=H / (N - 1), periodic=(False, False),
                     size=cfg.sheet_size, plane=cfg.sheet_plane, origin=cfg.origin)
    raise ValueError(cfg.scene)
