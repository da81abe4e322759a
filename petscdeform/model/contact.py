"""An IPC-style log barrier for node-obstacle contact (Li et al. 2020, Incremental
Potential Contact), for the implicit (Newton) step.

The explicit exponential force of obstacles.py stays as it is (the paper's model);
this module is the alternative the Newton step can add to its incremental
potential: per node, with h(x) the node's distance to a rigid obstacle,

    b(h) = -kappa (h - d)^2 ln(h / d)    for 0 < h < d,
    b(h) = 0                             for h >= d,
    b(h) = +inf                          for h <= 0,

    b'(h)  = -kappa [2 (h - d) ln(h/d) + (h - d)^2 / h]
    b''(h) = -kappa [2 ln(h/d) + 4 (h - d)/h - (h - d)^2 / h^2]

b, b' and b'' vanish at h = d (b is C^2 there; b''' jumps), b'' > 0 on (0, d)
(b is convex, b' increases from -inf to 0), and b -> inf as h -> 0+, so a step
that starts with every h > 0 and whose line search never crosses h = 0
(max_step) keeps every node outside.

    plane    h = (x - p).u                grad h = u          Hess h = 0
    sphere   h = |x - c| - R              grad h = g = (x - c)/|x - c|
                                          Hess h = (I - g g^T)/|x - c|
    points   h_k = |x - p_k| - delta      a node's barrier is sum_k b(h_k) over the
             points with h_k < d (|x - p_k| < d + delta: a dual-tree search of a
             tree over the nodes against the obstacle's cKDTree, in blocks of
             BLOCK nodes); grad and Hess h_k as for the sphere; the node's
             clearance is min_k h_k.

The node's 3x3 block is b''(h) grad h grad h^T + b'(h) Hess h (summed over the
points for the cloud); hessian_psd projects it onto the PSD cone (np.linalg.eigh
on the (n, 3, 3) stack, negative eigenvalues set to 0).  At a node with h <= 0
(any point for the cloud) the energy is +inf and the gradient and Hessian
entries are NaN: the line search never evaluates there.

Units are those of the Newton residual F(R) = K(R) R + c R - G_t (timestep/
newton.py): forces are per node as in mu g, c = mu/dt^2 + gamma/(2 dt), so kappa
is a force per length (b' = force, kappa d = force).

Everything is vectorised numpy over the nodes given (a rank's owned nodes): the
energy is a rank-local sum (the caller allreduces), max_step a per-node array
(the caller takes the min over nodes and ranks).

max_step(X, P) (a safe fraction of the update P; the line search takes alpha <=
the min over nodes and ranks): with s* the exact time of impact of the path
X + s P with h = 0 (+inf if it never gets there),

    t = min(1, CCD_SAFETY s*),    CCD_SAFETY = 0.8

as IPC scales its CCD time of impact: a step never closes more than 80% of the
remaining gap along its path (h linear in s: h(X + tP) >= 0.2 h(X) if the path
approaches), never ends on the surface, and a path that does not come within
that margin gets 1.  A node that starts with h <= 0 gets t = 0.
  plane           h is linear in s: s* = h / -(P.u) where P.u < 0.
  sphere          |X + sP - c| = R is a quadratic in s: s* is its first root.
  points          s* against every delta-sphere the path can reach: the points
                  within S|P|/2 + delta of the midpoint of the path's first S of
                  its length, S = 1/CCD_SAFETY (any point whose delta-sphere that
                  segment touches is there, by the triangle inequality), found by
                  dual-tree searches grouped by that radius; exact, like the
                  sphere's.  A node with S |P| > ccd_length = 2 (d + delta) is
                  checked only on its first ccd_length of path (bounded search
                  cost): t is the larger of min(1, CCD_SAFETY x (the impact
                  there, or ccd_length/|P| without one)) and the Lipschitz bound min(1,
                  LIPSCHITZ_SAFETY h(X)/|P|) (h is 1-Lipschitz, so s |P| < h(X)
                  keeps h > 0; 0.9 keeps the step 10% short of the first point at
                  which the bound allows contact).  The exact test matters for a
                  node sliding along the cloud: the Lipschitz bound alone would
                  limit its step to 0.9 h/|P| even though it never comes closer.

kappa (auto_stiffness): IPC chooses kappa so that the barrier's gradient balances
the rest of the incremental potential's gradient.  Here: the barrier's force at
mid-gap, -b'(d/2) = kappa d (ln 2 + 1/2), equals

    F = max(W, A d),   W = mu |g|      (the node's weight: a node resting on a
                                        plane then sits at h >= d/2; exactly d/2
                                        when the weight dominates)
                       A = c + k_el    (the diagonal stiffness of the step's other
                                        terms: the force they exert to move a node
                                        by d; c = mu/dt^2 + gamma/(2 dt) is the
                                        inertia of a node stopped within d, k_el
                                        = 4 max|eta| / h_grid^2 the membrane's
                                        diagonal block when eta and h_grid are given)

times `factor` (default 1).  Why d/2: the rest height and most contact states then
sit in the middle of (0, d), away from h -> 0 (where b'' blows up and Newton
crawls) and from h -> d (where the barrier is too soft to stop anything).  Why A d:
at h = d/2, b''/|b'| = (2 ln 2 + 5)/((ln 2 + 1/2) d) = 5.35/d, so b''(d/2) =
5.35 A when A d dominates: the contact rows of the Newton matrix are a few times
the rows without contact, neither negligible (the node would be driven deep into
the barrier, where it is stiff) nor dominating (conditioning).
"""
import math

import numpy as np

from ..errors import InputError

CCD_SAFETY = 0.8          # t = 0.8 x exact time of impact (plane, sphere, each cloud point)
LIPSCHITZ_SAFETY = 0.9    # t = 0.9 h(X)/|P|: the cloud's bound beyond the exactly checked path
MID_GAP_FORCE = math.log(2.0) + 0.5     # -b'(d/2) = kappa d (ln 2 + 1/2)


def barrier_terms(h, d, kappa):
    """(b, b', b'') at the distances h (any shape): 0 for h >= d; (+inf, nan, nan)
    for h <= 0.  ln(h/d) is log1p((h - d)/d) for h >= d/2 (accurate next to d,
    where b ~ (h - d)^3) and log(h/d) below (accurate as h -> 0)."""
    h = np.asarray(h, float)
    act = (h > 0.0) & (h < d)
    every = bool(act.all())                 # the usual case for contact pairs: no masking
    ha = h if every else h[act]
    q = ha - d
    L = np.where(ha >= 0.5 * d, np.log1p(q / d), np.log(ha / d))
    qh = q / ha
    vals = (-kappa * q * q * L, -kappa * (2.0 * q * L + q * qh), -kappa * (2.0 * L + 4.0 * qh - qh * qh))
    if every:
        return vals
    b, b1, b2 = np.zeros(h.shape), np.zeros(h.shape), np.zeros(h.shape)
    b[act], b1[act], b2[act] = vals
    inside = h <= 0.0
    if inside.any():
        b[inside] = np.inf
        b1[inside] = np.nan
        b2[inside] = np.nan
    nan = np.isnan(h)
    if nan.any():
        b[nan] = b1[nan] = b2[nan] = np.nan
    return b, b1, b2


def auto_stiffness(d, mass, gravity, c, eta=None, h_grid=None, factor=1.0):
    """kappa such that the barrier's force at mid-gap, -b'(d/2) = kappa d (ln 2 + 1/2),
    equals factor * max(W, A d) (the module docstring gives the rule and why):

        d        the barrier distance (-contact_distance), > 0
        mass     mu, the mass per node in the residual's units (-mass)
        gravity  the acceleration (a vector, or its norm): W = mu |g|
        c        the step's inertia coefficient mu/dt^2 + gamma/(2 dt), > 0
        eta, h_grid   optional: the membrane coefficients (-eta, one or three
                 numbers) and the smallest grid spacing; add k_el = 4 max|eta|/h_grid^2
                 to c in A
        factor   a multiple of the balanced force (> 0)

    Returns kappa > 0."""
    d = _positive("-contact_distance", d, "a number > 0 (the barrier's reach)")
    mass = _positive("-mass", mass, "a number > 0")
    c = _positive("c (mu/dt^2 + gamma/(2 dt))", c, "a number > 0")
    factor = _positive("factor", factor, "a number > 0")
    g = float(np.linalg.norm(np.atleast_1d(np.asarray(gravity, float))))
    if not math.isfinite(g):
        raise InputError(f"-gravity: '{gravity!r}' is not finite; accepted: a finite vector gx,gy,gz")
    A = c
    if eta is not None and h_grid is not None:
        h_grid = _positive("h_grid", h_grid, "the grid spacing, > 0")
        A += 4.0 * float(np.max(np.abs(np.asarray(eta, float)))) / (h_grid * h_grid)
    F = max(mass * g, A * d)
    kappa = factor * F / (d * MID_GAP_FORCE)
    if not (math.isfinite(kappa) and kappa > 0.0):
        raise InputError(f"-contact_stiffness: the automatic stiffness {kappa!r} is not a positive number "
                         f"(d {d:g}, mass {mass:g}, |g| {g:g}, c {c:g}); accepted: give -contact_stiffness > 0")
    return kappa


class Barrier:
    """The barrier of module contact on one obstacle (a SphereObstacle, PlaneObstacle
    or PointCloudObstacle of obstacles.py): Barrier(obstacle, distance d > 0,
    stiffness kappa > 0); Barrier.auto(obstacle, d, mass, gravity, c, ...) picks
    kappa with auto_stiffness.

    gradient(X) and hessian(X) both run evaluate(X), which returns energy,
    gradient and Hessian from one pass (one neighbour search for a point cloud)
    and keeps them for the last X: gradient then hessian (or energy) at the same
    positions costs one pass (the arrays returned are read-only: copy them to
    modify).  energy(X) alone skips the derivatives."""

    BLOCK = 1024                      # nodes per dual-tree search: bounds memory (pairs x ~150 bytes)
                                      # and keeps the gathers in cache (1024 measured ~1.5x faster than 16384)
    CCD_SAFETY = CCD_SAFETY
    LIPSCHITZ_SAFETY = LIPSCHITZ_SAFETY

    def __init__(self, obstacle, distance, stiffness, auto=False):
        if obstacle is None or getattr(obstacle, "kind", None) not in ("plane", "sphere", "points"):
            raise InputError("-contact barrier: needs an obstacle; accepted: -obstacle sphere, plane or points")
        self.obstacle = obstacle
        self.kind = obstacle.kind
        self.d = _positive("-contact_distance", distance, "a number > 0 (the barrier's reach)")
        self.kappa = _positive("-contact_stiffness", stiffness, "a number > 0")
        self.auto = bool(auto)
        if self.kind == "points":
            self.delta = float(obstacle.delta)
            self.points = obstacle.points
            self._pc = [np.ascontiguousarray(obstacle.points[:, a]) for a in range(3)]
            self.tree = obstacle.tree
            self.reach = self.d + self.delta                 # pairs with |x - p_k| < reach
            self.ccd_length = 2.0 * (self.d + self.delta)    # path checked exactly by max_step
        self._cache = None                                    # (X copy, E, G, H) of the last evaluate
        self._skipped = (None, 0.0)                           # (skip, the energy without them) of that evaluate
        self.pairs_last = 0                                   # (node, point) pairs in the last pass

    @classmethod
    def auto(cls, obstacle, distance, mass, gravity, c, eta=None, h_grid=None, factor=1.0):
        """The barrier with kappa = auto_stiffness(distance, mass, gravity, c, eta, h_grid, factor)."""
        kappa = auto_stiffness(distance, mass, gravity, c, eta=eta, h_grid=h_grid, factor=factor)
        return cls(obstacle, distance, kappa, auto=True)

    # ------------------------------------------------------------------ b(h)
    def b(self, h):
        return barrier_terms(h, self.d, self.kappa)[0]

    def db(self, h):
        return barrier_terms(h, self.d, self.kappa)[1]

    def d2b(self, h):
        return barrier_terms(h, self.d, self.kappa)[2]

    # ------------------------------------------------------------------ contacts
    def _contacts(self, X, derivatives=True, skip=None):
        """Blocks (lo, n_block, i, h, g, inv_r) of the contacts with h < d of the
        nodes X[lo:lo + n_block]: i the local node index, h the distance, g = grad h
        as 3 components (1-D arrays, or scalars for the plane) and inv_r the
        curvature of the level set (Hess h = inv_r (I - g g^T)); g and inv_r are
        None without `derivatives`.  For the cloud, the energy-only pass takes the
        distances from the tree search; with derivatives they are recomputed from
        the gathered coordinate differences (per component: a 1-D gather is ~3x
        faster than gathering (m, 3) rows), with which g is consistent."""
        n = X.shape[0]
        if self.kind == "plane":
            ob = self.obstacle
            h = ob.height(X)
            i = np.flatnonzero(h < self.d if skip is None else (h < self.d) & ~skip)
            g = tuple(float(v) for v in ob.u) if derivatives else None
            yield 0, n, i, h[i], g, (0.0 if derivatives else None)
            return
        if self.kind == "sphere":
            ob = self.obstacle
            D = X - ob.c
            r = np.sqrt(np.einsum("ij,ij->i", D, D))
            h = r - ob.R
            i = np.flatnonzero(h < self.d if skip is None else (h < self.d) & ~skip)
            if not derivatives:
                yield 0, n, i, h[i], None, None
                return
            ri = r[i]
            inv = np.divide(1.0, ri, out=np.full(i.size, np.nan), where=ri > 0.0)
            Di = D[i]
            yield 0, n, i, h[i], tuple(Di[:, a] * inv for a in range(3)), inv
            return
        from scipy.spatial import cKDTree
        pairs = 0
        for lo in range(0, n, self.BLOCK):
            Xb = X[lo:lo + self.BLOCK]
            p = cKDTree(Xb).sparse_distance_matrix(self.tree, self.reach, output_type="ndarray")
            i, j, r = p["i"], p["j"], p["v"]
            if derivatives:
                Dc = [Xb[:, a][i] - self._pc[a][j] for a in range(3)]
                r = np.sqrt(Dc[0] * Dc[0] + Dc[1] * Dc[1] + Dc[2] * Dc[2])
            keep = r < self.reach
            if not keep.all():
                i, r = i[keep], r[keep]
                if derivatives:
                    Dc = [c[keep] for c in Dc]
            pairs += i.size
            h = r - self.delta
            if not derivatives:
                yield lo, Xb.shape[0], i, h, None, None
                continue
            inv = np.divide(1.0, r, out=np.full(r.size, np.nan), where=r > 0.0)
            yield lo, Xb.shape[0], i, h, tuple(c * inv for c in Dc), inv
        self.pairs_last = pairs

    def node_energy(self, X):
        """(n,) each node's barrier (sum over the cloud's points); +inf where h <= 0."""
        X = _nodes(X)
        e = np.zeros(X.shape[0])
        for lo, nb, i, h, _, _ in self._contacts(X, derivatives=False):
            b = barrier_terms(h, self.d, self.kappa)[0]
            e[lo:lo + nb] = np.bincount(i, weights=b, minlength=nb)
        return e

    def energy(self, X, skip=None):
        """sum over the nodes X (n, 3) of their barrier (rank-local); +inf if any h <= 0.
        skip: (n,) bool, nodes left out (the pins): the sum over the others, the same
        numbers in the same order as energy(X[~skip]) (for the cloud: computed so)."""
        X = _nodes(X)
        if skip is not None and not skip.any():
            skip = None
        if skip is not None and self.kind == "points":
            return self.energy(X[~skip])              # (its blocks of nodes: the compacted rows)
        hit = self._cached(X) if skip is None else None
        if hit is not None:
            return hit[0]
        total = 0.0
        for _, _, _, h, _, _ in self._contacts(X, derivatives=False, skip=skip):
            if h.size and h.min() <= 0.0:
                return math.inf
            total += float(barrier_terms(h, self.d, self.kappa)[0].sum())
        return total

    def evaluate(self, X):
        """(energy, gradient (n, 3), hessian (n, 3, 3)) at the nodes X (n, 3) in one pass."""
        return self._evaluate(X, hessian=True)

    def energy_gradient(self, X, skip=None):
        """(the barrier summed over the nodes not in skip, gradient(X)) in one pass for
        the plane and the sphere: the energy summed from the same b(h) values as the
        gradient (the implicit path's Phi with its gradient, and Phi alone, both take it
        from here, so that the two agree bitwise).  The cloud: energy(X, skip) and
        gradient(X)."""
        X = _nodes(X)
        if skip is not None and not skip.any():
            skip = None
        if self.kind == "points":
            return self.energy(X, skip), self.gradient(X)
        E, G, _ = self._evaluate(X, hessian=False, skip=skip)
        return E, G

    def _evaluate(self, X, hessian, skip=None):
        """evaluate(X); for the plane and the sphere the Hessian only when asked for
        (kept as its parts until then: the residual needs the gradient alone).  skip (not
        for the cloud): the energy returned is the sum over the other nodes (inf where
        one of them has h <= 0)."""
        X = _nodes(X)
        hit = self._cached(X)
        if hit is not None and (skip is None or self._skipped[0] is skip):
            E, G, H = hit
            if H is None and hessian:
                H = self._hessian_of(X.shape[0], self._parts)
                H.setflags(write=False)
                self._cache = self._cache[:3] + (H,)
            return (E if skip is None else self._skipped[1]), G, H
        Es = 0.0
        n = X.shape[0]
        E = 0.0
        G = np.zeros((n, 3))
        H = None
        parts = []
        if self.kind == "points":
            H = np.zeros((n, 3, 3))
        for lo, nb, i, h, g, inv in self._contacts(X):
            b, b1, b2 = barrier_terms(h, self.d, self.kappa)
            E += float(b.sum()) if h.size else 0.0
            if skip is not None:
                bs = b[~skip[i]]
                Es += float(bs.sum()) if bs.size else 0.0
            beta = b1 * inv if np.ndim(inv) else 0.0   # b' Hess h = beta (I - g g^T); 0 for the plane
            alpha = b2 - beta                    # block = alpha g g^T + beta I
            if self.kind != "points":
                # one contact per node (i without repeats): the values written at i, the
                # same numbers bincount's sums of one term each gave; i is every node
                # in the usual floor scene: slices then, not an index
                if i.size == nb:
                    i = slice(None)
                for a in range(3):
                    G[i, a] = b1 * g[a]
                parts.append((i, alpha, beta, g))
                continue
            Hb = H[lo:lo + nb]
            for a in range(3):
                G[lo:lo + nb, a] = np.bincount(i, weights=b1 * g[a], minlength=nb)
                ag = alpha * g[a]
                for e in range(a, 3):
                    Hb[:, a, e] = np.bincount(i, weights=ag * g[e], minlength=nb)
                    if e != a:
                        Hb[:, e, a] = Hb[:, a, e]
            if np.ndim(beta):                        # the plane's Hess h is 0
                diag = np.bincount(i, weights=beta, minlength=nb)
                for a in range(3):
                    Hb[:, a, a] += diag
        if not math.isfinite(E):
            E = math.inf
        if not math.isfinite(Es):
            Es = math.inf
        self._skipped = (skip, Es)
        self._parts = parts
        if H is None and hessian:
            H = self._hessian_of(n, parts)
        G.setflags(write=False)                 # cached: read-only so a caller cannot alter it
        if H is not None:
            H.setflags(write=False)
        self._cache = (X.copy(), E, G, H)
        return (E if skip is None else Es), G, H

    @staticmethod
    def _hessian_of(n, parts):
        """The (n, 3, 3) blocks alpha g g^T + beta I at the contact nodes of `parts`."""
        H = np.zeros((n, 3, 3))
        for i, alpha, beta, g in parts:
            for a in range(3):
                ag = alpha * g[a]
                for e in range(a, 3):
                    H[i, a, e] = ag * g[e]
                    if e != a:
                        H[i, e, a] = H[i, a, e]
            if np.ndim(beta):
                for a in range(3):
                    H[i, a, a] += beta
        return H

    def gradient(self, X):
        """(n, 3): b'(h) grad h per node (summed over the cloud's near points)."""
        return self._evaluate(X, hessian=False)[1]

    def hessian(self, X):
        """(n, 3, 3): b''(h) grad h grad h^T + b'(h) Hess h per node."""
        return self._evaluate(X, hessian=True)[2]

    @property
    def hessian_is_psd(self):
        """True when every block of hessian() is PSD by construction: the plane's, b''(h)
        g g^T with b'' > 0 on (0, d) (the sphere's and the cloud's have b'/r (I - g g^T),
        b' < 0: negative tangentially)."""
        return self.kind == "plane"

    def hessian_psd(self, X):
        """(n, 3, 3): hessian(X) with each block projected onto the PSD cone
        (eigen-decomposition, negative eigenvalues set to 0); zero blocks and
        NaN blocks (h <= 0) are passed through."""
        return project_psd(self.hessian(X))

    def _cached(self, X):
        c = self._cache
        if c is not None and c[0].shape == X.shape and np.array_equal(c[0], X):
            return c[1:]
        return None

    # ------------------------------------------------------------------ geometry
    def clearance(self, X, upto=None):
        """(n,) h per node (min over the cloud's points); exact, or with `upto`
        exact below it and +inf beyond (a bounded search for the cloud)."""
        X = _nodes(X)
        if self.kind == "points":
            return self.obstacle.clearance(X, upto=upto)
        return self.obstacle.distance(X)[0]

    def max_step(self, X, P):
        """(n,) per node a fraction t in [0, 1] of the update P (n, 3) such that h > 0
        on the whole path X + s P, s in [0, t] (module docstring): t = min(1,
        CCD_SAFETY x the exact time of impact), 0 where h(X) <= 0."""
        X = _nodes(X)
        P = _nodes(P)
        if P.shape != X.shape:
            raise ValueError(f"max_step: P has shape {P.shape}, X has {X.shape}")
        if self.kind == "plane":
            ob = self.obstacle
            h = ob.height(X)
            v = ob.rate(P)                                  # dh/ds
            s = np.full(X.shape[0], np.inf)
            near = (v < 0.0) & (h + v / self.CCD_SAFETY <= 0.0)   # CCD_SAFETY s* <= 1
            s[near] = h[near] / -v[near]
            t = np.minimum(1.0, self.CCD_SAFETY * s)
            t[h <= 0.0] = 0.0
            return t
        if self.kind == "sphere":
            ob = self.obstacle
            Dc = X - ob.c
            s, start_inside = _first_impact(np.einsum("ij,ij->i", P, P), np.einsum("ij,ij->i", Dc, P),
                                            np.einsum("ij,ij->i", Dc, Dc) - ob.R * ob.R)
            t = np.minimum(1.0, self.CCD_SAFETY * s)
            t[start_inside] = 0.0
            return t
        return self._max_step_cloud(X, P)

    def _max_step_cloud(self, X, P):
        from scipy.spatial import cKDTree
        n = X.shape[0]
        L = np.sqrt(np.einsum("ij,ij->i", P, P))
        # the exactly checked part of the path: s in [0, S], S = 1/CCD_SAFETY unless
        # that is longer than ccd_length
        full = 1.0 / self.CCD_SAFETY
        S = np.minimum(full, np.divide(self.ccd_length, L, out=np.full(n, full), where=L > 0.0))
        centre = X + (0.5 * S)[:, None] * P
        radius = 0.5 * S * L + self.delta                   # every point the segment can reach
        s_hit = np.full(n, np.inf)                          # first time of impact within [0, S]
        inside = np.zeros(n, bool)
        # group the nodes by radius (factor 1.25) so that one search radius fits each group
        group = np.floor(np.log(radius / self.delta) / np.log(1.25)).astype(np.intp)
        for k in np.unique(group):
            nodes = np.flatnonzero(group == k)
            for lo in range(0, nodes.size, self.BLOCK):
                idx = nodes[lo:lo + self.BLOCK]
                rad = radius[idx]
                p = cKDTree(centre[idx]).sparse_distance_matrix(
                    self.tree, float(rad.max()) * (1.0 + 1e-12), output_type="ndarray")
                i, j, dist = p["i"], p["j"], p["v"]
                keep = dist <= rad[i] * (1.0 + 1e-12)
                i, j = i[keep], j[keep]
                if i.size == 0:
                    continue
                node = idx[i]
                Dc = [X[:, a][node] - self._pc[a][j] for a in range(3)]
                Pn = [P[:, a][node] for a in range(3)]
                s, start = _first_impact(Pn[0] * Pn[0] + Pn[1] * Pn[1] + Pn[2] * Pn[2],
                                         Dc[0] * Pn[0] + Dc[1] * Pn[1] + Dc[2] * Pn[2],
                                         Dc[0] * Dc[0] + Dc[1] * Dc[1] + Dc[2] * Dc[2] - self.delta ** 2)
                inside[node[start]] = True
                hit = s <= S[node]
                if hit.any():
                    np.minimum.at(s_hit, node[hit], s[hit])
        # an impact within the checked path: min(1, 0.8 s*); none: 1, or 0.8 S where
        # the checked path was cut at ccd_length (the impact may come right after it)
        t = np.minimum(1.0, self.CCD_SAFETY * np.where(np.isfinite(s_hit), s_hit, S))
        cut = (S < full) & ~inside
        if cut.any():                                       # beyond the checked path: Lipschitz bound
            Lc = L[cut]
            h = self.obstacle.clearance(X[cut], upto=float(Lc.max()) / self.LIPSCHITZ_SAFETY)
            t[cut] = np.maximum(t[cut], np.minimum(1.0, self.LIPSCHITZ_SAFETY * h / Lc))
        t[inside] = 0.0
        return t

    # ------------------------------------------------------------------ checks
    def check_start(self, X, node_ids):
        """Raise InputError if any node X (n, 3) starts with h <= 0 (rank-local: the
        caller makes it collective); node_ids (n, 2) are the nodes' grid indices
        (m, n), the first 10 offenders are listed."""
        X = _nodes(X)
        h = self.clearance(X, upto=self.d)
        bad = np.flatnonzero(~(h > 0.0))
        if bad.size == 0:
            return
        ids = np.asarray(node_ids).reshape(-1, 2)
        listed = ", ".join(f"({int(ids[k, 0])},{int(ids[k, 1])})" for k in bad[:10])
        more = f" and {bad.size - 10} more" if bad.size > 10 else ""
        raise InputError(
            f"-contact_distance: {self.d:g}: {bad.size} node(s) start inside or on the obstacle "
            f"(-obstacle {self.obstacle.describe(law=False)}) with -contact barrier: nodes {listed}{more}; "
            f"accepted: a surface that starts outside the obstacle (h > 0 at every node)")

    def rest_height(self, W):
        """The h in (0, d) with b'(h) = -W (W > 0): where a node of weight W pressed
        along -grad h rests (bisection to the last bit, then a safeguarded Newton
        polish; |b'(h) + W| <= 1e-12 W)."""
        W = float(W)
        if not (math.isfinite(W) and W > 0.0):
            raise ValueError(f"rest_height: W = {W!r}; accepted: a number > 0")
        f = lambda h: float(barrier_terms(np.array([h]), self.d, self.kappa)[1][0]) + W   # noqa: E731
        lo, hi = 0.5 * self.d, self.d                       # f(hi) = W > 0
        while f(lo) > 0.0:                                  # b' -> -inf as h -> 0: terminates
            hi, lo = lo, 0.5 * lo
        for _ in range(2000):
            mid = 0.5 * (lo + hi)
            if not (lo < mid < hi):
                break
            if f(mid) > 0.0:
                hi = mid
            else:
                lo = mid
        h = lo if abs(f(lo)) <= abs(f(hi)) else hi
        for _ in range(3):                                  # Newton on the bracketed root
            fh = f(h)
            step = fh / float(barrier_terms(np.array([h]), self.d, self.kappa)[2][0])
            hn = h - step
            if not (0.0 < hn < self.d) or abs(f(hn)) >= abs(fh):
                break
            h = hn
        return h

    def describe(self):
        return f"barrier d={self.d:g}, kappa={self.kappa:g} ({'auto' if self.auto else 'given'})"


# --------------------------------------------------------------------------
# a block whose principal minors are all >= -PSD_TOL s^k (s its largest entry, k the
# minor's order) is PSD to roundoff (its least eigenvalue >= -4 PSD_TOL s): kept as it is
PSD_TOL = 1e-12


def psd_blocks(H):
    """(m,) bool: which of the (m, 3, 3) symmetric blocks are positive semidefinite (to
    roundoff, PSD_TOL): Sylvester's test on all seven principal minors, vectorised (a
    PSD matrix is its own projection, so these need no eigen-decomposition: on the floor
    plane, whose blocks b'' g g^T all are, that was the barrier path's costliest part)."""
    a, b, c = H[:, 0, 0], H[:, 1, 1], H[:, 2, 2]
    x, y, z = H[:, 0, 1], H[:, 0, 2], H[:, 1, 2]
    s = np.abs(H).reshape(H.shape[0], -1).max(axis=1)
    t1, t2 = -PSD_TOL * s, -PSD_TOL * s * s
    ok = (a >= t1) & (b >= t1) & (c >= t1)
    ok &= (a * b - x * x >= t2) & (a * c - y * y >= t2) & (b * c - z * z >= t2)
    det = a * (b * c - z * z) - x * (x * c - z * y) + y * (x * z - b * y)
    ok &= det >= -PSD_TOL * s * s * s
    return ok


def project_psd(H):
    """(n, 3, 3) symmetric blocks projected onto the PSD cone: V max(w, 0) V^T from
    np.linalg.eigh on the nonzero, finite blocks that are not PSD already (psd_blocks;
    the rest are returned as they are)."""
    H = np.asarray(H, float)
    out = H.copy()
    flat = H.reshape(H.shape[0], -1)
    todo = np.flatnonzero(np.any(flat != 0.0, axis=1) & np.all(np.isfinite(flat), axis=1))
    if todo.size:
        todo = todo[~psd_blocks(H[todo])]
    if todo.size:
        w, V = np.linalg.eigh(H[todo])
        np.maximum(w, 0.0, out=w)
        out[todo] = np.einsum("nij,nj,nkj->nik", V, w, V)
    return out


def _first_impact(a, b, c0):
    """For paths D + s P (D = x - centre) and a sphere of radius R, given a = |P|^2,
    b = D.P and c0 = |D|^2 - R^2: (s, start) with s the first s >= 0 at which
    |D + s P| = R, i.e. a s^2 + 2 b s + c0 = 0 (+inf if none; 0 where the path
    starts on or inside, start = True).  A path from outside (c0 > 0) reaches the
    sphere iff b < 0 and b^2 >= a c0, first at s = c0 / (-b + sqrt(b^2 - a c0))
    (the smaller root, written without cancellation)."""
    disc = b * b - a * c0
    start = c0 <= 0.0
    reach = ~start & (b < 0.0) & (disc >= 0.0)
    s = np.full(a.shape[0], np.inf)
    s[reach] = c0[reach] / (-b[reach] + np.sqrt(disc[reach]))
    s[start] = 0.0
    return s, start


def _nodes(X):
    return np.ascontiguousarray(np.asarray(X, float).reshape(-1, 3))


def _positive(name, x, accepted):
    try:
        v = float(x)
        ok = math.isfinite(v) and v > 0.0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{name}: '{x!r}' is out of range; accepted: {accepted}")
    return v
