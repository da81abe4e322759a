"""The contact barrier end to end (-integrator implicit with an obstacle:
-contact barrier, Newton on the step's potential), serial suite.

1. Drops of a 9 x 9 sheet (tests/contact_scenes.py) onto a plane, a sphere and
   a point cloud (a bumpy planar cloud written with meshio into a temporary
   directory), with a small and a large -contact_distance, dropped from rest and
   thrown at 10, under -implicit_globalization trust and linesearch: the run
   completes, no written frame (every step is written) has a node inside, the
   recorded /min_clearance is the clearance recomputed from the positions and
   is > 0, and with damping the total energy h1 h2 [sum_nodes (1/2 mu |V|^2 -
   mu g.r + e(R)) + B(R)] (kinetic, gravitational, elastic, barrier: the
   potential's per-node terms times the node's area) does not grow from frame
   to frame beyond ENERGY_RTOL of the run's energy scale.  Then ten repeats per
   obstacle from jittered origins (fixed seeds) over the same combinations,
   shorter.  And a sheet thrown at a thin obstacle (the cloud floor, a small
   ball) must not pass through it.
2. 1 and 2 ranks agree: the same drop (a tilted plane, the bumpy cloud) through
   the real program on 2 ranks against the in-process serial run, to 1e-6 of the
   size (Newton's tolerance is ~1e-8 grid spacings; measured 2e-16 and 3e-16).
   tests/mpi/test_contact_parallel.py does the same from inside a 2-rank session.
3. The potential: its gradient (the minimizer's residual) against central
   differences of integ.potential, without and with a barrier (plane, sphere,
   cloud), with pins and with constant bending; the Hessian (integ.J after
   minimizer.assemble) times a vector against differences of the gradient, and
   its symmetry; Phi non-increasing over the accepted iterations of every step
   of a drop and of a compressed sheet (trust and linesearch).
4. elastic.positive_stress is the PSD projection of each node's 2x2 stress, and
   the trust region's preconditioner matrix (integ.min_pc_matrix, the Hessian's
   positive part) is PSD on a compressed sheet whose Hessian is indefinite,
   also with pins and with a sphere's (indefinite) barrier blocks; it equals
   the Hessian on a stretched sheet.
5. The peer's scene (options/peer_sheet.opts) at 17^2, 30 steps, trust: completes,
   no NaN.

Each comparison was checked to fail with a deliberately wrong expectation
(energy required to drop, a wrong sphere radius, the barrier or elastic energy
left out, the barrier gradient flipped, J without the barrier blocks, P replaced
by H, a perturbed stiffness on one side of the 1/2-rank comparison, ...).
"""
import contextlib
import os

import numpy as np
import pytest

import petscdeform
from conftest import OPTIONS_DIR, PETSc, ROOT, run, run_inprocess, size_of
from contact_scenes import CLOUD_DELTA, DROP, G, MU, cloud_tokens, parallel_scene, write_cloud
from petscdeform.app import build, run_case
from petscdeform.io.argv import option_pairs

HEIGHT = 0.15                      # the sheet starts this far above the obstacle's top (y = 0)
DISTANCES = {"small": 0.01, "large": 0.125}     # -contact_distance (the default is h/2 = 0.0625)
SPEEDS = {"rest": "0,0,0", "thrown": "0,-10,0"}
ENERGY_RTOL = 1e-9                 # energy growth allowed per frame, relative to the run's energy scale
SPHERE = dict(c=np.array([0.5, -0.5, 0.5]), R=0.5)


# --------------------------------------------------------------------------
# scenes
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def cloud(tmp_path_factory):
    """The bumpy floor of contact_scenes.cloud_points, written as PLY with meshio:
    (path, points)."""
    path = str(tmp_path_factory.mktemp("cloud") / "floor.ply")
    return path, write_cloud(path)


def obstacle_tokens(kind, cloud):
    if kind == "plane":
        return ["-obstacle", "plane", "-obstacle_point", "0,0,0", "-obstacle_normal", "0,1,0"]
    if kind == "sphere":
        return ["-obstacle", "sphere", "-obstacle_center", ",".join(map(str, SPHERE["c"])),
                "-obstacle_radius", str(SPHERE["R"])]
    return cloud_tokens(cloud[0])


def clearance(kind, cloud, X):
    """The clearance of each node X (n, 3), recomputed from its definition (brute force)."""
    if kind == "plane":
        return X[:, 1].copy()
    if kind == "sphere":
        return np.linalg.norm(X - SPHERE["c"], axis=1) - SPHERE["R"]
    pts = cloud[1]
    return np.sqrt(((X[:, None, :] - pts[None, :, :]) ** 2).sum(-1)).min(axis=1) - CLOUD_DELTA


def drop(tmp_path, kind, cloud, distance, speed, steps, origin=(0.0, HEIGHT, 0.0), name="drop.h5",
         method="trust"):
    """Run one drop in-process; returns (stats, results, per-frame energies (T, 4), tokens)."""
    tokens = DROP + obstacle_tokens(kind, cloud) + [
        "-contact_distance", str(distance), "-initial_velocity", speed, "-steps", str(steps),
        "-origin", ",".join(f"{v:.17g}" for v in origin), "-implicit_globalization", method]
    if method == "linesearch":
        # the line search's step is cut to 0.8 of the way to impact at every
        # iteration: a thrown impact with a small d takes it hundreds of iterations
        # (826 measured; the trust region: tens), so it gets a larger budget
        tokens += ["-snes_max_it", "1500"]
    got = {}

    def keep(sim):                        # the run's own elastic model and barrier, for the energies
        got["model"], got["barrier"] = sim.model, sim.barrier

    out = tmp_path / name
    stats = run_case(PETSc, tokens, output=str(out), prepare=keep)
    res = petscdeform.load(str(out))
    return stats, res, energies(res, got["model"], got["barrier"]), tokens


def energies(res, model, barrier):
    """(T, 4) per frame: kinetic, gravitational, elastic, barrier energy, each with
    the area factor h1 h2 (the potential's per-node terms times the node's area)."""
    area = float(np.prod(res.attrs["h"]))
    out = []
    for P, V in zip(res.position, res.velocity):
        X = P.reshape(-1, 3)
        out.append((0.5 * MU * float(np.sum(V * V)), -MU * float(np.sum(X @ G)),
                    float(model.energy_density(P).sum()), barrier.energy(X)))
    return area * np.array(out)


def check_drop(kind, cloud, stats, res, E, distance, tokens):
    """What every drop must show (module docstring, 1)."""
    cmd = " ".join(tokens)
    assert stats.status == "ok", f"{kind}: {stats.status}\n  reproduce: python -m petscdeform {cmd}"
    assert res.frames == stats.steps + 1 and stats.steps > 0
    assert res.attrs["contact"].startswith("barrier"), res.attrs["contact"]
    assert float(res.attrs["contact_distance"]) == distance
    assert float(res.attrs["contact_stiffness"]) > 0
    inside, lo = res.fields["nodes_inside"], res.fields["min_clearance"]
    assert inside.shape == lo.shape == (res.frames,)
    assert np.all(inside == 0), f"{kind}: nodes inside at frames {np.flatnonzero(inside)}"
    assert np.all(lo > 0), f"{kind}: min_clearance {lo.min()}"
    h = np.array([clearance(kind, cloud, P.reshape(-1, 3)).min() for P in res.position])
    np.testing.assert_allclose(lo, h, rtol=1e-12, atol=1e-14)
    assert lo.min() < distance, "the sheet never came within the barrier's reach: no contact tested"
    assert np.all(np.isfinite(E)), f"{kind}: a non-finite energy (a node at h <= 0?)"
    total = E.sum(axis=1)
    scale = float(np.abs(E).max(axis=0).sum())
    growth = np.diff(total) / scale
    k = int(np.argmax(growth))
    assert growth[k] <= ENERGY_RTOL, (
        f"{kind}: the total energy grows by {growth[k]:.3e} of its scale {scale:.4g} from frame {k} to "
        f"{k + 1} (t = {res.time[k]:.4g}): {E[k]} -> {E[k + 1]}\n  reproduce: python -m petscdeform {cmd}")


# --------------------------------------------------------------------------
# 1. drops
# --------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["trust", "linesearch"])
@pytest.mark.parametrize("speed", list(SPEEDS))
@pytest.mark.parametrize("dist", list(DISTANCES))
@pytest.mark.parametrize("kind", ["plane", "sphere", "points"])
def test_drop_stays_outside_and_loses_energy(tmp_path, cloud, kind, dist, speed, method):
    stats, res, E, tokens = drop(tmp_path, kind, cloud, DISTANCES[dist], SPEEDS[speed], steps=50, method=method)
    check_drop(kind, cloud, stats, res, E, DISTANCES[dist], tokens)
    # it fell (min_clearance < d is checked above: it reached the barrier)
    assert res.position[:, :, :, 1].min() < HEIGHT - 0.02


JITTER_REPEATS = 10


@pytest.mark.parametrize("kind", ["plane", "sphere", "points"])
def test_jittered_drops(tmp_path, cloud, kind):
    """Ten drops per obstacle from origins jittered by up to 0.1 in x and z and
    0.03 in y (seeded), cycling over the (distance, speed) combinations, 4 with
    trust, 4 with linesearch, 2 with trust; 30 steps each."""
    rng = np.random.default_rng({"plane": 11, "sphere": 12, "points": 13}[kind])
    combos = [(d, s) for d in DISTANCES for s in SPEEDS]
    failures = []
    for k in range(JITTER_REPEATS):
        dist, speed = combos[k % len(combos)]
        method = ("trust", "linesearch")[(k // len(combos)) % 2]
        origin = (rng.uniform(-0.1, 0.1), HEIGHT + rng.uniform(-0.03, 0.03), rng.uniform(-0.1, 0.1))
        stats, res, E, tokens = drop(tmp_path, kind, cloud, DISTANCES[dist], SPEEDS[speed], steps=30,
                                     origin=origin, name=f"jitter{k}.h5", method=method)
        try:
            check_drop(kind, cloud, stats, res, E, DISTANCES[dist], tokens)
        except AssertionError as exc:
            failures.append(f"repeat {k} ({dist} distance, {speed}, {method}, origin {origin}): {exc}")
    assert not failures, f"{len(failures)} of {JITTER_REPEATS} jittered drops failed:\n" + "\n".join(failures)


@pytest.mark.parametrize("kind", ["points", "small sphere"])
def test_thrown_sheet_does_not_pass_through_a_thin_obstacle(tmp_path, cloud, kind):
    """A sheet 0.03 above a thin obstacle, thrown at it at 10 (0.1 per step): the
    bumpy cloud floor (every node's vertical path crosses a delta-sphere: the
    nodes sit 0.0125 or 0.0375 off the cloud's lattice in x and z, so none is over
    one of the lattice's holes), or a ball of radius 0.1 right under the middle
    node.  The constant-velocity prediction R + dt V lands every node (the
    middle one) 0.07 into the ball or beyond the cloud; no node may get there: the
    sheet is stopped on top (every node stays above the cloud's lowest point; no
    node's straight path from one frame to the next passes through the ball: the
    middle node may slide off it, not go through).  A ball much smaller than the
    grid spacing (radius 0.03 against 0.125) is not a case the node barrier
    covers: within one step's Newton iterations a node may move around it and end
    below it (docs/implicit.md, 'The contact barrier')."""
    if kind == "points":
        ob, origin = obstacle_tokens("points", cloud), "0.0125,0.03,0.0125"
    else:
        ob, origin = ["-obstacle", "sphere", "-obstacle_center", "0.5,-0.1,0.5", "-obstacle_radius", "0.1"], \
            "0,0.03,0"
    tokens = DROP + ob + ["-origin", origin, "-initial_velocity", "0,-10,0", "-steps", "10"]
    stats = run_case(PETSc, tokens, output=str(tmp_path / "t.h5"))
    res = petscdeform.load(str(tmp_path / "t.h5"))
    cmd = "python -m petscdeform " + " ".join(tokens)
    if kind == "points":
        floor = cloud[1][:, 1].min()
        lowest = res.position[..., 1].min(axis=(1, 2))
        through = np.flatnonzero(lowest < floor)
        assert through.size == 0, (f"the sheet passed through the point cloud: frames {through} have nodes "
                                   f"below its lowest point (y = {floor:.4g}): lowest node y = {lowest}, "
                                   f"min_clearance = {res.fields['min_clearance']}, status {stats.status!r}"
                                   f"\n  reproduce: {cmd}")
    else:
        # the straight path of each node from frame to frame must not pass through the ball
        # (both ends outside: the path's closest approach to the centre below the radius)
        c, R = np.array([0.5, -0.1, 0.5]), 0.1
        P0, P1 = res.position[:-1].reshape(-1, 3), res.position[1:].reshape(-1, 3)
        D = P1 - P0
        s = np.clip(np.einsum("ij,ij->i", c - P0, D) / np.maximum(np.einsum("ij,ij->i", D, D), 1e-300), 0, 1)
        closest = np.linalg.norm(P0 + s[:, None] * D - c, axis=1)
        crossed = np.flatnonzero(closest < R)
        y = res.position[:, 4, 4, 1]
        assert crossed.size == 0, (f"{crossed.size} node path(s) between frames pass through the ball "
                                   f"(closest approach {closest.min():.3g} < R = {R}), the first from frame "
                                   f"{crossed[0] // 81}: the middle node's y per frame {y}, min_clearance = "
                                   f"{res.fields['min_clearance']}, status {stats.status!r}\n  reproduce: {cmd}")
    assert stats.status == "ok", f"{stats.status}\n  reproduce: {cmd}"
    assert np.all(res.fields["nodes_inside"] == 0) and np.all(res.fields["min_clearance"] > 0)


# --------------------------------------------------------------------------
# 2. one and two ranks
# --------------------------------------------------------------------------
@pytest.mark.parametrize("kind", ["plane", "points"])
def test_two_ranks_agree_with_one(tmp_path, cloud, kind):
    args = parallel_scene(kind, cloud[0])
    stats = run_inprocess(args, output=tmp_path / "one.h5", quiet=False)
    assert stats.status == "ok", stats.status
    run(args + ["-output", "two.h5"], nranks=2, cwd=tmp_path)
    a, b = petscdeform.load(str(tmp_path / "one.h5")), petscdeform.load(str(tmp_path / "two.h5"))
    assert b.attrs["mpi_ranks"] == 2 and a.attrs["mpi_ranks"] == 1
    assert a.status == b.status == "completed"
    assert a.position.shape == b.position.shape
    L = size_of(a.position)
    err = np.abs(a.position - b.position).max() / L
    assert err <= 1e-6, f"{kind}: 1 and 2 ranks differ by {err:.3e} of the size"
    np.testing.assert_array_equal(a.fields["nodes_inside"], b.fields["nodes_inside"])
    np.testing.assert_allclose(a.fields["min_clearance"], b.fields["min_clearance"], atol=1e-6 * L)
    assert np.all(a.fields["nodes_inside"] == 0) and a.fields["min_clearance"].min() > 0
    # the scene does make contact, unevenly (not a rigid fall)
    d = float(a.attrs["contact_distance"])
    assert a.fields["min_clearance"].min() < d
    assert np.ptp(a.position[-1][..., 1]) > 1e-3 * L


# --------------------------------------------------------------------------
# 3. the potential, its gradient and Hessian
# --------------------------------------------------------------------------
@contextlib.contextmanager
def built(tokens, output):
    """The Simulation of `tokens` (as run_case sets the options), destroyed and its
    options removed afterwards."""
    opts = PETSc.Options()
    pairs = option_pairs([str(t) for t in tokens]) + [("output", str(output)), ("quiet", "")]
    before = dict(opts.getAll())
    for k, v in pairs:
        opts.setValue(k, v)
    sim = None
    try:
        sim = build(PETSc, "x.h5")
        yield sim
    finally:
        if sim is not None:
            sim.destroy()
        for k, v in opts.getAll().items():
            if k not in before:
                opts.delValue(k)
            elif before[k] != v:
                opts.setValue(k, before[k])


# a 6 x 5 sheet (h1 = 0.2, h2 = 0.25: default d = 0.1) 0.04 above the obstacle: every
# node (plane, cloud) or the middle ones (sphere) within the barrier's reach
SMALL_SCENE = ["-da_grid_x", "6", "-da_grid_y", "5", "-sheet_plane", "xz", "-origin", "0,0.04,0",
               "-mass", "0.5", "-eta", "3", "-damping", "0.2", "-dt", "0.02", "-integrator", "implicit",
               "-initial_velocity", "0.1,-0.5,0.2"]
POTENTIAL_CASES = {
    "no obstacle": [],
    "no obstacle, pins": ["-pin", "0,0,-1,-1"],
    "bending": ["-beta", "0.01"],
    "plane": ["-obstacle", "plane", "-obstacle_normal", "-0.01,1,0.01"],
    "plane, pins": ["-obstacle", "plane", "-pin", "0,0,2,-1"],
    "sphere": ["-obstacle", "sphere", "-obstacle_center", "0.5,-1,0.5", "-obstacle_radius", "1"],
    "points": "cloud",
    "points, pins, linesearch": "cloud+",
}


def case_tokens(name, tmp_path):
    extra = POTENTIAL_CASES[name]
    if isinstance(extra, str):
        # a coarse cloud under the sheet: several points within d + delta of each node
        s = np.arange(-0.2, 1.21, 0.1)
        X, Z = np.meshgrid(s, s)
        pts = np.stack([X.ravel(), np.full(X.size, -0.05) + 0.003 * np.sin(7 * X.ravel()), Z.ravel()], 1)
        import meshio
        path = str(tmp_path / "cloud.ply")
        meshio.write_points_cells(path, pts, [])
        extra = ["-obstacle", "points", "-obstacle_file", path, "-obstacle_delta", "0.05"]
        if name.endswith("linesearch"):
            extra += ["-pin", "-1,0", "-implicit_globalization", "linesearch"]
    elif "-obstacle" not in extra:
        extra = extra + ["-implicit_globalization", "trust"]
    return SMALL_SCENE + extra


def step_state(sim, rng, amplitude):
    """Prepare the integrator's step from the initial state and return an
    admissible trial point x (n, 3): the prediction R + dt V plus a random
    perturbation (pins at R_t), and the free mask."""
    integ = sim.integrator
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    V = sim.V.getArray(readonly=True).reshape(-1, 3).copy()
    F = sim.forces(sim.grid.ghosted(sim.R), R)
    integ.prepare(R, V, F, sim.cfg.dt)
    free = ~integ.pinned
    x = R + sim.cfg.dt * V + amplitude * rng.uniform(-1, 1, R.shape)
    x[~free] = R[~free]
    return x, free


def vec(sim, a):
    v = sim.R.duplicate()
    v.setArray(np.ascontiguousarray(a).reshape(-1))
    return v


def gradient(sim, x):
    g = sim.R.duplicate()
    sim.integrator.minimizer.residual(vec(sim, x), g)
    return g.getArray(readonly=True).reshape(-1, 3).copy()


@pytest.mark.parametrize("name", list(POTENTIAL_CASES))
def test_gradient_and_hessian_of_the_potential(tmp_path, name):
    rng = np.random.default_rng(5)
    with built(case_tokens(name, tmp_path), tmp_path / "p.h5") as sim:
        integ = sim.integrator
        assert integ.minimizer is not None
        x, free = step_state(sim, rng, 0.008)
        if sim.barrier is not None:
            h = sim.barrier.clearance(x)
            assert h.min() > 0 and (h < sim.barrier.d).sum() >= 4, "the barrier must be active at some nodes"
            assert sim.barrier.energy(x[free]) > 0
        phi = lambda y: integ.potential(vec(sim, y))            # noqa: E731
        g = gradient(sim, x)
        # central differences of Phi on every free dof
        eps = 1e-6
        fd = np.zeros_like(x)
        for i in np.flatnonzero(free):
            for a in range(3):
                xp, xm = x.copy(), x.copy()
                xp[i, a] += eps
                xm[i, a] -= eps
                fd[i, a] = (phi(xp) - phi(xm)) / (2 * eps)
        scale = np.abs(g[free]).max()
        err = np.abs(fd[free] - g[free]).max() / scale
        assert err < 1e-6, f"{name}: |grad Phi - FD| = {err:.2e} of max |grad Phi|"
        # the pinned rows are the inertia's only: c (x - R_t) = 0 at x = R_t
        assert np.all(g[~free] == 0.0)
        # the Hessian along a random direction (0 at the pins) against FD of the gradient
        mz = integ.minimizer
        mz.assemble(vec(sim, x))
        v = rng.normal(size=x.shape)
        v[~free] = 0.0
        Jv = sim.R.duplicate()
        integ.J.mult(vec(sim, v), Jv)
        Jv = Jv.getArray(readonly=True).reshape(-1, 3)
        e = 1e-6 / np.abs(v).max()
        fdJ = (gradient(sim, x + e * v) - gradient(sim, x - e * v)) / (2 * e)
        errJ = np.abs(fdJ - Jv).max() / np.abs(Jv).max()
        assert errJ < 1e-6, f"{name}: |H v - FD| = {errJ:.2e} of max |H v|"
        # and H is symmetric (pins are fixed variables: the potential path is the symmetric method)
        u = rng.normal(size=x.shape)
        u[~free] = 0.0
        Ju = sim.R.duplicate()
        integ.J.mult(vec(sim, u), Ju)
        a, b = float(np.dot(u.ravel(), Jv.ravel())), float(np.dot(v.ravel(), Ju.getArray(readonly=True)))
        assert abs(a - b) <= 1e-10 * abs(a) + 1e-12 * np.abs(Jv).max(), (a, b)


def potential_history(tmp_path, tokens):
    """Run `tokens` in-process and record minimizer.potentials after every step's
    solve (Phi at the start and after each accepted iteration)."""
    seen = []

    def wrap(sim):
        mz = sim.integrator.minimizer
        solve = mz.solve

        def recording(x):
            ok = solve(x)
            seen.append((ok, list(mz.potentials), mz.its, mz.rejected))
            return ok
        mz.solve = recording

    stats = run_case(PETSc, [str(t) for t in tokens] + ["-quiet"], output=str(tmp_path / "h.h5"), prepare=wrap)
    return stats, seen


@pytest.mark.parametrize("case", ["plane drop, trust", "plane drop, linesearch", "sphere drop, trust",
                                  "compressed, trust", "compressed, linesearch"])
def test_potential_decreases_at_every_accepted_iteration(tmp_path, case):
    if "drop" in case:
        ob = "plane" if "plane" in case else "sphere"
        tokens = DROP + obstacle_tokens(ob, None) + ["-origin", "0,0.05,0", "-steps", "25",
                                                       "-initial_velocity", "0.3,-1,0"]
    else:   # a sheet started at 0.7 of its rest size, soft inertia: the Hessian is indefinite
        tokens = ["-da_grid_x", "9", "-da_grid_y", "9", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "30",
                  "-damping", "0.01", "-dt", "0.03", "-initial_scale", "0.7", "-integrator", "implicit",
                  "-steps", "8",
                  # the released sheet crumples, and the trust path's first step wanders through
                  # the non-convex potential for 94-134 iterations; which path it takes is decided
                  # by roundoff (initial scales 0.69, 0.7 + 1e-7 and 0.71 all took more than the
                  # default 100 on the code that took 94 at 0.7): the limit is not what this tests
                  "-snes_max_it", "300"]
    tokens = tokens + ["-implicit_globalization", case.split(", ")[1]]
    stats, seen = potential_history(tmp_path, tokens)
    assert stats.status == "ok", stats.status
    assert len(seen) == stats.steps
    assert sum(its for _, _, its, _ in seen) > stats.steps        # Newton did iterate
    bad = []
    for k, (ok, phis, its, rejected) in enumerate(seen):
        # Phi at the start, then after each accepted iteration (its counts the rejected ones too)
        assert ok and len(phis) == its - rejected + 1, (k, ok, len(phis), its, rejected)
        phis = np.array(phis)
        rise = np.diff(phis) / np.maximum(np.abs(phis[:-1]), 1e-300)
        if rise.size and rise.max() > 1e-12:
            j = int(np.argmax(rise))
            bad.append(f"step {k + 1}: Phi rose by {rise[j]:.3e} (relative) at accepted iteration {j + 1} "
                       f"of {its - rejected}: {phis[j]!r} -> {phis[j + 1]!r}")
    assert not bad, f"{case}: Phi increased at an accepted iteration:\n" + "\n".join(bad[:10])


# --------------------------------------------------------------------------
# 4. the positive part of the stress and the preconditioner
# --------------------------------------------------------------------------
def sym2(A):
    """(3, n) -> (n, 2, 2)."""
    a, b, d = A.reshape(3, -1)
    return np.stack([np.stack([a, b], -1), np.stack([b, d], -1)], -2)


def test_positive_stress_is_the_psd_projection():
    from petscdeform.model.elastic import positive_stress
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 40, 50))
    A[:, :5] = 0.0                                           # zero stress
    A[1, 5:10] = 0.0                                         # diagonal, mixed signs
    A[:, 10:15] = np.abs(A[:, 10:15]) * [[[1.0]], [[0.0]], [[1.0]]]   # diagonal, PSD
    A[:, 15, :] = 2.0                                        # singular PSD (eigenvalues 4, 0)
    P = positive_stress(A)
    assert P.shape == A.shape
    S, Sp = sym2(A), sym2(P)
    w, U = np.linalg.eigh(S)
    scale = np.abs(w).max()
    wp = np.linalg.eigvalsh(Sp)
    assert wp.min() >= -1e-12 * scale                                          # PSD
    np.testing.assert_allclose(wp, np.maximum(w, 0.0), atol=1e-12 * scale)     # eigenvalues max(l, 0)
    expect = np.einsum("nij,nj,nkj->nik", U, np.maximum(w, 0.0), U)            # the projection itself
    np.testing.assert_allclose(Sp, expect, atol=1e-12 * scale)
    psd = w.min(axis=1) >= 0.0
    assert psd.sum() > 100 and (~psd).sum() > 100
    np.testing.assert_array_equal(P.reshape(3, -1)[:, psd], A.reshape(3, -1)[:, psd])   # PSD: unchanged
    nsd = w.max(axis=1) <= 0.0
    assert nsd.sum() > 50 and np.all(P.reshape(3, -1)[:, nsd] == 0.0)                  # NSD: 0
    assert np.all(P[:, :5] == 0.0)


def dense(M):
    n = M.getSize()[0]
    return M.getValues(range(n), range(n))


@pytest.mark.parametrize("extra", [[], ["-pin", "0,0,-1,0"],
                                   ["-obstacle", "sphere", "-obstacle_center", "0.5,-1,0.5",
                                    "-obstacle_radius", "1", "-origin", "0,0.03,0"]],
                         ids=["free", "pins", "sphere barrier"])
def test_preconditioner_is_psd_on_a_compressed_sheet(tmp_path, extra):
    tokens = ["-da_grid_x", "5", "-da_grid_y", "6", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "100",
              "-dt", "0.03", "-initial_scale", "0.7", "-integrator", "implicit",
              "-implicit_globalization", "trust"] + extra
    rng = np.random.default_rng(9)
    with built(tokens, tmp_path / "pc.h5") as sim:
        integ = sim.integrator
        x, free = step_state(sim, rng, 0.002)
        integ.minimizer.assemble(vec(sim, x))
        H, P = dense(integ.J), dense(integ.min_pc_matrix)
        np.testing.assert_allclose(H, H.T, atol=1e-10 * np.abs(H).max())
        np.testing.assert_allclose(P, P.T, atol=1e-10 * np.abs(P).max())
        wH, wP = np.linalg.eigvalsh(H), np.linalg.eigvalsh(P)
        assert wH.min() < -1e-3 * wH.max(), f"the scene's Hessian is not indefinite ({wH.min()}, {wH.max()})"
        assert wP.min() >= -1e-10 * np.abs(wP).max(), f"P has eigenvalue {wP.min()} (max {wP.max()})"
        if sim.barrier is not None:
            Hb = sim.barrier.hessian(x)
            assert np.linalg.eigvalsh(Hb).min() < 0.0         # the sphere's blocks are indefinite
        # P differs from H only by the (tension-only) stress projection: the same pattern, and
        # H - P is negative semidefinite (P drops compression only)
        wD = np.linalg.eigvalsh(H - P)
        assert wD.max() <= 1e-10 * np.abs(wH).max(), wD.max()


def test_preconditioner_equals_the_hessian_in_tension(tmp_path):
    """A sheet started at 1.3 of its rest size: every node's stress is tension
    (PSD), so the positive part of H is H itself."""
    tokens = ["-da_grid_x", "5", "-da_grid_y", "6", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "100",
              "-dt", "0.03", "-initial_scale", "1.3", "-integrator", "implicit", "-implicit_globalization",
              "trust", "-pin", "0,0"]
    with built(tokens, tmp_path / "t.h5") as sim:
        integ = sim.integrator
        x, _ = step_state(sim, np.random.default_rng(1), 0.0)
        integ.minimizer.assemble(vec(sim, x))
        H, P = dense(integ.J), dense(integ.min_pc_matrix)
        np.testing.assert_allclose(P, H, rtol=0, atol=1e-12 * np.abs(H).max())


# --------------------------------------------------------------------------
# 5. the peer's scene
# --------------------------------------------------------------------------
def test_peer_sheet_at_17_completes(tmp_path):
    tokens = ["-options_file", os.path.join(OPTIONS_DIR, "peer_sheet.opts"), "-da_grid_x", "17",
              "-da_grid_y", "17", "-steps", "30", "-implicit_globalization", "trust"]
    stats = run_inprocess(tokens, output=tmp_path / "peer.h5", cwd=ROOT)
    assert stats.status == "ok", stats.status
    assert stats.steps == 30
    res = petscdeform.load(str(tmp_path / "peer.h5"))
    assert res.status == "completed"
    assert np.all(np.isfinite(res.position)) and np.all(np.isfinite(res.velocity))
    assert res.attrs["solver"].startswith("newton-trust"), res.attrs["solver"]


@pytest.mark.parametrize("pc", [["-pc_type", "jacobi"], ["-pc_type", "pbjacobi"]], ids=["jacobi", "pbjacobi"])
def test_a_diagonal_preconditioner_holds_only_the_positive_parts_diagonal_blocks(tmp_path, pc, monkeypatch):
    """With a PC that reads only the diagonal blocks, the trust path's PC matrix is those
    blocks of the positive part (9 values per node, not J's pattern), equal to the full
    positive part's there (made as before when reads_diagonal_blocks_only says no; and for
    -pc_jacobi_type rowmax, which reads whole rows), on a compressed sheet (P != H) on a
    barrier sphere; 6 steps of a compressed sheet give bitwise the frames of the full
    positive part."""
    from petscdeform.timestep import potential
    base = ["-da_grid_x", "7", "-da_grid_y", "6", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "100",
            "-dt", "0.03", "-initial_scale", "0.7", "-integrator", "implicit", "-implicit_globalization",
            "trust", "-obstacle", "sphere", "-obstacle_center", "0.5,-1,0.5", "-obstacle_radius", "1",
            "-origin", "0,0.03,0", "-implicit_matrix", "aij"]     # (one J layout for the three)
    x = None
    mats = {}
    for tag, extra, full in (("diag", pc, False), ("full", pc, True),
                             ("rowmax", ["-pc_type", "jacobi", "-pc_jacobi_type", "rowmax"], False)):
        if full:
            monkeypatch.setattr(potential, "reads_diagonal_blocks_only", lambda *a: False)
        with built(base + extra, tmp_path / f"{tag}.h5") as sim:
            integ = sim.integrator
            if x is None:
                x, _ = step_state(sim, np.random.default_rng(3), 0.002)
            integ.minimizer.assemble(vec(sim, x))
            P = integ.min_pc_matrix
            mats[tag] = dense(P), P.getInfo()["nz_used"], dense(integ.J)
        monkeypatch.undo()
    n = mats["diag"][0].shape[0]
    assert mats["diag"][1] == 3 * n and mats["full"][1] > 3 * n and mats["rowmax"][1] == mats["full"][1]
    blk = np.kron(np.eye(n // 3), np.ones((3, 3))) != 0
    Pd, Pf, H = mats["diag"][0], mats["full"][0], mats["full"][2]
    assert np.array_equal(Pd, np.where(blk, Pf, 0.0))
    assert not np.allclose(Pf, H)                       # the control: P is not H here
    # (the runs on a gentler compressed sheet: on the one above, on the sphere, Newton's
    # path through the buckling is decided by roundoff and up to 25 iterations a step)
    free = ["-da_grid_x", "7", "-da_grid_y", "6", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "100",
            "-dt", "0.03", "-initial_scale", "0.97", "-integrator", "implicit", "-steps", "6",
            "-snes_max_it", "300", "-implicit_matrix", "aij"]
    frames = []
    for full in (False, True):
        if full:
            monkeypatch.setattr(potential, "reads_diagonal_blocks_only", lambda *a: False)
        out = tmp_path / f"run_{full}.h5"
        run_inprocess(free + pc, output=out, check=True)
        monkeypatch.undo()
        frames.append(petscdeform.load(str(out)).position)
    assert np.array_equal(frames[0], frames[1])


def test_ilu_on_two_ranks_fails_at_once_and_says_why(tmp_path):
    """-pc_type ilu has no parallel factorisation: the trust path stops at its first solve
    with PETSc's reason and the way out (it used to retry 100 shifts, 'DIVERGED_MAX_IT')."""
    proc = run(["-da_grid_x", "9", "-da_grid_y", "9", "-integrator", "implicit", "-steps", "2",
                "-ksp_type", "gmres", "-pc_type", "ilu", "-output", str(tmp_path / "ilu.h5")],
               nranks=2, cwd=tmp_path, check=False)
    assert proc.returncode == 3, proc.stderr
    line = [ln for ln in proc.stderr.splitlines() if ln.startswith("petscdeform: error")]
    assert len(line) == 1 and "PETSc error 92" in line[0] and "-pc_type bjacobi" in line[0], proc.stderr
    assert "DIVERGED_MAX_IT" not in line[0]
