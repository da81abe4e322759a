"""Rigid obstacles and the collision force (docs/model.md section 8; paper section 5.3, eq. 26).

An obstacle has a signed distance h (h > 0 outside).  Each node at r with unit
surface normal n gets the force density

    f = (s / eps) exp(min(-h / eps, 50)) (grad h . n) n

(s: -obstacle_strength, eps: -obstacle_epsilon).  (grad h . n) n is the
projection of grad h onto the normal line, which does not change when n -> -n:
f points to the side where h grows (out of the obstacle) whichever way the
surface is oriented.  The seed prints eq. 26 with a leading minus sign, which
would pull the surface in; docs/model.md drops it and so do we.  A node whose normal
is 0 (a collapsed pole) gets no force.  The exponent is clamped at 50 so a node
deep inside stays finite.

    sphere   h = |r - c| - R                grad h = (r - c)/|r - c|
    plane    h = (r - p) . u, u = n/|n|     grad h = u
    points   h_k = |r - p_k| - delta        f = sum over the points with h_k < 30 eps
             (the paper's proposal: a rigid delta-sphere around every vertex of a mesh
             file); the node's clearance is min_k h_k.

Each obstacle has force_and_clearance(X, normal) -> (F, h) for the owned nodes
(F is a force density, added to mu g), clearance(X, upto=None) -> h,
closest(X) -> (min h, number of nodes with h < 0) and describe() -> str.  For a point cloud, the h that force_and_clearance returns is
exact below `exact_range` and +inf beyond it (see PointCloudObstacle);
clearance(X) is exact everywhere and clearance(X, upto=b) is exact below b and
+inf beyond (cheap: a bounded search).

Every rank evaluates only the nodes it owns.  A point cloud is read once (rank 0
reads, every rank gets the points) and each rank builds its own
scipy.spatial.cKDTree of the whole cloud, so the force needs no communication;
the near pairs come from a dual-tree search (a small tree over the rank's nodes
against the cloud's), so a step costs O(nodes x near points), not
O(nodes x points).

make_obstacle(cfg, comm) returns None for -obstacle none: then nothing in this
module runs (and scipy.spatial is not even imported).
"""
import math
import os

import numpy as np

from ..errors import InputError

EXP_CLAMP = 50.0        # docs/model.md 8: -h/eps is clamped to at most 50
CUTOFF = 30.0           # points with h_k >= 30 eps are skipped (exp(-30) < 1e-13)
MESH_FORMATS = "a mesh file meshio reads (STL, OBJ, PLY, VTU, VTK, OFF, ...) with at least one vertex"


class Obstacle:
    """The force law shared by every obstacle; subclasses give h and grad h."""
    kind = "obstacle"

    def __init__(self, epsilon, strength):
        _check_positive("-obstacle_epsilon", epsilon, "a number > 0 (the force range)")
        if not (math.isfinite(strength) and strength >= 0):
            raise InputError(f"-obstacle_strength: '{strength!r}' is out of range; accepted: a number >= 0")
        self.eps = float(epsilon)
        self.s = float(strength)

    def magnitude(self, h):
        """(s/eps) exp(min(-h/eps, 50)): the factor in front of (grad h . n) n."""
        return (self.s / self.eps) * np.exp(np.minimum(-np.asarray(h, float) / self.eps, EXP_CLAMP))

    def force_and_clearance(self, X, normal):
        """F (n, 3) force density at the owned nodes X (n, 3) with unit normals
        `normal` (n, 3), and the clearance h (n,)."""
        X = np.asarray(X, float).reshape(-1, 3)
        normal = np.asarray(normal, float).reshape(-1, 3)
        h, grad = self.distance(X)
        a = self.magnitude(h) * np.einsum("ij,ij->i", grad, normal)
        return a[:, None] * normal, h

    def clearance(self, X, upto=None):
        """h at each node X (n, 3); exact (an analytic h costs nothing, so `upto`,
        which lets a point cloud skip far nodes, is ignored)."""
        return self.distance(np.asarray(X, float).reshape(-1, 3))[0]

    def closest(self, X):
        """(min h over the nodes X, number of nodes with h < 0): the per-frame
        diagnostics and the -adapt_contact test; (inf, 0) for no nodes."""
        h = self.clearance(X)
        return (float(h.min()) if h.size else math.inf), int(np.count_nonzero(h < 0.0))

    def penetration(self, X):
        """(number of the nodes X inside the obstacle (h < 0), the smallest h
        among them, 0 if none): a bounded search for a point cloud (cheap)."""
        h = self.clearance(X, upto=0.0)
        inside = h < 0.0
        n = int(np.count_nonzero(inside))
        return n, (float(h[inside].min()) if n else 0.0)

    def _law(self, law=True):
        """', eps .., strength ..' (the paper's force law), or '' (law=False: with the
        barrier, which does not use them)."""
        return f", eps {self.eps:g}, strength {self.s:g}" if law else ""


class SphereObstacle(Obstacle):
    kind = "sphere"

    def __init__(self, center, radius, epsilon, strength):
        super().__init__(epsilon, strength)
        _check_positive("-obstacle_radius", radius, "a number > 0")
        self.c = _vector("-obstacle_center", center)
        self.R = float(radius)

    def distance(self, X):
        d = X - self.c
        r = np.linalg.norm(d, axis=1)
        ok = r > 0.0
        grad = np.where(ok[:, None], d / np.where(ok, r, 1.0)[:, None], 0.0)   # undefined at the centre
        return r - self.R, grad

    def describe(self, law=True):
        c = ",".join(f"{v:g}" for v in self.c)
        return f"sphere centre ({c}) radius {self.R:g}" + self._law(law)


class PlaneObstacle(Obstacle):
    kind = "plane"

    def __init__(self, point, normal, epsilon, strength):
        super().__init__(epsilon, strength)
        self.p = _vector("-obstacle_point", point)
        u = _vector("-obstacle_normal", normal)
        norm = float(np.linalg.norm(u))
        if norm == 0.0:
            raise InputError(f"-obstacle_normal: '{_fmt(normal)}' is the zero vector; accepted: a nonzero vector x,y,z")
        self.u = u / norm
        # an axis normal (+-e_k, a floor or a wall): the heights are one column's
        # difference, the same numbers as the product (the other terms are zeros)
        k = np.flatnonzero(self.u)
        self._axis = (int(k[0]), float(self.u[k[0]])) if k.size == 1 and abs(self.u[k[0]]) == 1.0 else None

    def height(self, X):
        """(n,) (X - p) . u for the nodes X (n, 3)."""
        if self._axis is None:
            return (X - self.p) @ self.u
        k, sign = self._axis
        h = np.subtract(X[:, k], self.p[k])
        return h if sign > 0.0 else np.negative(h, out=h)

    def rate(self, P):
        """(n,) P . u: the rate of change of the height along the updates P (n, 3)."""
        if self._axis is None:
            return P @ self.u
        k, sign = self._axis
        return np.array(P[:, k]) if sign > 0.0 else np.negative(P[:, k])

    def distance(self, X):
        return self.height(X), np.broadcast_to(self.u, X.shape)

    def describe(self, law=True):
        return f"plane through ({_fmt(self.p)}) normal ({_fmt(self.u)})" + self._law(law)


class PointCloudObstacle(Obstacle):
    """Rigid delta-spheres centred on a point cloud (paper section 5.3's proposal).

        F_i = (s/eps) sum_{k: h_ik < 30 eps} exp(min(-h_ik/eps, 50)) (g_ik . n_i) n_i
        h_ik = |r_i - p_k| - delta,  g_ik = (r_i - p_k)/|r_i - p_k|,  h_i = min_k h_ik

    The near pairs (|r_i - p_k| < 30 eps + delta) come from a dual-tree search
    of a tree over the nodes against the cloud's tree, in blocks of nodes so that
    memory stays bounded.  The nearest point of a node far from the cloud is
    expensive to find exactly (a kd-tree cannot prune the many nearly
    equidistant points of a curved cloud seen from afar: measured 5-10 us per
    node 50 above a 100k-point sphere, 40-150 us at 300), and nothing in a step
    depends on it, so force_and_clearance reports h exactly where it is below
    `exact_range` (30 eps, or contact_clearance if larger) and +inf (farther
    than that) elsewhere; clearance(X) is exact at every node.
    """
    kind = "points"
    BLOCK = 16384                                       # nodes per dual-tree search
    STRIDE = 64                                         # sample nodes in closest()

    def __init__(self, points, delta, epsilon, strength, source="points", contact_clearance=0.0):
        super().__init__(epsilon, strength)
        _check_positive("-obstacle_delta", delta, "a number > 0 (the radius of each point's sphere)")
        from scipy.spatial import cKDTree
        pts = np.ascontiguousarray(np.asarray(points, float).reshape(-1, 3))
        if pts.shape[0] == 0:
            raise InputError(f"-obstacle_file: '{source}' has no points; accepted: {MESH_FORMATS}")
        self.points = pts
        # coordinates about the cloud's centre, so that the split sum below does
        # not cancel digits far from the origin
        self._origin = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
        self._columns = [np.ascontiguousarray(pts[:, c] - self._origin[c]) for c in range(3)]
        self.delta = float(delta)
        self.source = source
        self.cutoff = CUTOFF * self.eps                  # points with h_k >= this are skipped
        self.reach = self.cutoff + self.delta            # ... i.e. |r - p_k| >= reach
        self.exact_range = max(self.cutoff, float(contact_clearance))
        self.tree = cKDTree(pts)
        self.pairs_last = 0                              # near (node, point) pairs in the last call

    def holes(self):
        """(the median nearest-neighbour spacing s of the points, the radius of the
        largest hole the delta-spheres leave in a square sampling of spacing s:
        s/sqrt(2) - delta, > 0 when a surface can pass between the spheres)."""
        if self.points.shape[0] < 2:
            return 0.0, 0.0
        r, _ = self.tree.query(self.points, k=2)
        spacing = float(np.median(r[:, 1]))
        return spacing, spacing / math.sqrt(2.0) - self.delta

    def near_pairs(self, X):
        """(node index, point index, distance) of every pair with h_k < 30 eps."""
        from scipy.spatial import cKDTree
        parts = []
        for b in range(0, X.shape[0], self.BLOCK):
            p = cKDTree(X[b:b + self.BLOCK]).sparse_distance_matrix(self.tree, self.reach,
                                                                    output_type="ndarray")
            parts.append((p["i"] + b, p["j"], p["v"]))
        if not parts:
            return np.zeros(0, np.intp), np.zeros(0, np.intp), np.zeros(0)
        i, j, r = (np.concatenate(a) for a in zip(*parts))
        keep = r < self.reach                           # h_k < 30 eps strictly
        return (i, j, r) if keep.all() else (i[keep], j[keep], r[keep])

    def clearance(self, X, upto=None):
        """min_k |r - p_k| - delta at each node X (n, 3).  With `upto`, nodes whose
        clearance is >= upto get +inf instead (a bounded search: much cheaper)."""
        X = np.asarray(X, float).reshape(-1, 3)
        if X.shape[0] == 0:
            return np.zeros(0)
        bound = np.inf if upto is None else float(upto) + self.delta
        r, _ = self.tree.query(X, k=1, distance_upper_bound=bound)
        return np.asarray(r, float) - self.delta

    def force_and_clearance(self, X, normal):
        X = np.asarray(X, float).reshape(-1, 3)
        normal = np.asarray(normal, float).reshape(-1, 3)
        n = X.shape[0]
        i, j, r = self.near_pairs(X)
        self.pairs_last = int(i.size)
        # F_i = a_i n_i with a_i = sum_k w_k (r_i - p_k) . n_i, w_k = (s/eps) e^{-h_k/eps} / |r_i - p_k|
        #     = (sum_k w_k) r_i . n_i - sum_c n_ic sum_k w_k p_kc   (per-pair work: 1-D arrays only;
        #       r and p taken about the cloud's centre)
        w = r - self.delta
        w *= -1.0 / self.eps
        np.minimum(w, EXP_CLAMP, out=w)
        np.exp(w, out=w)
        w *= self.s / self.eps
        w /= np.where(r > 0.0, r, np.inf)                  # g = 0 at r = 0
        a = np.bincount(i, weights=w, minlength=n) * np.einsum("ij,ij->i", X - self._origin, normal)
        for c in range(3):
            a -= np.bincount(i, weights=w * self._columns[c][j], minlength=n) * normal[:, c]
        # h: a node with a near pair has its nearest point within the reach; only
        # those need a (bounded, cheap) nearest-point search
        has = np.bincount(i, minlength=n) > 0
        h = np.full(n, np.inf)
        h[has] = self.clearance(X[has], upto=self.cutoff)
        if self.exact_range > self.cutoff:
            h[~has] = self.clearance(X[~has], upto=self.exact_range)
        return a[:, None] * normal, h

    def closest(self, X):
        """(min h, count of h < 0) over the nodes X, exactly, without the exact
        clearance of every node: a bounded search finds every node within
        exact_range; if none is, the clearance at every STRIDE-th node bounds
        the minimum from above, h is 1-Lipschitz (h_j >= h_s - |x_j - x_s|), and
        only the nodes that bound cannot rule out are searched (measured 7-10x
        faster than clearance(X) for a 257^2 sheet above a 100k-point sphere)."""
        from scipy.spatial import cKDTree
        X = np.asarray(X, float).reshape(-1, 3)
        if X.shape[0] == 0:
            return math.inf, 0
        h = self.clearance(X, upto=self.exact_range)
        inside = int(np.count_nonzero(h < 0.0))
        if np.isfinite(h).any():
            return float(h.min()), inside
        S = X[::self.STRIDE]
        hs = self.clearance(S)
        best = float(hs.min())
        rho, s = cKDTree(S).query(X, k=1)
        cand = hs[s] - rho < best
        if cand.any():
            best = min(best, float(self.clearance(X[cand], upto=best).min()))
        return best, inside

    def describe(self, law=True):
        lo, hi = self.points.min(axis=0), self.points.max(axis=0)
        return (f"points: {self.points.shape[0]} from {self.source}, delta {self.delta:g}, "
                f"box ({_fmt(lo)})-({_fmt(hi)})" + self._law(law))


# --------------------------------------------------------------------------
def make_obstacle(cfg, comm=None):
    """The obstacle that cfg names, or None for -obstacle none.  Collective for
    -obstacle points (rank 0 reads the file and broadcasts its points); raises
    InputError on every rank alike."""
    kind = cfg.obstacle
    if kind == "none":
        return None
    eps, s = cfg.obstacle_epsilon, cfg.obstacle_strength
    if kind == "sphere":
        return SphereObstacle(cfg.obstacle_center, cfg.obstacle_radius, eps, s)
    if kind == "plane":
        return PlaneObstacle(cfg.obstacle_point, cfg.obstacle_normal, eps, s)
    if kind == "points":
        # the numbers first, so a bad delta is reported before any file is read
        Obstacle(eps, s)
        _check_positive("-obstacle_delta", cfg.obstacle_delta, "a number > 0 (the radius of each point's sphere)")
        points = read_points_collective(cfg.obstacle_file, comm)
        return PointCloudObstacle(points, cfg.obstacle_delta, eps, s, source=cfg.obstacle_file,
                                  contact_clearance=getattr(cfg, "contact_clearance", 0.0))
    raise InputError(f"-obstacle: unknown value '{kind}'; accepted: none, sphere, plane, points")


def read_points(path):
    """The distinct vertices (P, 3) of a mesh file, or InputError naming what is wrong."""
    if path is None or str(path).strip() == "":
        raise InputError(f"-obstacle_file: required with -obstacle points; accepted: {MESH_FORMATS}")
    if not os.path.exists(path):
        raise InputError(f"-obstacle_file: '{path}' does not exist; accepted: {MESH_FORMATS}")
    if not os.path.isfile(path) or not os.access(path, os.R_OK):
        raise InputError(f"-obstacle_file: '{path}' is not a readable file; accepted: {MESH_FORMATS}")
    import meshio
    try:
        mesh = meshio.read(path)
    except Exception as exc:            # meshio raises ReadError, KeyError, ValueError, ... by format
        why = " ".join(str(exc).split()) or type(exc).__name__
        if len(why) > 160:
            why = why[:157] + "..."
        raise InputError(f"-obstacle_file: cannot read '{path}' as a mesh ({why}); accepted: {MESH_FORMATS}") from None
    pts = np.asarray(mesh.points, float)
    if pts.ndim != 2 or pts.shape[0] == 0:
        raise InputError(f"-obstacle_file: '{path}' has no points; accepted: {MESH_FORMATS}")
    if pts.shape[1] == 2:                               # a planar mesh: z = 0
        pts = np.column_stack([pts, np.zeros(len(pts))])
    if pts.shape[1] != 3:
        raise InputError(f"-obstacle_file: '{path}' has {pts.shape[1]}-dimensional points; "
                         f"accepted: {MESH_FORMATS} in 2 or 3 dimensions")
    if not np.all(np.isfinite(pts)):
        raise InputError(f"-obstacle_file: '{path}' has non-finite point coordinates; accepted: {MESH_FORMATS}")
    # a vertex repeated by the format (STL facets, split OBJ/PLY vertices) is one point
    return np.unique(pts, axis=0)


def read_points_collective(path, comm):
    comm = _mpi(comm)
    if comm is None or comm.Get_size() == 1:
        return read_points(path)
    result = None
    if comm.Get_rank() == 0:
        try:
            result = read_points(path)
        except InputError as exc:
            result = exc
    result = comm.bcast(result, root=0)
    if isinstance(result, InputError):
        raise InputError(str(result))
    return result


# --------------------------------------------------------------------------
def _mpi(comm):
    if comm is None:
        return None
    return comm.tompi4py() if hasattr(comm, "tompi4py") else comm


def _fmt(v):
    return ",".join(f"{float(x):g}" for x in np.ravel(v))


def _vector(name, v):
    a = np.asarray(v, float).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise InputError(f"{name}: '{_fmt(a)}' is not a finite vector; accepted: 3 comma-separated numbers x,y,z")
    return a


def _check_positive(name, x, accepted):
    try:
        ok = math.isfinite(float(x)) and float(x) > 0
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InputError(f"{name}: '{x!r}' is out of range; accepted: {accepted}")
