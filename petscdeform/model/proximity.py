"""Geometric kernels of self-contact: squared distances between a point and a
triangle and between two segments with their exact first and second derivatives,
IPC's edge-edge mollifier, the log barrier in squared distance, conservative
continuous collision detection (additive CCD) and an independent
segment-triangle crossing counter.  Pure numpy, no PETSc; every function is
vectorised over m pairs given as (m, 3) arrays (docs/selfcontact_geometry.md).

Distances (`point_triangle_distance`, `edge_edge_distance`).  Each pair's four
vertices are V = (p, a, b, c) or (a0, a1, b0, b1), x = V stacked (12 numbers).
The closest points are q1 = sum_i u_i V_i on one primitive and q2 on the other,
and r = q1 - q2 = sum_i w_i(y) V_i with weights w affine in the free parameters
y of the closest-feature region ("type"):

    point-triangle   r = p - a - s (b - a) - t (c - a)     face: y = (s, t)
                     edge ab/bc/ca: one parameter,  vertex a/b/c: none
    edge-edge        r = a0 + s (a1 - a0) - b0 - t (b1 - b0)
                     edge-edge: y = (s, t); endpoint-edge: one; endpoint-endpoint: none

d2(x) = min_y f(x, y), f = |r|^2, with the minimiser y* inside its region's
domain.  By the envelope theorem and the implicit function theorem, exactly,

    grad d2 = f_x = 2 w (x) r                               (block i: 2 w_i r)
    Hess d2 = f_xx - f_xy f_yy^-1 f_yx,
    f_xx = 2 (w w^T) (x) I3,   f_yy = 2 E^T E (E_j = dr/dy_j = sum_i W_ij V_i),
    f_xy[block i, j] = 2 (W_ij r + w_i E_j),                W = dw/dy.

The type of each pair is the candidate with the smallest d2 among the features'
stationary points that lie inside their domains (vertices always; an edge where
its parameter is in (0, 1); the face / the edge-edge interior where (s, t) is
inside and the Gram matrix is not degenerate).  That is the true minimum, so d2
is exact, and its gradient is continuous across regions (d2 is C1 where the
closest points are unique).  Where two candidates tie (a region boundary) either
one is taken: d2 and its gradient agree there; the Hessian is that of one side.

Nearly parallel edges: the edge-edge interior candidate is dropped when
|e1 x e2|^2 <= PARALLEL * |e1|^2 |e2|^2; the minimum over segments that are
parallel is attained at an endpoint, so the endpoint-edge candidates give d2 to
within PARALLEL |e|^2 (the mollifier of IPC makes the barrier vanish there).

All derivatives are with respect to the 12 coordinates stacked in argument order
(p, a, b, c) or (a0, a1, b0, b1), xyz within each vertex.
"""
import math
from collections import namedtuple

import numpy as np

from .contact import barrier_terms, MID_GAP_FORCE

PARALLEL = 1e-10          # relative |e1 x e2|^2 below which the edge-edge interior type is not used
DEGENERATE = 1e-14        # relative Gram determinant below which a triangle's face type is not used

# point-triangle types (IPC's PointTriangleDistanceType order)
PT_P_A, PT_P_B, PT_P_C, PT_P_AB, PT_P_BC, PT_P_CA, PT_P_T = range(7)
PT_TYPES = ("P_A", "P_B", "P_C", "P_AB", "P_BC", "P_CA", "P_T")
# edge-edge types: endpoint-endpoint, endpoint-edge, edge-edge
EE_A0_B0, EE_A0_B1, EE_A1_B0, EE_A1_B1, EE_A_B0, EE_A_B1, EE_A0_B, EE_A1_B, EE_A_B = range(9)
EE_TYPES = ("A0_B0", "A0_B1", "A1_B0", "A1_B1", "EA_B0", "EA_B1", "A0_EB", "A1_EB", "EA_EB")

WANTS = ("d2", "grad", "hess")
_I3 = np.eye(3)


def _want(want):
    if want not in WANTS:
        raise ValueError(f"want: {want!r}; accepted: {', '.join(WANTS)}")
    return WANTS.index(want)


def _stack(*P):
    V = np.stack([np.asarray(x, float).reshape(-1, 3) for x in P], axis=1)     # (m, 4, 3)
    return V


def _dot(u, v):
    return np.einsum("...d,...d->...", u, v)


def _cross2(u, v):
    c = np.cross(u, v)
    return _dot(c, c)


# ---------------------------------------------------------------------------- weights per type
# w = w0 + W y for each type: w0 (4,), W (4, k); y = (s,) or (s, t) in the type's own parameters.
_PT_AFFINE = {
    PT_P_A: (np.array([1.0, -1.0, 0.0, 0.0]), np.zeros((4, 0))),
    PT_P_B: (np.array([1.0, 0.0, -1.0, 0.0]), np.zeros((4, 0))),
    PT_P_C: (np.array([1.0, 0.0, 0.0, -1.0]), np.zeros((4, 0))),
    # p - a - s (b - a)
    PT_P_AB: (np.array([1.0, -1.0, 0.0, 0.0]), np.array([[0.0], [1.0], [-1.0], [0.0]])),
    # p - b - s (c - b)
    PT_P_BC: (np.array([1.0, 0.0, -1.0, 0.0]), np.array([[0.0], [0.0], [1.0], [-1.0]])),
    # p - c - s (a - c)
    PT_P_CA: (np.array([1.0, 0.0, 0.0, -1.0]), np.array([[0.0], [-1.0], [0.0], [1.0]])),
    # p - a - s (b - a) - t (c - a)
    PT_P_T: (np.array([1.0, -1.0, 0.0, 0.0]), np.array([[0.0, 0.0], [1.0, 1.0], [-1.0, 0.0], [0.0, -1.0]])),
}
_EE_AFFINE = {
    # a_i - b_j
    EE_A0_B0: (np.array([1.0, 0.0, -1.0, 0.0]), np.zeros((4, 0))),
    EE_A0_B1: (np.array([1.0, 0.0, 0.0, -1.0]), np.zeros((4, 0))),
    EE_A1_B0: (np.array([0.0, 1.0, -1.0, 0.0]), np.zeros((4, 0))),
    EE_A1_B1: (np.array([0.0, 1.0, 0.0, -1.0]), np.zeros((4, 0))),
    # a0 + s (a1 - a0) - b_j
    EE_A_B0: (np.array([1.0, 0.0, -1.0, 0.0]), np.array([[-1.0], [1.0], [0.0], [0.0]])),
    EE_A_B1: (np.array([1.0, 0.0, 0.0, -1.0]), np.array([[-1.0], [1.0], [0.0], [0.0]])),
    # a_i - b0 - t (b1 - b0)
    EE_A0_B: (np.array([1.0, 0.0, -1.0, 0.0]), np.array([[0.0], [0.0], [1.0], [-1.0]])),
    EE_A1_B: (np.array([0.0, 1.0, -1.0, 0.0]), np.array([[0.0], [0.0], [1.0], [-1.0]])),
    # a0 + s (a1 - a0) - b0 - t (b1 - b0)
    EE_A_B: (np.array([1.0, 0.0, -1.0, 0.0]), np.array([[-1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])),
}


def _edge_param(u, e):
    """s* = u.e/|e|^2 (nan for a zero-length edge) and whether it is inside (0, 1)."""
    ee = _dot(e, e)
    s = np.divide(_dot(u, e), ee, out=np.full(ee.shape, np.nan), where=ee > 0.0)
    return s, (s > 0.0) & (s < 1.0)


def _pt_candidates(V):
    """(type (m,), y (m, 2), d2 (m,)) of each point-triangle pair: its closest feature,
    that feature's parameters (unused entries 0) and the squared distance."""
    p, a, b, c = V[:, 0], V[:, 1], V[:, 2], V[:, 3]
    m = V.shape[0]
    D = np.full((m, 7), np.inf)
    Y = np.zeros((m, 7, 2))
    for k, v in ((PT_P_A, a), (PT_P_B, b), (PT_P_C, c)):
        u = p - v
        D[:, k] = _dot(u, u)
    for k, o, e in ((PT_P_AB, a, b - a), (PT_P_BC, b, c - b), (PT_P_CA, c, a - c)):
        u = p - o
        s, ok = _edge_param(u, e)
        r = u - np.where(ok, s, 0.0)[:, None] * e
        D[:, k] = np.where(ok, _dot(r, r), np.inf)
        Y[:, k, 0] = np.where(ok, s, 0.0)
    e1, e2, u = b - a, c - a, p - a
    g11, g12, g22 = _dot(e1, e1), _dot(e1, e2), _dot(e2, e2)
    det = _cross2(e1, e2)
    good = det > DEGENERATE * g11 * g22
    h1, h2 = _dot(u, e1), _dot(u, e2)
    dsafe = np.where(good, det, 1.0)
    s = (g22 * h1 - g12 * h2) / dsafe
    t = (g11 * h2 - g12 * h1) / dsafe
    ok = good & (s > 0.0) & (t > 0.0) & (s + t < 1.0)
    r = u - s[:, None] * e1 - t[:, None] * e2
    D[:, PT_P_T] = np.where(ok, _dot(r, r), np.inf)
    Y[:, PT_P_T, 0] = np.where(ok, s, 0.0)
    Y[:, PT_P_T, 1] = np.where(ok, t, 0.0)
    typ = np.argmin(D, axis=1)
    ar = np.arange(m)
    return typ, Y[ar, typ], D[ar, typ]


def _ee_candidates(V):
    """(type (m,), y (m, 2), d2 (m,)) of each edge-edge pair (EE_* types)."""
    a0, a1, b0, b1 = V[:, 0], V[:, 1], V[:, 2], V[:, 3]
    m = V.shape[0]
    D = np.full((m, 9), np.inf)
    Y = np.zeros((m, 9, 2))
    for k, x, y in ((EE_A0_B0, a0, b0), (EE_A0_B1, a0, b1), (EE_A1_B0, a1, b0), (EE_A1_B1, a1, b1)):
        u = x - y
        D[:, k] = _dot(u, u)
    ea, eb = a1 - a0, b1 - b0
    for k, q in ((EE_A_B0, b0), (EE_A_B1, b1)):          # b endpoint against edge a: r = a0 + s ea - q
        u = q - a0
        s, ok = _edge_param(u, ea)
        r = np.where(ok, s, 0.0)[:, None] * ea - u
        D[:, k] = np.where(ok, _dot(r, r), np.inf)
        Y[:, k, 0] = np.where(ok, s, 0.0)
    for k, q in ((EE_A0_B, a0), (EE_A1_B, a1)):          # a endpoint against edge b: r = q - b0 - t eb
        u = q - b0
        t, ok = _edge_param(u, eb)
        r = u - np.where(ok, t, 0.0)[:, None] * eb
        D[:, k] = np.where(ok, _dot(r, r), np.inf)
        Y[:, k, 0] = np.where(ok, t, 0.0)
    g11, g12, g22 = _dot(ea, ea), _dot(ea, eb), _dot(eb, eb)
    det = _cross2(ea, eb)
    good = det > PARALLEL * g11 * g22
    u = b0 - a0                                            # r = s ea - t eb - u
    h1, h2 = _dot(u, ea), _dot(u, eb)
    dsafe = np.where(good, det, 1.0)
    # normal equations: [g11 -g12; -g12 g22] (s, t) = (h1, -h2)
    s = (g22 * h1 - g12 * h2) / dsafe
    t = (g12 * h1 - g11 * h2) / dsafe
    ok = good & (s > 0.0) & (s < 1.0) & (t > 0.0) & (t < 1.0)
    r = s[:, None] * ea - t[:, None] * eb - u
    D[:, EE_A_B] = np.where(ok, _dot(r, r), np.inf)
    Y[:, EE_A_B, 0] = np.where(ok, s, 0.0)
    Y[:, EE_A_B, 1] = np.where(ok, t, 0.0)
    typ = np.argmin(D, axis=1)
    ar = np.arange(m)
    return typ, Y[ar, typ], D[ar, typ]


def _evaluate(V, typ, Y, d2, affine, level, factors=None, hess_rows=None):
    """(d2, grad, hess) of the pairs V (m, 4, 3) of the given types and squared
    distances d2 (from the candidates: the same numbers at every `want` level).
    factors: None, or a list that gets (w (m, 4), r (m, 3), D (m, 2, 12)) with
    grad = 2 w (x) r and hess = 2 (w w^T) (x) I3 - D_0 D_0^T - D_1 D_1^T (rows of D
    unused by a type are 0): the Hessian's factors (project_barrier_pairs).
    hess_rows: None, or (m,) bool: hess only for those rows (the others 0)."""
    m = V.shape[0]
    grad = np.empty((m, 12)) if level >= 1 else None
    hess = None
    if level >= 2:
        hess = np.empty((m, 12, 12)) if hess_rows is None else np.zeros((m, 12, 12))
    if factors is not None:
        fw, fr, fD = np.zeros((m, 4)), np.zeros((m, 3)), np.zeros((m, 2, 12))
        factors[:] = [fw, fr, fD]
    for k in np.unique(typ):
        idx = np.flatnonzero(typ == k)
        w0, W = affine[int(k)]
        nk = W.shape[1]
        Vk = V[idx]
        w = w0[None, :] + Y[idx, :nk] @ W.T                     # (q, 4)
        r = np.einsum("qi,qid->qd", w, Vk)                       # (q, 3)
        grad[idx] = (2.0 * w[:, :, None] * r[:, None, :]).reshape(-1, 12)
        if factors is not None:
            fw[idx], fr[idx] = w, r
        if level < 2:
            continue
        q = idx.size
        hs = slice(None) if hess_rows is None else np.flatnonzero(hess_rows[idx])
        wh = w[hs]
        ww = 2.0 * wh[:, :, None] * wh[:, None, :]               # (q, 4, 4)
        A = (ww[:, :, None, :, None] * _I3[None, None, :, None, :]).reshape(wh.shape[0], 12, 12)
        if nk:
            # f_xy f_yy^-1 f_yx = D D^T with D = B L^-T, f_yy = L L^T (Cholesky): a sum of
            # outer products c c^T, exactly symmetric
            E = np.einsum("ik,qid->qkd", W, Vk)                   # (q, k, 3): dr/dy_j
            B = 2.0 * (W[None, :, None, :] * r[:, None, :, None]
                       + w[:, :, None, None] * np.transpose(E, (0, 2, 1))[:, None, :, :])   # (q, 4, 3, k)
            B = B.reshape(q, 12, nk)
            l00 = np.sqrt(2.0 * _dot(E[:, 0], E[:, 0]))
            D0 = B[:, :, 0] / l00[:, None]
            A -= D0[hs, :, None] * D0[hs, None, :]
            if factors is not None:
                fD[idx, 0] = D0
            if nk == 2:
                l10 = 2.0 * _dot(E[:, 0], E[:, 1]) / l00
                l11 = np.sqrt(4.0 * _cross2(E[:, 0], E[:, 1])) / l00      # sqrt(det f_yy) / l00
                D1 = (B[:, :, 1] - l10[:, None] * D0) / l11[:, None]
                A -= D1[hs, :, None] * D1[hs, None, :]
                if factors is not None:
                    fD[idx, 1] = D1
        hess[idx[hs]] = A
    return d2, grad, hess


def point_triangle_distance_type(p, a, b, c):
    """(m,) the closest-feature type (PT_* constants, names in PT_TYPES) of each pair."""
    return _pt_candidates(_stack(p, a, b, c))[0]


def edge_edge_distance_type(a0, a1, b0, b1):
    """(m,) the closest-feature type (EE_* constants, names in EE_TYPES) of each pair."""
    return _ee_candidates(_stack(a0, a1, b0, b1))[0]


def point_triangle_distance(p, a, b, c, want="hess"):
    """Squared distance between the points p and the triangles abc (each (m, 3)):
    (d2 (m,), grad (m, 12) or None, hess (m, 12, 12) or None), the derivatives with
    respect to (p, a, b, c); want = "d2" | "grad" | "hess" says how far to go."""
    level = _want(want)
    V = _stack(p, a, b, c)
    typ, Y, d2 = _pt_candidates(V)
    if level == 0:
        return d2, None, None
    return _evaluate(V, typ, Y, d2, _PT_AFFINE, level)


def edge_edge_distance(a0, a1, b0, b1, want="hess"):
    """Squared distance between the segments a0a1 and b0b1 (each (m, 3)): (d2 (m,),
    grad (m, 12) or None, hess (m, 12, 12) or None), derivatives with respect to
    (a0, a1, b0, b1); want = "d2" | "grad" | "hess"."""
    level = _want(want)
    V = _stack(a0, a1, b0, b1)
    typ, Y, d2 = _ee_candidates(V)
    if level == 0:
        return d2, None, None
    return _evaluate(V, typ, Y, d2, _EE_AFFINE, level)


def pair_distance_parts(V, kind):
    """(type, params, d2) of the pairs V (m, 4, 3) (kind 'pt': point, triangle; 'ee': two
    edges): the closest feature of each pair, its parameters and the squared distance,
    for pair_distance_from_parts on any subset of them (the same numbers as
    point_triangle_distance / edge_edge_distance give on that subset)."""
    return _pt_candidates(V) if kind == "pt" else _ee_candidates(V)


def pair_distance_from_parts(V, kind, parts, want="hess", factors=None, hess_rows=None):
    """(d2, grad, hess) of the pairs V (m, 4, 3) from their pair_distance_parts
    (computed on these V): point_triangle_distance / edge_edge_distance without
    finding the closest features again; factors, hess_rows: as _evaluate's."""
    level = _want(want)
    typ, Y, d2 = parts
    if level == 0:
        return d2, None, None
    return _evaluate(V, typ, Y, d2, _PT_AFFINE if kind == "pt" else _EE_AFFINE, level, factors, hess_rows)


def segment_distance2(a0, a1, b0, b1):
    """(m,) squared distance between the segments a0a1 and b0b1 (each (m, 3)), by the
    clamped closest-point parameters (Ericson, Real-Time Collision Detection 5.1.9):
    the same minimum as edge_edge_distance's d2 to roundoff, without its derivatives
    and its nine candidate types, for the candidate search's reach test.  Parallel
    segments (the Gram determinant at or below PARALLEL |e1|^2 |e2|^2) start from
    s = 0 and are clamped the same way, which is exact for them; zero-length
    segments are points."""
    a0, a1, b0, b1 = (np.asarray(v, float).reshape(-1, 3) for v in (a0, a1, b0, b1))
    d1, d2, r = a1 - a0, b1 - b0, a0 - b0
    a, e = _dot(d1, d1), _dot(d2, d2)
    b, c, f = _dot(d1, d2), _dot(d1, r), _dot(d2, r)
    den = a * e - b * b
    with np.errstate(divide="ignore", invalid="ignore"):
        s = np.where(den > PARALLEL * a * e, np.clip((b * f - c * e) / den, 0.0, 1.0), 0.0)
        s = np.where(a > 0.0, s, 0.0)
        t = np.where(e > 0.0, (b * s + f) / e, 0.0)
        lo, hi = t < 0.0, t > 1.0
        t = np.clip(t, 0.0, 1.0)
        s = np.where(lo & (a > 0.0), np.clip(-c / a, 0.0, 1.0), s)
        s = np.where(hi & (a > 0.0), np.clip((b - c) / a, 0.0, 1.0), s)
    w = r + s[:, None] * d1 - t[:, None] * d2
    return _dot(w, w)


# ---------------------------------------------------------------------------- mollifier
def edge_edge_cross_squared(a0, a1, b0, b1):
    """(m,) c = |(a1 - a0) x (b1 - b0)|^2, the quantity the mollifier is a function of."""
    V = _stack(a0, a1, b0, b1)
    return _cross2(V[:, 1] - V[:, 0], V[:, 3] - V[:, 2])


def edge_edge_mollifier_threshold(a0, a1, b0, b1, scale=1e-3):
    """(m,) eps_x = scale |a1 - a0|^2 |b1 - b0|^2 (IPC: at the rest shape, scale 1e-3)."""
    V = _stack(a0, a1, b0, b1)
    ea, eb = V[:, 1] - V[:, 0], V[:, 3] - V[:, 2]
    return scale * _dot(ea, ea) * _dot(eb, eb)


def edge_edge_mollifier(a0, a1, b0, b1, eps_x, want="hess"):
    """IPC's mollifier of nearly parallel edges, with c = |e_a x e_b|^2:

        m = (2 - c/eps_x) c/eps_x   for c < eps_x,    m = 1 otherwise

    (C1 at c = eps_x, m = 0 for parallel edges).  Returns (m (m,), grad (m, 12) or
    None, hess (m, 12, 12) or None) with respect to (a0, a1, b0, b1); eps_x a
    number or (m,) > 0."""
    level = _want(want)
    V = _stack(a0, a1, b0, b1)
    n = V.shape[0]
    eps = np.broadcast_to(np.asarray(eps_x, float), (n,))
    ea, eb = V[:, 1] - V[:, 0], V[:, 3] - V[:, 2]
    gaa, gab, gbb = _dot(ea, ea), _dot(ea, eb), _dot(eb, eb)
    c = _cross2(ea, eb)
    x = c / eps
    low = x < 1.0
    val = np.where(low, (2.0 - x) * x, 1.0)
    if level < 1:
        return val, None, None
    grad = np.zeros((n, 12))
    hess = np.zeros((n, 12, 12)) if level >= 2 else None
    k = np.flatnonzero(low)                                          # m = 1 elsewhere: derivatives 0
    if k.size == 0:
        return val, grad, hess
    ea, eb, gaa, gab, gbb, x, eps = ea[k], eb[k], gaa[k], gab[k], gbb[k], x[k], eps[k]
    q = k.size
    m1 = (2.0 - 2.0 * x) / eps                                       # dm/dc
    # dc/dea = 2 |eb|^2 ea - 2 (ea.eb) eb,  dc/deb = 2 |ea|^2 eb - 2 (ea.eb) ea
    ga = 2.0 * (gbb[:, None] * ea - gab[:, None] * eb)
    gb = 2.0 * (gaa[:, None] * eb - gab[:, None] * ea)
    gc = np.concatenate([-ga, ga, -gb, gb], axis=1)                  # d(ea, eb)/d(a0, a1, b0, b1)
    grad[k] = m1[:, None] * gc
    if level < 2:
        return val, grad, None
    m2 = -2.0 / (eps * eps)
    I3 = np.eye(3)
    Haa = 2.0 * (gbb[:, None, None] * I3 - eb[:, :, None] * eb[:, None, :])
    Hbb = 2.0 * (gaa[:, None, None] * I3 - ea[:, :, None] * ea[:, None, :])
    # d/deb of dc/dea = 4 ea eb^T - 2 eb ea^T - 2 (ea.eb) I
    Hab = (4.0 * ea[:, :, None] * eb[:, None, :] - 2.0 * eb[:, :, None] * ea[:, None, :]
           - 2.0 * gab[:, None, None] * I3)
    He = np.empty((q, 2, 3, 2, 3))
    He[:, 0, :, 0, :] = Haa
    He[:, 0, :, 1, :] = Hab
    He[:, 1, :, 0, :] = np.transpose(Hab, (0, 2, 1))
    He[:, 1, :, 1, :] = Hbb
    edge, sgn = np.array([0, 0, 1, 1]), np.array([-1.0, 1.0, -1.0, 1.0])     # vertex -> edge, sign
    Hc = (He[:, edge][:, :, :, edge] * (sgn[:, None, None, None] * sgn[None, None, :, None])).reshape(q, 12, 12)
    hess[k] = m2[:, None, None] * gc[:, :, None] * gc[:, None, :] + m1[:, None, None] * Hc
    return val, grad, hess


# ---------------------------------------------------------------------------- barrier
def barrier(d2, dhat2, kappa=1.0):
    """IPC's log barrier in the squared distance, b(d2) = -kappa (d2 - dhat2)^2 ln(d2/dhat2)
    for 0 < d2 < dhat2, 0 for d2 >= dhat2, +inf for d2 <= 0 (derivatives nan there):
    (b, db/dd2, d2b/dd2^2), the same function as model/contact.py's barrier_terms
    with h -> d2 and d -> dhat2 (C2 at dhat2, convex on (0, dhat2))."""
    return barrier_terms(np.asarray(d2, float), float(dhat2), float(kappa))


def squared_stiffness(kappa, dhat):
    """The kappa of `barrier` (in d2) whose force at mid-gap d = dhat/2,
    -d b(d^2)/dd = kappa2 dhat^3 (3 ln 2 + 9/4), equals that of contact.py's barrier in
    h with stiffness kappa, -b'(dhat/2) = kappa dhat (ln 2 + 1/2): so that
    contact.auto_stiffness's rule carries over (kappa2 = kappa (ln 2 + 1/2) /
    (dhat^2 (3 ln 2 + 9/4)))."""
    return float(kappa) * MID_GAP_FORCE / (float(dhat) ** 2 * (3.0 * math.log(2.0) + 2.25))


def project_psd(H):
    """(m, k, k) symmetric blocks projected onto the PSD cone: V max(w, 0) V^T from
    np.linalg.eigh (contact.project_psd's rule: zero and non-finite blocks are
    returned unchanged), with the product formed by matmul."""
    H = np.asarray(H, float)
    out = H.copy()
    flat = H.reshape(H.shape[0], -1)
    todo = np.flatnonzero(np.any(flat != 0.0, axis=1) & np.all(np.isfinite(flat), axis=1))
    if todo.size:
        w, V = np.linalg.eigh(H[todo])
        neg = np.any(w < 0.0, axis=1)               # blocks already PSD are kept as they are
        if neg.any():
            Vn = V[neg]
            out[todo[neg]] = (Vn * np.maximum(w[neg], 0.0)[:, None, :]) @ np.transpose(Vn, (0, 2, 1))
    return out


def _translation_complement():
    """(12, 9) orthonormal basis of the 12 pair coordinates orthogonal to the three
    rigid translations (the four vertices moved together)."""
    T = np.kron(np.ones((4, 1)), np.eye(3)) / 2.0                   # (12, 3), orthonormal
    P = np.eye(12) - T @ T.T
    w, V = np.linalg.eigh(P)
    return np.ascontiguousarray(V[:, w > 0.5])                      # the 9 unit eigenvalues


_Q9 = _translation_complement()


def project_psd_pairs(H):
    """project_psd for (m, 12, 12) Hessians of pair energies that depend only on the
    four vertices' relative positions (distances, IPC's mollifier): such an H is zero
    along the rigid translations, H = Q (Q^T H Q) Q^T with Q the (12, 9) orthonormal
    basis of the rest, so its projection is Q PSD(Q^T H Q) Q^T: the eigenproblem of
    size 9 instead of 12 (the same as project_psd's to roundoff)."""
    H = np.asarray(H, float)
    out = H.copy()
    flat = H.reshape(H.shape[0], -1)
    todo = np.flatnonzero(np.any(flat != 0.0, axis=1) & np.all(np.isfinite(flat), axis=1))
    if todo.size:
        Q = _Q9
        Hr = Q.T @ H[todo] @ Q
        Hr = 0.5 * (Hr + np.transpose(Hr, (0, 2, 1)))
        w, V = np.linalg.eigh(Hr)
        neg = np.any(w < 0.0, axis=1)               # blocks already PSD are kept as they are
        if neg.any():
            QV = Q @ V[neg]                         # (k, 12, 9)
            out[todo[neg]] = (QV * np.maximum(w[neg], 0.0)[:, None, :]) @ np.transpose(QV, (0, 2, 1))
    return out


def project_barrier_pairs(b1, b2, factors):
    """The PSD projections (m, 12, 12) of the pair Hessians b2 g g^T + b1 H_d2 (the
    barrier of the squared distance, no mollifier; b1, b2 (m,) its first and second
    derivatives) from the distance's factors (_evaluate: g = 2 w (x) r, H_d2 = 2 (w
    w^T) (x) I3 - D_0 D_0^T - D_1 D_1^T).  Such a Hessian lives in the span of the
    five vectors w (x) e_i (i = 1..3, orthogonal, of norm |w|) and D_0, D_1: in an
    orthonormal basis B (12, 5) of that span (Gram-Schmidt, twice) it is B S B^T with
    S (5, 5), so its projection is B PSD(S) B^T, an eigenproblem of size 5 instead of
    project_psd_pairs's 9 (the same projection to roundoff)."""
    w, r, D = factors
    m = w.shape[0]
    n = np.sqrt(_dot(w, w))                                             # > 0: w has a unit entry
    B = np.zeros((m, 5, 12))                                            # the basis, as rows
    Bq = B[:, :3].reshape(m, 3, 4, 3)
    for i in range(3):
        Bq[:, i, :, i] = w / n[:, None]
    C = np.zeros((m, 2, 5))                                             # D_j's coordinates
    for j in range(2):
        v = D[:, j].copy()
        for _ in range(2):                                              # (re-orthogonalised)
            c = np.einsum("mkx,mx->mk", B[:, :3 + j], v)
            C[:, j, :3 + j] += c
            v -= np.einsum("mk,mkx->mx", c, B[:, :3 + j])
        a = np.sqrt(_dot(v, v))
        C[:, j, 3 + j] = a
        B[:, 3 + j] = np.divide(v, a[:, None], out=np.zeros_like(v), where=a[:, None] > 0.0)
    gam = 2.0 * n[:, None] * r                                          # g's coordinates (the first 3)
    S = -b1[:, None, None] * (C[:, 0, :, None] * C[:, 0, None, :] + C[:, 1, :, None] * C[:, 1, None, :])
    S[:, :3, :3] += b2[:, None, None] * gam[:, :, None] * gam[:, None, :]
    for i in range(3):
        S[:, i, i] += 2.0 * b1 * n * n
    S = 0.5 * (S + np.transpose(S, (0, 2, 1)))
    lam, U = np.linalg.eigh(S)
    BU = np.einsum("mkx,mkl->mxl", B, U)                                # (m, 12, 5): B^T U
    return (BU * np.maximum(lam, 0.0)[:, None, :]) @ np.transpose(BU, (0, 2, 1))


def pair_barrier(d2, grad, hess, dhat2, kappa, mollifier=None, psd=True):
    """The barrier of m pairs and its derivatives with respect to their 12 coordinates:
    E = mo b(d2), from d2 (m,), grad (m, 12), hess (m, 12, 12) or None (energy and
    gradient only) of a distance function and optionally mollifier = (mo, grad mo,
    hess mo) of edge_edge_mollifier.  Returns (E (m,), G (m, 12), H (m, 12, 12) or
    None), H projected onto the PSD cone per pair when psd.  Pairs with d2 >= dhat2
    give zeros; d2 <= 0 gives E = inf and nan derivatives."""
    b, b1, b2 = barrier(d2, dhat2, kappa)
    grad = np.asarray(grad, float)
    G = b1[:, None] * grad
    H = None
    if hess is not None:
        H = b2[:, None, None] * grad[:, :, None] * grad[:, None, :] + b1[:, None, None] * hess
    E = b
    if mollifier is not None:
        mo, mg, mh = mollifier
        E = mo * b
        Gn = mo[:, None] * G + b[:, None] * mg
        if H is not None:
            cross = G[:, :, None] * mg[:, None, :]
            H = mo[:, None, None] * H + cross + np.transpose(cross, (0, 2, 1)) + b[:, None, None] * mh
        G = Gn
    if H is not None and psd:
        H = project_psd(H)
    return E, G, H


# ---------------------------------------------------------------------------- CCD
def _accd(V0, V1, dist2, split, min_distance, tolerance, max_iterations, t_max):
    """Additive CCD (Li, Kaufman, Jiang 2021, algorithm 1), vectorised: returns toi (m,)
    such that the distance stays > min_distance on [0, toi] of the linear motion
    V0 -> V1 (docs/selfcontact_geometry.md)."""
    if not 0.0 < tolerance < 1.0:
        raise ValueError(f"ccd: tolerance {tolerance!r}; accepted: a number in (0, 1)")
    if not min_distance >= 0.0:
        raise ValueError(f"ccd: min_distance {min_distance!r}; accepted: a number >= 0")
    if V1.shape != V0.shape:
        raise ValueError(f"ccd: the end state has shape {V1.shape}, the start {V0.shape}")
    m = V0.shape[0]
    P = V1 - V0
    P = P - P.mean(axis=1, keepdims=True)
    nP = np.sqrt(_dot(P, P))                                   # (m, 4)
    lp = nP[:, :split].max(axis=1) + nP[:, split:].max(axis=1)
    xi = float(min_distance)

    def gap(V):
        d2 = dist2(V)
        return (d2 - xi * xi) / (np.sqrt(d2) + xi) if xi > 0.0 else np.sqrt(d2)

    toi = np.ones(m)
    g0 = gap(V0)
    toi[~(g0 > 0.0)] = 0.0                                      # starts within min_distance (or nan)
    # the gap changes by at most lp over the step: lp < gap at the start is clear
    act = np.flatnonzero((g0 > 0.0) & ~(lp < g0))
    if act.size == 0:
        return toi
    target = tolerance * g0[act]
    t = np.zeros(act.size)
    tl = (1.0 - tolerance) * g0[act] / lp[act]
    it = 0
    while act.size:
        if it >= max_iterations:                               # give up: the time reached is safe
            toi[act] = t
            break
        it += 1
        Vt = V0[act] + (t + tl)[:, None, None] * P[act]
        gt = gap(Vt)
        stop = (t > 0.0) & ~(gt >= target)                     # close enough: t is safe
        t_new = t + tl
        clear = ~stop & (t_new > t_max)                        # no contact up to t_max
        toi[act[stop]] = t[stop]
        toi[act[clear]] = 1.0 if t_max >= 1.0 else t_max
        keep = ~stop & ~clear
        act, t, target = act[keep], t_new[keep], target[keep]
        tl = 0.9 * gt[keep] / lp[act]
    return np.minimum(toi, 1.0)


def ccd_point_triangle(p0, a0, b0, c0, p1, a1, b1, c1, min_distance=0.0, tolerance=0.1,
                       max_iterations=1000):
    """Conservative time of impact (m,) in [0, 1] of the points p against the triangles
    abc moving linearly from state 0 to state 1: the distance stays > min_distance on
    [0, toi] (toi = 1: no contact within the step).  Additive CCD: toi is where the
    gap first drops below `tolerance` x its start value (or the last safe time after
    max_iterations); 0 for pairs that start within min_distance."""
    V0 = _stack(p0, a0, b0, c0)
    V1 = _stack(p1, a1, b1, c1)
    return _accd(V0, V1, lambda V: _pt_candidates(V)[2], 1,
                 min_distance, tolerance, max_iterations, 1.0)


def ccd_edge_edge(a0, a1, b0, b1, a0e, a1e, b0e, b1e, min_distance=0.0, tolerance=0.1,
                  max_iterations=1000):
    """Conservative time of impact (m,) of the segments a0a1 and b0b1 moving linearly
    from (a0, a1, b0, b1) to (a0e, a1e, b0e, b1e); as ccd_point_triangle."""
    V0 = _stack(a0, a1, b0, b1)
    V1 = _stack(a0e, a1e, b0e, b1e)
    return _accd(V0, V1, lambda V: _ee_candidates(V)[2], 2,
                 min_distance, tolerance, max_iterations, 1.0)


def relative_motion(D, split):
    """(m,) an upper bound of how much the distance between two primitives changes
    when their vertices (m, 4, 3; the first `split` vertices one primitive, the rest
    the other) are displaced by D (m, 4, 3): max_i |D_i - c| over the first plus
    max_j |D_j - c| over the second, c the mean of the four (the distance is
    invariant under a common translation, and each closest point moves by at most its
    primitive's largest vertex displacement)."""
    D = np.asarray(D, float)
    R = D - D.mean(axis=1, keepdims=True)
    n = np.sqrt(np.einsum("mkd,mkd->mk", R, R))
    return n[:, :split].max(axis=1) + n[:, split:].max(axis=1)


def motion_clear(dist0, D0, D1, split, min_distance=0.0):
    """(m,) bool: the pairs that provably stay farther apart than min_distance on the
    whole linear path of vertex displacements D0 -> D1 (each (m, 4, 3), measured from
    the positions where their distance was dist0 (m,)), a one-shot conservative bound
    before any iterative CCD: dist(s) >= dist0 - relative_motion(D(s)), and
    relative_motion(D(s)) (a maximum of norms affine in s, with c(s) affine too) is
    convex in s, so on the path it is at most its larger end value.  Never True for a
    pair that could come within min_distance (rounding: a margin of 1e-9 of the
    distance)."""
    dist0 = np.asarray(dist0, float)
    r = relative_motion(D0, split)
    if D1 is not D0:                                  # (the same displacement: one bound)
        r = np.maximum(r, relative_motion(D1, split))
    return dist0 * (1.0 - 1e-9) - r > float(min_distance)


# ---------------------------------------------------------------------------- crossing check
Crossings = namedtuple("Crossings", "count degenerate pairs")
Crossings.__doc__ = """count: segment-triangle pairs that cross properly (the segment's ends
strictly on either side of the triangle's plane, the line through the triangle's
interior); degenerate: pairs that touch without crossing properly (an end on the
plane, the line through an edge or vertex, or a coplanar overlap); pairs: (count, 2)
indices (segment, triangle) of the proper crossings."""

_ERR3 = 1e-14     # float filters of the orientation determinants (Shewchuk's bounds are ~8e-16, 3.3e-16)
_ERR2 = 1e-14


_TINY = 1e-150


def _no_tiny(*D):
    """(m,) no difference component in (0, _TINY): their products cannot underflow."""
    ok = None
    for d in D:
        a = np.abs(d)
        k = ~np.any((a > 0.0) & (a < _TINY), axis=1)
        ok = k if ok is None else ok & k
    return ok


def _exact_ints(P):
    """P (k, npts, dim) floats -> object array of Python ints, P_r * 2^-E_r exactly (E_r
    the smallest binary exponent of row r's nonzero entries): the signs of polynomial
    determinants homogeneous in P are those of the floats'."""
    mant, ex = np.frexp(P)
    mi = (mant * 2.0 ** 53).astype(np.int64)                      # exact: P = mi 2^(ex - 53)
    ex = ex.astype(np.int64)
    ex_nz = np.where(mi != 0, ex, np.iinfo(np.int64).max)
    E = ex_nz.reshape(P.shape[0], -1).min(axis=1)
    E = np.where(E == np.iinfo(np.int64).max, 0, E)
    shift = np.where(mi != 0, ex - E[:, None, None], 0)
    out = mi.astype(object)
    return out * (np.ones(shift.shape, dtype=object) * 2) ** shift.astype(object)


def _det3_sign_exact(a, b, c, d):
    P = _exact_ints(np.stack([a, b, c, d], axis=1))
    ad, bd, cd = P[:, 0] - P[:, 3], P[:, 1] - P[:, 3], P[:, 2] - P[:, 3]
    det = (ad[:, 0] * (bd[:, 1] * cd[:, 2] - bd[:, 2] * cd[:, 1])
           - ad[:, 1] * (bd[:, 0] * cd[:, 2] - bd[:, 2] * cd[:, 0])
           + ad[:, 2] * (bd[:, 0] * cd[:, 1] - bd[:, 1] * cd[:, 0]))
    return np.array([(v > 0) - (v < 0) for v in det], dtype=np.int8)


def _det2_sign_exact(a, b, c):
    P = _exact_ints(np.stack([a, b, c], axis=1))
    ac, bc = P[:, 0] - P[:, 2], P[:, 1] - P[:, 2]
    det = ac[:, 0] * bc[:, 1] - ac[:, 1] * bc[:, 0]
    return np.array([(v > 0) - (v < 0) for v in det], dtype=np.int8)


def orient3d(a, b, c, d):
    """(m,) int8 exact sign of det[a - d, b - d, c - d] (positive when d lies below
    the plane of a, b, c seen with a, b, c counter-clockwise): a float evaluation with
    an error bound, the uncertain ones in exact rational arithmetic."""
    ad, bd, cd = a - d, b - d, c - d
    m1 = bd[:, 1] * cd[:, 2] - bd[:, 2] * cd[:, 1]
    m2 = bd[:, 0] * cd[:, 2] - bd[:, 2] * cd[:, 0]
    m3 = bd[:, 0] * cd[:, 1] - bd[:, 1] * cd[:, 0]
    det = ad[:, 0] * m1 - ad[:, 1] * m2 + ad[:, 2] * m3
    A = np.abs
    perm = (A(ad[:, 0]) * (A(bd[:, 1] * cd[:, 2]) + A(bd[:, 2] * cd[:, 1]))
            + A(ad[:, 1]) * (A(bd[:, 0] * cd[:, 2]) + A(bd[:, 2] * cd[:, 0]))
            + A(ad[:, 2]) * (A(bd[:, 0] * cd[:, 1]) + A(bd[:, 1] * cd[:, 0])))
    s = np.sign(det).astype(np.int8)
    unsure = np.flatnonzero(~(np.abs(det) > _ERR3 * perm))
    if unsure.size:
        # every product exactly 0 (a zero factor in each: no product of normal numbers of
        # magnitude > TINY underflows to 0) -> the determinant is exactly 0
        zero = (perm[unsure] == 0.0) & _no_tiny(ad[unsure], bd[unsure], cd[unsure])
        unsure = unsure[~zero]
    if unsure.size:
        s[unsure] = _det3_sign_exact(a[unsure], b[unsure], c[unsure], d[unsure])
    return s


def orient2d(a, b, c):
    """(m,) int8 exact sign of det[a - c, b - c] for 2-D points (m, 2)."""
    ac, bc = a - c, b - c
    l, r = ac[:, 0] * bc[:, 1], ac[:, 1] * bc[:, 0]
    det = l - r
    s = np.sign(det).astype(np.int8)
    perm = np.abs(l) + np.abs(r)
    unsure = np.flatnonzero(~(np.abs(det) > _ERR2 * perm))
    if unsure.size:
        unsure = unsure[~((perm[unsure] == 0.0) & _no_tiny(ac[unsure], bc[unsure]))]
    if unsure.size:
        s[unsure] = _det2_sign_exact(a[unsure], b[unsure], c[unsure])
    return s


def _coplanar_touch(p, q, a, b, c):
    """(m,) bool: coplanar segment pq and triangle abc intersect (closed sets).
    Exact: projected on the coordinate plane in which abc is not degenerate."""
    m = p.shape[0]
    hit = np.zeros(m, bool)
    left = np.ones(m, bool)
    for drop in (2, 1, 0):
        keep_ax = [k for k in range(3) if k != drop]
        idx = np.flatnonzero(left)
        if idx.size == 0:
            break
        P, Q, A_, B_, C_ = (x[idx][:, keep_ax] for x in (p, q, a, b, c))
        o = orient2d(A_, B_, C_)
        use = o != 0
        left[idx[use]] = False
        if not use.any():
            continue
        sel = idx[use]
        P, Q, A_, B_, C_, o = P[use], Q[use], A_[use], B_[use], C_[use], o[use]

        def inside(X):
            s1, s2, s3 = orient2d(A_, B_, X) * o, orient2d(B_, C_, X) * o, orient2d(C_, A_, X) * o
            return (s1 >= 0) & (s2 >= 0) & (s3 >= 0)

        def seg_seg(U0, U1, W0, W1):            # closed segments intersect (collinear overlap included)
            d1, d2 = orient2d(W0, W1, U0), orient2d(W0, W1, U1)
            d3, d4 = orient2d(U0, U1, W0), orient2d(U0, U1, W1)
            proper = (d1 * d2 <= 0) & (d3 * d4 <= 0)
            col = (d1 == 0) & (d2 == 0)
            ov = (np.all(np.maximum(np.minimum(U0, U1), np.minimum(W0, W1))
                         <= np.minimum(np.maximum(U0, U1), np.maximum(W0, W1)), axis=1))
            return np.where(col, ov, proper)

        h = inside(P) | inside(Q) | seg_seg(P, Q, A_, B_) | seg_seg(P, Q, B_, C_) | seg_seg(P, Q, C_, A_)
        hit[sel] = h
    # a triangle degenerate in every projection is a segment or a point: treat as touching if the
    # bounding boxes overlap (the caller has checked that), conservatively
    hit[left] = True
    return hit


def box_overlap_pairs(lo_s, hi_s, lo_t, hi_t, max_pairs=4_000_000, upper=False):
    """The broad phase: yield (i, j) index arrays of the pairs of boxes, i of the
    first set (corners lo_s, hi_s (n, 3)) and j of the second (lo_t, hi_t (m, 3)),
    that overlap (closed boxes), each pair once, in chunks of at most about
    max_pairs; upper=True (the two sets are the same boxes): only the pairs i < j.  Uniform cells of the second set's mean box size (coarser when boxes
    would span too many); a pair is reported by the cell that holds the lower corner
    of the intersection of its boxes.  Vectorised, no per-box Python loop.  (The
    crossing counter's search and self-contact's candidate search: give each
    primitive's box grown by half the reach to find the pairs whose boxes are within
    the reach of each other in every coordinate.)"""
    ext = (hi_t - lo_t).max(axis=1)
    h = float(np.mean(ext)) if ext.size else 1.0
    span = float(max(np.max(hi_s) - np.min(lo_s), np.max(hi_t) - np.min(lo_t), 1e-300))
    h = max(h, span * 1e-6, 1e-300)
    origin = np.minimum(lo_s.min(axis=0), lo_t.min(axis=0))

    def ranges(lo, hi, h):
        i0 = np.floor((lo - origin) / h).astype(np.int64)
        i1 = np.floor((hi - origin) / h).astype(np.int64)
        return i0, i1 - i0 + 1

    while True:                                        # coarser cells if boxes span too many
        t0, tc = ranges(lo_t, hi_t, h)
        s0, sc = ranges(lo_s, hi_s, h)
        tn, sn = tc.prod(axis=1), sc.prod(axis=1)
        if tn.sum() <= 8 * max(tn.size, 1) and sn.sum() <= 8 * max(sn.size, 1) or h >= span:
            break
        h *= 2.0
    dims = np.maximum(t0.max(axis=0) + tc.max(axis=0), s0.max(axis=0) + sc.max(axis=0)) + 1

    def expand(i0, cnt, n):
        own = np.repeat(np.arange(n.size), n)
        local = np.arange(own.size) - np.repeat(np.cumsum(n) - n, n)
        c = cnt[own]
        ix = i0[own, 0] + local % c[:, 0]
        iy = i0[own, 1] + (local // c[:, 0]) % c[:, 1]
        iz = i0[own, 2] + local // (c[:, 0] * c[:, 1])
        return own, (ix * dims[1] + iy) * dims[2] + iz

    lo_s, hi_s, lo_t, hi_t = ([np.ascontiguousarray(b[:, ax]) for ax in range(3)] for b in (lo_s, hi_s, lo_t, hi_t))
    tri, tkey = expand(t0, tc, tn)
    order = np.argsort(tkey, kind="stable")
    tri, tkey = tri[order], tkey[order]
    seg, skey = expand(s0, sc, sn)
    first = np.searchsorted(tkey, skey, "left")
    cnt = np.searchsorted(tkey, skey, "right") - first
    cum = np.cumsum(cnt)
    start = 0
    while start < seg.size:
        base = cum[start - 1] if start else 0
        stop = int(np.searchsorted(cum, base + max_pairs, "right"))
        stop = max(stop, start + 1)
        c = cnt[start:stop]
        n = int(c.sum())
        if n:
            e = np.repeat(np.arange(start, stop), c)
            pos = np.arange(n) - np.repeat(np.cumsum(c) - c, c) + first[e]
            S, T, key = seg[e], tri[pos], skey[e]
            if upper:
                up = S < T
                S, T, key = S[up], T[up], key[up]
                n = S.size
            ok = np.ones(n, bool)
            ckey = np.zeros(n, np.int64)
            for ax in range(3):
                lo = np.maximum(lo_s[ax][S], lo_t[ax][T])
                ok &= lo <= np.minimum(hi_s[ax][S], hi_t[ax][T])
                ckey = ckey * (dims[ax] if ax else 1) + np.floor((lo - origin[ax]) / h).astype(np.int64)
            ok &= ckey == key
            yield S[ok], T[ok]
        start = stop


def count_crossings(X, triangles, segments, node_ids=None):
    """Exact segment-triangle intersection count between `segments` (k, 2) and
    `triangles` (t, 3) (node indices into X (n, 3)) that share no node: Crossings
    (count, degenerate, pairs).  node_ids (n,) optionally maps nodes to identities
    (e.g. coincident_ids of the rest shape: pole nodes, a welded seam), so that
    pairs sharing an identity are skipped, and triangles / segments two of whose
    nodes share an identity and still coincide in X (collapsed) are left out; once
    such nodes have separated, their triangles are checked like any other.  Orientation signs are exact (float
    filter, rational arithmetic where uncertain); candidates come from a uniform
    spatial binning of the bounding boxes."""
    X = np.asarray(X, float).reshape(-1, 3)
    if not np.all(np.isfinite(X)):
        raise ValueError("count_crossings: the positions are not all finite")
    T = np.asarray(triangles, np.int64).reshape(-1, 3)
    S = np.asarray(segments, np.int64).reshape(-1, 2)
    ids = np.arange(X.shape[0]) if node_ids is None else np.asarray(node_ids, np.int64).reshape(-1)
    iT, iS = ids[T], ids[S]

    def collapsed(P, I, i, j):               # the same identity and, in this frame, the same position
        return (I[:, i] == I[:, j]) & np.all(X[P[:, i]] == X[P[:, j]], axis=1)

    T = T[~(collapsed(T, iT, 0, 1) | collapsed(T, iT, 1, 2) | collapsed(T, iT, 2, 0))]
    S = S[~collapsed(S, iS, 0, 1)]
    iT, iS = ids[T], ids[S]
    if T.shape[0] == 0 or S.shape[0] == 0:
        return Crossings(0, 0, np.zeros((0, 2), np.int64))
    XT, XS = X[T], X[S]
    lo_t, hi_t = XT.min(axis=1), XT.max(axis=1)
    lo_s, hi_s = XS.min(axis=1), XS.max(axis=1)
    count, degenerate, pairs = 0, 0, []
    for s, t in box_overlap_pairs(lo_s, hi_s, lo_t, hi_t):
        share = np.zeros(s.size, bool)
        for i in range(2):
            for j in range(3):
                share |= iS[s, i] == iT[t, j]
        s, t = s[~share], t[~share]
        if s.size == 0:
            continue
        p, q = XS[s, 0], XS[s, 1]
        a, b, c = XT[t, 0], XT[t, 1], XT[t, 2]
        s1, s2 = orient3d(a, b, c, p), orient3d(a, b, c, q)
        cop = (s1 == 0) & (s2 == 0)
        cand = ~cop & (s1 * s2 <= 0)
        k = np.flatnonzero(cand)
        o1 = orient3d(p[k], q[k], a[k], b[k])
        o2 = orient3d(p[k], q[k], b[k], c[k])
        o3 = orient3d(p[k], q[k], c[k], a[k])
        pos = (o1 >= 0) & (o2 >= 0) & (o3 >= 0)
        neg = (o1 <= 0) & (o2 <= 0) & (o3 <= 0)
        line_hits = pos | neg
        strict = (o1 != 0) & (o2 != 0) & (o3 != 0) & (s1[k] * s2[k] < 0)
        proper = line_hits & strict
        count += int(proper.sum())
        degenerate += int((line_hits & ~strict).sum())
        pairs.append(np.stack([s[k[proper]], t[k[proper]]], axis=1))
        c_ = np.flatnonzero(cop)
        if c_.size:
            degenerate += int(_coplanar_touch(p[c_], q[c_], a[c_], b[c_], c[c_]).sum())
    pairs = np.concatenate(pairs) if pairs else np.zeros((0, 2), np.int64)
    return Crossings(count, degenerate, pairs)


def quad_surface(quads):
    """(triangles (2q, 3), segments (k, 2)) of a quadrilateral surface: each quad
    (a, b, c, d) as the triangles (a, b, c), (a, c, d) (export.py's split), the
    segments its distinct edges and both diagonals of every quad."""
    Q = np.asarray(quads, np.int64).reshape(-1, 4)
    tris = np.concatenate([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]])
    e = np.concatenate([Q[:, [0, 1]], Q[:, [1, 2]], Q[:, [2, 3]], Q[:, [3, 0]]])
    e = np.unique(np.sort(e, axis=1), axis=0)
    diag = np.concatenate([Q[:, [0, 2]], Q[:, [1, 3]]])
    return tris, np.concatenate([e, diag])


def surface_crossings(X, quads, node_ids=None):
    """count_crossings of a quadrilateral surface (quad_surface): every grid edge and
    quad diagonal against every triangle that shares no node with it.  X (n, 3) or
    (N, M, 3) in the natural node order of the quads."""
    tris, segs = quad_surface(quads)
    return count_crossings(X, tris, segs, node_ids=node_ids)


def coincident_ids(X):
    """(n,) identities of the nodes X (n, 3): nodes at exactly the same position share
    one (the smallest index among them), e.g. the pole nodes of a sphere or a welded
    seam in the rest shape."""
    X = np.asarray(X, float).reshape(-1, 3) + 0.0          # -0.0 -> 0.0: equal positions, equal bytes
    _, first, inv = np.unique(X, axis=0, return_index=True, return_inverse=True)
    return first[inv.reshape(-1)]
