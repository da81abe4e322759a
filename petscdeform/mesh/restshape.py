"""Rest shapes and their parametrisation (docs/model.md section 1, docs/interface.md 'Scene').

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


def _angles(m, M, welded):
    """t_m = 2 pi m/M (welded: a1 periodic) or 2 pi m/(M-1) (open: the seam
    column m = M-1 duplicates m = 0, and is made to coincide with it exactly)."""
    m = np.asarray(m)
    if welded:
        return 2.0 * np.pi * (m % M) / M
    t = 2.0 * np.pi * m / (M - 1)
    return np.where(m == M - 1, 0.0, t)


@dataclass(frozen=True)
class Cylinder(RestShape):
    radius: float = 1.0
    length: float = 2.0
    welded: bool = True
    M: int = 3
    origin: tuple = (0.0, 0.0, 0.0)

    def positions(self, m, n):
        """Node (R cos t_m, n h2, R sin t_m)."""
        t = _angles(m, self.M, self.welded)
        tt, nn = np.meshgrid(t, np.asarray(n, float))
        r = np.stack([self.radius * np.cos(tt), nn * self.h2, self.radius * np.sin(tt)], axis=-1)
        return r + np.asarray(self.origin)


@dataclass(frozen=True)
class Sphere(RestShape):
    radius: float = 1.0
    welded: bool = True
    M: int = 3
    N: int = 3
    origin: tuple = (0.0, 0.0, 0.0)

    def positions(self, m, n):
        """Node R (cos s_n cos t_m, sin s_n, cos s_n sin t_m), s_n = -pi/2 + pi n/(N-1).
        The pole rows n = 0 and N-1 are coincident nodes (cos s_n is set to 0
        exactly there), so their a1 edges have rest length 0 and normal 0."""
        n = np.asarray(n)
        s = -0.5 * np.pi + np.pi * n / (self.N - 1)
        cs = np.where((n == 0) | (n == self.N - 1), 0.0, np.cos(s))
        ss = np.where(n == 0, -1.0, np.where(n == self.N - 1, 1.0, np.sin(s)))
        t = _angles(m, self.M, self.welded)
        tt, cc = np.meshgrid(t, cs)
        _, sn = np.meshgrid(t, ss)
        R = self.radius
        r = np.stack([R * cc * np.cos(tt), R * sn, R * cc * np.sin(tt)], axis=-1)
        return r + np.asarray(self.origin)


@dataclass(frozen=True)
class Torus(RestShape):
    radii: tuple = (1.0, 0.3)
    M: int = 3
    N: int = 3
    origin: tuple = (0.0, 0.0, 0.0)

    def positions(self, m, n):
        """Node ((R + r cos s_n) cos t_m, r sin s_n, (R + r cos s_n) sin t_m),
        t_m = 2 pi m/M, s_n = 2 pi n/N: periodic in both directions."""
        R, r = self.radii
        t = 2.0 * np.pi * (np.asarray(m) % self.M) / self.M
        s = 2.0 * np.pi * (np.asarray(n) % self.N) / self.N
        tt, ss = np.meshgrid(t, s)
        ring = R + r * np.cos(ss)
        x = np.stack([ring * np.cos(tt), r * np.sin(ss), ring * np.sin(tt)], axis=-1)
        return x + np.asarray(self.origin)


def make_rest_shape(cfg, M, N):
    if cfg.scene == "sheet":
        W, H = cfg.sheet_size
        return Sheet(name="sheet", h1=W / (M - 1), h2=H / (N - 1), periodic=(False, False),
                     size=cfg.sheet_size, plane=cfg.sheet_plane, origin=cfg.origin)
    welded = cfg.seam == "welded"
    if cfg.scene == "cylinder":
        R = cfg.cylinder_radius
        h1 = 2.0 * np.pi * R / (M if welded else M - 1)
        return Cylinder(name="cylinder", h1=h1, h2=cfg.cylinder_length / (N - 1), periodic=(welded, False),
                        radius=R, length=cfg.cylinder_length, welded=welded, M=M, origin=cfg.origin)
    if cfg.scene == "sphere":
        R = cfg.sphere_radius
        h1 = 2.0 * np.pi * R / (M if welded else M - 1)
        return Sphere(name="sphere", h1=h1, h2=np.pi * R / (N - 1), periodic=(welded, False),
                      radius=R, welded=welded, M=M, N=N, origin=cfg.origin)
    if cfg.scene == "torus":
        R, r = cfg.torus_radii
        return Torus(name="torus", h1=2.0 * np.pi * R / M, h2=2.0 * np.pi * r / N, periodic=(True, True),
                     radii=(R, r), M=M, N=N, origin=cfg.origin)
    raise ValueError(cfg.scene)
