"""Energies of a results file, computed with numpy from docs/model.md (independently of
petscdeform's own code, so that the study checks the program rather than repeating it).

For a sheet (the only scene the stability study uses) on M x N nodes with spacings
h1, h2 and the rest shape's metric G0 (and curvature B0):

    kinetic  E_kin = 1/2 mu h1 h2 sum_nodes |V|^2
    elastic  E_el  = h1 h2 sum_nodes e,   e = 1/4 sum_ij eta_ij (G_ij - G0_ij)^2     (membrane)
                                            + 1/2 beta sum_ij |D_ij+ r|^2              (constant -beta)
                                            + 1/4 sum_ij xi_ij (B_ij - B0_ij)^2        (-xi, eq. 17)

with ij over 11, 12, 21, 22 (so the 12 terms count twice) and each term only where
its difference is defined (docs/model.md sections 2-4).  This is the energy whose gradient
is the elastic force, the one `-monitor` prints; tests/test_stability_study.py
compares the two.
"""
import numpy as np


def _parse_reals(text, n=None):
    vals = [float(v) for v in str(text).split(",") if v.strip()]
    if n is not None and len(vals) == 1:
        vals = vals * n
    return vals


def _attr(attrs, name, default=None):
    v = attrs.get("option:" + name, default)
    if isinstance(v, bytes):
        v = v.decode()
    return v


class SheetEnergy:
    """Energy of frames of a flat sheet (M x N nodes, spacings h1, h2)."""

    def __init__(self, M, N, h1, h2, mass, eta, xi=(0.0, 0.0, 0.0), beta=None):
        self.M, self.N, self.h1, self.h2 = M, N, h1, h2
        self.mass = mass
        self.eta = np.broadcast_to(np.asarray(eta, float), (3,))
        self.xi = np.broadcast_to(np.asarray(xi, float), (3,))
        self.beta = beta
        mm, nn = np.meshgrid(np.arange(M, dtype=float), np.arange(N, dtype=float))
        rest = np.stack([mm * h1, np.zeros_like(mm), nn * h2], axis=-1)       # (N, M, 3)
        self.G0 = self.metric(rest)
        self.B0 = self.curvature(rest)

    @classmethod
    def from_attrs(cls, attrs):
        scene = _attr(attrs, "-scene", "sheet")
        if scene != "sheet":
            raise ValueError(f"energy: only sheets are supported, not '{scene}'")
        M, N = (int(v) for v in attrs["grid"])
        h1, h2 = (float(v) for v in attrs["h"])
        beta = _attr(attrs, "-beta", "unset")
        beta = None if beta in (None, "unset", "none", "") else float(beta)
        return cls(M, N, h1, h2, float(_attr(attrs, "-mass")),
                   _parse_reals(_attr(attrs, "-eta"), 3), _parse_reals(_attr(attrs, "-xi", "0"), 3), beta)

    # differences on a (..., N, M, 3) array; axis -2 is m (a1), axis -3 is n (a2)
    def _d1(self, R):
        return (R[..., :, 1:, :] - R[..., :, :-1, :]) / self.h1          # (N, M-1): m < M-1

    def _d2(self, R):
        return (R[..., 1:, :, :] - R[..., :-1, :, :]) / self.h2          # (N-1, M)

    def metric(self, R):
        """[G11 (N, M-1), G12 (N-1, M-1), G22 (N-1, M)] where defined."""
        d1, d2 = self._d1(R), self._d2(R)
        G11 = np.sum(d1 * d1, -1)
        G22 = np.sum(d2 * d2, -1)
        G12 = np.sum(d1[..., :-1, :, :] * d2[..., :, :-1, :], -1)
        return G11, G12, G22

    def second(self, R):
        """[D11+ (N, M-2) at m=1..M-2, D12+ (N-1, M-1), D22+ (N-2, M) at n=1..N-2]."""
        h1, h2 = self.h1, self.h2
        d11 = (R[..., :, 2:, :] - 2 * R[..., :, 1:-1, :] + R[..., :, :-2, :]) / h1 ** 2
        d22 = (R[..., 2:, :, :] - 2 * R[..., 1:-1, :, :] + R[..., :-2, :, :]) / h2 ** 2
        d12 = (R[..., 1:, 1:, :] - R[..., :-1, 1:, :] - R[..., 1:, :-1, :] + R[..., :-1, :-1, :]) / (h1 * h2)
        return d11, d12, d22

    def normal(self, R):
        """Unit t1 x t2 with central tangents inside, one-sided at the edges (docs/model.md 3)."""
        t1 = np.empty_like(R)
        t1[..., :, 1:-1, :] = (R[..., :, 2:, :] - R[..., :, :-2, :]) / (2 * self.h1)
        t1[..., :, 0, :] = (R[..., :, 1, :] - R[..., :, 0, :]) / self.h1
        t1[..., :, -1, :] = (R[..., :, -1, :] - R[..., :, -2, :]) / self.h1
        t2 = np.empty_like(R)
        t2[..., 1:-1, :, :] = (R[..., 2:, :, :] - R[..., :-2, :, :]) / (2 * self.h2)
        t2[..., 0, :, :] = (R[..., 1, :, :] - R[..., 0, :, :]) / self.h2
        t2[..., -1, :, :] = (R[..., -1, :, :] - R[..., -2, :, :]) / self.h2
        c = np.cross(t1, t2)
        norm = np.linalg.norm(c, axis=-1, keepdims=True)
        return np.where(norm > 0, c / np.where(norm > 0, norm, 1.0), 0.0)

    def curvature(self, R):
        n = self.normal(R)
        d11, d12, d22 = self.second(R)
        return (np.sum(n[..., :, 1:-1, :] * d11, -1), np.sum(n[..., :-1, :-1, :] * d12, -1),
                np.sum(n[..., 1:-1, :, :] * d22, -1))

    def elastic(self, R):
        """E_el of each frame of R (..., N, M, 3)."""
        mult = (1.0, 2.0, 1.0)
        e = 0.0
        for w, k, G, G0 in zip(mult, range(3), self.metric(R), self.G0):
            e = e + 0.25 * w * self.eta[k] * np.sum((G - G0) ** 2, axis=(-2, -1))
        if self.beta:
            for w, D in zip(mult, self.second(R)):
                e = e + 0.5 * w * self.beta * np.sum(D * D, axis=(-3, -2, -1))
        if np.any(self.xi != 0):
            for w, k, B, B0 in zip(mult, range(3), self.curvature(R), self.B0):
                e = e + 0.25 * w * self.xi[k] * np.sum((B - B0) ** 2, axis=(-2, -1))
        return self.h1 * self.h2 * np.asarray(e, float)

    def kinetic(self, V):
        return 0.5 * self.mass * self.h1 * self.h2 * np.sum(V * V, axis=(-3, -2, -1))

    def stretch(self, R):
        """Largest edge length / rest length of each frame."""
        l1 = np.linalg.norm(self._d1(R), axis=-1)          # rest |D1+ r0| = 1 on a flat sheet
        l2 = np.linalg.norm(self._d2(R), axis=-1)
        return np.maximum(l1.max(axis=(-2, -1)), l2.max(axis=(-2, -1)))


def file_energies(path):
    """dict(time, E_kin, E_el, stretch (per frame), finite (all frames finite)) of a results file."""
    import h5py
    with h5py.File(path, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
        P = f["position"][()]
        V = f["velocity"][()]
        t = f["time"][()]
    en = SheetEnergy.from_attrs(attrs)
    finite = bool(np.all(np.isfinite(P)) and np.all(np.isfinite(V)))
    return dict(time=t, E_kin=en.kinetic(V), E_el=en.elastic(P), stretch=en.stretch(P),
                finite=finite, status=attrs.get("status", ""))
