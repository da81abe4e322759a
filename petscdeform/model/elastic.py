"""The elastic model: tensors, coefficients and the stiffness stencil (docs/model.md
sections 2-4; paper eqs. 11 and 14-18), on the stencils of mesh/stencil.py.

Everything works on numpy arrays over a rank's ghosted DMDA patch, shape
(n, m[, 3]).  The stiffness K(r) is built from its definition

    K = sum_ij (D_i+)^T diag(alpha_ij) D_j+  +  sum_ij (D_ij+)^T diag(beta_ij) D_ij+

(the term lists ALPHA_TERMS, BETA_TERMS, shared with the implicit Jacobian in
solvers/jacobian.py) as the coefficients of each owned row's stencil: a term
w (a-stencil)(b-stencil)^T at node k adds ca*cb*w[k] to row k+oa, column k+ob.
No per-node loops.
"""
import numpy as np

from ..mesh.stencil import add_product, reach, window_split


# K's terms (docs/model.md 4): K = sum_t m_t A_t^T diag(w_t) B_t, each term as
# (k, m_t, A, B) with w_t = alpha_k (ALPHA_TERMS) or beta_k (BETA_TERMS), k indexing
# (11, 12, 22) (stencil.METRIC, stencil.CURVATURE), A and B names of stencil.DIFFERENCES
ALPHA_TERMS = ((0, 1.0, "1", "1"), (1, 1.0, "1", "2"), (1, 1.0, "2", "1"), (2, 1.0, "2", "2"))
BETA_TERMS = ((0, 1.0, "11", "11"), (1, 2.0, "12", "12"), (2, 1.0, "22", "22"))


def positive_stress(A):
    """The positive semidefinite part of each node's symmetric 2x2 matrix
    [[a11, a12], [a12, a22]] (A = (a11, a12, a22), (3, n, m)): sum of max(l, 0) v v^T
    over its eigenpairs, so that v^T A+ v >= 0 for the node's (D1 x, D2 x)."""
    a, b, d = A
    m = 0.5 * (a + d)
    r = np.sqrt((0.5 * (a - d)) ** 2 + b * b)
    l1, l2 = m + r, m - r
    out = np.array(A)
    neg = l1 <= 0.0                              # both eigenvalues <= 0: nothing left
    out[:, neg] = 0.0
    mixed = (l2 < 0.0) & ~neg                    # l2 < 0 < l1: l1 v1 v1^T = l1 (A - l2 I)/(l1 - l2)
    f = np.where(mixed, l1 / np.where(mixed, l1 - l2, 1.0), 0.0)
    out[0] = np.where(mixed, f * (a - l2), out[0])
    out[1] = np.where(mixed, f * b, out[1])
    out[2] = np.where(mixed, f * (d - l2), out[2])
    return out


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
        self.terms = ALPHA_TERMS + (BETA_TERMS if self.bending else ())
        # K's structural nonzeros: the column offsets (dm, dn) that some term reaches,
        # sorted by (dn, dm).  The membrane's 3x3 box has 7 of them ((1,1) and
        # (-1,-1) are always 0); with bending the 5x5 box has 13 of 25.
        D = ops.D
        self.membrane_offsets = reach([(D[a], D[b]) for _, _, a, b in ALPHA_TERMS])
        self.offsets = reach([(D[a], D[b]) for _, _, a, b in self.terms])
        self.slot = {o: s for s, o in enumerate(self.offsets)}

    # with project_stress set, K's membrane part uses each node's 2x2 stress
    # [[alpha11, alpha12], [alpha12, alpha22]] projected to positive semidefinite
    # (tension only): the positive part of the implicit step's Hessian
    project_stress = False

    # the metric of the last state max_stretch measured (the step check's trial, the
    # next step's R_t once accepted): (R, G), so that the semi-implicit assembly at
    # that R reuses it instead of differencing R again (one use: alpha consumes it)
    _metric_cache = None
    # the membrane stencil's scaled alpha of the last state the step check measured
    # (largest_stretch with keep): (R, A), A = ((G - G0) eta) alpha_scale() plane by
    # plane, made in the check's metric pass while each strip is in cache; the
    # semi-implicit assembly at that R takes it (_membrane_slots) instead of forming
    # alpha and its scaling in passes of its own.  It shares the kept array with the
    # metric cache: at most one of the two is set
    _alpha_cache = None

    def metric(self, R, keep=False):
        """ops.metric(R), from the one-slot cache when R is the state it was computed
        for (the same array object, unchanged: the ghosted copies are never written).
        keep: leave it cached (max_stretch); else the cache is taken (alpha overwrites
        the array)."""
        cached = self._metric_cache
        if cached is not None and cached[0] is R:
            if not keep:
                self._metric_cache = None
            return cached[1]
        out = None
        if keep:        # into one kept array: the cache is its only holder (alpha consumes it)
            out = self.__dict__.get("_keep_buf")
            if out is None or out.shape != (3,) + R.shape[:2]:
                out = self._keep_buf = np.empty((3,) + R.shape[:2])
            self._alpha_cache = None                    # (its array is about to be overwritten)
        G = self.ops.metric(R, out=out)
        self._metric_cache = (R, G) if keep else None
        return G

    def forget_metric(self, R):
        """Drop the cached metric if it is R's (R's contents are about to change)."""
        cached = self._metric_cache
        if cached is not None and cached[0] is R:
            self._metric_cache = None
        cached = self._alpha_cache
        if cached is not None and cached[0] is R:
            self._alpha_cache = None

    def alpha_scale(self):
        """The factors _membrane_slots scales alpha's planes by: a = alpha11/h1^2, c =
        alpha12/(h1 h2), b = alpha22/h2^2, negated (exactly: -(x s) = x (-s))."""
        h1, h2 = self.ops.h1, self.ops.h2
        return (-1.0 / h1 ** 2, -1.0 / (h1 * h2), -1.0 / h2 ** 2)

    def alpha(self, R, d=None):
        """alpha_ij = eta_ij (G_ij - G0_ij) where defined, else 0 (eq. 16): (3, n, m).
        d: R's differences if the caller has them (Operators.metric)."""
        if d is None:
            A = self.metric(R)
        else:
            self._metric_cache = None
            A = self.ops.metric(R, d)
        A -= self.G0
        A *= self.eta
        if self.project_stress:
            A = positive_stress(A)
        return A

    def beta_coeffs(self, R):
        """beta_ij (eq. 17), or the constant beta, where D_ij+ is defined: (3, n, m)."""
        if self.use_xi:
            return self.xi * (self.ops.curvature(R) - self.B0)
        return self.beta * np.stack(self.ops.curvature_masks).astype(float)

    def term_weights(self, R, d=None):
        """K(R)'s terms with their weights over the patch: [(w_t, m_t, A, B)].
        d: R's differences if the caller has them (Operators.metric)."""
        alpha = self.alpha(R, d)
        out = [(alpha[k], mult, a, b) for k, mult, a, b in ALPHA_TERMS]
        if self.bending:
            beta = self.beta_coeffs(R)
            out += [(beta[k], mult, a, b) for k, mult, a, b in BETA_TERMS]
        return out

    def stencil(self, R, owned):
        """K(R)'s coefficients for the owned rows: array (2w+1, 2w+1, n_own, m_own),
        indexed [dn + w, dm + w] for the column at offset (dm, dn)."""
        w = self.width
        slots = self.stencil_slots(R, owned)
        out = np.zeros((2 * w + 1, 2 * w + 1) + slots.shape[1:])
        for s, (dm, dn) in enumerate(self.offsets):
            out[dn + w, dm + w] = slots[s]
        return out

    def stencil_slots(self, R, owned, out=None):
        """K(R)'s coefficients for the owned rows at the structural offsets only:
        array (len(offsets), n_own, m_own), slot s for the column at offsets[s].
        `out` (that shape) is overwritten and returned.  The membrane part is the
        closed form of sum_ij (D_i+)^T diag(alpha_ij) D_j+ (_membrane_slots); the
        bending part adds each of BETA_TERMS (stencil.add_product)."""
        js, is_ = owned
        shape = (len(self.offsets), js.stop - js.start, is_.stop - is_.start)
        if out is None:
            out = np.empty(shape)
        self._membrane_slots(R, owned, out)
        if self.bending:
            if self.use_xi:
                self._add_bending(out, R, owned)
            else:
                out += self._constant_bending(R, owned, shape)
        return out

    def _add_bending(self, out, R, owned):
        """Add the bending part (each of BETA_TERMS, stencil.add_product) to `out`."""
        coeffs = self.beta_coeffs(R)
        D = self.ops.D
        tmp = np.empty(out.shape[1:])
        for k, mult, a, b in BETA_TERMS:
            add_product(out, self.slot, coeffs[k], D[a], D[b], owned, scale=mult, tmp=tmp)
        return out

    _bending_cache = None

    def _constant_bending(self, R, owned, shape):
        """With a constant beta the bending part of K does not depend on the state: it is
        computed once per block of rows and kept (one pass per step instead of the
        ~30 of add_product; the same entries to roundoff: the membrane part is now
        added to the bending sum instead of the terms to the membrane part)."""
        key = (owned[0].start, owned[0].stop, owned[1].start, owned[1].stop)
        c = self._bending_cache
        if c is None or c[0] != key:
            B = self._add_bending(np.zeros(shape), R, owned)
            B.setflags(write=False)
            c = self._bending_cache = (key, B)
        return c[1]

    def _membrane_slots(self, R, owned, out):
        """The alpha part of K, written over `out`.  With a = alpha11/h1^2,
        b = alpha22/h2^2, c = alpha12/(h1 h2) (zero where undefined), node k adds
        a[k] (e_k+1 - e_k)(e_k+1 - e_k)^T along a1, b[k] likewise along a2, and
        c[k] [(e_k+1 - e_k)(e_k+2 - e_k)^T + transpose] (1 = a1 neighbour, 2 = a2).
        Row p therefore reads a, b, c at p, p - e1 (W) and p - e2 (S):
            (0,0)  a + aW + b + bS + 2c     (+-1,0)  -(a + c), -(aW + cW)
            (0,+-1) -(b + c), -(bS + cS)    (-1,1) cW    (1,-1) cS
        and (1,1), (-1,-1) are 0."""
        # a, b, c negated (exactly: -(x s) = x (-s)), so that the four off-diagonal
        # entries are one addition each, without a negation pass
        cached = self._alpha_cache
        if cached is not None and cached[0] is R and not self.project_stress:
            self._alpha_cache = None
            G = cached[1]                          # the check's pass made it (largest_stretch)
        else:
            G = self.alpha(R)
            for Gk, f in zip(G, self.alpha_scale()):
                Gk *= f
        A, C, B = G
        js, is_ = owned
        a, b, c = A[js, is_], B[js, is_], C[js, is_]
        # the W and S neighbours' values as views where they lie in the patch; beyond it
        # (a patch without a ghost column or row there: the grid's edge) they read 0, as
        # stencil.window's zero-filled copies did, here by the same operations with 0.0
        wd, (aW, cW), wrest = self._split(owned, (A, C), -1, 0)
        sd, (bS, cS), srest = self._split(owned, (B, C), 0, -1)
        s = self.slot
        if len(self.offsets) > len(self.membrane_offsets):   # bending slots: filled by the caller
            out[[k for o, k in s.items() if o not in self.membrane_offsets]] = 0.0
        o = out[s[(0, 0)]]
        for x, y, at, rest in ((a, aW, wd, wrest), (o, b, None, ()), (o, bS, sd, srest), (o, c, None, ()),
                               (o, c, None, ())):
            if at is None:
                np.add(x, y, out=o)
                continue
            if y is not None:
                np.add(x[at], y, out=o[at])
            for r in rest:
                np.add(x[r], 0.0, out=o[r])
        np.negative(o, out=o)
        np.add(a, c, out=out[s[(1, 0)]])
        np.add(b, c, out=out[s[(0, 1)]])
        for key, neg, (x, y), at, rest in (((-1, 0), (-1, 1), (aW, cW), wd, wrest),
                                           ((0, -1), (1, -1), (bS, cS), sd, srest)):
            t, u = out[s[key]], out[s[neg]]
            if x is not None:
                np.add(x, y, out=t[at])
                np.negative(y, out=u[at])
            for r in rest:
                t[r] = 0.0                       # 0.0 + 0.0
                u[r] = -0.0                      # -(0.0)
        return out

    @staticmethod
    def _split(owned, planes, dm, dn):
        """stencil.window_split of each of planes (the same patch) at (dm, dn): (dst,
        [views or None], rest)."""
        views = []
        for X in planes:
            dst, v, rest = window_split(X, dm, dn, owned)
            views.append(v)
        return dst, views, rest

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
                sq = np.stack([np.sum(d ** 2, -1) * mask
                               for d, mask in zip(self.ops.second(R), self.ops.curvature_masks)])
                e += 0.5 * self.beta * np.sum(mult * sq, axis=0)
        return e

    def energy(self, R, owned):
        """energy_density(R) summed over the owned block `owned` (a float; equal to
        energy_density(R)[owned].sum() to roundoff, the terms summed in another order),
        with two temporaries instead of energy_density's five full-size ones: the
        metric, then per ij the owned block of G_ij - G0_ij into one owned-size buffer
        and its dot product (the potential path's Phi with bending, and the reference
        its fused membrane sum is tested against: ImplicitSystem.residual's energy).  With
        bending, energy_density's sum."""
        if self.bending:
            return float(self.energy_density(R)[owned].sum())
        js, is_ = owned
        G = self.ops.metric(R)
        d = np.empty((js.stop - js.start, is_.stop - is_.start))
        total = 0.0
        for k, mult in enumerate((1.0, 2.0, 1.0)):
            np.subtract(G[k][owned], self.G0[k][owned], out=d)
            v = d.reshape(-1)
            total += 0.25 * mult * float(self.eta[k].reshape(-1)[0]) * float(np.dot(v, v))
        return total

    def max_stretch(self, R, rest_lengths, block=None):
        """Each edge's length over its rest length (edges of D1+, D2+; 0 where the edge
        does not exist), over the patch or its `block`.  |D_d+ R|^2 = G_dd unmasked, so
        this is sqrt(G_dd) from the metric, which it leaves cached for the next
        assembly at R (ElasticModel.metric)."""
        G = self.metric(R, keep=True)
        if getattr(self, "_stretch_key", None) is not rest_lengths:
            r1, r2 = rest_lengths
            self._stretch_key = rest_lengths
            self._stretch_den = (np.where(r1 > 0, r1, 1.0), np.where(r2 > 0, r2, 1.0))
            d = self.ops.defined
            self._stretch_mask = (d["1"] & (r1 > 0), d["2"] & (r2 > 0))
        b = block if block is not None else (slice(None), slice(None))
        out = []
        for Gdd, den, mask in zip((G[0], G[2]), self._stretch_den, self._stretch_mask):
            l = np.sqrt(Gdd[b])
            l /= den[b]
            l *= mask[b]
            out.append(l)
        return tuple(out)

    def largest_stretch(self, R, rest_lengths, block=None, keep=True):
        """The largest value of max_stretch's two fields over the patch or its `block`
        (NaN if a field holds a NaN), without forming them: sqrt(max G_dd w_d), w_d =
        the edge mask over the rest length squared (equal to the fields' max to
        roundoff); with keep the membrane stencil's scaled alpha of R is made in the same
        pass and cached for the next assembly at R (_alpha_cache; the metric itself,
        where R's is cached already, stays cached), unless keep is False: then only G11
        and G22 are computed, strip by strip, and nothing is kept (Operators.edge_top:
        the same value bit for bit)."""
        if getattr(self, "_largest_key", None) is not rest_lengths:
            self._largest_key = rest_lengths
            self._largest_w = self.stretch_weights(rest_lengths)
            self._largest_tmp = np.empty(R.shape[:2])
        b = block if block is not None else (slice(None), slice(None))
        cached = self._metric_cache
        if not keep and (cached is None or cached[0] is not R) and hasattr(self.ops, "edge_top"):
            return float(np.sqrt(np.max(self.ops.edge_top(R, self._largest_w, b))))   # a NaN propagates
        if (cached is None or cached[0] is not R) and hasattr(self.ops, "metric_and_top"):
            # the metric, the maxima and the scaled alpha in one pass (strips), kept
            out = self.__dict__.get("_keep_buf")
            if out is None or out.shape != (3,) + R.shape[:2]:
                out = self._keep_buf = np.empty((3,) + R.shape[:2])
            self._metric_cache = None               # (the kept array is overwritten)
            if self.project_stress:                 # alpha is projected: keep the metric
                G, top = self.ops.metric_and_top(R, self._largest_w, b, out=out)
                self._metric_cache, self._alpha_cache = (R, G), None
            else:
                A, top = self.ops.metric_and_top(R, self._largest_w, b, out=out,
                                                 alpha=(self.G0, self.eta, self.alpha_scale()))
                self._alpha_cache = (R, A)
            return float(np.sqrt(np.max(top)))         # a NaN propagates
        G = self.metric(R, keep=True)
        top = [np.multiply(Gdd[b], w[b], out=self._largest_tmp[b]).max(initial=0.0)
               for Gdd, w in zip((G[0], G[2]), self._largest_w)]
        return float(np.sqrt(np.max(top)))             # a NaN propagates

    def stretch_weights(self, rest_lengths):
        """(w1, w2) over the patch: the edge mask over the rest length squared (0 where
        the edge does not exist), so that an edge's stretch squared is G_dd w_d."""
        d = self.ops.defined
        return tuple(np.where(mask & (r > 0), 1.0 / np.where(r > 0, r, 1.0) ** 2, 0.0)
                     for r, mask in zip(rest_lengths, (d["1"], d["2"])))

    def rest_lengths(self, rest):
        return self.ops.edge_lengths(rest)
