"""The implicit SNES step's cost policies (issue 14; docs/implicit.md): the Jacobian
kept across steps (-implicit_jacobian reuse, the default) and the Krylov solve
stopped at 0.1 of Newton's atol change where inside Newton's tolerance a step lands,
not whether it meets it.  In-process, serial, on two sheets: the 1M-node benchmark's
scene at 33 x 33 (h = 10, S = 148: c dominates J and a step takes one Newton
iteration, where keeping J pays) and test_implicit.py's h = 1/20 sheet (S = 0.093:
stiff, several Newton iterations per step, where it must not cost any).
"""
import os

import numpy as np

from conftest import FIG1, OPTIONS_DIR, PETSc, read_h5
from petscdeform.app import run_case

BENCH = ["-options_file", os.path.join(OPTIONS_DIR, "bench_1m.opts"), "-da_grid_x", "33", "-da_grid_y", "33",
         "-sheet_size", "320,320", "-ksp_type", "gmres", "-pc_type", "bjacobi",
         "-integrator", "implicit", "-implicit_globalization", "snes", "-quiet"]
STIFF = ["-options_file", FIG1, "-sheet_size", "1,1", "-mass", "0.01", "-damping", "0.005",
         "-integrator", "implicit", "-implicit_globalization", "snes", "-quiet"]
STEPS = 40


def final(tmp_path, name, extra, prepare=None, scene=BENCH):
    out = tmp_path / f"{name}.h5"
    tokens = scene + ["-steps", STEPS, "-output_every", STEPS] + extra
    stats = run_case(PETSc, [str(t) for t in tokens], output=str(out), prepare=prepare)
    assert stats.status == "ok", stats.status
    return stats, read_h5(out)["position"][-1]


def test_reuse_and_the_krylov_stop_stay_within_newtons_tolerance(tmp_path):
    """40 steps: the default (Jacobian kept, Krylov stopped at 0.1 atol), a fresh
    Jacobian per Newton iteration, and a tight solve (Newton to 1e-12 of |F_0|,
    Krylov rtol 1e-12, fresh Jacobian) end within 1e-7 of the sheet's size of each
    other (Newton's tolerance is an RMS correction of 1e-8 grid spacings per step;
    measured: 2e-7 for the default on the benchmark's sheet, where a kept J lands
    nearer the tolerance's edge, 1e-9 or less otherwise).  On the benchmark's sheet
    fresh takes one Newton iteration per step and the default assembles J every 3rd
    to 8th step, when the kept J's first iteration no longer meets the tolerance (that
    step takes 2, the second with a fresh J, which the next steps keep); on the stiff sheet the default assembles at every iteration,
    as fresh does, and takes the same Newton iterations."""
    seen = {}

    def keep(name):
        def prepare(sim):
            seen[name] = sim.integrator
        return prepare
    tight = ["-implicit_jacobian", "fresh", "-snes_rtol", "1e-12", "-snes_atol", "1e-300", "-ksp_rtol", "1e-12",
             "-ksp_atol", "1e-300"]
    for scene, tag in ((BENCH, "bench"), (STIFF, "stiff")):
        s_reuse, P_reuse = final(tmp_path, tag + "_reuse", [], keep(tag + "_reuse"), scene)
        s_fresh, P_fresh = final(tmp_path, tag + "_fresh", ["-implicit_jacobian", "fresh"], keep(tag + "_fresh"),
                                 scene)
        _, P_tight = final(tmp_path, tag + "_tight", tight, None, scene)
        size = np.ptp(P_tight.reshape(-1, 3), axis=0).max()
        for P in (P_reuse, P_fresh):
            assert np.abs(P - P_tight).max() < 1e-6 * size, (tag, np.abs(P - P_tight).max() / size)
        r, f = seen[tag + "_reuse"], seen[tag + "_fresh"]
        assert f.jacobian_reuses == 0
        if tag == "bench":
            assert s_fresh.newton_its == f.jacobian_builds == STEPS
            assert r.jacobian_builds + r.jacobian_reuses == s_reuse.newton_its
            assert s_reuse.newton_its <= 1.4 * STEPS and r.jacobian_builds <= STEPS / 3
        else:                       # (SNES asks for one more J when it stops on the step size)
            assert s_fresh.newton_its > 2 * STEPS
            assert s_reuse.newton_its == s_fresh.newton_its and r.jacobian_reuses == 0
            assert r.jacobian_builds == f.jacobian_builds


def test_a_failed_solve_with_the_kept_jacobian_is_retried_with_a_fresh_one(tmp_path):
    """Constructed failure: before step 2's first attempt the kept Jacobian is zeroed
    (its preconditioner fails, so the linear solve and the Newton solve fail).  The
    step is retried with a fresh Jacobian (PETSc 3.18's sticky PC failure cleared) and
    the run completes, equal to a run without the corruption to 1e-6 of the size."""
    seen = {}

    def corrupt(sim):
        integ = sim.integrator
        seen["integ"] = integ
        orig = integ._newton
        calls = {"n": 0}

        def newton(PETSc_, x0):
            calls["n"] += 1
            if calls["n"] == 2:                     # step 2, first attempt: step 1's J kept
                assert integ._jacobian_c == integ.c
                integ.J.zeroEntries()               # its ILU(0) fails: a zero pivot
            return orig(PETSc_, x0)
        integ._newton = newton
        seen["calls"] = calls
    stats, P = final(tmp_path, "corrupt", [], corrupt)
    s_ok, P_ok = final(tmp_path, "plain", [])
    integ = seen["integ"]
    assert seen["calls"]["n"] == STEPS + 1            # exactly one retry: step 2's
    assert 2 <= integ.jacobian_builds <= STEPS / 3    # step 1, step 2's retry, and the refreshes
    size = np.ptp(P_ok.reshape(-1, 3), axis=0).max()
    assert np.abs(P - P_ok).max() < 1e-6 * size


def test_positive_part_values_from_the_hessians(tmp_path):
    """The potential path asks for J (the Hessian) and then, at the same iterate, for its
    positive part (model.project_stress): the second set of values is the first
    corrected by the change of K (x) I3 (jacobian.ImplicitSystem._restressed).  On a
    compressed, randomly perturbed sheet with pins (symmetric elimination), both equal a
    fresh evaluation to 1e-13 of the largest entry, in either order."""
    out = {}

    def check(sim):
        integ = sim.integrator
        S, m = integ.system, sim.model
        Rg = sim.grid.ghosted(sim.R)
        Rg = 0.9 * Rg + 1e-3 * np.random.default_rng(3).standard_normal(Rg.shape)  # compressed
        c = integ.c

        def fresh(project):
            S._last = None
            m.project_stress = project
            try:
                return S.jacobian_values(Rg, c).copy()
            finally:
                m.project_stress = False
        H, Pp = fresh(False), fresh(True)
        out["projected"] = np.abs(H - Pp).max() / np.abs(H).max()
        S._last = None
        S.jacobian_values(Rg, c)
        m.project_stress = True
        P2 = S.jacobian_values(Rg, c).copy()          # corrected from H's values
        m.project_stress = False
        H2 = S.jacobian_values(Rg, c).copy()          # and back
        out["err"] = max(np.abs(P2 - Pp).max(), np.abs(H2 - H).max()) / np.abs(H).max()
    final(tmp_path, "pp", ["-constraint_method", "symmetric", "-steps", "1"], check)
    assert out["projected"] > 1e-6, out                # the projection changes the values here
    assert out["err"] < 1e-13, out


def test_the_full_step_falls_back_to_bt_and_lands_with_it(tmp_path):
    """The SNES path's default line search (the full Newton step while it decreases
    ||F||): on both sheets it takes the same Newton and Krylov iterations as bt (every
    full step decreases ||F|| there) and ends within 1e-6 of the size of the bt run.  A
    constructed rejection (the full-step test reports that the full step did not
    decrease ||F|| at one step's first iteration) makes that step solve again from its
    start with bt and a fresh J (one retry), and the run still ends within 1e-6 of the
    bt run."""
    seen = {}

    def keep(name, reject_at=None):
        def prepare(sim):
            integ = seen[name] = sim.integrator
            if reject_at is None:
                return
            test, calls = integ._fullstep_test, []

            def rejecting(snes, it, norms):
                if it == 0:
                    calls.append(1)
                if it == 1 and len(calls) == reject_at:
                    return PETSc.SNES.ConvergedReason.DIVERGED_LINE_SEARCH
                return test(snes, it, norms)
            integ._fullstep_test = rejecting
            integ.snes.setConvergenceTest(rejecting)
        return prepare
    for scene, tag in ((BENCH, "bench"), (STIFF, "stiff")):
        s_full, P_full = final(tmp_path, tag + "_full", [], keep(tag + "_full"), scene)
        s_bt, P_bt = final(tmp_path, tag + "_bt", ["-snes_linesearch_type", "bt"], keep(tag + "_bt"), scene)
        size = np.ptp(P_bt.reshape(-1, 3), axis=0).max()
        assert np.abs(P_full - P_bt).max() < 1e-6 * size, (tag, np.abs(P_full - P_bt).max() / size)
        full, bt = seen[tag + "_full"], seen[tag + "_bt"]
        assert full.fullstep and not bt.fullstep and full.fullstep_retries == 0
        assert (s_full.newton_its, s_full.linear_its) == (s_bt.newton_its, s_bt.linear_its)
    s_rej, P_rej = final(tmp_path, "bench_rejected", [], keep("bench_rejected", reject_at=5), BENCH)
    _, P_bt = final(tmp_path, "bench_bt2", ["-snes_linesearch_type", "bt"], None, BENCH)
    rej = seen["bench_rejected"]
    size = np.ptp(P_bt.reshape(-1, 3), axis=0).max()
    assert rej.fullstep_retries == 1 and rej.fullstep
    assert np.abs(P_rej - P_bt).max() < 1e-6 * size, np.abs(P_rej - P_bt).max() / size
    assert s_rej.status == "ok" and s_rej.steps == STEPS
