"""-implicit_jacobian reuse on the implicit paths other than the SNES one (issue 14;
petscdeform/timestep/reuse.py): the potential path (the default trust region, also with
the barrier on a floor plane) and the TS integrator (alpha2, bdf2 at fixed dt) keep the
last Jacobian for a step's first Newton iteration while the step coefficient (TS: the
shift) is unchanged and the last step converged in one iteration of a fresh one.
In-process, serial, on the 1M-node benchmark's scene at 33 x 33 (h = 10, S = 148: one
Newton iteration per step, where keeping J pays).
"""
import os

import numpy as np
import pytest

from conftest import OPTIONS_DIR, PETSc, read_h5
from petscdeform.app import run_case

SCENE = ["-options_file", os.path.join(OPTIONS_DIR, "bench_1m.opts"), "-da_grid_x", "33", "-da_grid_y", "33",
         "-sheet_size", "320,320", "-quiet"]
FLOOR = ["-obstacle", "plane", "-obstacle_point", "0,-3,0", "-obstacle_normal", "0,1,0"]
PATHS = {
    "trust": ["-integrator", "implicit"],
    "barrier": ["-integrator", "implicit"] + FLOOR,
    "alpha2": ["-integrator", "ts", "-ts_type", "alpha2", "-ts_adapt_type", "none"],
    "bdf2": ["-integrator", "ts", "-ts_type", "bdf", "-ts_bdf_order", "2", "-ts_adapt_type", "none"],
}
TIGHT = ["-implicit_jacobian", "fresh", "-snes_rtol", "1e-12", "-snes_atol", "1e-300", "-ksp_rtol", "1e-12",
         "-ksp_atol", "1e-300"]
STEPS = 30


def final(tmp_path, name, extra, prepare=None, steps=STEPS):
    out = tmp_path / f"{name}.h5"
    tokens = SCENE + ["-steps", steps, "-output_every", steps] + extra
    stats = run_case(PETSc, [str(t) for t in tokens], output=str(out), prepare=prepare)
    assert stats.status == "ok", stats.status
    return stats, read_h5(out)["position"][-1]


def keep(seen, name):
    def prepare(sim):
        seen[name] = sim.integrator
    return prepare


@pytest.mark.parametrize("path", list(PATHS))
def test_reuse_stays_within_newtons_tolerance(tmp_path, path):
    """30 steps with the kept Jacobian (the default), a fresh one at every Newton
    iteration, and a tight solve (fresh, Newton to 1e-12 of |F_0|, Krylov rtol 1e-12)
    end within 1e-6 of the sheet's size of each other (test_implicit_cost.py's bound for
    the SNES path).  Without the barrier the kept J serves most steps; on the floor
    plane (the barrier's Hessian changing fast) the kept J takes the barrier's blocks at
    each iterate (potential.refresh), its membrane part lagged, and is assembled afresh
    after an iteration that cut |g| by less than LAGGED_CUT.
    Measured (distance from tight, kept / fresh; Newton iterations, kept / fresh): trust
    1.5e-7 / 2.6e-8, 36 / 30; barrier 67 / 57 iterations with 11 / 57 assemblies; alpha2
    1.0e-7 / 1.5e-8, 35 / 32; bdf2 1.4e-7 / 4.3e-11, 31 / 31."""
    seen = {}
    s_reuse, P_reuse = final(tmp_path, "reuse", PATHS[path], keep(seen, "reuse"))
    s_fresh, P_fresh = final(tmp_path, "fresh", PATHS[path] + ["-implicit_jacobian", "fresh"], keep(seen, "fresh"))
    _, P_tight = final(tmp_path, "tight", PATHS[path] + TIGHT)
    size = np.ptp(P_tight.reshape(-1, 3), axis=0).max()
    for P in (P_reuse, P_fresh):
        assert np.abs(P - P_tight).max() < 1e-6 * size, (path, np.abs(P - P_tight).max() / size)
    r, f = seen["reuse"], seen["fresh"]
    assert f.jacobian_reuses == 0 and f.jacobian_builds >= s_fresh.newton_its
    if path == "barrier":
        # on the floor plane the kept J's barrier blocks are refreshed at each iterate
        # (potential.refresh): few assemblies, a few more (lagged-membrane) iterations;
        # with this scene's point Jacobi the PC reads a matrix of its own, so the refreshed
        # operator is J + B (potential.BlockSum), J's values untouched
        assert getattr(r, "block_sum", None) is not None
        assert r.jacobian_builds <= s_fresh.newton_its / 3, (r.jacobian_builds, s_fresh.newton_its)
        assert s_reuse.newton_its <= 1.3 * s_fresh.newton_its, (s_reuse.newton_its, s_fresh.newton_its)
    else:
        assert r.jacobian_reuses >= STEPS / 2, (path, r.jacobian_builds, r.jacobian_reuses)
        assert r.jacobian_builds <= STEPS / 2
        assert s_reuse.newton_its <= 1.4 * s_fresh.newton_its


def test_a_kept_hessian_whose_step_fails_is_replaced_by_a_fresh_one(tmp_path):
    """Constructed failure on the potential path: before step 5's solve, which keeps the
    last H, H is negated (so its step is not a descent: the model test refuses it).  The
    iteration is made again with a fresh H at the same lambda, the run completes, and it
    ends within 1e-6 of the size of a run without the corruption."""
    seen = {}

    def corrupt(sim):
        integ = sim.integrator
        seen["integ"] = integ
        mz = integ.minimizer
        orig = mz.solve
        calls = {"n": 0, "tried": None, "reused": None}

        def solve(x):
            calls["n"] += 1
            if calls["n"] == 5:
                assert mz.reuse_first               # step 4 converged in one iteration
                integ.J.scale(-1.0)
                ok = orig(x)
                calls["tried"], calls["reused"] = mz.reuse_tried, mz.reused
                return ok
            return orig(x)
        mz.solve = solve
        seen["calls"] = calls
    _, P = final(tmp_path, "corrupt", PATHS["trust"], corrupt, steps=10)
    _, P_ok = final(tmp_path, "plain", PATHS["trust"], steps=10)
    c = seen["calls"]
    assert c["tried"] is True and c["reused"] is False, c     # tried, refused, assembled afresh
    size = np.ptp(P_ok.reshape(-1, 3), axis=0).max()
    assert np.abs(P - P_ok).max() < 1e-6 * size


@pytest.mark.parametrize("path", ["alpha2", "bdf2"])
def test_a_ts_step_that_fails_with_the_kept_jacobian_is_taken_again_fresh(tmp_path, path):
    """Constructed failure on the TS path: at step 5's first Jacobian evaluation, which
    keeps the last J, J is zeroed (the Krylov solve cannot converge, so the Newton solve
    fails and TSAdapt cuts dt).  The step is taken back and solved again at its dt with a
    fresh Jacobian at every iteration: the run completes with the same number of steps
    and ends within 1e-6 of the size of a run without the corruption."""
    seen = {}

    def corrupt(sim):
        integ = sim.integrator
        seen["integ"] = integ
        integ.ksp.setTolerances(max_it=50)          # the corrupted solve fails fast
        orig = integ._keep_jacobian
        calls = {"kept": 0, "done": False}

        def keep_jacobian(ts, key):
            kept = orig(ts, key)
            if kept:
                calls["kept"] += 1
                if integ.ts.getStepNumber() == 4 and not calls["done"]:
                    calls["done"] = True
                    integ.system.J.zeroEntries()
            return kept
        integ._keep_jacobian = keep_jacobian
        seen["calls"] = calls
    s, P = final(tmp_path, "corrupt", PATHS[path], corrupt, steps=10)
    s_ok, P_ok = final(tmp_path, "plain", PATHS[path], steps=10)
    integ = seen["integ"]
    assert seen["calls"]["done"] and integ.jacobian_retries == 1, (seen["calls"], integ.jacobian_retries)
    assert s.steps == s_ok.steps == 10
    size = np.ptp(P_ok.reshape(-1, 3), axis=0).max()
    assert np.abs(P - P_ok).max() < 1e-6 * size


def test_block_sum_is_the_matrix_with_the_blocks_added():
    """potential.BlockSum (the refreshed barrier Hessian's operator J + B, B block
    diagonal): its product, diagonal and shift equal those of J with B's blocks added
    to its diagonal blocks (MatAXPY), to roundoff, on a dof-3 DMDA matrix."""
    from petscdeform.solvers.jacobian import BlockDiagonal
    from petscdeform.timestep.potential import BlockSum
    da = PETSc.DMDA().create([9, 7], dof=3, stencil_width=1, setup=False)
    da.setFromOptions()
    da.setUp()
    J = da.createMatrix()
    rng = np.random.default_rng(3)
    x = da.createGlobalVec()
    J.setRandom()                       # (every preallocated entry, diagonal blocks included)
    J.assemble()
    B = BlockDiagonal(PETSc, J).twin()
    D = rng.standard_normal((B.n, 3, 3))
    B.add_diagonal(D)
    S = BlockSum(PETSc, J, B)
    ref = J.duplicate(copy=True)
    ref.axpy(1.0, B.A, structure=PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)
    x.setArray(rng.standard_normal(x.getLocalSize()))
    y, z = x.duplicate(), x.duplicate()
    for shift in (0.0, 2.5):
        if shift:
            S.mat.shift(shift)
            ref.shift(shift)
        S.mat.mult(x, y)
        ref.mult(x, z)
        scale = np.abs(z.getArray()).max()
        assert np.abs(y.getArray() - z.getArray()).max() <= 1e-13 * scale
        assert np.allclose(S.mat.getDiagonal().getArray(), ref.getDiagonal().getArray(), rtol=1e-14, atol=0)
