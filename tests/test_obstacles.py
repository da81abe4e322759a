"""Obstacles and collisions (docs/model.md section 8, issue 4).

In-process checks of petscdeform.model.obstacles against docs/model.md's formulas written
out here independently (plane, sphere, an all-pairs point-cloud sum, a
quadrature of the continuum limit of a sampled sphere), then the real program:
a sheet dropped on a plane rests at the analytic equilibrium height with either
orientation, Figure 5 thrown at the sphere with and without -adapt_contact, the
point cloud on 1 and 2 ranks, no collision code without an obstacle, bad input.
"""
import os
import re

import numpy as np
import pytest

from conftest import DIRECT, OPTIONS_DIR, ROOT, check_exit_2, input_error, read_h5, run
from petscdeform.io.options import Config, InputError
from petscdeform.model.obstacles import (PlaneObstacle, PointCloudObstacle, SphereObstacle, make_obstacle,
                                   read_points)

FIG5 = os.path.join(OPTIONS_DIR, "fig5_sphere_drape.opts")
FIG5_POINTS = os.path.join(OPTIONS_DIR, "fig5_sphere_drape_points.opts")
FIG5_MESH = os.path.join(OPTIONS_DIR, "data", "fig5_sphere.ply")


def model_force(h, grad, n, s, eps):
    """docs/model.md 8, transcribed: f = (s/eps) exp(min(-h/eps, 50)) (grad h . n) n."""
    out = np.empty((len(h), 3))
    for i in range(len(h)):
        e = min(-h[i] / eps, 50.0)
        out[i] = (s / eps) * np.exp(e) * float(np.dot(grad[i], n[i])) * n[i]
    return out


def unit(v):
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def random_normals(rng, n):
    return unit(rng.normal(size=(n, 3)))


# --------------------------------------------------------------------------
# the force law, in process
# --------------------------------------------------------------------------
def test_plane_force_is_model_formula():
    """A node at distance h from a plane gets exactly docs/model.md's force, for h
    from deep inside (the exponent clamped at 50) to beyond the range; the
    plane's normal option is raw (not normalised)."""
    rng = np.random.default_rng(1)
    eps, s = 0.02, 3.0
    p, raw = np.array([0.5, -1.0, 2.0]), np.array([0.0, 3.0, 4.0])
    u = raw / 5.0
    h = np.concatenate([[-5.0, -1.0, -50 * eps, -eps, 0.0, 1e-9, eps, 10 * eps, 40 * eps], rng.uniform(-0.1, 0.3, 40)])
    tang = unit(np.cross(u, rng.normal(size=(len(h), 3))))
    X = p + h[:, None] * u + rng.uniform(-3, 3, (len(h), 1)) * tang
    n = random_normals(rng, len(h))
    ob = PlaneObstacle(tuple(p), tuple(raw), eps, s)
    F, hh = ob.force_and_clearance(X, n)
    np.testing.assert_allclose(hh, h, rtol=0, atol=1e-13)
    want = model_force(h, np.tile(u, (len(h), 1)), n, s, eps)
    np.testing.assert_allclose(F, want, rtol=1e-13, atol=1e-13 * np.abs(want).max())
    assert np.all(np.isfinite(F))
    # the clamp: at 50 eps inside and deeper the magnitude stops growing
    mag = np.abs(np.einsum("ij,ij->i", F, n) / np.einsum("j,ij->i", u, n))
    assert mag[0] == pytest.approx((s / eps) * np.exp(50.0), rel=1e-13)
    assert mag[1] == pytest.approx(mag[0], rel=1e-13) and mag[2] == pytest.approx(mag[0], rel=1e-13)
    np.testing.assert_allclose(ob.clearance(X), h, atol=1e-13)


@pytest.mark.parametrize("kind", ["plane", "sphere", "points"])
def test_flipped_orientation_gives_the_same_force(kind):
    """n -> -n (the sheet's orientation flipped) gives the identical force, and
    the force always points out of the obstacle (F . grad h >= 0): repulsion,
    whichever way n points (docs/model.md 8's sign decision)."""
    rng = np.random.default_rng(2)
    eps = 0.05
    X = rng.uniform(-1.3, 1.3, (300, 3))
    if kind == "plane":
        ob = PlaneObstacle((0, 0.2, 0), (0, 1, 0), eps, 1.0)
        grad = np.tile([0.0, 1.0, 0.0], (len(X), 1))
    elif kind == "sphere":
        ob = SphereObstacle((0.1, 0, 0), 1.0, eps, 1.0)
        grad = unit(X - [0.1, 0, 0])
    else:
        P = unit(rng.normal(size=(3000, 3)))
        ob = PointCloudObstacle(P, 0.05, eps, 1.0)
        grad = None
    n = random_normals(rng, len(X))
    F1, h1 = ob.force_and_clearance(X, n)
    F2, h2 = ob.force_and_clearance(X, -n)
    assert np.array_equal(F1, F2) and np.array_equal(h1, h2, equal_nan=True)
    assert np.abs(F1).max() > 0
    if grad is not None:
        assert np.all(np.einsum("ij,ij->i", F1, grad) >= 0)
    else:   # each point pushes the node away from itself: F . (sum of the gradients) >= 0
        i, j, r = ob.near_pairs(X)
        g = np.zeros_like(X)
        np.add.at(g, i, (X[i] - P[j]) / r[:, None] * np.exp(-(r - 0.05) / eps)[:, None])
        assert np.all(np.einsum("ij,ij->i", F1, g) >= -1e-12 * np.abs(F1).max())


def test_sphere_force_is_model_formula():
    """h = |r - c| - R, grad h = (r - c)/|r - c|; the centre itself (grad h
    undefined) gets no force; a zero normal (a collapsed pole) gets none."""
    rng = np.random.default_rng(3)
    c, R, eps, s = np.array([1.0, -2.0, 0.5]), 2.0, 0.1, 0.7
    d = unit(rng.normal(size=(60, 3)))
    h = rng.uniform(-1.9, 1.0, 60)          # -R < h: from near the centre to outside
    X = c + (R + h)[:, None] * d
    n = random_normals(rng, 60)
    n[:3] = 0.0
    ob = SphereObstacle(tuple(c), R, eps, s)
    F, hh = ob.force_and_clearance(np.vstack([X, c]), np.vstack([n, random_normals(rng, 1)]))
    np.testing.assert_allclose(hh[:-1], h, atol=1e-13)
    assert hh[-1] == -R and np.all(F[-1] == 0) and np.all(F[:3] == 0)
    want = model_force(h, d, n, s, eps)
    np.testing.assert_allclose(F[:-1], want, rtol=1e-12, atol=1e-12 * np.abs(want).max())


def brute_cloud(X, n, P, delta, eps, s):
    """docs/model.md 8 for a point cloud, all pairs: sum over the points with h_k < 30 eps."""
    D = X[:, None, :] - P[None, :, :]
    r = np.linalg.norm(D, axis=2)
    hk = r - delta
    F = np.zeros_like(X)
    for i in range(len(X)):
        near = hk[i] < 30 * eps
        rr = r[i, near][:, None]
        g = np.divide(D[i, near], rr, out=np.zeros_like(D[i, near]), where=rr > 0)   # grad h_k: 0 at p_k
        w = (s / eps) * np.exp(np.minimum(-hk[i, near] / eps, 50.0))
        F[i] = np.sum(w * (g @ n[i])) * n[i]
    return F, hk.min(axis=1)


def test_point_cloud_equals_the_all_pairs_sum():
    """The kd-tree force equals docs/model.md's sum over every point with h_k < 30 eps
    (an all-pairs transcription), inside, near and far; clearance(X) is the
    exact min_k h_k everywhere, force_and_clearance's h is exact below
    exact_range (30 eps) and +inf beyond, and clearance(X, upto) likewise."""
    rng = np.random.default_rng(4)
    P = rng.uniform(-1, 1, (1500, 3)) * [1, 1, 0.2]
    delta, eps, s = 0.03, 0.01, 2.0
    X = np.vstack([rng.uniform(-1.2, 1.2, (400, 3)) * [1, 1, 0.5],
                   P[:20] + 0.5 * delta * unit(rng.normal(size=(20, 3))),        # inside a delta-sphere
                   P[20:25]])                                                    # at a point: g = 0
    n = random_normals(rng, len(X))
    ob = PointCloudObstacle(P, delta, eps, s)
    F, h = ob.force_and_clearance(X, n)
    Fb, hb = brute_cloud(X, n, P, delta, eps, s)
    np.testing.assert_allclose(F, Fb, rtol=1e-12, atol=1e-12 * np.abs(Fb).max())
    np.testing.assert_allclose(ob.clearance(X), hb, rtol=0, atol=1e-14)
    near = hb < 30 * eps
    assert near.sum() > 50 and (~near).sum() > 50
    np.testing.assert_allclose(h[near], hb[near], atol=1e-14)
    assert np.all(np.isinf(h[~near]))
    lim = ob.clearance(X, upto=0.1)
    np.testing.assert_allclose(lim[hb < 0.1], hb[hb < 0.1], atol=1e-14)
    assert np.all(np.isinf(lim[hb >= 0.1]))
    # closest(): the exact (min h, count inside), near the cloud and far from it
    assert ob.closest(X) == (hb.min(), int(np.sum(hb < 0)))
    for shift in (0.5, 3.0):
        Xf = X.copy()
        Xf[:, 2] = 0.2 + shift + np.abs(X[:, 2])            # all above the cloud's slab
        hf = brute_cloud(Xf, n, P, delta, eps, s)[1]
        assert hf.min() > 30 * eps
        assert ob.closest(Xf) == (hf.min(), 0)
    assert ob.closest(np.zeros((0, 3))) == (np.inf, 0)
    # points farther than 30 eps are skipped: only near pairs are formed
    assert ob.pairs_last == int(np.sum(np.linalg.norm(X[:, None] - P[None], axis=2) - delta < 30 * eps))
    far = X[:, 2] > 0.2 + delta + 30 * eps
    assert far.sum() > 10 and np.all(F[far] == 0)


def fibonacci_sphere(P, radius):
    """P points of equal area per point on a sphere (the golden spiral)."""
    i = np.arange(P)
    z = 1.0 - (2 * i + 1) / P
    phi = i * np.pi * (3.0 - np.sqrt(5.0))
    r = np.sqrt(1.0 - z * z)
    return radius * np.column_stack([r * np.cos(phi), r * np.sin(phi), z])


def test_sphere_and_refined_point_sampling_converge():
    """A sphere of radius R and its point sampling (points on radius R - delta,
    so the union of their delta-spheres is the sphere) converge as the sampling
    is refined: the clearance to the cloud -> the sphere's h like spacing^2, and
    the summed force -> its continuum limit sigma * (the surface integral of one
    point's force), computed here by quadrature; the force's direction is the
    normal line for both.  With docs/model.md's sum (not an average) that limit is
    the sphere's force times C = sigma 2 pi eps (h + delta) (for h, delta << R),
    sigma = points per unit area: a cloud acts like the sphere with strength
    C s.  The test checks C too, and shows C = 1 (the sphere's own force) at
    sigma = 1/(2 pi eps (h + delta))."""
    from scipy.integrate import quad
    R, delta, eps, s = 1.0, 0.05, 0.01, 1.0
    rp = R - delta
    rng = np.random.default_rng(5)
    d = unit(rng.normal(size=(60, 3)))
    d = d[np.abs(d[:, 2]) < 0.9][:40]           # away from the spiral's poles, where it is irregular
    n = unit(d + 0.5 * rng.normal(size=d.shape))
    sph = SphereObstacle((0, 0, 0), R, eps, s)
    for h in (0.0, 0.03):
        X = (R + h) * d
        Fs, _ = sph.force_and_clearance(X, n)
        a_sphere = np.einsum("ij,ij->i", Fs, n)
        D = R + h
        # the continuum: sigma * 2 pi rp / D * int (s/eps) e^{-(r - delta)/eps} (r^2 + D^2 - rp^2)/(2D) dr
        integral = quad(lambda r: (s / eps) * np.exp(-(r - delta) / eps) * (r * r + D * D - rp * rp) / (2 * D),
                        D - rp, delta + 30 * eps, epsabs=0, epsrel=1e-13)[0]
        errs, clr = [], []
        for P in (1000, 4000, 16000, 64000):
            sigma = P / (4 * np.pi * rp ** 2)
            radial = sigma * 2 * np.pi * rp / D * integral        # |F| of the continuum, along d
            a_cont = radial * np.einsum("ij,ij->i", d, n)
            ob = PointCloudObstacle(fibonacci_sphere(P, rp), delta, eps, s)
            F, _ = ob.force_and_clearance(X, n)
            assert np.allclose(np.cross(F, n), 0, atol=1e-12 * np.abs(F).max())        # along n
            a = np.einsum("ij,ij->i", F, n)
            errs.append(np.abs(a - a_cont).max() / radial)
            clr.append(np.abs(ob.clearance(X) - h).max())
            C = sigma * 2 * np.pi * rp / D * integral / ((s / eps) * np.exp(-h / eps))
            np.testing.assert_allclose(a_cont, C * a_sphere, rtol=1e-12)
            assert C == pytest.approx(sigma * 2 * np.pi * eps * (h + delta), rel=0.15)
        assert all(b < a / 2.5 for a, b in zip(clr, clr[1:])) and clr[-1] < clr[0] / 30, clr   # O(spacing^2)
        assert clr[-1] < 1e-3 * R
        assert all(b < a for a, b in zip(errs, errs[1:])), errs
        assert errs[0] > 0.5 and errs[-1] < 1e-6, errs


def test_make_obstacle_and_describe(tmp_path):
    """-obstacle none builds nothing; each kind describes itself in one line."""
    assert make_obstacle(Config(), None) is None
    sph = make_obstacle(Config(obstacle="sphere", obstacle_center=(1, 2, 3), obstacle_radius=4), None)
    assert isinstance(sph, SphereObstacle) and "\n" not in sph.describe() and "radius 4" in sph.describe()
    pl = make_obstacle(Config(obstacle="plane", obstacle_normal=(0, 0, -2)), None)
    assert np.allclose(pl.u, [0, 0, -1])
    pc = make_obstacle(Config(obstacle="points", obstacle_file=FIG5_MESH, obstacle_delta=4.0), None)
    assert pc.points.shape == (10242, 3) and "10242" in pc.describe()


@pytest.mark.parametrize("ext", ["stl", "obj", "ply", "vtu", "off"])
def test_point_cloud_from_mesh_formats(tmp_path, ext):
    """The vertices of any meshio-readable mesh are the cloud; a vertex the
    format repeats (STL stores each facet's corners) counts once."""
    import importlib.util
    import meshio
    spec = importlib.util.spec_from_file_location("make_sphere_mesh", os.path.join(OPTIONS_DIR, "data",
                                                                                  "make_sphere_mesh.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    v, f = mod.icosphere(1)
    path = str(tmp_path / f"s.{ext}")
    meshio.write(path, meshio.Mesh(3.0 * v, [("triangle", f.astype(np.int32))]))
    pts = read_points(path)
    assert pts.shape == (42, 3)
    np.testing.assert_allclose(np.sort(np.linalg.norm(pts, axis=1)), 3.0, rtol=1e-6)


# --------------------------------------------------------------------------
# the real program
# --------------------------------------------------------------------------
PLANE_DROP = ["-da_grid_x", "5", "-da_grid_y", "5", "-sheet_size", "40,40", "-mass", "0.01",
              "-damping", "0.05", "-obstacle", "plane", "-obstacle_epsilon", "0.3",
              "-obstacle_strength", "1", "-steps", "300", "-output_every", "10"] + DIRECT


def test_sheet_dropped_on_a_plane_comes_to_rest_above_it(tmp_path):
    """A free flat sheet dropped 3 above the plane y = 0 falls rigidly (K r = 0),
    is stopped by the force and rests where it balances gravity,
    (s/eps) exp(-h/eps) = mu g: h = eps ln(s/(eps mu g)) = 1.058.  Every frame
    has min_clearance > 0 and nodes_inside = 0.  The same sheet in the xy plane
    dropped along -z onto z = 0 has the opposite orientation (its normal points
    along grad h, the xz sheet's against it) and gives the same clearance at
    every frame."""
    run(PLANE_DROP + ["-sheet_plane", "xz", "-origin", "0,3,0", "-gravity", "0,-9.8,0",
                      "-obstacle_normal", "0,1,0", "-output", "xz.h5"], cwd=tmp_path)
    run(PLANE_DROP + ["-sheet_plane", "xy", "-origin", "0,0,3", "-gravity", "0,0,-9.8",
                      "-obstacle_normal", "0,0,5", "-output", "xy.h5"], cwd=tmp_path)
    a = read_h5(tmp_path / "xz.h5")
    attrs = a["attrs"]
    b = read_h5(tmp_path / "xy.h5")
    h_eq = 0.3 * np.log(1.0 / (0.3 * 0.01 * 9.8))
    assert np.all(a["min_clearance"] > 0) and np.all(a["nodes_inside"] == 0)
    assert a["min_clearance"].min() < 0.99 * h_eq           # it landed, overshot and came back
    y = a["position"][-1][..., 1]
    assert np.abs(y - h_eq).max() < 1e-6 * h_eq
    assert np.abs(a["velocity"][-1]).max() < 1e-6
    assert a["min_clearance"][-1] == pytest.approx(h_eq, rel=1e-6)
    np.testing.assert_allclose(b["min_clearance"], a["min_clearance"], rtol=1e-12)
    np.testing.assert_allclose(b["position"][-1][..., 2], y, rtol=1e-12)
    assert "plane" in attrs["obstacle"]


THROWN = ["-options_file", FIG5, "-initial_velocity", "0,-100,0", "-steps", "40", "-output_every", "1"]


def sphere_h(position):
    return np.linalg.norm(position - np.array([0.0, -80.0, 0.0]), axis=-1) - 60.0


def test_adapt_contact_keeps_figure5_outside_and_counts_honestly(tmp_path):
    """Figure 5 thrown at the sphere at 100 (3 per step, 10 eps): without -adapt_contact nodes step inside, the stored nodes_inside and
    min_clearance agree with the positions at every frame, and the run then
    blows up (exit 3, the frames before it kept).  With -adapt_contact the steps
    that would end inside are repeated at dt/2 (the dt dataset shows it), no
    node is ever inside and the run completes."""
    bad = run(THROWN + ["-adapt_contact", "false", "-output", "no.h5"], cwd=tmp_path, check=False)
    good = run(THROWN + ["-output", "yes.h5"], cwd=tmp_path)
    assert bad.returncode == 3, bad.stderr
    a = read_h5(tmp_path / "no.h5")
    aa = a["attrs"]
    h = sphere_h(a["position"])
    T = len(a["time"])
    np.testing.assert_array_equal(a["nodes_inside"], (h < 0).reshape(T, -1).sum(axis=1))
    np.testing.assert_allclose(a["min_clearance"], h.reshape(T, -1).min(axis=1), atol=1e-9)
    assert a["nodes_inside"].max() > 0
    assert aa["status"].startswith("failed")
    b = read_h5(tmp_path / "yes.h5")
    ba = b["attrs"]
    assert good.returncode == 0 and ba["status"] == "completed"
    hb = sphere_h(b["position"])
    assert np.all(b["nodes_inside"] == 0) and np.all(hb > 0) and b["min_clearance"].min() > 0
    np.testing.assert_allclose(b["min_clearance"], hb.reshape(len(b["time"]), -1).min(axis=1), atol=1e-9)
    assert b["dt"].min() < 0.03 / 2                      # reduced at impact ...
    assert b["dt"][-1] == 0.03                           # ... and grown back
    assert b["time"][-1] == pytest.approx(40 * 0.03)
    assert np.all(np.diff(b["time"]) > 0)
    steps = np.diff(b["time"])                           # output times follow the actual steps
    k = np.log2(0.03 / steps)
    assert np.allclose(k, np.round(k), atol=1e-6) and steps.min() < 0.03 / 2


def test_point_cloud_on_one_and_two_ranks(tmp_path):
    """Figure 5 with the sphere as a point cloud, to just after the landing
    (t = 3.3): each rank computes the forces on its own nodes against its own
    kd-tree of the whole cloud, and 2 ranks give the 1-rank positions to 1e-10
    of the sheet size (direct solver); the sheet rests on the delta-spheres."""
    args = ["-options_file", FIG5_POINTS, "-obstacle_file", FIG5_MESH, "-steps", "110",
            "-output_every", "10"] + DIRECT
    run(args + ["-output", "one.h5"], cwd=tmp_path)
    run(args + ["-output", "two.h5"], nranks=2, cwd=tmp_path)
    a = read_h5(tmp_path / "one.h5")
    attrs = a["attrs"]
    b = read_h5(tmp_path / "two.h5")
    assert np.abs(a["position"] - b["position"]).max() < 1e-10 * 200
    np.testing.assert_allclose(a["min_clearance"], b["min_clearance"], rtol=1e-9)
    assert a["min_clearance"][-1] < 5.0 and np.all(a["nodes_inside"] == 0)   # in contact, outside
    assert "points: 10242" in attrs["obstacle"]
    # the clearance to the cloud is that of its delta-sphere envelope, within 0.25 of the sphere
    assert abs(a["min_clearance"][-1] - sphere_h(a["position"][-1]).min()) < 0.25


def stage_lines(text):
    """The 'Summary of Stages' table of -log_view: {name: time}."""
    block = text.split("Summary of Stages:")[1].split("-----\n")[0]
    out = {}
    for line in block.splitlines():
        m = re.match(r"\s*\d+:\s+([\w ]+?):\s+([0-9.e+-]+)", line)
        if m:
            out[m.group(1).strip()] = float(m.group(2))
    return out


def test_no_collision_code_without_an_obstacle(tmp_path):
    """-obstacle none: -log_view has no 'collision' stage (no spatial index, no
    force evaluation) and the file has no clearance datasets; with an obstacle
    the stage is there and takes time."""
    base = ["-da_grid_x", "9", "-da_grid_y", "9", "-steps", "5", "-log_view"]
    none = run(base + ["-output", "none.h5"], cwd=tmp_path)
    sph = run(base + ["-obstacle", "sphere", "-obstacle_center", "0.5,0.5,-1", "-output", "s.h5"],
              cwd=tmp_path)
    st_none, st_sph = stage_lines(none.stdout), stage_lines(sph.stdout)
    assert "solve" in st_none and "collision" not in st_none, st_none
    assert st_sph.get("collision", 0) > 0, st_sph
    d = read_h5(tmp_path / "none.h5")
    assert "min_clearance" not in d and "nodes_inside" not in d
    d = read_h5(tmp_path / "s.h5")
    assert d["min_clearance"].shape == d["time"].shape


# --------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------
def bad_inputs(tmp_path):
    junk = tmp_path / "junk.stl"
    junk.write_text("this is not\na mesh\n")
    empty = tmp_path / "empty.obj"
    empty.write_text("# an OBJ file without vertices\n")
    (tmp_path / "adir.stl").mkdir()
    pts = ["-obstacle", "points", "-obstacle_delta", "0.1"]
    return [
        ("unknown", ["-obstacle", "cube"], ["-obstacle"], "cube"),
        ("missing_file", pts + ["-obstacle_file", "nowhere.stl"], ["-obstacle_file"], "nowhere.stl"),
        ("no_file", pts, ["-obstacle_file"], ""),
        ("unreadable_file", pts + ["-obstacle_file", str(junk)], ["-obstacle_file"], "junk.stl"),
        ("directory", pts + ["-obstacle_file", str(tmp_path / "adir.stl")], ["-obstacle_file"], "adir.stl"),
        ("no_points", pts + ["-obstacle_file", str(empty)], ["-obstacle_file"], "no points"),
        ("radius_zero", ["-obstacle", "sphere", "-obstacle_radius", "0"], ["-obstacle_radius"], "0"),
        ("radius_negative", ["-obstacle", "sphere", "-obstacle_radius", "-2"], ["-obstacle_radius"], "-2"),
        ("eps_zero", ["-obstacle", "plane", "-obstacle_epsilon", "0"], ["-obstacle_epsilon"], "0"),
        ("eps_negative", ["-obstacle", "sphere", "-obstacle_epsilon", "-0.1"], ["-obstacle_epsilon"], "-0.1"),
        ("delta_zero", ["-obstacle", "points", "-obstacle_file", FIG5_MESH, "-obstacle_delta", "0"],
         ["-obstacle_delta"], "0"),
        ("delta_negative", ["-obstacle", "points", "-obstacle_file", FIG5_MESH, "-obstacle_delta", "-1"],
         ["-obstacle_delta"], "-1"),
        ("zero_normal", ["-obstacle", "plane", "-obstacle_normal", "0,0,0"], ["-obstacle_normal"], "0"),
        ("strength_negative", ["-obstacle", "sphere", "-obstacle_strength", "-1"], ["-obstacle_strength"], "-1"),
        ("adapt_without_obstacle", ["-adapt_contact"], ["-adapt_contact"], ""),
    ]


BAD_IDS = ["unknown", "missing_file", "no_file", "unreadable_file", "directory", "no_points",
           "radius_zero", "radius_negative", "eps_zero", "eps_negative", "delta_zero", "delta_negative",
           "zero_normal", "strength_negative", "adapt_without_obstacle"]


@pytest.mark.parametrize("which", BAD_IDS)
def test_bad_obstacle_input(in_tmp, which):
    """Each bad obstacle input is refused before anything runs: InputError, one
    line naming the option, the value and what is accepted, no output file
    (in-process; exit status and stderr: test_runs.py and the 2-rank case below)."""
    case = dict((i, (a, n, v)) for i, a, n, v in bad_inputs(in_tmp))[which]
    args, names, value = case
    input_error(["-da_grid_x", "5", "-da_grid_y", "5", "-steps", "1", "-output", "o.h5"] + args,
                names, [value, "accepted"], cwd=in_tmp)


def test_bad_obstacle_file_two_ranks(tmp_path):
    """Rank 0 reads the cloud and broadcasts it (or the error): on 2 ranks an
    unreadable file still gives exit 2 and the message once, without a hang
    (the collective read of a missing file on 2 ranks, in-process:
    tests/mpi/test_obstacles_parallel.py)."""
    case = dict((i, (a, n, v)) for i, a, n, v in bad_inputs(tmp_path))["unreadable_file"]
    args, names, value = case
    proc = run(["-da_grid_x", "5", "-da_grid_y", "5", "-steps", "1", "-output", "o.h5"] + args,
               nranks=2, cwd=tmp_path, check=False, timeout=60)
    check_exit_2(proc, names, tmp_path, only_line=False, contains=[value, "accepted"])


def test_obstacle_module_rejects_bad_values_itself():
    """Defensive checks in the module (config.py rejects these first)."""
    for make, name in [(lambda: SphereObstacle((0, 0, 0), 0.0, 0.1, 1), "-obstacle_radius"),
                       (lambda: SphereObstacle((0, 0, 0), 1.0, 0.0, 1), "-obstacle_epsilon"),
                       (lambda: PlaneObstacle((0, 0, 0), (0, 0, 0), 0.1, 1), "-obstacle_normal"),
                       (lambda: PointCloudObstacle(np.zeros((3, 3)), -1.0, 0.1, 1), "-obstacle_delta"),
                       (lambda: PointCloudObstacle(np.zeros((0, 3)), 1.0, 0.1, 1), "-obstacle_file"),
                       (lambda: SphereObstacle((0, 0, 0), 1.0, 0.1, -1), "-obstacle_strength"),
                       (lambda: read_points(os.path.join(ROOT, "setup.py")), "-obstacle_file")]:
        with pytest.raises(InputError, match=re.escape(name)):
            make()


def test_paper_force_never_reports_plain_success_inside(tmp_path):
    """A sheet dropped on a floor with the paper's force and default contact
    options (issue: 'passes through it and the run says completed'): the
    status names the nodes inside, and -contact_strict fails the run (exit 3)
    without writing the state that has nodes inside."""
    from conftest import read_h5, run
    args = ["-da_grid_x", "9", "-da_grid_y", "9", "-sheet_plane", "xz", "-origin", "0,0.3,0", "-mass", "1",
            "-eta", "10", "-damping", "0.1", "-dt", "0.01", "-steps", "40", "-obstacle", "plane"]
    run(args + ["-output", "a.h5"], cwd=tmp_path)
    a = read_h5(tmp_path / "a.h5")
    assert a["attrs"]["status"].startswith("completed with nodes inside the obstacle")
    assert "81 node(s)" in a["attrs"]["status"]
    proc = run(args + ["-output", "b.h5", "-contact_strict"], cwd=tmp_path, check=False)
    assert proc.returncode == 3 and "-contact_strict" in proc.stderr and "Traceback" not in proc.stderr
    b = read_h5(tmp_path / "b.h5")
    assert b["attrs"]["status"].startswith("failed:")
    import h5py
    with h5py.File(tmp_path / "b.h5") as f:
        assert np.all(f["nodes_inside"][()] == 0)


def test_barrier_drop_on_a_floor_rests_at_the_analytic_height(tmp_path):
    """-integrator implicit with an obstacle uses the contact barrier by default: a
    free sheet dropped on a floor never has a node inside (every frame), its
    energy does not grow once it lands, and it comes to rest where the barrier
    carries its weight, b'(h) = -mu |g|, to 1e-8."""
    import petscdeform
    from conftest import run
    from petscdeform.model.contact import Barrier
    from petscdeform.model.obstacles import PlaneObstacle
    args = ["-da_grid_x", "9", "-da_grid_y", "9", "-sheet_plane", "xz", "-origin", "0,0.3,0", "-mass", "1",
            "-eta", "10", "-damping", "0.5", "-dt", "0.01", "-steps", "300", "-obstacle", "plane",
            "-integrator", "implicit", "-output", "a.h5", "-output_every", "10"]
    run(args, cwd=tmp_path)
    a = petscdeform.load(str(tmp_path / "a.h5"))
    assert a.status == "completed"
    assert "barrier" in a.attrs["contact"]
    assert np.all(a.fields["nodes_inside"] == 0) and np.all(a.fields["min_clearance"] > 0)
    d = float(a.attrs["contact_distance"])
    assert d == 0.5 * (1.0 / 8)                           # the default: half the grid spacing
    kappa = float(a.attrs["contact_stiffness"])
    b = Barrier(PlaneObstacle((0, 0, 0), (0, 1, 0), 0.01, 1.0), d, kappa)
    h_rest = b.rest_height(9.8)
    y = a.position[-1][..., 1]
    assert np.abs(y - h_rest).max() < 1e-8, (y.min(), y.max(), h_rest)
    assert 0 < h_rest < d


@pytest.mark.parametrize("extra,name", [
    (["-contact", "barrier"], "-contact"),                                   # semi-implicit
    (["-integrator", "implicit", "-contact", "glue"], "-contact"),
    (["-integrator", "implicit", "-contact_distance", "0"], "-contact_distance"),
    (["-integrator", "implicit", "-contact_stiffness", "-1"], "-contact_stiffness"),
    (["-integrator", "implicit", "-implicit_globalization", "snes"], "-implicit_globalization"),
    (["-integrator", "implicit", "-xi", "1"], "-contact"),
    (["-integrator", "implicit", "-origin", "0,-0.5,0"], "-contact_distance"),   # starts below the floor
    (["-contact_strict"], None),                                 # accepted with an obstacle, and runs
])
def test_barrier_bad_input(tmp_path, extra, name):
    """Each is one InputError naming the option (in-process), except the last."""
    from conftest import PETSc
    from petscdeform.app import run_case
    from petscdeform.errors import InputError
    base = ["-da_grid_x", "5", "-da_grid_y", "5", "-sheet_plane", "xz", "-steps", "1", "-obstacle", "plane",
            "-obstacle_point", "0,-0.1,0", "-quiet"]
    if name is None:
        assert run_case(PETSc, base + extra, output=tmp_path / "ok.h5").status == "ok"
        return
    with pytest.raises(InputError) as e:
        run_case(PETSc, base + extra, output=tmp_path / "x.h5")
    assert str(e.value).startswith(name + ":"), str(e.value)
    assert not (tmp_path / "x.h5").exists()


@pytest.mark.parametrize("normal", [(0, 1, 0), (0, -2, 0), (3, 0, 0), (0, 0, -1), (0.1, 1, 0)])
def test_plane_heights_are_the_product(normal):
    """PlaneObstacle.height and rate: (X - p) . u and P . u, one column's difference for an
    axis normal (bitwise the product: its other terms are zeros), the product otherwise."""
    from petscdeform.model.obstacles import PlaneObstacle
    ob = PlaneObstacle((0.3, -3.0, 1.7), normal, 0.1, 1.0)
    rng = np.random.default_rng(7)
    X = rng.standard_normal((1000, 3)) * 10.0
    P = rng.standard_normal((1000, 3))
    assert (ob._axis is not None) == (np.count_nonzero(normal) == 1)
    assert np.array_equal(ob.height(X), (X - ob.p) @ ob.u)
    assert np.array_equal(ob.rate(P), P @ ob.u)
    assert np.array_equal(ob.distance(X)[0], (X - ob.p) @ ob.u)
