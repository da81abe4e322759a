"""Self-collision (-self_collision, docs/selfcontact.md), serial suite."""
import numpy as np
import pytest

from conftest import PETSc, check_exit_2, input_error, run
from selfcontact_scenes import COMMON, SCENES, check_frames, energy_recorder
from test_contact_integration import built, vec, gradient

# a 9 x 5 sheet in the xz plane, h = 0.125 x 0.25 -> d = 0.0625 by default
FOLD = ["-da_grid_x", "9", "-da_grid_y", "5", "-sheet_size", "1,1", "-sheet_plane", "xz", "-mass", "0.5",
        "-eta", "3", "-damping", "0.2", "-dt", "0.02", "-integrator", "implicit", "-self_collision",
        "-gravity", "0,0,0"]


def folded(sim, gap):
    """The sheet folded in the middle (x = 0.5) so that its right half lies `gap`
    above its left half, a little skewed so that every pair type occurs."""
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    x = R.copy()
    right = R[:, 0] > 0.5 + 1e-9
    x[right, 0] = 1.0 - R[right, 0] + 0.03 * R[right, 2]
    x[right, 1] = gap
    mid = np.isclose(R[:, 0], 0.5)
    x[mid, 1] = 0.5 * gap
    return x


def prepared(sim, x):
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    V = np.zeros_like(R)
    F = np.zeros_like(R)
    integ = sim.integrator
    integ.prepare(R, V, F, sim.cfg.dt)
    sc = sim.self_contact
    sc.begin_step(vec(sim, x), 0.0)
    return integ, sc


def test_gradient_and_hessian(tmp_path):
    """The barrier's gradient (in the minimizer's residual) against central differences of
    the potential; the operator's Hessian times a vector against differences of the
    gradient; the preconditioner's contact blocks are the per-pair PSD projection."""
    rng = np.random.default_rng(3)
    with built(FOLD, tmp_path / "f.h5") as sim:
        sc = sim.self_contact
        x = folded(sim, 0.6 * sc.d) + 0.002 * rng.uniform(-1, 1, (45, 3))
        integ, sc = prepared(sim, x)
        e = sc.energy(vec(sim, x))
        assert e > 0 and np.isfinite(e)
        assert sc.pairs_last[0] > 5 and sc.pairs_last[1] > 5, sc.pairs_last
        phi = lambda y: integ.potential(vec(sim, y))            # noqa: E731
        g = gradient(sim, x)
        eps = 1e-7
        fd = np.zeros_like(x)
        for i in range(x.shape[0]):
            for a in range(3):
                xp, xm = x.copy(), x.copy()
                xp[i, a] += eps
                xm[i, a] -= eps
                fd[i, a] = (phi(xp) - phi(xm)) / (2 * eps)
        err = np.abs(fd - g).max() / np.abs(g).max()
        assert err < 1e-6, err
        mz = integ.minimizer
        mz.assemble(vec(sim, x))
        assert mz.H.handle != integ.J.handle            # J + the contact blocks
        v = rng.normal(size=x.shape)
        Hv = sim.R.duplicate()
        mz.H.mult(vec(sim, v), Hv)
        Hv = Hv.getArray(readonly=True).reshape(-1, 3)
        h = 1e-6 / np.abs(v).max()
        fdH = (gradient(sim, x + h * v) - gradient(sim, x - h * v)) / (2 * h)
        errH = np.abs(fdH - Hv).max() / np.abs(Hv).max()
        assert errH < 1e-5, errH
        # the PC matrix minus J's positive part: the projected contact blocks, PSD and
        # not the exact ones (some pair Hessians are indefinite here)
        Pm = integ.min_ksp.getOperators()[1]
        dense = lambda A: A.convert("dense").getDenseArray().copy()     # noqa: E731
        Cp = dense(Pm) - dense(integ.min_pc_matrix)
        C = dense(mz.H) - dense(integ.J)
        w = np.linalg.eigvalsh(0.5 * (Cp + Cp.T))
        assert w.min() > -1e-9 * w.max(), (w.min(), w.max())
        assert np.linalg.eigvalsh(0.5 * (C + C.T)).min() < -1e-6 * w.max()
        assert np.abs(C - Cp).max() > 1e-6 * np.abs(C).max()


def test_contact_sum_is_the_axpy_sum(tmp_path):
    """One rank: the operator and the PC matrix that ContactSum sums in numpy (J + C,
    P + C_psd) have MatAXPY's pattern and values, entry by entry, on a new contact
    pattern and again on the kept one (the same matrices, new values)."""
    rng = np.random.default_rng(5)
    with built(FOLD, tmp_path / "f.h5") as sim:
        sc = sim.self_contact
        x = folded(sim, 0.6 * sc.d) + 0.002 * rng.uniform(-1, 1, (45, 3))
        integ, sc = prepared(sim, x)
        mz = integ.minimizer
        diff = PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN
        kept = None
        for y in (x, x + 1e-4 * rng.uniform(-1, 1, x.shape)):
            mz.assemble(vec(sim, y))
            H, Pm = integ.min_ksp.getOperators()
            assert H.getAttr("__csr__") is not None           # ContactSum's (on our arrays)
            if kept is not None:
                assert (H.handle, Pm.handle) == kept          # the kept pattern: the same matrices
            kept = (H.handle, Pm.handle)
            C, Cp, _ = sc.hessian_matrix(vec(sim, y))
            for A, B, S in ((integ.J, C, H), (integ.min_pc_matrix, Cp, Pm)):
                R = A.duplicate(copy=True)
                R.axpy(1.0, B, structure=diff)
                a, b = R.getValuesCSR(), S.getValuesCSR()
                R.destroy()
                for u, v in zip(a, b):
                    assert np.array_equal(u, v)
            C.destroy()
            if Cp.handle != C.handle:
                Cp.destroy()


def test_max_step_cuts_a_crossing_and_clears_near_misses(tmp_path):
    """The step bound (the one-shot bounds, then the iterative CCD): the folded sheet's
    upper half pushed through the lower one by twice its gap is cut before it reaches
    the lower half (and by the CCD, not only the motion allowance); pushed down by half
    its gap (close, never touching), slid sideways at its gap or moved with the lower
    half, the step is not cut; a common motion of the whole sheet leaves every pair to
    the one-shot bounds."""
    with built(FOLD, tmp_path / "f.h5") as sim:
        sc = sim.self_contact
        gap = 0.6 * sc.d
        x = folded(sim, gap)
        integ, sc = prepared(sim, x)
        upper = x[:, 1] > 0.75 * gap
        lower = x[:, 1] < 0.25 * gap
        assert upper.sum() >= 15 and lower.sum() >= 15

        def bound(p):
            return sc.max_step(vec(sim, x), vec(sim, p))

        down = np.zeros_like(x)
        down[upper, 1] = -2.0 * gap                        # reaches the lower half at s = 0.5
        t = bound(down)
        assert 0.0 < t < 0.5 and t < sc.limits[0], (t, sc.limits)
        assert np.all((x + t * down)[upper, 1] > 0.0)
        near = np.zeros_like(x)
        near[upper, 1] = -0.5 * gap
        assert bound(near) == 1.0
        slide = np.zeros_like(x)
        slide[upper, 2] = 0.2 * sc.d
        assert bound(slide) == 1.0
        common = np.tile([0.0, 0.3 * sc.d, 0.2 * sc.d], (x.shape[0], 1))
        assert bound(common) == 1.0 and sc.ccd_last == (0, 0)


# --------------------------------------------------------------------------
# the exclusion rule (docs/selfcontact.md)
def pairs_of(sc):
    """[(kind, natural node ids (k, 4), rec)] of the candidates of the last build."""
    return [(k, sc.nat[rec["idx"]], rec) for k, rec in (("pt", sc.pt), ("ee", sc.ee))]


def test_pairs_sharing_a_node_are_never_candidates(tmp_path):
    with built(FOLD, tmp_path / "f.h5") as sim:
        sc = sim.self_contact
        sc.delta = 0.5                      # every pair of the small sheet is a candidate
        sc.build(sim.R)
        total = 0
        for kind, nn, rec in pairs_of(sc):
            split = 1 if kind == "pt" else 2
            for a in range(split):
                for b in range(split, 4):
                    assert not np.any(nn[:, a] == nn[:, b])
            total += nn.shape[0]
        # 45 points x 64 triangles minus the ones sharing a node, and the edge pairs
        assert total > 2000


SPHERE = ["-scene", "sphere", "-da_grid_x", "12", "-da_grid_y", "7", "-sphere_radius", "0.5",
          "-integrator", "implicit", "-self_collision", "-gravity", "0,0,0", "-eta", "2"]


def test_sphere_poles_count_as_one_node(tmp_path):
    with built(SPHERE, tmp_path / "s.h5") as sim:          # the start check passes
        sc = sim.self_contact
        M, N = sim.grid.M, sim.grid.N
        topo = sc.topo
        assert np.all(topo.cid[:M] == 0) and np.all(topo.cid[(N - 1) * M:] == (N - 1) * M)
        sc.delta = 0.3
        sc.build(sim.R)
        for kind, nn, rec in pairs_of(sc):
            c = topo.cid[nn]
            split = 1 if kind == "pt" else 2
            for a in range(split):
                for b in range(split, 4):
                    assert not np.any(c[:, a] == c[:, b]), "a pair shares a pole"
        # the pairs near a pole that are closer than d at rest get no barrier
        near_pole = [(~rec["bar"]).sum() for _, _, rec in pairs_of(sc)]
        assert sum(near_pole) > 0


def test_open_seam_is_free_to_separate_then_counts(tmp_path):
    tokens = ["-scene", "cylinder", "-seam", "open", "-da_grid_x", "13", "-da_grid_y", "4",
              "-cylinder_radius", "0.5", "-cylinder_length", "0.6", "-integrator", "implicit",
              "-self_collision", "-gravity", "0,0,0"]
    with built(tokens, tmp_path / "c.h5") as sim:         # coincident columns: no InputError
        sc = sim.self_contact
        M = sim.grid.M
        sc.build(sim.R)
        seam = [rec["seam"] for _, _, rec in pairs_of(sc)]
        assert sum(s.sum() for s in seam) > 0, "the seam's pairs are found"
        for kind, nn, rec in pairs_of(sc):
            s = rec["seam"]
            assert not np.any(rec["bar"][s]) and not np.any(rec["ccd"][s])
            m = nn[s] % M
            assert np.all(np.any(m == M - 1, axis=1) | np.any(m == 0, axis=1))
        # open the seam by 3 d (column M-1 moves radially out): released
        R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
        m = np.arange(R.shape[0]) % M
        X = R.copy()
        X[m == M - 1, 0] += 3 * sc.d
        held = sc.held.size
        assert held > 0
        sc.begin_step(vec(sim, X), 0.0)
        assert sc.held.size == 0
        assert sc.energy(vec(sim, X)) == 0.0
        # now the seam's pairs count: column M-1 back within d/2 of column 0 costs energy
        Y = R.copy()
        Y[m == M - 1, 0] += 0.5 * sc.d
        sc.build(vec(sim, Y))
        assert sum(rec["seam"].sum() for _, _, rec in pairs_of(sc)) == 0
        assert sc.energy(vec(sim, Y)) > 0.0

def test_neighbours_closer_than_d_at_rest_get_no_barrier(tmp_path):
    # d = 0.12 > h1 h2 / |(h1, h2)| = 0.112: the diagonals of neighbouring quads are closer than d at rest
    with built(FOLD + ["-self_collision_distance", "0.12"], tmp_path / "f.h5") as sim:
        sc = sim.self_contact
        sc.build(sim.R)
        ee = sc.ee
        close = ~ee["bar"]
        nn = sc.nat[ee["idx"][close]]
        R = sc.topo.rest[nn]
        from petscdeform.model.proximity import edge_edge_distance
        d2 = edge_edge_distance(R[:, 0], R[:, 1], R[:, 2], R[:, 3], want="d2")[0]
        assert np.all(d2 < sc.d ** 2)
        # apart at rest: still in the CCD; touching at rest (the two diagonals of one
        # quad): left out of it too
        apart = d2 > 0
        assert apart.sum() > 0 and (~apart).sum() > 0
        assert np.all(ee["ccd"][close][apart]) and not np.any(ee["ccd"][close][~apart])
        assert sc.energy(sim.R) == 0.0


# --------------------------------------------------------------------------
# bad input: one line, exit 2
BASE = ["-da_grid_x", "6", "-da_grid_y", "5", "-steps", "1"]


@pytest.mark.parametrize("extra, names", [
    (["-self_collision"], ["-self_collision"]),                                         # semi-implicit
    (["-integrator", "implicit", "-self_collision", "-implicit_globalization", "snes"],
     ["-implicit_globalization"]),
    (["-integrator", "implicit", "-self_collision", "-xi", "0.01"], ["-self_collision"]),
    (["-integrator", "implicit", "-self_collision", "-wind", "1,0,0"], ["-self_collision"]),
    (["-integrator", "implicit", "-self_collision", "-self_collision_distance", "0"],
     ["-self_collision_distance"]),
    (["-integrator", "implicit", "-self_collision", "-self_collision_distance", "-0.1"],
     ["-self_collision_distance"]),
    (["-integrator", "implicit", "-self_collision_distance", "-1"], ["-self_collision_distance"]),
])
def test_bad_input(extra, names):
    input_error(BASE + extra, names)


def test_a_rest_shape_closer_than_d_says_where():
    # a torus whose hole is 0.02 wide: its inner equator's opposite sides (grid rings
    # apart) are closer than d = 0.05
    msg = input_error(["-scene", "torus", "-torus_radii", "1,0.99", "-da_grid_x", "16", "-da_grid_y", "8",
                       "-integrator", "implicit", "-self_collision", "-self_collision_distance", "0.05",
                       "-steps", "1"], ["-self_collision_distance"], contains=["distance"])
    assert "triangle" in msg or "edges" in msg


def test_bad_input_exits_2(tmp_path):
    proc = run(["-da_grid_x", "6", "-da_grid_y", "5", "-self_collision"], cwd=tmp_path, check=False)
    check_exit_2(proc, ["-self_collision"], cwd=tmp_path)


# --------------------------------------------------------------------------
# the scenes: no crossing in any frame, nothing inside the floor, energy not growing
@pytest.mark.parametrize("name", list(SCENES))
def test_scene(tmp_path, name):
    import petscdeform
    from petscdeform.app import run_case
    records = []
    out = tmp_path / f"{name}.h5"
    stats = run_case(PETSc, SCENES[name] + COMMON + ["-quiet"], output=str(out), prepare=energy_recorder(records))
    assert stats.status == "ok", stats.status
    check_frames(petscdeform.load(str(out)), records, name)


def test_three_ranks_match_one(tmp_path):
    """The folding sheet's first steps (pairs within d from step 2) on 3 ranks, through
    the real program, against the in-process serial run (2 ranks: tests/mpi)."""
    import petscdeform
    from conftest import size_of
    from petscdeform.app import run_case
    args = [a if a != "12" else "4" for a in SCENES["folds"]] + COMMON
    one, three = tmp_path / "one.h5", tmp_path / "three.h5"
    stats = run_case(PETSc, args + ["-quiet"], output=str(one))
    assert stats.status == "ok"
    run(args + ["-output", str(three)], nranks=3, cwd=tmp_path)
    a, b = petscdeform.load(str(one)), petscdeform.load(str(three))
    assert b.attrs["mpi_ranks"] == 3 and a.position.shape == b.position.shape
    err = float(np.abs(a.position - b.position).max()) / size_of(a.position)
    assert err <= 1e-6, f"3 ranks and 1 differ by {err:.3e} of the size"
    assert np.all(np.isfinite(b.fields["min_self_distance"]))
    assert b.fields["min_self_distance"].min() < float(b.attrs["self_collision_distance"])
