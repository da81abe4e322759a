"""The self-contact geometry kernels of model/proximity.py: distances against
independent references, derivatives against finite differences in every
closest-feature region, the degenerate cases, the mollifier and barrier, the
continuous collision check and the exact crossing counter."""
import math

import numpy as np
import pytest

from petscdeform.model import proximity as px

RNG_SEED = 12


def _split(x):
    return x[:, 0:3], x[:, 3:6], x[:, 6:9], x[:, 9:12]


def _pt(x, want="hess"):
    return px.point_triangle_distance(*_split(x), want=want)


def _ee(x, want="hess"):
    return px.edge_edge_distance(*_split(x), want=want)


def _fd(fun, x, h=1e-6):
    """Central differences of fun's value (m,) and of its gradient (m, 12)."""
    m = x.shape[0]
    g = np.zeros((m, 12))
    H = np.zeros((m, 12, 12))
    for k in range(12):
        e = np.zeros(12)
        e[k] = h
        fp, gp, _ = fun(x + e, "grad")
        fm, gm, _ = fun(x - e, "grad")
        g[:, k] = (fp - fm) / (2 * h)
        H[:, :, k] = (gp - gm) / (2 * h)
    return g, H


def _stable(typefun, x, h=1e-6):
    """Pairs whose type does not change within the finite-difference stencil."""
    t0 = typefun(*_split(x))
    ok = np.ones(x.shape[0], bool)
    for k in range(12):
        for sgn in (1, -1):
            e = np.zeros(12)
            e[k] = sgn * h
            ok &= typefun(*_split(x + e)) == t0
    return t0, ok


# ------------------------------------------------------------------ independent references
def _closest_on_triangle(p, a, b, c):
    """Ericson, Real-Time Collision Detection 5.1.5 (scalar): closest point of abc to p."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = ab @ ap, ac @ ap
    if d1 <= 0 and d2 <= 0:
        return a
    bp = p - b
    d3, d4 = ab @ bp, ac @ bp
    if d3 >= 0 and d4 <= d3:
        return b
    vc = d1 * d4 - d3 * d2
    if vc <= 0 and d1 >= 0 and d3 <= 0:
        return a + d1 / (d1 - d3) * ab
    cp = p - c
    d5, d6 = ab @ cp, ac @ cp
    if d6 >= 0 and d5 <= d6:
        return c
    vb = d5 * d2 - d1 * d6
    if vb <= 0 and d2 >= 0 and d6 <= 0:
        return a + d2 / (d2 - d6) * ac
    va = d3 * d6 - d5 * d4
    if va <= 0 and (d4 - d3) >= 0 and (d5 - d6) >= 0:
        return b + (d4 - d3) / ((d4 - d3) + (d5 - d6)) * (c - b)
    den = 1.0 / (va + vb + vc)
    return a + ab * vb * den + ac * vc * den


def _segment_segment_ref(a0, a1, b0, b1):
    """min over (s, t) in [0, 1]^2 by a 41 x 41 grid then bounded L-BFGS-B polish."""
    from scipy.optimize import minimize

    def f(y):
        r = a0 + y[0] * (a1 - a0) - b0 - y[1] * (b1 - b0)
        return r @ r, 2 * np.array([r @ (a1 - a0), -r @ (b1 - b0)])

    s = np.linspace(0, 1, 41)
    S, T = np.meshgrid(s, s)
    R = (a0[None, None] + S[..., None] * (a1 - a0) - b0 - T[..., None] * (b1 - b0))
    D = np.einsum("ijk,ijk->ij", R, R)
    i, j = np.unravel_index(np.argmin(D), D.shape)
    best = D[i, j]
    res = minimize(f, [S[i, j], T[i, j]], jac=True, method="L-BFGS-B", bounds=[(0, 1), (0, 1)],
                   options={"ftol": 1e-15, "gtol": 1e-13})
    return min(best, res.fun)


def test_point_triangle_distance_matches_reference():
    rng = np.random.default_rng(RNG_SEED)
    m = 400
    x = rng.normal(size=(m, 12))
    d2, _, _ = _pt(x, "d2")
    ref = np.array([np.sum((xi[0:3] - _closest_on_triangle(xi[0:3], xi[3:6], xi[6:9], xi[9:12])) ** 2)
                    for xi in x])
    assert np.allclose(d2, ref, rtol=1e-10, atol=1e-13)
    # and never more than the distance to any sampled point of the triangle
    u = rng.random((200, 2))
    u = np.where(u.sum(axis=1, keepdims=True) > 1, 1 - u, u)
    p, a, b, c = _split(x)
    Q = a[:, None] + u[None, :, :1] * (b - a)[:, None] + u[None, :, 1:] * (c - a)[:, None]
    sampled = np.min(np.sum((Q - p[:, None]) ** 2, axis=2), axis=1)
    assert np.all(d2 <= sampled * (1 + 1e-12))
    types = px.point_triangle_distance_type(p, a, b, c)
    assert set(np.unique(types)) == set(range(7))          # every region represented


def test_edge_edge_distance_matches_reference():
    rng = np.random.default_rng(RNG_SEED + 1)
    m = 150
    x = rng.normal(size=(m, 12))
    d2, _, _ = _ee(x, "d2")
    ref = np.array([_segment_segment_ref(*(xi[3 * k:3 * k + 3] for k in range(4))) for xi in x])
    assert np.all(d2 <= ref * (1 + 1e-9) + 1e-14)           # never above the minimiser found
    assert np.allclose(d2, ref, rtol=1e-7, atol=1e-12)
    assert set(np.unique(px.edge_edge_distance_type(*_split(x)))) == set(range(9))


def test_segment_distance2_matches_edge_edge_distance():
    """The candidate search's cheap segment distance: the same minimum as the reference
    and as edge_edge_distance, on random pairs and on the degenerate ones (parallel,
    collinear, reversed, zero-length, crossing)."""
    rng = np.random.default_rng(RNG_SEED + 7)
    x = rng.normal(size=(400, 12))
    h = 0.3
    special = [
        ([0, 0, 0], [1, 0, 0], [0.2, h, 0], [1.5, h, 0]),       # parallel, overlapping
        ([0, 0, 0], [1, 0, 0], [1.5, 0, h], [2.5, 0, h]),       # parallel, disjoint along the line
        ([0, 0, 0], [1, 0, 0], [0.8, h, 0], [0.1, h, 0]),       # parallel, reversed
        ([0, 0, 0], [1, 0, 0], [2, 0, 0], [3, 0, 0]),           # collinear, apart
        ([0, 0, 0], [1, 0, 0], [0.5, 0, 0], [3, 0, 0]),         # collinear, overlapping
        ([0, 0, 0], [0, 0, 0], [0.5, h, 0], [3, h, 0]),         # a point and a segment
        ([0, 0, 0], [0, 0, 0], [1, 1, 1], [1, 1, 1]),           # two points
        ([0, -1, 0], [0, 1, 0], [-1, 0, 0], [1, 0, 0]),         # crossing
        ([0, -1, 0], [0, 1, 0], [-1, 0, h], [1, 0, h]),         # crossing at a height
    ]
    y = np.array([np.concatenate([np.array(v, float) for v in cs]) for cs in special])
    x = np.concatenate([x, y])
    d2 = px.segment_distance2(*_split(x))
    ref = np.array([_segment_segment_ref(*(xi[3 * k:3 * k + 3] for k in range(4))) for xi in x])
    assert np.all(np.abs(d2 - ref) <= 1e-9 * ref + 1e-12)
    # scaled down and up (the reference's absolute tolerances do not scale): against the
    # nine-type minimum of edge_edge_distance
    for f in (1e-3, 1.0, 1e3):
        assert np.allclose(px.segment_distance2(*_split(f * x)), _ee(f * x, "d2")[0], rtol=1e-9,
                           atol=1e-13 * f * f)


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_derivatives_match_finite_differences_in_every_region(kind):
    rng = np.random.default_rng(RNG_SEED + 2)
    x = rng.normal(size=(1500, 12))
    fun, typefun, ntypes = ((_pt, px.point_triangle_distance_type, 7) if kind == "pt"
                            else (_ee, px.edge_edge_distance_type, 9))
    t, ok = _stable(typefun, x)
    x, t = x[ok], t[ok]
    d2, g, H = fun(x)
    gfd, Hfd = _fd(fun, x)
    scale = 1.0 + np.abs(g).max(axis=1)
    for k in range(ntypes):
        sel = t == k
        assert sel.sum() >= 20, (kind, k)
        assert np.max(np.abs(g[sel] - gfd[sel]).max(axis=1) / scale[sel]) < 1e-7, (kind, k)
        Hs = 1.0 + np.abs(H[sel]).max(axis=(1, 2))
        assert np.max(np.abs(H[sel] - Hfd[sel]).max(axis=(1, 2)) / Hs) < 1e-5, (kind, k)
        assert np.array_equal(H[sel], np.transpose(H[sel], (0, 2, 1)))     # exactly symmetric
    # grad and d2 agree between the want levels
    d2b, gb, Hb = fun(x, "grad")
    assert Hb is None and np.array_equal(d2b, d2) and np.array_equal(gb, g)
    d2c, gc, Hc = fun(x, "d2")
    assert gc is None and Hc is None and np.array_equal(d2c, d2)
    # translation invariance: the gradient blocks sum to zero
    assert np.allclose(g.reshape(-1, 4, 3).sum(axis=1), 0.0, atol=1e-10 * scale.max())


@pytest.mark.parametrize("height", [1e-3, 1e-6])
def test_derivatives_near_contact(height):
    """A point just above a face and two edges just apart (the barrier's working range):
    d2 to its rounding level, derivatives against finite differences."""
    rng = np.random.default_rng(RNG_SEED + 11)
    m = 100
    a, b, c = (rng.normal(size=(m, 3)) for _ in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1)[:, None]
    u = rng.uniform(0.1, 0.4, size=(m, 2))
    p = a + u[:, :1] * (b - a) + u[:, 1:] * (c - a) + height * n
    x = np.concatenate([p, a, b, c], axis=1)
    d2, g, H = _pt(x)
    assert np.all(px.point_triangle_distance_type(p, a, b, c) == px.PT_P_T)
    assert np.allclose(d2, height ** 2, rtol=1e-8)
    gfd, Hfd = _fd(_pt, x, h=1e-7)
    assert np.max(np.abs(g - gfd).max(axis=1) / np.abs(g).max(axis=1)) < 1e-5
    assert np.max(np.abs(H - Hfd).max(axis=(1, 2)) / np.abs(H).max(axis=(1, 2))) < 1e-4
    # crossing edges height apart at interior parameters
    s, t = rng.uniform(0.2, 0.8, size=(2, m, 1))
    ea, eb = rng.normal(size=(2, m, 3))
    nn = np.cross(ea, eb)
    nn /= np.linalg.norm(nn, axis=1)[:, None]
    a0 = rng.normal(size=(m, 3))
    b0 = a0 + s * ea - t * eb + height * nn
    x = np.concatenate([a0, a0 + ea, b0, b0 + eb], axis=1)
    d2, g, H = _ee(x)
    assert np.all(px.edge_edge_distance_type(*_split(x)) == px.EE_A_B)
    assert np.allclose(d2, height ** 2, rtol=1e-8)
    gfd, Hfd = _fd(_ee, x, h=1e-7)
    assert np.max(np.abs(g - gfd).max(axis=1) / np.abs(g).max(axis=1)) < 1e-5
    assert np.max(np.abs(H - Hfd).max(axis=(1, 2)) / np.abs(H).max(axis=(1, 2))) < 1e-4


# ------------------------------------------------------------------ degenerate cases
def test_point_over_an_edge_and_over_a_vertex():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    cases = [  # (p, exact d2)
        (np.array([0.5, 0.0, 0.3]), 0.09),              # over edge ab: face / edge boundary
        (np.array([0.5, 0.5, 0.2]), 0.04),              # over the hypotenuse bc
        (np.array([0.0, 0.0, 0.4]), 0.16),              # over vertex a
        (np.array([1.0, 0.0, -0.7]), 0.49),             # under vertex b
        (np.array([1.3, -0.2, 0.0]), 0.09 + 0.04),      # in the plane, beyond b
        (np.array([0.25, 0.25, 0.0]), 0.0),             # on the face
    ]
    x = np.array([np.concatenate([p, a, b, c]) for p, _ in cases])
    d2, g, H = _pt(x)
    assert np.allclose(d2, [v for _, v in cases], atol=1e-15)
    gfd, _ = _fd(_pt, x, h=1e-7)
    assert np.max(np.abs(g - gfd)) < 1e-6              # d2 is C1 across the region boundaries
    assert np.all(np.isfinite(H))


def test_degenerate_triangle_and_zero_length_edge():
    rng = np.random.default_rng(RNG_SEED + 4)
    a, b = rng.normal(size=(50, 3)), rng.normal(size=(50, 3))
    c = a + 0.3 * (b - a)                               # collinear: a segment
    p = rng.normal(size=(50, 3))
    d2, g, H = px.point_triangle_distance(p, a, b, c)
    ref = np.array([_segment_segment_ref(p[i], p[i], a[i], b[i]) for i in range(50)])
    assert np.allclose(d2, ref, rtol=1e-8, atol=1e-13)
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(H))
    d2, g, H = px.edge_edge_distance(p, p, a, b)          # a zero-length edge
    assert np.allclose(d2, ref, rtol=1e-8, atol=1e-13)
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(H))


def test_parallel_edges():
    h = 0.3
    cases = [  # overlapping, disjoint along the line, exactly coincident direction reversed
        ([0, 0, 0], [1, 0, 0], [0.2, h, 0], [1.5, h, 0], h * h),
        ([0, 0, 0], [1, 0, 0], [1.5, 0, h], [2.5, 0, h], 0.25 + h * h),
        ([0, 0, 0], [1, 0, 0], [0.8, h, 0], [0.1, h, 0], h * h),
    ]
    x = np.array([np.concatenate([np.array(v, float) for v in cs[:4]]) for cs in cases])
    d2, g, H = _ee(x)
    assert np.allclose(d2, [cs[4] for cs in cases], atol=1e-15)
    t = px.edge_edge_distance_type(*_split(x))
    assert not np.any(t == px.EE_A_B)                    # the interior type is never used for parallel edges
    assert np.all(np.isfinite(g)) and np.all(np.isfinite(H))
    # moves that keep the edges parallel (translations of one edge): the gradient is exact
    for k in range(3):
        e = np.zeros(12)
        e[[6 + k, 9 + k]] = 1e-7
        fd = (_ee(x + e, "d2")[0] - _ee(x - e, "d2")[0]) / 2e-7
        assert np.allclose(g[:, 6 + k] + g[:, 9 + k], fd, atol=1e-7)
    # nearly parallel: d2 is continuous with the parallel value
    for eps in (1e-4, 1e-6, 1e-9):
        y = x.copy()
        y[:, 10] += eps
        assert np.allclose(_ee(y, "d2")[0], d2, atol=3 * eps)


# ------------------------------------------------------------------ mollifier and barrier
def test_mollifier_derivatives_and_limits():
    rng = np.random.default_rng(RNG_SEED + 5)
    x = rng.normal(size=(400, 12))
    c = px.edge_edge_cross_squared(*_split(x))
    eps = np.median(c)                                   # half the pairs mollified
    fun = lambda y, want="hess": px.edge_edge_mollifier(*_split(y), eps, want=want)   # noqa: E731
    m, g, H = fun(x)
    assert 0.3 < np.mean(m < 1) < 0.7 and np.all((m >= 0) & (m <= 1))
    far = np.abs(c - eps) > 1e-3 * eps
    gfd, Hfd = _fd(fun, x)
    assert np.max(np.abs(g - gfd)[far]) < 1e-6 * (1 + np.abs(g).max())
    assert np.max(np.abs(H - Hfd)[far]) < 1e-5 * (1 + np.abs(H).max())
    assert np.all(g[c >= eps] == 0) and np.all(H[c >= eps] == 0)
    # parallel edges: value and gradient 0 (the barrier times the mollifier is smooth there)
    xp = np.array([[0, 0, 0, 1, 0, 0, 0.2, 0.3, 0, 1.5, 0.3, 0]], float)
    m0, g0, _ = px.edge_edge_mollifier(*_split(xp), 1e-3)
    assert m0[0] == 0.0 and np.all(g0 == 0.0)
    # C1 at c = eps_x: the value approaches 1 and dm/dc approaches 0 from below
    eps_x = px.edge_edge_mollifier_threshold(*_split(x))
    assert np.allclose(eps_x, 1e-3 * np.sum((x[:, 3:6] - x[:, :3]) ** 2, 1) * np.sum((x[:, 9:] - x[:, 6:9]) ** 2, 1))
    y = x[:1].copy()
    y[0, 9:12] = y[0, 6:9] + (y[0, 3:6] - y[0, 0:3])                      # parallel
    y[0, 9:12] += 1e-6 * np.cross(y[0, 3:6] - y[0, 0:3], [0.3, 0.5, 0.7])
    cy = px.edge_edge_cross_squared(*_split(y))[0]
    for r in (0.999, 0.99999):
        mv, mg, _ = px.edge_edge_mollifier(*_split(y), cy / r)
        assert abs(mv[0] - 1) < 2 * (1 - r) ** 2 and np.abs(mg).max() < 10 * (1 - r) * np.abs(
            px.edge_edge_mollifier(*_split(y), cy / 0.5)[1]).max()


def test_barrier_in_squared_distance():
    dhat2 = 0.04
    d2 = np.linspace(1e-4, 0.06, 600)
    b, b1, b2 = px.barrier(d2, dhat2, kappa=3.0)
    h = 1e-8
    bp, b1p, _ = px.barrier(d2 + h, dhat2, 3.0)
    bm, b1m, _ = px.barrier(d2 - h, dhat2, 3.0)
    inner = np.abs(d2 - dhat2) > 2 * h
    assert np.allclose(((bp - bm) / (2 * h))[inner], b1[inner], rtol=1e-6, atol=1e-9)
    assert np.allclose(((b1p - b1m) / (2 * h))[inner], b2[inner], rtol=1e-5, atol=1e-6)
    assert np.all(b[d2 >= dhat2] == 0) and np.all(b1[d2 >= dhat2] == 0) and np.all(b2[d2 >= dhat2] == 0)
    assert np.all(b[d2 < dhat2] > 0) and np.all(b2[d2 < dhat2] > 0)
    for r in (1e-4, 1e-6):                     # C2 at dhat2: b ~ r^3, b' ~ r^2, b'' ~ r (r = 1 - d2/dhat2)
        bn, b1n, b2n = (float(v[0]) for v in px.barrier(np.array([dhat2 * (1 - r)]), dhat2, 3.0))
        assert 0 < bn < 10 * 3 * dhat2 ** 2 * r ** 3 and abs(b1n) < 10 * 3 * dhat2 * r ** 2
        assert 0 < b2n < 10 * 3 * r
    b0, db0, _ = px.barrier(np.array([0.0, -1.0, 1e-12]), dhat2)
    assert b0[0] == math.inf and b0[1] == math.inf and np.isnan(db0[0]) and b0[2] > 1e-3
    # squared_stiffness: same force at mid-gap as contact.py's barrier in h
    from petscdeform.model.contact import barrier_terms
    kappa, dhat = 7.0, 0.2
    k2 = px.squared_stiffness(kappa, dhat)
    f_h = -barrier_terms(np.array([dhat / 2]), dhat, kappa)[1][0]
    f_sq = -px.barrier(np.array([(dhat / 2) ** 2]), dhat * dhat, k2)[1][0] * 2 * (dhat / 2)   # -db/dd
    assert f_sq == pytest.approx(f_h, rel=1e-12)


def test_pair_barrier_product_rule_and_psd():
    rng = np.random.default_rng(RNG_SEED + 6)
    x = rng.normal(scale=0.3, size=(600, 12))
    t, ok = _stable(px.edge_edge_distance_type, x)
    x = x[ok]
    d2 = _ee(x, "d2")[0]
    dhat2 = float(np.quantile(d2, 0.6))
    eps = float(np.median(px.edge_edge_cross_squared(*_split(x))))

    def energy(y, want="hess"):
        d2, g, H = _ee(y, want)
        mo = px.edge_edge_mollifier(*_split(y), eps, want=want)
        E, G, Hb = px.pair_barrier(d2, g, H, dhat2, 2.0, mollifier=mo, psd=False)
        return E, G, Hb

    E, G, H = energy(x)
    active = (d2 < dhat2 * 0.999) & (d2 > 0)
    assert active.sum() > 50
    gfd, Hfd = _fd(energy, x, h=1e-7)
    sc = 1 + np.abs(G).max(axis=1)
    assert np.max((np.abs(G - gfd).max(axis=1) / sc)[active]) < 1e-5
    scH = 1 + np.abs(H).max(axis=(1, 2))
    assert np.max((np.abs(H - Hfd).max(axis=(1, 2)) / scH)[active]) < 1e-4
    _, _, Hp = px.pair_barrier(*_ee(x), dhat2, 2.0, psd=True)
    w = np.linalg.eigvalsh(Hp[active])
    assert w.min() > -1e-9 * np.abs(w).max()
    # project_psd leaves a PSD stack alone and clamps an indefinite one
    A = rng.normal(size=(5, 12, 12))
    S = A @ np.transpose(A, (0, 2, 1))
    assert np.allclose(px.project_psd(S), S, atol=1e-12 * np.abs(S).max())
    D = np.zeros((1, 12, 12))
    D[0, 0, 0], D[0, 1, 1] = -2.0, 3.0
    assert np.allclose(px.project_psd(D)[0], np.diag([0, 3.0] + [0] * 10))
    # the pairs' projection in the 9 relative coordinates: the same as the full one on
    # the (translation-invariant) barrier Hessians, mollified edge pairs and point-triangle
    # pairs, and PSD
    Hpt = px.pair_barrier(*_pt(x), float(np.quantile(_pt(x, "d2")[0], 0.6)), 2.0, psd=False)[2]
    for B in (H[active], Hpt):
        scale = np.abs(B).max(axis=(1, 2))[:, None, None] + 1e-300
        full, fast = px.project_psd(B), px.project_psd_pairs(B)
        assert np.max(np.abs(fast - full) / scale) < 1e-10
        assert np.linalg.eigvalsh(fast).min() > -1e-12 * np.abs(B).max()


def test_project_barrier_pairs_is_the_projection():
    """The barrier Hessians' projection from the distance's factors (an eigenproblem of
    size 5) equals project_psd's on point-triangle and edge-edge pairs of every
    closest-feature type, including degenerate triangles and edges of zero and nearly zero length,
    to roundoff, and the factors reproduce the distance's Hessian."""
    rng = np.random.default_rng(RNG_SEED)
    for kind in ("pt", "ee"):
        V = rng.normal(size=(3000, 4, 3))
        V[:100, 2 if kind == "pt" else 3] = V[:100, 1 if kind == "pt" else 2]   # a degenerate triangle / edge
        V[100:200, 3] = V[100:200, 2] + 1e-9 * rng.normal(size=(100, 3))
        parts = px.pair_distance_parts(V, kind)
        fac = []
        d2, g, H = px.pair_distance_from_parts(V, kind, parts, "hess", factors=fac)
        ref = (_pt if kind == "pt" else _ee)(V.reshape(-1, 12))
        assert np.array_equal(d2, ref[0]) and np.array_equal(g, ref[1]) and np.array_equal(H, ref[2])
        w, r, D = fac
        assert np.all(np.isfinite(D))
        Wi = (w[:, :, None, None] * np.eye(3)[None, None]).reshape(-1, 12, 3)       # w (x) I3
        Hf = 2.0 * Wi @ np.transpose(Wi, (0, 2, 1)) - np.einsum("mji,mjk->mik", D, D)
        assert np.max(np.abs(Hf - H)) < 1e-12 * (1 + np.abs(H).max())
        dhat2 = float(np.quantile(d2, 0.7))
        on = d2 < dhat2
        _, b1, b2 = px.barrier(d2[on], dhat2, 2.0)
        Hb = px.pair_barrier(d2[on], g[on], H[on], dhat2, 2.0, psd=False)[2]
        fast = px.project_barrier_pairs(b1, b2, (w[on], r[on], D[on]))
        scale = np.abs(Hb).max(axis=(1, 2))[:, None, None]
        assert np.max(np.abs(fast - px.project_psd(Hb)) / scale) < 1e-10
        assert np.max(np.abs(fast - np.transpose(fast, (0, 2, 1)))) == 0.0 or \
            np.max(np.abs(fast - np.transpose(fast, (0, 2, 1))) / scale) < 1e-14


# ------------------------------------------------------------------ continuous collision detection
def _pt_motion(p0, a0, b0, c0, p1, a1, b1, c1, ts):
    """distance along the linear motion at the times ts (m, k)."""
    out = []
    for t in ts:
        f = lambda u, v: u + t * (v - u)                 # noqa: E731
        out.append(np.sqrt(px.point_triangle_distance(f(p0, p1), f(a0, a1), f(b0, b1), f(c0, c1), "d2")[0]))
    return np.stack(out, axis=1)


def _ee_motion(V0, V1, ts):
    out = []
    for t in ts:
        V = [u + t * (v - u) for u, v in zip(V0, V1)]
        out.append(np.sqrt(px.edge_edge_distance(*V, want="d2")[0]))
    return np.stack(out, axis=1)


def test_ccd_point_triangle_constructed():
    tri = [np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])]
    still = tri
    # straight through the face at t* = 0.4
    toi = px.ccd_point_triangle(np.array([[0.2, 0.2, 0.4]]), *tri, np.array([[0.2, 0.2, -0.6]]), *still)
    assert 0.5 * 0.4 <= toi[0] <= 0.4
    # the triangle moves onto a static point (face through the point at t* = 0.25)
    up = [v + [0, 0, 1.0] for v in tri]
    toi = px.ccd_point_triangle(np.array([[0.3, 0.3, 0.25]]), *tri, np.array([[0.3, 0.3, 0.25]]), *up)
    assert 0.125 <= toi[0] <= 0.25
    # with min_distance: stops before the gap reaches 0.1 (t = 0.3)
    toi = px.ccd_point_triangle(np.array([[0.2, 0.2, 0.4]]), *tri, np.array([[0.2, 0.2, -0.6]]), *still,
                                min_distance=0.1)
    assert 0.15 <= toi[0] <= 0.3
    # onto a vertex (vertex-vertex) at t* = 0.5, and onto an edge grazing it at t* = 0.5
    toi = px.ccd_point_triangle(np.array([[-0.5, -0.5, 0.0]]), *tri, np.array([[0.5, 0.5, 0.0]]), *still)
    assert 0.25 <= toi[0] <= 0.5
    toi = px.ccd_point_triangle(np.array([[0.5, -0.3, 0.3]]), *tri, np.array([[0.5, -0.3, -0.3]]), *still)
    assert toi[0] == 1.0                                   # passes beside the edge, 0.3 away: clear
    toi = px.ccd_point_triangle(np.array([[0.5, -0.0, 0.3]]), *tri, np.array([[0.5, 0.0, -0.3]]), *still)
    assert 0.25 <= toi[0] <= 0.5                           # touches the edge ab at t = 0.5 (grazing)
    # only comes close: passes 0.2 above the face, starting 1.0 away; moves away; moves along
    toi = px.ccd_point_triangle(np.array([[-1.0, 0.2, 0.2]]), *tri, np.array([[1.5, 0.2, 0.2]]), *still)
    assert toi[0] == 1.0
    toi = px.ccd_point_triangle(np.array([[0.2, 0.2, 0.1]]), *tri, np.array([[0.2, 0.2, 3.0]]), *still)
    assert toi[0] == 1.0
    toi = px.ccd_point_triangle(np.array([[0.2, 0.2, 0.1]]), *tri, np.array([[0.2, 0.2, 0.1]]), *still)
    assert toi[0] == 1.0                                   # no relative motion
    shift = [v + [5.0, 1.0, 0.0] for v in tri]
    toi = px.ccd_point_triangle(np.array([[0.2, 0.2, 0.1]]), *tri, np.array([[5.2, 1.2, 0.1]]), *shift)
    assert toi[0] == 1.0                                   # rigid translation of the pair
    # sliding along the face 0.01 above it, 100 times the gap: marched through, clear
    toi = px.ccd_point_triangle(np.array([[0.05, 0.2, 0.01]]), *tri, np.array([[1.05, 0.2, 0.01]]), *still)
    assert toi[0] == 1.0
    # starting on the face: 0
    toi = px.ccd_point_triangle(np.array([[0.2, 0.2, 0.0]]), *tri, np.array([[0.2, 0.2, 1.0]]), *still)
    assert toi[0] == 0.0


def test_ccd_edge_edge_constructed():
    a0, a1 = np.array([[-1.0, 0, 0]]), np.array([[1.0, 0, 0]])
    b0, b1 = np.array([[0.0, -1, 0.5]]), np.array([[0.0, 1, 0.5]])
    down = np.array([[0, 0, -1.0]])
    toi = px.ccd_edge_edge(a0, a1, b0, b1, a0, a1, b0 + down, b1 + down)    # crosses at t* = 0.5
    assert 0.25 <= toi[0] <= 0.5
    toi = px.ccd_edge_edge(a0, a1, b0, b1, a0, a1, b0 + 0.4 * down, b1 + 0.4 * down)
    assert toi[0] == 1.0                                   # comes to 0.1 from 0.5 away: close, never touches
    # parallel edges sliding onto each other at t* = 0.5
    c0, c1 = np.array([[-1.0, 0.0, 0.4]]), np.array([[1.0, 0.0, 0.4]])
    toi = px.ccd_edge_edge(a0, a1, c0, c1, a0, a1, c0 + 0.8 * down, c1 + 0.8 * down)
    assert 0.25 <= toi[0] <= 0.5
    # endpoint onto endpoint, head-on: gap 1 closing at speed 2 -> t* = 0.5
    e0, e1 = np.array([[2.0, 0, 0]]), np.array([[3.0, 0, 0]])
    toi = px.ccd_edge_edge(a0, a1, e0, e1, a0 + [[1.0, 0, 0]], a1 + [[1.0, 0, 0]], e0 - [[1.0, 0, 0]],
                           e1 - [[1.0, 0, 0]])
    assert 0.25 <= toi[0] <= 0.5
    # a rotating edge sweeping through the other (nonlinear distance along the path)
    f0, f1 = np.array([[0.0, 0.5, -1.0]]), np.array([[0.0, 0.5, 1.0]])
    g0, g1 = np.array([[0.0, -0.5, -1.0]]), np.array([[0.0, -0.5, 1.0]])
    toi = px.ccd_edge_edge(a0, a1, f0, f1, a0, a1, g0, g1)                 # crosses x axis at t = 0.5
    assert 0.2 <= toi[0] <= 0.5


def _random_motions(kind, m, rng):
    """m random linear motions of pairs; the first half are made to touch at a random
    time t* in (0.1, 0.9): one primitive's motion is shifted so that a random point of
    it meets a random point of the other at t*."""
    V0 = [rng.normal(size=(m, 3)) for _ in range(4)]
    V1 = [v + rng.normal(scale=1.5, size=(m, 3)) for v in V0]
    h = m // 2
    ts = rng.uniform(0.1, 0.9, size=h)
    at = [(v0[:h] + ts[:, None] * (v1[:h] - v0[:h])) for v0, v1 in zip(V0, V1)]
    if kind == "pt":
        u = rng.random((h, 2))
        u = np.where(u.sum(axis=1, keepdims=True) > 1, 1 - u, u)
        q = at[1] + u[:, :1] * (at[2] - at[1]) + u[:, 1:] * (at[3] - at[1])
        delta = q - at[0]
        V1[0][:h] += delta / ts[:, None]
    else:
        s, t = rng.random((h, 1)), rng.random((h, 1))
        delta = (at[2] + t * (at[3] - at[2])) - (at[0] + s * (at[1] - at[0]))
        V1[0][:h] += delta / ts[:, None]
        V1[1][:h] += delta / ts[:, None]
    return V0, V1, ts


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_ccd_random_motions_are_conservative(kind):
    """On random motions (half of them made to touch at a known t*) the distance stays
    above min_distance on [0, toi] (sampled finely), toi <= t* on the touching ones,
    and a pair that comes no closer than half its start gap gets toi = 1."""
    rng = np.random.default_rng(RNG_SEED + 7 + (kind == "ee"))
    m = 400
    V0, V1, tstar = _random_motions(kind, m, rng)
    ts = np.linspace(0, 1, 801)
    for xi in (0.0, 0.05):
        if kind == "pt":
            toi = px.ccd_point_triangle(*V0, *V1, min_distance=xi)
            D = _pt_motion(*V0, *V1, ts)
        else:
            toi = px.ccd_edge_edge(*V0, *V1, min_distance=xi)
            D = _ee_motion(V0, V1, ts)
        assert np.all((toi >= 0) & (toi <= 1))
        before = ts[None, :] <= toi[:, None]
        start = D[:, 0] > xi
        assert np.all(toi[~start] == 0.0)
        assert np.all(np.where(before, D, np.inf).min(axis=1)[start] > xi)
        h = m // 2
        assert np.all(toi[:h] <= tstar)
        clear = (D.min(axis=1) - xi) > 0.5 * (D[:, 0] - xi)
        assert clear.sum() > 20 and np.all(toi[clear] == 1.0)
        # the first sampled time at or below min_distance bounds toi from above, and toi is not
        # needlessly small: it reaches at least half of that time on most pairs
        assert np.median(toi[:h] / tstar) > 0.5
        if xi > 0:
            hits = (D.min(axis=1) <= xi) & start
            assert hits.sum() >= h // 2
            first = ts[np.argmax(D <= xi, axis=1)]
            assert np.all(toi[hits] <= first[hits])
            assert np.median(toi[hits] / first[hits]) > 0.5


@pytest.mark.parametrize("kind", ["pt", "ee"])
def test_motion_clear_is_conservative(kind):
    """The one-shot bound before the iterative CCD (motion_clear): on random motions (half
    of them touching at a known time) a pair it clears stays farther than min_distance
    at every sampled time of the path, also for a path that starts away from the
    positions where dist0 was measured; pairs that touch are never cleared; pairs that
    move (almost) together are cleared."""
    rng = np.random.default_rng(RNG_SEED + 11 + (kind == "ee"))
    m = 400
    split = 1 if kind == "pt" else 2
    dist = (lambda V: px.point_triangle_distance(*V, want="d2")[0]) if kind == "pt" else \
        (lambda V: px.edge_edge_distance(*V, want="d2")[0])
    motion = (lambda A, B, ts: _pt_motion(*A, *B, ts)) if kind == "pt" else _ee_motion
    ts = np.linspace(0, 1, 401)
    V0, V1, tstar = _random_motions(kind, m, rng)
    X0 = [v - rng.normal(scale=0.1, size=v.shape) for v in V0]     # where dist0 was measured
    # a common motion plus a small relative one: the pairs the bound is for
    W1 = [v + 0.3 * c for v, c in zip(V0, [rng.normal(size=(m, 3))] * 4)]
    W1 = [w + rng.normal(scale=0.01, size=w.shape) for w in W1]
    dist0 = np.sqrt(dist(X0))
    for B, touching in ((V1, True), (W1, False)):
        D = motion(V0, B, ts).min(axis=1)
        D0 = np.stack([v - x for v, x in zip(V0, X0)], axis=1)
        D1 = np.stack([b - x for b, x in zip(B, X0)], axis=1)
        for xi in (0.0, 0.05):
            clear = px.motion_clear(dist0, D0, D1, split, min_distance=xi)
            assert np.all(D[clear] > xi)
            if touching:
                assert not np.any(clear[: m // 2])
            else:
                assert clear[dist0 > 1.0].mean() > 0.95
    # the bound's triangle inequality: a common translation changes nothing
    D = np.ones((3, 4, 3)) * np.array([1.0, -2.0, 0.5])
    np.testing.assert_allclose(px.relative_motion(D, split), 0.0, atol=1e-15)


def test_box_overlap_pairs_brute_force():
    """The public broad phase against all pairs: every overlapping pair once, with
    upper=True (one set against itself) exactly the pairs i < j."""
    rng = np.random.default_rng(RNG_SEED + 13)
    lo = rng.uniform(0, 4, (300, 3))
    hi = lo + rng.uniform(0, 0.5, (300, 3))
    lo2 = rng.uniform(0, 4, (200, 3))
    hi2 = lo2 + rng.uniform(0, 0.8, (200, 3))

    def brute(a0, a1, b0, b1):
        ov = np.all((a0[:, None] <= b1[None]) & (b0[None] <= a1[:, None]), axis=2)
        return set(zip(*np.nonzero(ov)))

    def found(*args, **kw):
        out = [(int(i), int(j)) for I, J in px.box_overlap_pairs(*args, **kw) for i, j in zip(I, J)]
        assert len(out) == len(set(out))
        return set(out)

    assert found(lo, hi, lo2, hi2) == brute(lo, hi, lo2, hi2)
    assert found(lo, hi, lo2, hi2, max_pairs=50) == brute(lo, hi, lo2, hi2)
    assert found(lo, hi, lo, hi, upper=True) == {(i, j) for i, j in brute(lo, hi, lo, hi) if i < j}


def test_ccd_refuses_bad_arguments():
    z = np.zeros((1, 3))
    o = np.ones((1, 3))
    for kw, msg in (({"tolerance": 0.0}, "tolerance"), ({"tolerance": 1.0}, "tolerance"),
                    ({"min_distance": -1.0}, "min_distance")):
        with pytest.raises(ValueError, match=msg):
            px.ccd_edge_edge(z, o, z + 2, o + 2, z, o, z + 2, o + 2, **kw)
    with pytest.raises(ValueError, match="shape"):
        px.ccd_point_triangle(z, z, o, o, np.zeros((2, 3)), z, o, o)


def test_ccd_iteration_cap_is_conservative():
    # a fast point approaching a face it misses by a hair needs many iterations: the cap
    # returns a time that is still safe
    tri = [np.array([[0.0, 0, 0]]), np.array([[1.0, 0, 0]]), np.array([[0.0, 1, 0]])]
    p0, p1 = np.array([[0.1, 0.3, 1e-3]]), np.array([[10.0, 0.3, 1e-3]])
    full = px.ccd_point_triangle(p0, *tri, p1, *tri)
    capped = px.ccd_point_triangle(p0, *tri, p1, *tri, max_iterations=3)
    assert full[0] == 1.0 and 0.0 < capped[0] < 1e-3


# ------------------------------------------------------------------ the crossing counter
def _brute_crossings(X, tris, segs):
    """All pairs sharing no node, Moeller-Trumbore in floats (generic positions only)."""
    S, T = np.meshgrid(np.arange(len(segs)), np.arange(len(tris)), indexing="ij")
    S, T = S.ravel(), T.ravel()
    share = np.zeros(S.size, bool)
    for i in range(2):
        for j in range(3):
            share |= segs[S, i] == tris[T, j]
    S, T = S[~share], T[~share]
    p, q = X[segs[S, 0]], X[segs[S, 1]]
    a, b, c = X[tris[T, 0]], X[tris[T, 1]], X[tris[T, 2]]
    d = q - p
    e1, e2 = b - a, c - a
    h = np.cross(d, e2)
    det = np.einsum("ij,ij->i", e1, h)
    f = 1.0 / det
    s = p - a
    u = f * np.einsum("ij,ij->i", s, h)
    qv = np.cross(s, e1)
    v = f * np.einsum("ij,ij->i", d, qv)
    t = f * np.einsum("ij,ij->i", e2, qv)
    hit = (u > 0) & (v > 0) & (u + v < 1) & (t > 0) & (t < 1)
    return set(zip(S[hit].tolist(), T[hit].tolist()))


def test_crossings_single_pairs():
    X = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0],            # triangle 0 1 2 in z = 0
                  [0.2, 0.2, -1], [0.2, 0.2, 1],             # 3-4 through the face
                  [2.0, 2.0, -1], [2.0, 2.0, 1],             # 5-6 beside it
                  [0.5, 0.0, -1], [0.5, 0.0, 1],             # 7-8 through the edge 0-1
                  [0.2, 0.2, 0], [0.2, 0.2, 1],              # 9-10 ends on the face
                  [-1, 0.1, 0], [1, 0.1, 0],                 # 11-12 in the plane, across the face
                  [-1, -0.5, 0], [2, -0.5, 0],               # 13-14 in the plane, beside it
                  [0.0, 0.0, -1], [0.0, 0.0, 1]],            # 15-16 through the vertex 0
                 float)
    tri = np.array([[0, 1, 2]])
    expect = {(3, 4): (1, 0), (5, 6): (0, 0), (7, 8): (0, 1), (9, 10): (0, 1), (11, 12): (0, 1),
              (13, 14): (0, 0), (15, 16): (0, 1), (0, 4): (0, 0)}      # (0, 4) shares node 0: skipped
    for seg, (count, degenerate) in expect.items():
        r = px.count_crossings(X, tri, np.array([seg]))
        assert (r.count, r.degenerate) == (count, degenerate), seg
    r = px.count_crossings(X, tri, np.array([[3, 4]]), node_ids=np.r_[0, 1, 2, 0, 4:17])
    assert r.count == 0                                        # node 3 identified with node 0
    # the predicates are exact: a segment through the face a few ulps off the plane still crosses
    Y = X.copy()
    Y[3] = [0.2, 0.2, -1e-300]
    Y[4] = [0.2, 0.2, 1e-300]
    assert px.count_crossings(Y, tri, np.array([[3, 4]])).count == 1
    Y[5] = np.nan
    with pytest.raises(ValueError, match="not all finite"):
        px.count_crossings(Y, tri, np.array([[3, 4]]))


def test_crossings_random_soup_matches_brute_force():
    rng = np.random.default_rng(RNG_SEED + 9)
    X = rng.random((300, 3))
    tris = rng.integers(0, 300, size=(200, 3))
    tris = tris[(tris[:, 0] != tris[:, 1]) & (tris[:, 1] != tris[:, 2]) & (tris[:, 0] != tris[:, 2])]
    segs = rng.integers(0, 300, size=(300, 2))
    segs = segs[segs[:, 0] != segs[:, 1]]
    r = px.count_crossings(X, tris, segs)
    ref = _brute_crossings(X, tris, segs)
    assert len(ref) > 100 and r.count == len(ref) and r.degenerate == 0
    assert set(map(tuple, r.pairs.tolist())) == ref


def _sheet(M, z):
    from petscdeform.io.writer import quad_connectivity
    u, v = np.meshgrid(np.linspace(0, 1, M), np.linspace(0, 1, M))
    return u, v, quad_connectivity(M, M)


def test_crossings_of_surfaces():
    rng = np.random.default_rng(RNG_SEED + 10)
    M = 15
    u, v, Q = _sheet(M, 0)
    flat = np.stack([u, v, 0 * u], -1).reshape(-1, 3)
    r = px.surface_crossings(flat, Q)
    assert (r.count, r.degenerate) == (0, 0)
    wavy = np.stack([u, v, 0.1 * np.sin(7 * u) * np.cos(5 * v)], -1).reshape(-1, 3)
    assert px.surface_crossings(wavy, Q)[:2] == (0, 0)
    # folded back at u = 0.5 so that the second half passes through the first (along x = 0.3)
    x = np.where(u < 0.5, u, 1 - u)
    z = np.where(u < 0.5, -0.05, 0.05 - 0.25 * (u - 0.5) / 0.2 * 0.4)
    folded = np.stack([x, v, z], -1).reshape(-1, 3) + 1e-4 * rng.normal(size=(M * M, 3))
    tris, segs = px.quad_surface(Q)
    r = px.surface_crossings(folded, Q)
    ref = _brute_crossings(folded, tris, segs)
    assert r.count > M and r.count == len(ref) and r.degenerate == 0
    # the same fold held above the first half: no crossing
    z2 = np.where(u < 0.5, -0.05, 0.05 + 0.1 * (u - 0.5))
    above = np.stack([x, v, z2], -1).reshape(-1, 3) + 1e-4 * rng.normal(size=(M * M, 3))
    assert px.surface_crossings(above, Q)[:2] == (0, 0)


def test_crossings_of_a_sphere_with_coincident_poles():
    from petscdeform.io.writer import quad_connectivity
    M, N = 24, 13                                   # periodic in m, poles at rows 0 and N-1
    th = np.linspace(0, np.pi, N)
    ph = 2 * np.pi * np.arange(M) / M
    P, T = np.meshgrid(ph, th)
    X = np.stack([np.sin(T) * np.cos(P), np.sin(T) * np.sin(P), np.cos(T)], -1).reshape(-1, 3)
    X[:M] = [0, 0, 1.0]                             # the pole rows: coincident nodes
    X[-M:] = [0, 0, -1.0]
    Q = quad_connectivity(M, N, (True, False))
    ids = px.coincident_ids(X)
    assert np.all(ids[:M] == 0) and len(np.unique(ids)) == M * (N - 2) + 2
    Xm = X.copy()
    Xm[1:M, 0] = -0.0                                # a signed zero is the same position
    assert np.array_equal(px.coincident_ids(Xm), ids)
    r = px.surface_crossings(X, Q, node_ids=ids)
    assert (r.count, r.degenerate) == (0, 0)
    # without the identities the pole triangles touch each other at the pole: reported as degenerate
    assert px.surface_crossings(X, Q).degenerate > 0
    # the pole opens (its nodes spread on a small circle): its triangles are checked again, no
    # crossing; a needle through one of them (between the circle and the first ring) is found
    Z = X.copy()
    Z[:M, :2] += 0.05 * np.stack([np.cos(ph + 0.1), np.sin(ph + 0.1)], -1)
    r = px.surface_crossings(Z, Q, node_ids=ids)
    assert (r.count, r.degenerate) == (0, 0)
    tris, segs = px.quad_surface(Q)
    c, sn = 0.12 * np.cos(0.3), 0.12 * np.sin(0.3)
    needle = np.vstack([Z, [[c, sn, 0.5], [c, sn, 1.5]]])
    r = px.count_crossings(needle, tris, np.array([[M * N, M * N + 1]]), node_ids=np.r_[ids, M * N, M * N + 1])
    assert r.count == 1
    # push a cap of the sphere through the opposite side: crossings
    Y = X.copy()
    cap = Y[:, 2] > 0.6
    Y[cap, 2] -= 1.9
    r = px.surface_crossings(Y, Q, node_ids=ids)
    assert r.count > 0
