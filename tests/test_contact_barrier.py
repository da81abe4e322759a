"""The IPC-style contact barrier (petscdeform/model/contact.py), in process and serial.

b, b', b'' against finite differences (and C^2 at h = d); energy, gradient and
Hessian of the plane (tilted), the sphere and a point cloud against central
finite differences, including nodes beyond d; the PSD projection; max_step
against an independent time of impact (and h > 0 along every returned path);
+inf inside, check_start's message, the resting height and the automatic
stiffness.  Several tests also check that a deliberately broken variant (a sign
flipped, the Hess h term dropped) would fail the same comparison.
"""
import math

import numpy as np
import pytest

from petscdeform.errors import InputError
from petscdeform.model.contact import (CCD_SAFETY, MID_GAP_FORCE, Barrier, auto_stiffness, barrier_terms,
                                       project_psd, psd_blocks)
from petscdeform.model.obstacles import PlaneObstacle, PointCloudObstacle, SphereObstacle

D, KAPPA = 0.02, 3.0
EPS_OB, S_OB = 0.01, 1.0          # the obstacles' own force law (unused by the barrier)


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def plane():
    return PlaneObstacle((0.3, -0.2, 0.1), (0.3, 1.0, -0.4), EPS_OB, S_OB)      # tilted, raw normal


def sphere(R=0.1):
    return SphereObstacle((0.2, -0.1, 0.3), R, EPS_OB, S_OB)


def cloud(rng, n=200, size=0.4, delta=0.05):
    return PointCloudObstacle(rng.uniform(0.0, size, (n, 3)), delta, EPS_OB, S_OB)


def brute_h(points, delta, X):
    """min_k |x - p_k| - delta over all points (no tree)."""
    r = np.linalg.norm(X[:, None, :] - points[None, :, :], axis=2)
    return r.min(axis=1) - delta


def keep_away_from_d(h):
    """distances not within 1% of d (b''' jumps at d: FD of b'' across it is O(step))."""
    return np.abs(h - D) > 0.01 * D


# --------------------------------------------------------------------------
# b(h)
# --------------------------------------------------------------------------
def test_barrier_terms_match_finite_differences():
    h = np.concatenate([np.geomspace(1e-3 * D, 0.999 * D, 60), np.linspace(0.05 * D, 0.95 * D, 40)])
    b, b1, b2 = barrier_terms(h, D, KAPPA)
    e = 1e-6 * h
    bp, b1p, _ = barrier_terms(h + e, D, KAPPA)
    bm, b1m, _ = barrier_terms(h - e, D, KAPPA)
    fd1 = (bp - bm) / (2 * e)
    fd2 = (b1p - b1m) / (2 * e)
    e2 = 1e-4 * h                                                   # 2nd difference: rounding ~ eps b/e^2
    fd2b = (barrier_terms(h + e2, D, KAPPA)[0] - 2 * b + barrier_terms(h - e2, D, KAPPA)[0]) / (e2 * e2)
    np.testing.assert_allclose(b1, fd1, rtol=1e-6, atol=0)
    np.testing.assert_allclose(b2, fd2, rtol=1e-6, atol=0)
    np.testing.assert_allclose(b2, fd2b, rtol=1e-5, atol=0)
    # the formula itself: b = -kappa (h - d)^2 ln(h/d); convex, decreasing, >= 0
    np.testing.assert_allclose(b, -KAPPA * (h - D) ** 2 * np.log(h / D), rtol=1e-12)
    assert np.all(b > 0) and np.all(b1 < 0) and np.all(b2 > 0)


def test_barrier_is_c2_at_d():
    """b, b', b'' go to 0 at h = d from below like kappa e^3/d, -3 kappa e^2/d, 6 kappa e/d
    (e = d - h), and are exactly 0 at and above d."""
    e = D * np.geomspace(1e-7, 1e-3, 9)
    b, b1, b2 = barrier_terms(D - e, D, KAPPA)
    np.testing.assert_allclose(b / (KAPPA * e ** 3 / D), 1.0, rtol=2e-3)
    np.testing.assert_allclose(b1 / (-3 * KAPPA * e ** 2 / D), 1.0, rtol=2e-3)
    np.testing.assert_allclose(b2 / (6 * KAPPA * e / D), 1.0, rtol=2e-3)
    # ... to full relative precision right next to d (ln(h/d) as log1p((h - d)/d); a
    # plain log(h/d) has an absolute error ~1e-16, i.e. 1e-3 relative at d - h = 1e-13 d)
    h = D - D * np.geomspace(1e-13, 1e-9, 5)
    e = D - h                                                          # exact (Sterbenz)
    b, b1, b2 = barrier_terms(h, D, KAPPA)
    np.testing.assert_allclose(b / (KAPPA * e ** 3 / D), 1.0, rtol=1e-7)
    np.testing.assert_allclose(b1 / (-3 * KAPPA * e ** 2 / D), 1.0, rtol=1e-7)
    np.testing.assert_allclose(b2 / (6 * KAPPA * e / D), 1.0, rtol=1e-7)
    above = D + np.concatenate([[0.0], e])
    for arr in barrier_terms(above, D, KAPPA):
        assert np.all(arr == 0.0)
    # a central difference straddling d sees the continuous derivatives
    for step in (1e-4 * D, 1e-6 * D):
        bp, b1p, _ = barrier_terms(np.array([D + step]), D, KAPPA)
        bm, b1m, b2m = barrier_terms(np.array([D - step]), D, KAPPA)
        assert abs((bp - bm) / (2 * step)) <= KAPPA * step ** 2 / D * 2
        assert abs((b1p - b1m) / (2 * step)) <= 6 * KAPPA * step / D


def test_barrier_is_infinite_at_and_inside_the_obstacle():
    b, b1, b2 = barrier_terms(np.array([0.0, -1e-300, -1.0]), D, KAPPA)
    assert np.all(np.isposinf(b)) and np.all(np.isnan(b1)) and np.all(np.isnan(b2))
    rng = np.random.default_rng(3)
    pl, sp, pc = plane(), sphere(), cloud(rng)
    X = np.array([[0.0, 5.0, 0.0], [0.3, -0.2, 0.1]])                 # the second is on the plane
    assert Barrier(pl, D, KAPPA).energy(X) == math.inf
    assert Barrier(pl, D, KAPPA).energy(X[:1]) == 0.0
    Y = sp.c + np.array([[0.0, 0.0, sp.R + 0.5 * D], [0.0, 0.5 * sp.R, 0.0]])   # one outside, one inside
    assert Barrier(sp, D, KAPPA).energy(Y) == math.inf
    assert 0.0 < Barrier(sp, D, KAPPA).energy(Y[:1]) < math.inf
    Z = pc.points[:1] + np.array([[0.0, 0.0, 0.3 * pc.delta]])        # inside the first point's sphere
    B = Barrier(pc, D, KAPPA)
    assert B.energy(Z) == math.inf
    assert np.all(np.isnan(B.gradient(Z)))


# --------------------------------------------------------------------------
# energy, gradient, Hessian against finite differences
# --------------------------------------------------------------------------
def fd_errors(B, X, step=1e-6 * D):
    """(gradient error, Hessian error, G, H, G_fd, H_fd): per node, the largest
    deviation relative to that node's largest finite-difference entry."""
    E, G, H = B.evaluate(X)
    Gfd = np.zeros_like(G)
    Hfd = np.zeros_like(H)
    for a in range(3):
        dX = np.zeros_like(X)
        dX[:, a] = step
        Gfd[:, a] = (B.node_energy(X + dX) - B.node_energy(X - dX)) / (2 * step)
        Hfd[:, :, a] = (B.gradient(X + dX) - B.gradient(X - dX)) / (2 * step)
    return _relerr(G, Gfd), _relerr(H, Hfd), G, H, Gfd, Hfd


def _relerr(A, Afd):
    n = A.shape[0]
    A, Afd = A.reshape(n, -1), Afd.reshape(n, -1)
    scale = np.abs(Afd).max(axis=1)
    floor = 1e-9 * scale.max()
    return float((np.abs(A - Afd).max(axis=1) / np.maximum(scale, floor)).max())


def check_against_fd(B, X, h_each_node, beyond):
    E = B.energy(X)
    assert math.isfinite(E)
    np.testing.assert_allclose(E, B.node_energy(X).sum(), rtol=1e-13)
    np.testing.assert_allclose(E, sum(B.energy(X[k:k + 1]) for k in range(len(X))), rtol=1e-12)
    eg, eh, G, H, Gfd, Hfd = fd_errors(B, X)
    assert eg < 1e-6, f"gradient vs finite differences: {eg:.3g}"
    assert eh < 1e-6, f"Hessian vs finite differences: {eh:.3g}"
    np.testing.assert_array_equal(H, np.swapaxes(H, 1, 2))
    # nodes beyond d: nothing at all
    assert beyond.any() and (~beyond).any()
    assert np.all(G[beyond] == 0.0) and np.all(H[beyond] == 0.0) and np.all(B.node_energy(X)[beyond] == 0.0)
    assert np.all(np.abs(G[~beyond]).max(axis=1) > 0)
    # the same comparison rejects a flipped gradient sign and a Hessian without b''
    assert _relerr(-G, Gfd) > 1.0
    return G, H, Gfd, Hfd


def test_plane_gradient_hessian_match_fd():
    rng = np.random.default_rng(11)
    ob = plane()
    B = Barrier(ob, D, KAPPA)
    h = rng.uniform(0.05 * D, 1.6 * D, 60)
    h = h[keep_away_from_d(h)]
    tang = unit(np.cross(ob.u, rng.normal(size=(h.size, 3))))
    X = ob.p + h[:, None] * ob.u + rng.uniform(-2, 2, (h.size, 1)) * tang
    np.testing.assert_allclose(B.clearance(X), h, atol=1e-14)
    G, H, Gfd, Hfd = check_against_fd(B, X, h, h >= D)
    # the plane's block is b'' u u^T exactly
    _, b1, b2 = barrier_terms(B.clearance(X), D, KAPPA)
    np.testing.assert_allclose(G, b1[:, None] * ob.u, rtol=1e-13, atol=0)
    np.testing.assert_allclose(H, b2[:, None, None] * np.outer(ob.u, ob.u), rtol=1e-13, atol=1e-300)


def test_sphere_gradient_hessian_match_fd():
    rng = np.random.default_rng(12)
    ob = sphere(R=0.1)
    B = Barrier(ob, D, KAPPA)
    h = rng.uniform(0.05 * D, 1.6 * D, 60)
    h = h[keep_away_from_d(h)]
    g = unit(rng.normal(size=(h.size, 3)))
    X = ob.c + (ob.R + h)[:, None] * g
    np.testing.assert_allclose(B.clearance(X), h, atol=1e-14)
    G, H, Gfd, Hfd = check_against_fd(B, X, h, h >= D)
    # dropping the b'(h) (I - g g^T)/|x - c| term fails the comparison
    _, b1, _ = barrier_terms(h, D, KAPPA)
    term = (b1 / (ob.R + h))[:, None, None] * (np.eye(3) - g[:, :, None] * g[:, None, :])
    assert _relerr(H - term, Hfd) > 1e-3
    assert _relerr(H - 2 * term, Hfd) > 1e-3             # ... and so does its sign flipped


def test_point_cloud_gradient_hessian_match_fd():
    """A random cloud of 200 points (delta 0.05) and nodes around it: many nodes see
    several delta-spheres within d, some see none."""
    rng = np.random.default_rng(13)
    ob = cloud(rng)
    B = Barrier(ob, D, KAPPA)
    k = rng.integers(0, len(ob.points), 400)
    X = ob.points[k] + (ob.delta + rng.uniform(0.05 * D, 1.6 * D, k.size))[:, None] * unit(rng.normal(size=(k.size, 3)))
    # every pair distance of a kept node is > 0.05 d and not within 1% of d
    hk = np.linalg.norm(X[:, None, :] - ob.points[None], axis=2) - ob.delta
    ok = np.all((hk > 0.05 * D) & keep_away_from_d(hk), axis=1)
    X, hk = X[ok], hk[ok]
    near = (hk < D).sum(axis=1)
    assert X.shape[0] > 100 and (near >= 2).sum() >= 10 and (near == 0).sum() >= 5
    np.testing.assert_allclose(B.clearance(X), hk.min(axis=1), atol=1e-14)
    G, H, Gfd, Hfd = check_against_fd(B, X, hk.min(axis=1), near == 0)
    assert B.pairs_last == near.sum()
    # the sum over every near point: the same with an all-pairs sum written out here
    R = X[:, None, :] - ob.points[None]
    r = np.linalg.norm(R, axis=2)
    _, b1, b2 = barrier_terms(r - ob.delta, D, KAPPA)
    gk = R / r[..., None]
    G_all = np.einsum("nk,nkc->nc", b1, gk)
    H_all = (np.einsum("nk,nka,nkb->nab", b2 - b1 / r, gk, gk)
             + np.einsum("nk,ab->nab", b1 / r, np.eye(3)))
    np.testing.assert_allclose(G, G_all, rtol=1e-10, atol=1e-12 * np.abs(G_all).max())
    np.testing.assert_allclose(H, H_all, rtol=1e-10, atol=1e-12 * np.abs(H_all).max())
    # without the Hess h_k terms the comparison fails
    term = np.einsum("nk,nab->nab", b1 / r, np.zeros((1, 3, 3)) + np.eye(3)) \
        - np.einsum("nk,nka,nkb->nab", b1 / r, gk, gk)
    assert _relerr(H - term, Hfd) > 1e-3


def test_point_cloud_blocks_and_cache():
    """Several node blocks give the same result as one; the cached result of the
    last evaluate is not returned for changed positions, and cannot be altered."""
    rng = np.random.default_rng(14)
    ob = cloud(rng)
    X = ob.points[rng.integers(0, 200, 300)] + (ob.delta + 0.5 * D) * unit(rng.normal(size=(300, 3)))
    X = X[brute_h(ob.points, ob.delta, X) > 0.05 * D]
    one = Barrier(ob, D, KAPPA)
    many = Barrier(ob, D, KAPPA)
    many.BLOCK = 7
    E1, G1, H1 = one.evaluate(X)
    E2, G2, H2 = many.evaluate(X)
    np.testing.assert_allclose(E1, E2, rtol=1e-13)
    np.testing.assert_array_equal(G1, G2)
    np.testing.assert_array_equal(H1, H2)
    assert one.energy(X) == E1 and one.gradient(X) is G1
    with pytest.raises(ValueError):
        G1[0, 0] = 1.0
    Y = X.copy()
    Y[0] += 0.25 * D * unit(Y[0] - ob.points[np.argmin(np.linalg.norm(ob.points - Y[0], axis=1))])
    assert one.energy(Y) != E1 and not np.array_equal(one.gradient(Y), G1)
    np.testing.assert_allclose(one.energy(Y), Barrier(ob, D, KAPPA).node_energy(Y).sum(), rtol=1e-13)


# --------------------------------------------------------------------------
# PSD projection
# --------------------------------------------------------------------------
def test_hessian_psd_is_the_projection():
    rng = np.random.default_rng(21)
    ob = sphere(R=0.1)
    B = Barrier(ob, D, KAPPA)
    h = rng.uniform(0.05 * D, 1.5 * D, 80)
    X = ob.c + (ob.R + h)[:, None] * unit(rng.normal(size=(80, 3)))
    H = B.hessian(X)
    P = B.hessian_psd(X)
    w = np.linalg.eigvalsh(H)
    scale = np.abs(w).max()
    assert (w.min(axis=1) < -1e-6 * scale).sum() > 10            # the sphere's blocks are indefinite
    wp = np.linalg.eigvalsh(P)
    assert wp.min() >= -1e-12 * scale
    # the projection onto the PSD cone: P - H is PSD, P (P - H) = 0, and the
    # eigenvalues of P are max(eigenvalues of H, 0)
    np.testing.assert_allclose(wp, np.maximum(w, 0), atol=1e-12 * scale)
    assert np.linalg.eigvalsh(P - H).min() >= -1e-12 * scale
    np.testing.assert_allclose(np.einsum("nij,njk->nik", P, P - H), 0, atol=1e-10 * scale ** 2)
    np.testing.assert_array_equal(P[h >= D], 0.0)
    # where H is PSD, P = H (the plane's blocks b'' u u^T always are)
    psd = w.min(axis=1) >= 0
    np.testing.assert_allclose(P[psd], H[psd], atol=1e-12 * scale)
    pl = Barrier(plane(), D, KAPPA)
    Y = pl.obstacle.p + rng.uniform(0.05 * D, 1.5 * D, (50, 1)) * pl.obstacle.u
    np.testing.assert_allclose(pl.hessian_psd(Y), pl.hessian(Y), atol=1e-12 * np.abs(pl.hessian(Y)).max())
    # the cloud's blocks too
    pc = cloud(rng)
    Bc = Barrier(pc, D, KAPPA)
    Z = pc.points[:100] + (pc.delta + 0.5 * D) * unit(rng.normal(size=(100, 3)))
    Z = Z[brute_h(pc.points, pc.delta, Z) > 0.05 * D]
    assert np.linalg.eigvalsh(Bc.hessian_psd(Z)).min() >= -1e-12 * np.abs(Bc.hessian(Z)).max()
    # NaN (inside) and zero blocks pass through
    Q = project_psd(np.stack([np.full((3, 3), np.nan), np.zeros((3, 3)), -np.eye(3)]))
    assert np.all(np.isnan(Q[0])) and np.all(Q[1:] == 0)


# --------------------------------------------------------------------------
# max_step
# --------------------------------------------------------------------------
def test_max_step_plane():
    rng = np.random.default_rng(31)
    ob = plane()
    B = Barrier(ob, D, KAPPA)
    n = 500
    h0 = rng.uniform(1e-4, 3 * D, n)
    X = ob.p + h0[:, None] * ob.u + unit(np.cross(ob.u, rng.normal(size=(n, 3))))
    # crossing: dh/ds = v < -h0
    v = -h0 * rng.uniform(1.01, 50, n)
    P = v[:, None] * ob.u + rng.normal(size=(n, 1)) * 0.1 * np.cross(ob.u, [1, 0, 0])
    v = P @ ob.u
    t = B.max_step(X, P)
    s_star = h0 / -v
    assert np.all(s_star < 1)
    np.testing.assert_allclose(t, CCD_SAFETY * s_star, rtol=1e-12)
    assert np.all(B.clearance(X + t[:, None] * P) > 0)
    # not coming close: moving away, sideways, or stopping at half the gap (before
    # CCD_SAFETY s* = 1): 1
    side = 0.5 * unit(np.cross(ob.u, rng.normal(size=(n, 3))))
    Q = np.concatenate([np.abs(rng.normal(size=(n // 2, 1))) * ob.u,
                        -0.5 * h0[n // 2:, None] * ob.u]) + side
    np.testing.assert_array_equal(B.max_step(X, Q), 1.0)
    # stopping at 10% of the gap: the path does not cross, but closes more than
    # 80% of the gap: t = 0.8 s* = 0.8/0.9
    np.testing.assert_allclose(B.max_step(X, -0.9 * h0[:, None] * ob.u + side), CCD_SAFETY / 0.9, rtol=1e-12)
    # starting on or inside: 0
    Xin = ob.p - np.array([[0.0], [1e-3]]) * ob.u
    np.testing.assert_array_equal(B.max_step(Xin, np.tile(ob.u, (2, 1))), 0.0)


def first_impact_sphere_bruteforce(X, P, c, R):
    """the smaller root of |X + sP - c| = R by the textbook formula, +inf if none in [0, inf)."""
    D_ = X - c
    a = np.sum(P * P, axis=-1)
    b = np.sum(D_ * P, axis=-1)
    cc = np.sum(D_ * D_, axis=-1) - R * R
    disc = b * b - a * cc
    with np.errstate(invalid="ignore", divide="ignore"):
        s = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (s >= 0), s, np.inf)


def test_max_step_sphere():
    rng = np.random.default_rng(32)
    ob = sphere(R=0.1)
    B = Barrier(ob, D, KAPPA)
    n = 1000
    h0 = rng.uniform(1e-4, 0.2, n)
    dirs = unit(rng.normal(size=(n, 3)))
    X = ob.c + (ob.R + h0)[:, None] * dirs
    # aimed at random points of the ball: every path crosses before 1
    target = ob.c + rng.uniform(0, 0.9 * ob.R, (n, 1)) * unit(rng.normal(size=(n, 3)))
    P = (target - X) * rng.uniform(1.0, 3.0, (n, 1))
    t = B.max_step(X, P)
    s_star = first_impact_sphere_bruteforce(X, P, ob.c, ob.R)
    assert np.all(s_star < 1)
    np.testing.assert_allclose(t, CCD_SAFETY * s_star, rtol=1e-9)
    s = np.linspace(0, 1, 101)[None, :, None] * t[:, None, None]
    path = X[:, None, :] + s * P[:, None, :]
    assert np.all(np.linalg.norm(path - ob.c, axis=2) - ob.R > 0)
    # missing the sphere (tangential, clear by > 0.01 R), moving away, stopping short: 1
    perp = unit(np.cross(dirs, rng.normal(size=(n, 3))))
    miss = perp * (ob.R + h0)[:, None] * 3
    away = dirs * rng.uniform(0.01, 1, (n, 1))
    short = -dirs * (0.5 * h0)[:, None]
    for Q in (miss, away, short):
        np.testing.assert_array_equal(B.max_step(X, Q), 1.0)
    np.testing.assert_allclose(B.max_step(X, -dirs * (0.9 * h0)[:, None]), CCD_SAFETY / 0.9, rtol=1e-12)
    # a path passing the sphere at a chord: crosses, t is before the entry
    Xc = ob.c + np.array([[-1.0, 0.5 * ob.R, 0.0]])
    tc = B.max_step(Xc, np.array([[2.0, 0.0, 0.0]]))
    entry = (1.0 - math.sqrt(ob.R ** 2 - (0.5 * ob.R) ** 2)) / 2.0
    np.testing.assert_allclose(tc, CCD_SAFETY * entry, rtol=1e-12)
    assert B.max_step(ob.c + np.array([[0.5 * ob.R, 0, 0]]), np.ones((1, 3)))[0] == 0.0


def floor_cloud(n=41, spacing=0.01, delta=0.02):
    x = (np.arange(n) - (n - 1) / 2) * spacing
    gx, gz = np.meshgrid(x, x)
    return PointCloudObstacle(np.column_stack([gx.ravel(), np.zeros(gx.size), gz.ravel()]), delta, EPS_OB, S_OB)


def test_max_step_point_cloud_is_safe_and_exact():
    """1000 random nodes and updates around a 200-point cloud: h > 0 along every
    returned path (checked at 40 points of it, by an all-points clearance), and
    for updates up to ccd_length t is CCD_SAFETY x the first impact found by an
    all-points quadratic (or 1 without one)."""
    rng = np.random.default_rng(33)
    ob = cloud(rng)
    B = Barrier(ob, D, KAPPA)
    n = 1000
    k = rng.integers(0, len(ob.points), n)
    X = ob.points[k] + (ob.delta + rng.uniform(1e-4, 3 * D, n))[:, None] * unit(rng.normal(size=(n, 3)))
    X = X[brute_h(ob.points, ob.delta, X) > 0]
    n = X.shape[0]
    L = rng.uniform(0.0, 2.0, n) * B.ccd_length * rng.choice([0.05, 0.5, 1.0], n)
    P = L[:, None] * unit(rng.normal(size=(n, 3)))
    t = B.max_step(X, P)
    assert np.all((t >= 0) & (t <= 1))
    s = np.linspace(0, 1, 40)[None, :, None] * t[:, None, None]
    path = (X[:, None, :] + s * P[:, None, :]).reshape(-1, 3)
    assert brute_h(ob.points, ob.delta, path).min() > 0
    # the exact time of impact (all points, textbook roots)
    s_star = np.min(np.stack([first_impact_sphere_bruteforce(X, P, p, ob.delta) for p in ob.points]), axis=0)
    exact = L / CCD_SAFETY <= B.ccd_length
    np.testing.assert_allclose(t[exact], np.minimum(1.0, CCD_SAFETY * s_star[exact]), rtol=1e-9)
    assert (s_star[exact] <= 1).sum() > 50 and (s_star[exact] > 2).sum() > 100
    # longer updates: before the first impact, at least the Lipschitz bound and 0.8 of
    # the checked path (or of the way to the impact within it)
    long = ~exact
    assert long.sum() > 50 and (s_star[long] < 1).sum() > 10
    assert np.all(t[long] < s_star[long])
    h0 = brute_h(ob.points, ob.delta, X)
    assert np.all(t[long] >= np.minimum(1, 0.9 * h0[long] / L[long]) * (1 - 1e-12))
    checked = B.ccd_length / L[long]
    assert np.all(t[long] >= np.minimum(1, CCD_SAFETY * np.minimum(s_star[long], checked)) * (1 - 1e-12))


def test_max_step_point_cloud_sliding_and_inside():
    """A node sliding along a floor of delta-spheres at constant height gets the whole
    step (the Lipschitz bound alone would give 0.9 h/|P|); one pushed into it gets
    0.8 of its time of impact; one starting inside gets 0."""
    ob = floor_cloud()
    B = Barrier(ob, D, KAPPA)
    h = 0.5 * D
    X = np.array([[0.0, ob.delta + h, 0.0]] * 3)
    P = np.array([[0.05, 0.0, 0.03], [0.0, -2 * h, 0.0], [0.03, -0.015, 0.0]])
    assert np.linalg.norm(P[0]) / CCD_SAFETY < B.ccd_length
    t = B.max_step(X, P)
    assert t[0] == 1.0 and 0.9 * h / np.linalg.norm(P[0]) < 0.2
    np.testing.assert_allclose(t[1], CCD_SAFETY * 0.5, rtol=1e-12)          # the point right below
    assert 0 < t[2] < 1 and brute_h(ob.points, ob.delta, X[2:] + t[2] * P[2:]) > 0
    # sliding farther than ccd_length: the checked part of the path, 0.8 of it
    long = np.array([[0.3, 0.0, 0.0]])
    np.testing.assert_allclose(B.max_step(X[:1], long), CCD_SAFETY * B.ccd_length / 0.3, rtol=1e-12)
    assert 0.9 * h / 0.3 < CCD_SAFETY * B.ccd_length / 0.3
    Xin = np.array([[0.0, 0.5 * ob.delta, 0.0]])
    assert B.max_step(Xin, np.array([[0.0, 1.0, 0.0]]))[0] == 0.0
    assert B.max_step(Xin, np.zeros((1, 3)))[0] == 0.0


# --------------------------------------------------------------------------
# check_start, rest height, stiffness
# --------------------------------------------------------------------------
def test_check_start_names_the_nodes():
    ob = plane()
    B = Barrier(ob, D, KAPPA)
    h = np.array([0.5, 0.1, -0.2, 0.0, 0.3] + [-0.1] * 12)
    X = ob.p + h[:, None] * ob.u
    ids = np.array([[m, 7] for m in range(len(h))])
    with pytest.raises(InputError) as err:
        B.check_start(X, ids)
    msg = str(err.value)
    assert msg.startswith("-contact_distance") and "plane through" in msg and "-contact barrier" in msg
    assert "14 node(s)" in msg and "(2,7), (3,7), (5,7)" in msg and "(12,7)" in msg and "(13,7)" not in msg
    assert "and 4 more" in msg and "accepted: a surface that starts outside the obstacle" in msg
    B.check_start(X[:2], ids[:2])                                    # all outside: no error
    pc = floor_cloud()
    Bc = Barrier(pc, D, KAPPA)
    Y = np.array([[0.0, pc.delta + 0.5 * D, 0.0], [0.01, pc.delta, 0.0], [0.0, 0.99 * pc.delta, 0.0]])
    with pytest.raises(InputError, match=r"2 node\(s\).*-obstacle points: 1681.*nodes \(1,4\), \(2,5\);"):
        Bc.check_start(Y, [[0, 3], [1, 4], [2, 5]])
    sp = sphere()
    with pytest.raises(InputError, match=r"sphere centre.*nodes \(0,0\)"):
        Barrier(sp, D, KAPPA).check_start(sp.c[None], [[0, 0]])


def test_rest_height_solves_the_force_balance():
    B = Barrier(plane(), D, KAPPA)
    for W in np.geomspace(1e-6, 1e6, 25) * KAPPA * D:
        h = B.rest_height(W)
        assert 0 < h < D
        assert abs(B.db(np.array([h]))[0] + W) <= 1e-12 * W, (W, h)
    # a node at its resting height on the tilted plane: the barrier's gradient is -W u,
    # balancing the weight W along -u
    W = 0.7 * KAPPA * D
    h = B.rest_height(W)
    X = B.obstacle.p + h * B.obstacle.u + np.array([[0.3, 0.0, 0.2]])
    X = X - ((X - B.obstacle.p) @ B.obstacle.u - h)[:, None] * B.obstacle.u
    np.testing.assert_allclose(B.gradient(X)[0], -W * B.obstacle.u, rtol=1e-12)
    with pytest.raises(ValueError):
        B.rest_height(0.0)


def test_auto_stiffness_balances_the_mid_gap_force():
    mu, g, dt = 0.5, np.array([0.0, -9.8, 0.0]), 0.01
    c = mu / dt ** 2
    # inertia dominates: -b'(d/2) = c d
    k = auto_stiffness(D, mu, g, c)
    assert k > 0
    np.testing.assert_allclose(-barrier_terms(np.array([D / 2]), D, k)[1][0], c * D, rtol=1e-13)
    np.testing.assert_allclose(k, c * D / (D * MID_GAP_FORCE), rtol=1e-15)
    # weight dominates: a node of that weight rests exactly at d/2
    k2 = auto_stiffness(D, mu, 9.8e6, c, factor=1.0)
    W = mu * 9.8e6
    assert W > c * D
    B = Barrier.auto(PlaneObstacle((0, 0, 0), (0, 1, 0), EPS_OB, S_OB), D, mu, (0, -9.8e6, 0), c)
    np.testing.assert_allclose(B.kappa, k2, rtol=1e-15)
    np.testing.assert_allclose(B.rest_height(W), D / 2, rtol=1e-12)
    assert B.describe() == f"barrier d={D:g}, kappa={k2:g} (auto)"
    assert Barrier(B.obstacle, D, 2.5).describe() == f"barrier d={D:g}, kappa=2.5 (given)"
    # the membrane's diagonal adds to c; factor scales
    k3 = auto_stiffness(D, mu, g, c, eta=(0.3, 0.1, -2.0), h_grid=0.01)
    np.testing.assert_allclose(k3, (c + 4 * 2.0 / 0.01 ** 2) * D / (D * MID_GAP_FORCE), rtol=1e-14)
    np.testing.assert_allclose(auto_stiffness(D, mu, g, c, factor=3.0), 3 * k, rtol=1e-15)
    for bad in (dict(d=0.0), dict(d=-1.0), dict(mass=0.0), dict(c=float("nan")), dict(factor=0.0)):
        kw = dict(d=D, mass=mu, gravity=g, c=c)
        kw.update(bad)
        with pytest.raises(InputError):
            auto_stiffness(**kw)


def test_barrier_input_errors():
    ob = plane()
    with pytest.raises(InputError, match="-contact_distance"):
        Barrier(ob, 0.0, KAPPA)
    with pytest.raises(InputError, match="-contact_stiffness"):
        Barrier(ob, D, -1.0)
    with pytest.raises(InputError, match="-contact_stiffness"):
        Barrier(ob, D, float("inf"))
    with pytest.raises(InputError, match="needs an obstacle"):
        Barrier(None, D, KAPPA)
    with pytest.raises(ValueError):
        Barrier(ob, D, KAPPA).max_step(np.zeros((2, 3)), np.zeros((3, 3)))


def points_in_reach(ob, rng, n):
    """n points about the obstacle ob, most within the barrier's reach D (along a tilted
    plane, around the sphere, near the cloud's points)."""
    if ob.kind == "plane":
        T = rng.normal(size=(n, 3))
        T -= (T @ ob.u)[:, None] * ob.u                  # along the plane
        return ob.p + rng.uniform(0.1 * D, 1.5 * D, (n, 1)) * ob.u + T
    if ob.kind == "sphere":
        return ob.c + unit(rng.normal(size=(n, 3))) * (ob.R + rng.uniform(0.1 * D, 1.5 * D, (n, 1)))
    return ob.points[rng.integers(0, ob.points.shape[0], n)] + \
        unit(rng.normal(size=(n, 3))) * (ob.delta + rng.uniform(0.3 * D, 1.5 * D, (n, 1)))


def test_energy_with_nodes_left_out_is_that_of_the_others():
    """energy(X, skip) (the potential path's pins, without a copy of the free rows) is
    bit for bit energy(X[~skip]) for each kind; a skipped node inside the obstacle does not
    make it infinite; the plane's blocks are PSD as hessian_is_psd says (the others' not)."""
    rng = np.random.default_rng(5)
    for ob in (plane(), sphere(), cloud(rng, n=12, size=4.0)):
        B = Barrier(ob, D, KAPPA)
        X = points_in_reach(ob, rng, 300)
        skip = np.zeros(300, bool)
        skip[[3, 17, 150]] = True
        e = B.energy(X, skip=skip)
        assert 0.0 < e < math.inf and e == B.energy(X[~skip])
        assert B.energy(X, skip=np.zeros(300, bool)) == B.energy(X)
        Y = X.copy()
        Y[17] = ob.p - 0.1 * D * ob.u if ob.kind == "plane" else (ob.c if ob.kind == "sphere" else ob.points[0])
        assert B.energy(Y) == math.inf and B.energy(Y, skip=skip) == e
        w = np.linalg.eigvalsh(B.hessian(X))
        assert B.hessian_is_psd == (ob.kind == "plane")
        if B.hessian_is_psd:
            assert w.min() >= -1e-12 * w.max() and w.max() > 0.0     # (eigvalsh's roundoff)
            assert np.all(psd_blocks(B.hessian(X)))
        else:
            assert w.min() < 0.0


def test_energy_gradient_is_energy_and_gradient_in_one_pass():
    """energy_gradient(X, skip) (the implicit path's Phi with its gradient, and Phi alone)
    gives the energy of the nodes not skipped, equal to energy(X, skip) (bitwise where the
    b(h) values are the same numbers: every kind here), and gradient(X); a skipped node
    inside the obstacle leaves it finite, a free one makes it infinite; a call at the
    same X with another skip is not served from the cache."""
    rng = np.random.default_rng(11)
    for ob in (plane(), sphere(), cloud(rng, n=12, size=4.0)):
        B = Barrier(ob, D, KAPPA)
        X = points_in_reach(ob, rng, 200)
        near = np.flatnonzero(Barrier(ob, D, KAPPA).node_energy(X) > 0.0)
        a, b, free = near[0], near[1], near[2]               # two skipped nodes in reach, one free
        skip = np.zeros(200, bool)
        skip[[a, b]] = True
        e, g = B.energy_gradient(X, skip)
        assert 0.0 < e < math.inf and e == Barrier(ob, D, KAPPA).energy(X, skip=skip)
        assert np.array_equal(g, Barrier(ob, D, KAPPA).gradient(X))
        e_all, _ = B.energy_gradient(X)                       # the same X, no skip: not the cached sum
        assert e_all == Barrier(ob, D, KAPPA).energy(X) and e_all > e
        assert B.energy_gradient(X, skip)[0] == e
        Y = X.copy()
        Y[b] = ob.p - 0.1 * D * ob.u if ob.kind == "plane" else (ob.c if ob.kind == "sphere" else ob.points[0])
        assert B.energy_gradient(Y, skip)[0] == e
        Y[free] = Y[b]
        assert B.energy_gradient(Y, skip)[0] == math.inf
