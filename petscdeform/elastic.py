"""The elastic model: difference operators, tensors, coefficients and the
stiffness stencil (MODEL.md sections 2-4; paper eqs. 11 and 14-18).

Everything works on numpy arrays over a rank's ghosted DMDA patch, shape
(n, m[, 3]).  The stiffness K(r) is built from its definition

    K = sum_ij (D_i+)^T diag(alpha_ij) D_j+  +  sum_ij (D_ij+)^T diag(beta_ij) D_ij+

as the coefficients of each owned row's stencil: a term w (a-stencil)(b-stencil)^T
at node k adds ca*cb*w[k] to row k+oa, column k+ob.  No per-node loops.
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
        d1 = (shift(R, 1, 0) - R) / self.h1
        d2 = (shift(R, 0, 1) - R) / self.h2
        return d1, d2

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
        d1, d2 = self.first(R)
        G11 = np.einsum("...k,...k->...", d1, d1)
        G12 = np.einsum("...k,...k->...", d1, d2)
        G22 = np.einsum("...k,...k->...", d2, d2)
        return np.stack([G11 * self.def1, G12 * self.def12, G22 * self.def2])

    def curvature(self, R):
        n = self.normal(R)
        d11, d12, d22 = self.second(R)
        B11 = np.einsum("...k,...k->...", n, d11)
        B12 = np.einsum("...k,...k->...", n, d12)
        B22 = np.einsum("...k,...k->...", n, d22)
        return np.stack([B11 * self.def11, B12 * self.def12, B22 * self.def22])


class ElasticModel:
    """alpha_ij, beta_ij and K's stencil for one patch and one material."""

    def __init__(self, ops, rest, eta, xi=(0.0, 0.0, 0.0), beta=None):
        self.ops = ops
        self.eta = np.asarray(eta, float)[:, None, None]
        self.xi = np.asarray(xi, float)[:, None, None]
        self.beta = beta
        self.use_xi = bool(np.any(self.xi != 0.0))
        self.bending = self.use_xi or (beta is not None and beta != 0.0)
        self.width = 2 if self.bending else 1
        self.G0 = ops.metric(rest)                     # rest metric: rest shape is force-free
        self.B0 = ops.curvature(rest) if self.use_xi else None
        h1, h2 = ops.h1, ops.h2
        D1 = [((0, 0), -1.0 / h1), ((1, 0), 1.0 / h1)]
        D2 = [((0, 0), -1.0 / h2), ((0, 1), 1.0 / h2)]
        D11 = [((-1, 0), 1.0 / h1 ** 2), ((0, 0), -2.0 / h1 ** 2), ((1, 0), 1.0 / h1 ** 2)]
        D22 = [((0, -1), 1.0 / h2 ** 2), ((0, 0), -2.0 / h2 ** 2), ((0, 1), 1.0 / h2 ** 2)]
        c12 = 1.0 / (h1 * h2)
        D12 = [((0, 0), c12), ((1, 0), -c12), ((0, 1), -c12), ((1, 1), c12)]
        # (coefficient index, weight multiplier, a-stencil, b-stencil); ij over 11, 12, 21, 22
        self.alpha_terms = [(0, 1.0, D1, D1), (1, 1.0, D1, D2), (1, 1.0, D2, D1), (2, 1.0, D2, D2)]
        self.beta_terms = [(0, 1.0, D11, D11), (1, 2.0, D12, D12), (2, 1.0, D22, D22)]

    def alpha(self, R):
        """alpha_ij = eta_ij (G_ij - G0_ij) where defined, else 0 (eq. 16)."""
        return self.eta * (self.ops.metric(R) - self.G0)

    def beta_coeffs(self, R):
        """beta_ij (eq. 17), or the constant beta, where D_ij+ is defined."""
        o = self.ops
        mask = np.stack([o.def11, o.def12, o.def22]).astype(float)
        if self.use_xi:
            return self.xi * (o.curvature(R) - self.B0) * mask
        return self.beta * mask

    def stencil(self, R, owned):
        """K(R)'s coefficients for the owned rows: array (2w+1, 2w+1, n_own, m_own),
        indexed [dn + w, dm + w] for the column at offset (dm, dn)."""
        w = self.width
        js, is_ = owned
        shape = (js.stop - js.start, is_.stop - is_.start)
        out = np.zeros((2 * w + 1, 2 * w + 1) + shape)
        terms = [(self.alpha(R), self.alpha_terms)]
        if self.bending:
            terms.append((self.beta_coeffs(R), self.beta_terms))
        for coeffs, tlist in terms:
            for k, mult, a, b in tlist:
                c = coeffs[k]
                for (oa, ca) in a:
                    # row p = k + oa reads the coefficient at node p - oa
                    wk = shift(c, -oa[0], -oa[1])[js, is_] * (mult * ca)
                    for (ob, cb) in b:
                        out[ob[1] - oa[1] + w, ob[0] - oa[0] + w] += cb * wk
        return out

    def energy_density(self, R):
        """Elastic energy per unit parameter area at each node: the energy whose
        gradient is the force (1/4 eta (G-G0)^2 for the membrane; 1/2 beta |D_ij r|^2
        for constant beta; 1/4 xi (B-B0)^2 for eq. 17), summed over ij (12 twice)."""
        mult = np.array([1.0, 2.0, 1.0])[:, None, None]
        dG = self.ops.metric(R) - self.G0
        e = 0.25 * np.sum(mult * self.eta * dG ** 2, axis=0)
        if self.bending:
            if self.use_xi:
                dB = self.ops.curvature(R) - self.B0
                e += 0.25 * np.sum(mult * self.xi * dB ** 2, axis=0)
            else:
                d11, d12, d22 = self.ops.second(R)
                o = self.ops
                sq = np.stack([np.sum(d11 ** 2, -1) * o.def11, np.sum(d12 ** 2, -1) * o.def12,
                               np.sum(d22 ** 2, -1) * o.def22])
                e += 0.5 * self.beta * np.sum(mult * sq, axis=0)
        return e

    def max_stretch(self, R, rest_lengths):
        """Largest ratio of an edge's length to its rest length (edges of D1+, D2+)."""
        d1, d2 = self.ops.first(R)
        l1 = np.linalg.norm(d1, axis=-1)
        l2 = np.linalg.norm(d2, axis=-1)
        r1, r2 = rest_lengths
        s1 = np.where(self.ops.def1 & (r1 > 0), l1 / np.where(r1 > 0, r1, 1.0), 0.0)
        s2 = np.where(self.ops.def2 & (r2 > 0), l2 / np.where(r2 > 0, r2, 1.0), 0.0)
        return s1, s2

    def rest_lengths(self, rest):
        d1, d2 = self.ops.first(rest)
        return np.linalg.norm(d1, axis=-1), np.linalg.norm(d2, axis=-1)
