"""Stencils on a rank's ghosted DMDA patch (docs/model.md sections 2-3): shifts and
windows of patch arrays, the difference operators, tangents, normals, the metric
and the curvature.  Every array is (n, m[, 3]) over the ghosted patch; no per-node loops.
"""
import numpy as np


def shift(X, dm, dn):
    """Y[j, i] = X[j + dn, i + dm], zero where that falls outside the patch."""
    Y = np.zeros_like(X)
    ny, nx = X.shape[:2]
    j0, j1 = max(0, -dn), min(ny, ny - dn)
    i0, i1 = max(0, -dm), min(nx, nx - dm)
    if j1 > j0 and i1 > i0:
        Y[j0:j1, i0:i1] = X[j0 + dn:j1 + dn, i0 + dm:i1 + dm]
    return Y


def window(X, js, is_, dn, dm):
    """X[j + dn, i + dm] for j in js, i in is_ (the owned block), zero where that
    falls outside the patch: shift(X, dm, dn)[js, is_] without the full-size
    copy (a view when the window lies inside the patch)."""
    ny, nx = X.shape[:2]
    j0, j1, i0, i1 = js.start + dn, js.stop + dn, is_.start + dm, is_.stop + dm
    if j0 >= 0 and i0 >= 0 and j1 <= ny and i1 <= nx:
        return X[j0:j1, i0:i1]
    Y = np.zeros((js.stop - js.start, is_.stop - is_.start) + X.shape[2:], X.dtype)
    a0, a1, b0, b1 = max(j0, 0), min(j1, ny), max(i0, 0), min(i1, nx)
    if a1 > a0 and b1 > b0:
        Y[a0 - j0:a1 - j0, b0 - i0:b1 - i0] = X[a0:a1, b0:b1]
    return Y


# the 3x3 box offsets (dm, dn) the membrane part of K reaches
MEMBRANE_OFFSETS = ((0, -1), (1, -1), (-1, 0), (0, 0), (1, 0), (-1, 1), (0, 1))


class Operators:
    """Where each difference is defined on a ghosted patch (MODEL.md 2-3)."""

    def __init__(self, patch, M, N, periodic, h1, h2):
        self.h1, self.h2 = h1, h2
        gm = patch.global_m()[None, :]
        gn = patch.global_n()[:, None]
        p1, p2 = periodic
        shape = patch.ghost_shape
        ones = np.ones(shape, bool)
        self.next1 = ones & ((gm + 1 < M) | p1)       # node m+1 exists
        self.prev1 = ones & ((gm - 1 >= 0) | p1)      # node m-1 exists
        self.next2 = ones & ((gn + 1 < N) | p2)
        self.prev2 = ones & ((gn - 1 >= 0) | p2)
        self.def1 = self.next1                        # D1+ defined
        self.def2 = self.next2
        self.def12 = self.next1 & self.next2          # D12+ (and alpha12)
        self.def11 = self.next1 & self.prev1          # D11+
        self.def22 = self.next2 & self.prev2

    # ---- differences (eq. 15 and MODEL.md 2) -------------------------
    def first(self, R):
        """D1+ R and D2+ R over the patch (the last column/row reads 0 beyond the
        patch, as shift does; those entries are masked by def1/def2 where used)."""
        d1 = np.empty_like(R)
        np.subtract(R[:, 1:], R[:, :-1], out=d1[:, :-1])
        np.negative(R[:, -1], out=d1[:, -1])
        d1 /= self.h1
        d2 = np.empty_like(R)
        np.subtract(R[1:], R[:-1], out=d2[:-1])
        np.negative(R[-1], out=d2[-1])
        d2 /= self.h2
        return d1, d2

    def edge_lengths(self, R):
        """|D1+ R| and |D2+ R| over the patch (the norms of first(R), computed one
        coordinate plane at a time without (n, m, 3) temporaries)."""
        ny, nx = R.shape[:2]
        l1 = np.zeros((ny, nx))
        l2 = np.zeros((ny, nx))
        d1 = np.empty((ny, nx - 1))
        d2 = np.empty((ny - 1, nx))
        for k in range(R.shape[2]):
            X = R[..., k]
            np.subtract(X[:, 1:], X[:, :-1], out=d1)
            d1 /= self.h1
            d1 *= d1
            l1[:, :-1] += d1
            l1[:, -1] += (X[:, -1] / self.h1) ** 2     # first(): 0 beyond the patch
            np.subtract(X[1:], X[:-1], out=d2)
            d2 /= self.h2
            d2 *= d2
            l2[:-1] += d2
            l2[-1] += (X[-1] / self.h2) ** 2
        np.sqrt(l1, out=l1)
        np.sqrt(l2, out=l2)
        return l1, l2

    def second(self, R):
        h1, h2 = self.h1, self.h2
        d11 = (shift(R, 1, 0) - 2.0 * R + shift(R, -1, 0)) / h1 ** 2
        d22 = (shift(R, 0, 1) - 2.0 * R + shift(R, 0, -1)) / h2 ** 2
        d12 = (shift(R, 1, 1) - shift(R, 1, 0) - shift(R, 0, 1) + R) / (h1 * h2)
        return d11, d12, d22

    def tangent(self, R, direction):
        """Central difference where both neighbours exist, else forward, else backward."""
        h = self.h1 if direction == 1 else self.h2
        step = (1, 0) if direction == 1 else (0, 1)
        nxt = self.next1 if direction == 1 else self.next2
        prv = self.prev1 if direction == 1 else self.prev2
        fwd = shift(R, *step)
        bwd = shift(R, -step[0], -step[1])
        central = (fwd - bwd) / (2 * h)
        forward = (fwd - R) / h
        backward = (R - bwd) / h
        t = np.where((nxt & prv)[..., None], central, np.where(nxt[..., None], forward, backward))
        return t

    def normal(self, R):
        """Unit normal along t1 x t2; 0 where |t1 x t2| vanishes (a collapsed pole)."""
        t1 = self.tangent(R, 1)
        t2 = self.tangent(R, 2)
        c = np.cross(t1, t2)
        norm = np.linalg.norm(c, axis=-1)
        scale = np.linalg.norm(t1, axis=-1) * np.linalg.norm(t2, axis=-1)
        ok = norm > 1e-12 * scale
        return np.where(ok[..., None], c / np.where(ok, norm, 1.0)[..., None], 0.0)

    # ---- tensors (eqs. 16-17) ----------------------------------------
    def metric(self, R):
        """(G11, G12, G22) over the patch, 0 where undefined: array (3, n, m).
        Computed one coordinate plane at a time (no (n, m, 3) temporaries);
        entries whose +1 neighbour lies beyond the patch (outer ghost ring) are 0."""
        ny, nx = R.shape[:2]
        G = np.zeros((3, ny, nx))
        G11, G12, G22 = G[0, :, :-1], G[1, :-1, :-1], G[2, :-1, :]
        d1 = np.empty((ny, nx - 1))
        d2 = np.empty((ny - 1, nx))
        t = np.empty((ny - 1, nx - 1))
        for k in range(R.shape[2]):
            X = R[..., k]
            np.subtract(X[:, 1:], X[:, :-1], out=d1)
            d1 /= self.h1
            np.subtract(X[1:], X[:-1], out=d2)
            d2 /= self.h2
            np.multiply(d1[:-1], d2[:, :-1], out=t)
            G12 += t
            d1 *= d1
            G11 += d1
            d2 *= d2
            G22 += d2
        G[0] *= self.def1
        G[1] *= self.def12
        G[2] *= self.def2
        return G

    def curvature(self, R):
        n = self.normal(R)
        d11, d12, d22 = self.second(R)
        B11 = np.einsum("...k,...k->...", n, d11)
        B12 = np.einsum("...k,...k->...", n, d12)
        B22 = np.einsum("...k,...k->...", n, d22)
        return np.stack([B11 * self.def11, B12 * self.def12, B22 * self.def22])


class OwnedWindow:
    """Owned-node windows of ghosted arrays: win(X, dm, dn)[j, i] = X[j + dn, i + dm]
    over the owned nodes (elastic.shift restricted to the owned block), 0 where that
    falls outside the ghosted patch.  A view when it fits, which is the usual case."""

    def __init__(self, patch):
        js, is_ = patch.owned
        self.j0, self.j1, self.i0, self.i1 = js.start, js.stop, is_.start, is_.stop
        self.shape = patch.owned_shape
        self.gshape = patch.ghost_shape

    def __call__(self, X, dm, dn):
        ny, nx = self.gshape
        j0, j1, i0, i1 = self.j0 + dn, self.j1 + dn, self.i0 + dm, self.i1 + dm
        if j0 >= 0 and i0 >= 0 and j1 <= ny and i1 <= nx:
            return X[j0:j1, i0:i1]
        out = np.zeros(self.shape + X.shape[2:], X.dtype)
        a0, a1, b0, b1 = max(j0, 0), min(j1, ny), max(i0, 0), min(i1, nx)
        if a1 > a0 and b1 > b0:
            out[a0 - j0:a1 - j0, b0 - i0:b1 - i0] = X[a0:a1, b0:b1]
        return out

    def last(self, X, dm, dn):
        """The same window of an array whose last two axes are the patch (..., gny, gnx)."""
        ny, nx = self.gshape
        j0, j1, i0, i1 = self.j0 + dn, self.j1 + dn, self.i0 + dm, self.i1 + dm
        if j0 >= 0 and i0 >= 0 and j1 <= ny and i1 <= nx:
            return X[..., j0:j1, i0:i1]
        out = np.zeros(X.shape[:-2] + self.shape, X.dtype)
        a0, a1, b0, b1 = max(j0, 0), min(j1, ny), max(i0, 0), min(i1, nx)
        if a1 > a0 and b1 > b0:
            out[..., a0 - j0:a1 - j0, b0 - i0:b1 - i0] = X[..., a0:a1, b0:b1]
        return out
