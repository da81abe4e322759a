"""The stencil module (docs/model.md sections 2-3): everything that knows offsets
and stencils on a rank's ghosted DMDA patch.

* `window(X, dm, dn, block)`: the array at offset (dm, dn) over a block of the
  patch, the one shift primitive (`windows`: at several offsets);
* `column_valid(...)`: does node (m + dm, n + dn) exist, per node of a block;
* `DIFFERENCES`: the difference stencils as data, scaled by h1, h2 in
  `scaled_stencils`; `reach(...)`: the column offsets products A^T diag(w) B of
  stencils reach, `add_product(...)`: such a product's stencil, by offset;
* `Operators`: where each difference is defined, the tangent stencils, the
  differences, tangents, the normal, the metric and the curvature of a state.

Offsets are (dm, dn) everywhere: dm along a1 (m, the arrays' second patch axis),
dn along a2 (n, the first).  Arrays are (n, m[, 3]) over the ghosted patch unless
said otherwise; nothing loops over nodes.
"""
import numpy as np


# ---- the shift primitive ---------------------------------------------------
def _overlap(ny, nx, block, dm, dn):
    """Where node (j + dn, i + dm) lies inside the (ny, nx) patch for (j, i) in
    block: (slices into the block, slices into the patch), or None if nowhere."""
    js, is_ = block if block is not None else (slice(0, ny), slice(0, nx))
    j0, j1, i0, i1 = js.start + dn, js.stop + dn, is_.start + dm, is_.stop + dm
    a0, a1, b0, b1 = max(j0, 0), min(j1, ny), max(i0, 0), min(i1, nx)
    if a1 <= a0 or b1 <= b0:
        return None
    return (slice(a0 - j0, a1 - j0), slice(b0 - i0, b1 - i0)), (slice(a0, a1), slice(b0, b1))


def window(X, dm, dn, block=None, lead=0):
    """X at offset (dm, dn) over `block`: Y[j, i] = X[j + dn, i + dm] for (j, i) in
    block, 0 where that falls outside the patch.  `block` is a (rows, columns) pair
    of slices of the patch (Patch.owned, say), the whole patch if None; the patch is
    X's axes lead and lead + 1 (lead=0: (n, m, ...) arrays, lead=X.ndim - 2:
    component-major (..., n, m) ones).  A view of X when the window lies inside the
    patch (the usual case for the owned block), else a new array."""
    ny, nx = X.shape[lead:lead + 2]
    rows, cols = block if block is not None else (slice(0, ny), slice(0, nx))
    pre = (slice(None),) * lead
    both = _overlap(ny, nx, (rows, cols), dm, dn)
    shape = (rows.stop - rows.start, cols.stop - cols.start)
    if both is not None and both[0] == (slice(0, shape[0]), slice(0, shape[1])):
        return X[pre + both[1]]                    # all inside: a view
    Y = np.zeros(X.shape[:lead] + shape + X.shape[lead + 2:], X.dtype)
    if both is not None:
        Y[pre + both[0]] = X[pre + both[1]]
    return Y


def window_split(X, dm, dn, block):
    """window(X, dm, dn, block) without a copy: (dst, view, rest), dst the block-relative
    slices where the window lies inside the patch, view X there (None if nowhere), rest
    the block-relative slice pairs (up to four) where the window reads 0.  So
    op(x, window(...)) is op(x[dst], view) on dst and op(x[r], 0.0) on each r of rest,
    the same numbers (X's patch axes first)."""
    ny, nx = X.shape[:2]
    rows, cols = block
    h, w = rows.stop - rows.start, cols.stop - cols.start
    both = _overlap(ny, nx, block, dm, dn)
    if both is None:
        return (slice(0, 0), slice(0, 0)), None, [(slice(0, h), slice(0, w))]
    dst, src = both
    rest = []
    if dst[0].start > 0:
        rest.append((slice(0, dst[0].start), slice(0, w)))
    if dst[0].stop < h:
        rest.append((slice(dst[0].stop, h), slice(0, w)))
    if dst[1].start > 0:
        rest.append((dst[0], slice(0, dst[1].start)))
    if dst[1].stop < w:
        rest.append((dst[0], slice(dst[1].stop, w)))
    return dst, X[src], rest


def _mask_lines(mask):
    """(rows, columns) where the boolean (n, m) mask is not all True, if it is True
    everywhere else (mask == outer(row_ok, column_ok): the metric's masks, which
    are False only at the grid's last column and row); else None."""
    row_ok, col_ok = mask.any(axis=1), mask.any(axis=0)
    if not np.array_equal(mask, row_ok[:, None] & col_ok[None, :]):
        return None
    return np.flatnonzero(~row_ok), np.flatnonzero(~col_ok)


def windows(X, offsets, block=None):
    """window(X, dm, dn, block) for each (dm, dn) in offsets: (len(offsets), rows, columns, ...)."""
    return np.stack([window(X, dm, dn, block) for dm, dn in offsets])


def column_valid(patch, M, N, periodic, offsets, block=None):
    """Does node (m + dm, n + dn) exist, for each (dm, dn) in offsets and each node
    (n, m) of `block` (a pair of slices of the ghosted patch; all of it if None):
    bool array (len(offsets), rows, columns).  A periodic direction wraps, so every
    offset along it exists."""
    gm, gn = patch.global_m(), patch.global_n()
    if block is not None:
        gn, gm = gn[block[0]], gm[block[1]]
    out = np.empty((len(offsets), len(gn), len(gm)), bool)
    for s, (dm, dn) in enumerate(offsets):
        ok_m = np.ones(len(gm), bool) if periodic[0] else (gm + dm >= 0) & (gm + dm < M)
        ok_n = np.ones(len(gn), bool) if periodic[1] else (gn + dn >= 0) & (gn + dn < N)
        np.logical_and(ok_n[:, None], ok_m[None, :], out=out[s])
    return out


# ---- the difference stencils (docs/model.md 2, paper eq. 15) as data -------------
# name -> ((((dm, dn), weight), ...), (p1, p2)): the difference at node k is
# sum weight X[k + (dm, dn)] / (h1^p1 h2^p2)
DIFFERENCES = {
    "1": ((((0, 0), -1.0), ((1, 0), 1.0)), (1, 0)),                             # D1+
    "2": ((((0, 0), -1.0), ((0, 1), 1.0)), (0, 1)),                             # D2+
    "11": ((((-1, 0), 1.0), ((0, 0), -2.0), ((1, 0), 1.0)), (2, 0)),            # D11+
    "22": ((((0, -1), 1.0), ((0, 0), -2.0), ((0, 1), 1.0)), (0, 2)),            # D22+
    "12": ((((0, 0), 1.0), ((1, 0), -1.0), ((0, 1), -1.0), ((1, 1), 1.0)), (1, 1)),  # D12+
}
METRIC = (("1", "1"), ("1", "2"), ("2", "2"))   # G_11, G_12, G_22 = D_i+ r . D_j+ r (eq. 16)
CURVATURE = ("11", "12", "22")                  # B_ij = n . D_ij+ r (eq. 17)


def scaled_stencils(h1, h2):
    """DIFFERENCES with the spacings in: name -> [((dm, dn), coefficient)]."""
    return {name: [(o, w / (h1 ** p1 * h2 ** p2)) for o, w in st]
            for name, (st, (p1, p2)) in DIFFERENCES.items()}


def reach(pairs):
    """The column offsets ob - oa that the products A^T diag(w) B of the stencil
    pairs (A, B) reach (coefficients may be per-node arrays), sorted by (dn, dm)."""
    offs = {(ob[0] - oa[0], ob[1] - oa[1]) for a, b in pairs for oa, _ in a for ob, _ in b}
    return sorted(offs, key=lambda o: (o[1], o[0]))


def add_product(out, slot, w, A, B, block, scale=1.0, lead=0, tmp=None):
    """Add the rows `block` of scale A^T diag(w) B to a stencil stored by offset:
    out[slot[ob - oa]][p] += scale ca cb w[k] for the rows p = k + oa, A = [(oa, ca)],
    B = [(ob, cb)], cb a number or a per-node array over the patch.  w is over the
    patch (its patch axes at `lead`); out[s] and tmp have w's shape with the patch
    replaced by the block.  One window of w per oa for the numbers cb (a window
    beyond the patch is a copy), one of w cb per (ob, oa) for the arrays."""
    for oa, ca in A:
        # row p = k + oa reads w at node p - oa
        Wa = None
        for ob, cb in B:
            if not isinstance(cb, np.ndarray):
                if Wa is None:
                    Wa = window(w, -oa[0], -oa[1], block, lead)
                t = np.multiply(Wa, (scale * ca) * cb, out=tmp)
                out[slot[(ob[0] - oa[0], ob[1] - oa[1])]] += t
    for ob, cb in B:
        if isinstance(cb, np.ndarray):
            W = w * cb
            for oa, ca in A:
                t = np.multiply(window(W, -oa[0], -oa[1], block, lead), scale * ca, out=tmp)
                out[slot[(ob[0] - oa[0], ob[1] - oa[1])]] += t


class Operators:
    """The stencils of one ghosted patch (docs/model.md 2-3) and what they compute.

    D[name]: the difference stencils (scaled_stencils); defined[name]: where that
    difference is defined (all its nodes exist); tangents[d]: the tangent stencil
    along a_d, [((dm, dn), per-node coefficient array)] over R[k - e_d], R[k],
    R[k + e_d]: central where both neighbours exist, else forward, else backward."""

    def __init__(self, patch, M, N, periodic, h1, h2):
        self.h1, self.h2 = h1, h2
        self.D = scaled_stencils(h1, h2)
        self.defined = {name: column_valid(patch, M, N, periodic, [o for o, _ in st]).all(axis=0)
                        for name, st in self.D.items()}
        next1, prev1, next2, prev2 = column_valid(patch, M, N, periodic, ((1, 0), (-1, 0), (0, 1), (0, -1)))
        self.metric_masks = tuple(self.defined[i] & self.defined[j] for i, j in METRIC)
        self.curvature_masks = tuple(self.defined[ij] for ij in CURVATURE)
        self.tangents = {}
        for d, h, nxt, prv, step in ((1, h1, next1, prev1, (1, 0)), (2, h2, next2, prev2, (0, 1))):
            central = nxt & prv
            forward = nxt & ~prv
            backward = ~nxt
            cm = np.where(central, -0.5 / h, np.where(backward, -1.0 / h, 0.0))
            c0 = np.where(forward, -1.0 / h, np.where(backward, 1.0 / h, 0.0))
            cp = np.where(central, 0.5 / h, np.where(forward, 1.0 / h, 0.0))
            self.tangents[d] = [((-step[0], -step[1]), cm), ((0, 0), c0), (step, cp)]

    # ---- differences ---------------------------------------------------
    def apply(self, stencil, X):
        """sum c X[k + o] over the stencil [(o, c)] (c a number or a per-node array),
        over the whole patch; X beyond the patch reads 0 (as window)."""
        out = np.zeros_like(X)
        ny, nx = X.shape[:2]
        for (dm, dn), c in stencil:
            both = _overlap(ny, nx, None, dm, dn)
            if both is None:
                continue
            dst, src = both
            if isinstance(c, np.ndarray):
                out[dst] += c[dst].reshape(c[dst].shape + (1,) * (X.ndim - c.ndim)) * X[src]
            elif c == 1.0:
                out[dst] += X[src]
            elif c == -1.0:
                out[dst] -= X[src]
            else:
                out[dst] += c * X[src]
        return out

    def first(self, R):
        """D1+ R and D2+ R over the patch: the two-point stencils D['1'], D['2'] as
        (X[k + e_d] - X[k]) / h_d slice by slice (the last column/row reads 0 beyond
        the patch, as window does; masked by defined['1'/'2'] where used)."""
        d1 = np.empty_like(R)
        np.subtract(R[:, 1:], R[:, :-1], out=d1[:, :-1])
        np.negative(R[:, -1], out=d1[:, -1])
        d1 /= self.h1
        d2 = np.empty_like(R)
        np.subtract(R[1:], R[:-1], out=d2[:-1])
        np.negative(R[-1], out=d2[-1])
        d2 /= self.h2
        return d1, d2

    def _forward_planes(self, R):
        """D1+ and D2+ of R one coordinate plane at a time, inside the patch: yields
        (X, d1, d2) with X = R[..., k], d1 = D1+ X over (n, m - 1), d2 = D2+ X over
        (n - 1, m), in buffers reused (and free to overwrite) from plane to plane."""
        ny, nx = R.shape[:2]
        d1 = np.empty((ny, nx - 1))
        d2 = np.empty((ny - 1, nx))
        for k in range(R.shape[2]):
            X = R[..., k]
            np.subtract(X[:, 1:], X[:, :-1], out=d1)
            d1 /= self.h1
            np.subtract(X[1:], X[:-1], out=d2)
            d2 /= self.h2
            yield X, d1, d2

    def edge_lengths(self, R):
        """|D1+ R| and |D2+ R| over the patch (the norms of first(R), computed one
        coordinate plane at a time without (n, m, 3) temporaries)."""
        l1 = np.zeros(R.shape[:2])
        l2 = np.zeros(R.shape[:2])
        for X, d1, d2 in self._forward_planes(R):
            d1 *= d1
            l1[:, :-1] += d1
            l1[:, -1] += (X[:, -1] / self.h1) ** 2     # first(): 0 beyond the patch
            d2 *= d2
            l2[:-1] += d2
            l2[-1] += (X[-1] / self.h2) ** 2
        np.sqrt(l1, out=l1)
        np.sqrt(l2, out=l2)
        return l1, l2

    def difference(self, name, X):
        """DIFFERENCES[name] applied to X over the patch (unmasked; X beyond the patch
        reads 0): the integer weights summed, then divided by h1^p1 h2^p2 once."""
        st, (p1, p2) = DIFFERENCES[name]
        out = self.apply(st, X)
        out /= self.h1 ** p1 * self.h2 ** p2
        return out

    def second(self, R):
        """D11+ R, D12+ R, D22+ R over the patch (unmasked)."""
        return tuple(self.difference(ij, R) for ij in CURVATURE)

    def differences(self, X, second=False):
        """{'1': D1+ X, '2': D2+ X} and, with second, '11', '12', '22' (unmasked)."""
        d1, d2 = self.first(X)
        out = {"1": d1, "2": d2}
        if second:
            out["11"], out["12"], out["22"] = self.second(X)
        return out

    def tangent(self, R, direction):
        """t_d: the tangent stencil along a_direction applied to R."""
        return self.apply(self.tangents[direction], R)

    def normal_frame(self, R):
        """(n, inv, t1, t2): the unit normal n = t1 x t2 |t1 x t2|^-1, inv =
        1/|t1 x t2|, and the tangents; n = inv = 0 where |t1 x t2| vanishes (a
        collapsed pole: |t1 x t2| <= 1e-12 |t1| |t2|)."""
        t1 = self.tangent(R, 1)
        t2 = self.tangent(R, 2)
        c = np.cross(t1, t2)
        norm = np.linalg.norm(c, axis=-1)
        scale = np.linalg.norm(t1, axis=-1) * np.linalg.norm(t2, axis=-1)
        ok = norm > 1e-12 * scale
        inv = np.where(ok, 1.0 / np.where(ok, norm, 1.0), 0.0)
        c *= inv[..., None]
        return c, inv, t1, t2

    def normal(self, R):
        """The unit normal along t1 x t2; 0 at a collapsed pole (normal_frame)."""
        return self.normal_frame(R)[0]

    # ---- tensors (eqs. 16-17) ----------------------------------------
    def metric(self, R, d=None, out=None):
        """(G11, G12, G22) over the patch, 0 where undefined: array (3, n, m).  From
        `d` = differences(R) when the caller has them, else strip by strip
        (_metric_strips: no full-size temporaries; into `out` if given).  Entries
        whose +1 neighbour lies beyond the patch (outer ghost ring) are 0."""
        ny, nx = R.shape[:2]
        if d is not None:
            G = np.empty((3, ny, nx))
            for Gk, (i, j) in zip(G, METRIC):
                np.einsum("...k,...k->...", d[i], d[j], out=Gk)
            G[0, :, -1] = G[1, :, -1] = G[1, -1] = G[2, -1] = 0.0
        else:
            return self._metric_strips(R, out)
        for Gk, mask in zip(G, self.metric_masks):
            Gk *= mask
        return G

    # rows per strip of _metric_strips: its difference buffers hold ~STRIP_NODES nodes
    # (its ~40 numpy calls per strip cost more than the strip's cache misses: on a
    # 1025 x 514 patch 11.8 ms at 16384 nodes, 10.3 at 32768, 29 at 2048)
    STRIP_NODES = 32768

    def metric_and_top(self, R, weights, block, out=None, alpha=None):
        """(metric(R) into `out`, [max of G11 w1, max of G22 w2 over `block`]), the
        maxima taken strip by strip while the strip is in cache (a NaN propagates):
        ElasticModel.largest_stretch without a second pass over G.  alpha: (G0, eta,
        scale), each (3,) per-plane factors or (3, n, m) planes: `out` then receives
        ((G - G0) eta) scale, plane by plane, computed strip by strip after the maxima
        (the same operations as on the whole planes afterwards, bitwise)."""
        top = []
        G = self._metric_strips(R, out, (weights, block, top), alpha=alpha)
        return G, [float(np.max([t[0] for t in top], initial=0.0)), float(np.max([t[1] for t in top], initial=0.0))]

    def edge_top(self, R, weights, block):
        """metric_and_top's maxima [max of G11 w1, max of G22 w2 over `block`] (bitwise the
        same: the same operations on the same values) without the metric: G11 and G22
        strip by strip in the strips' own buffers, no G12 and no write of a (3, n, m)
        array (the step check of an integrator that does not reuse the metric)."""
        top = []
        self._metric_strips(R, None, (weights, block, top), store=False)
        return [float(np.max([t[0] for t in top], initial=0.0)), float(np.max([t[1] for t in top], initial=0.0))]

    def _metric_strips(self, R, out=None, top=None, store=True, alpha=None):
        """metric(R) one strip of rows at a time: the strip's coordinates copied into a
        planar buffer (one pass over the interleaved R), the strip's D1+ and D2+ of each
        coordinate from it (small contiguous buffers that stay in cache), their products
        summed into G, the masks; one pass over R and one write of G, no full-size
        temporaries; the same operations in the same order as summing (D_i+ x)(D_j+ x)
        plane by plane (bitwise the same G).  `out` (3, n, m) is overwritten and returned.
        top: ((w1, w2), block, list) appends each strip's (max G11 w1, max G22 w2) over
        the block's rows and columns in it (metric_and_top).  alpha: (G0, eta, scale) as
        metric_and_top's, applied to each strip's rows of G after the maxima.
        store=False (edge_top): G11 and G22 only, each strip's rows in a strip buffer
        (G12 is not computed and nothing is returned)."""
        ny, nx = R.shape[:2]
        nc = R.shape[2]
        S = max(2, self.STRIP_NODES // max(nx, 1))
        bufs = getattr(self, "_strip_buffers", None)
        if bufs is None or bufs[0].shape != (3, S, nx - 1) or bufs[3].shape != (nc, S + 1, nx):
            bufs = self._strip_buffers = (np.empty((3, S, nx - 1)), np.empty((3, S, nx)), np.empty((S, nx)),
                                          np.empty((nc, S + 1, nx)))
        P1, P2, T, Q = bufs
        if store:
            G = np.empty((3, ny, nx)) if out is None else out
        else:
            G = self.__dict__.get("_strip_G")
            if G is None or G.shape != (3, S, nx):
                G = self._strip_G = np.empty((3, S, nx))
        G[0, :, -1] = G[1, :, -1] = G[1, -1] = G[2, -1] = 0.0
        h1, h2 = self.h1, self.h2
        masks = self.metric_masks
        plan = self.__dict__.get("_mask_plan")
        if plan is None or plan[0] is not masks:        # (a copy of these Operators may have others)
            plan = self._mask_plan = (masks, tuple(_mask_lines(m) for m in masks))
        plan = plan[1]
        for j0 in range(0, ny, S):
            j1 = min(j0 + S, ny)
            je = min(j1, ny - 1)                   # rows whose a2 neighbour is in the patch
            n1, n2 = j1 - j0, je - j0
            r0 = j0 if store else 0                # the strip's first row in G
            if not store:
                G[2, n2:n1] = 0.0                  # rows without an a2 neighbour (the last)
            g11, g12, g22 = G[0, r0:r0 + n1, :-1], G[1, r0:r0 + n2, :-1], G[2, r0:r0 + n2]
            q = Q[:, :max(n1, n2 + 1)]
            np.copyto(q, R[j0:j0 + q.shape[1]].transpose(2, 0, 1))   # the strip's rows, planar
            for k in range(nc):
                X = q[k]
                d1 = P1[k, :n1]
                np.subtract(X[:n1, 1:], X[:n1, :-1], out=d1)
                d1 /= h1
                if k == 0:
                    np.multiply(d1, d1, out=g11)
                else:
                    t = np.multiply(d1, d1, out=T[:n1, :-1])
                    g11 += t
                if not n2:
                    continue
                d2 = P2[k, :n2]
                np.subtract(X[1:n2 + 1], X[:n2], out=d2)
                d2 /= h2
                if k == 0:
                    np.multiply(d2, d2, out=g22)
                    if store:
                        np.multiply(d1[:n2], d2[:, :-1], out=g12)
                else:
                    t = np.multiply(d2, d2, out=T[:n2])
                    g22 += t
                    if store:
                        t = np.multiply(d1[:n2], d2[:, :-1], out=T[:n2, :-1])
                        g12 += t
            for Gk, mask, lines in zip(G if store else (G[0], G[2]), masks if store else (masks[0], masks[2]),
                                       plan if store else (plan[0], plan[2])):
                if lines is None:
                    Gk[r0:r0 + n1] *= mask[j0:j1]
                    continue
                # the mask is 1 outside some whole rows and columns: multiplying by 1.0
                # changes nothing, so only those lines are multiplied (an entry on both
                # twice: x 0 0 = x 0, bitwise, NaN and signed zeros too)
                rows, cols = lines
                rr = rows[(rows >= j0) & (rows < j1)]
                if len(rr):
                    Gk[rr - j0 + r0] *= mask[rr]
                if len(cols):
                    g = Gk[r0:r0 + n1]
                    g[:, cols] *= mask[j0:j1][:, cols]
            if top is not None:
                (w1, w2), (bj, bi), found = top
                a, b = max(j0, bj.start), min(j1, bj.stop)
                if a < b:
                    t = T[:b - a, :bi.stop - bi.start]
                    found.append([np.multiply(Gdd[a - j0 + r0:b - j0 + r0, bi], w[a:b, bi], out=t).max(initial=0.0)
                                  for Gdd, w in ((G[0], w1), (G[2], w2))])
            if alpha is not None:
                G0, eta, scale = alpha
                zero = self.__dict__.get("_zero_G0")
                if zero is None or zero[0] is not G0:    # x - 0.0 = x: a plane of zeros not subtracted
                    zero = self._zero_G0 = (G0, [not G0[k].any() for k in range(3)])
                for k in range(3):
                    g = G[k, r0:r0 + n1]
                    if not zero[1][k]:
                        g -= G0[k][j0:j1]
                    g *= eta[k]
                    g *= scale[k]
        return G if store else None

    def curvature(self, R):
        """(B11, B12, B22) = n . D_ij+ R where defined, else 0: array (3, n, m)."""
        n = self.normal(R)
        return np.stack([np.einsum("...k,...k->...", n, d) * mask
                         for d, mask in zip(self.second(R), self.curvature_masks)])
