"""-integrator ts (petscdeform/timestep/ts.py, docs/ts.md) through the real program.

The reference is the semi-discrete model itself, mu r'' + gamma r' + K(r) r = f with
the pins fixed, integrated by scipy's DOP853 (an explicit Runge-Kutta method of
order 8) at rtol = atol = 1e-12, with the program's own elastic force
(ImplicitSystem.elastic_force of the scene the program builds): no TS, no Newton,
no Jacobian.  The scene: a 7 x 6 sheet (1 x 1, xz plane) pinned at its two far
corners, falling for 0.6 s under gravity (mu 1, gamma 0.2, eta 0.3; the sheet
stretches by half, so the step is truly nonlinear).  Errors are the largest node
distance at t = 0.6 (the sheet's size is ~1.2).
"""
import os

import numpy as np
import pytest

from conftest import PETSc, check_exit_2, input_error, read_h5, run, run_inprocess

SCENE = ["-da_grid_x", "7", "-da_grid_y", "6", "-sheet_plane", "xz", "-pin", "0,-1,-1,-1",
         "-mass", "1", "-damping", "0.2", "-eta", "0.3"]
LU = ["-ksp_type", "preonly", "-pc_type", "lu"]
T = 0.6


def reference(scene, t_final, max_step=np.inf):
    """(positions (N, M, 3) at t_final, the program's Simulation data) from DOP853."""
    import shutil
    import tempfile
    from scipy.integrate import solve_ivp
    from petscdeform.app import build
    opts = PETSc.Options()
    scratch = tempfile.mkdtemp(prefix="ts_reference_")      # the Simulation's (empty) results file
    pairs = list(zip(scene[0::2], scene[1::2])) + [("-integrator", "ts"), ("-quiet", ""),
                                                   ("-output", os.path.join(scratch, "unused.h5"))]
    for k, v in pairs:
        opts.setValue(k[1:], v)
    try:
        sim = build(PETSc, "unused.h5")
    finally:
        for k, _ in pairs:
            opts.delValue(k[1:])
        shutil.rmtree(scratch, ignore_errors=True)
    system, grid = sim.integrator.system, sim.grid
    N, M = grid.N, grid.M
    work = grid.da.createGlobalVec()

    def ghosted(R):           # periodic directions have ghost nodes even on one rank
        work.setArray(R.reshape(-1))
        return grid.ghosted(work)

    f = sim.forces.gravity
    p = sim.pins.owned_mask.reshape(-1)
    mu, gamma = sim.cfg.mass, sim.cfg.damping
    R0 = sim.R.getArray().reshape(-1, 3).copy()
    n = R0.size
    obstacle, owned, wind = sim.obstacle, system.owned, sim.integrator.wind
    barrier = sim.barrier                  # -contact barrier: its force -grad B(r) replaces the paper's
    if barrier is not None:
        obstacle = None

    def rhs(t, y):
        R, V = y[:n].reshape(-1, 3), y[n:].reshape(-1, 3)
        Rg = ghosted(R)
        F = f
        if obstacle is not None or wind is not None:
            nrm = sim.model.ops.normal(Rg)[owned].reshape(-1, 3)
            if obstacle is not None:       # the paper's force (eq. 26) at r
                F = F + obstacle.force_and_clearance(R, nrm)[0]
            if wind is not None:           # the wind's c ((w - v) . n) n
                F = F + wind.force(nrm, V)
        if barrier is not None:
            F = F - barrier.gradient(R)
        A = (F - gamma * V - system.elastic_force(Rg)) / mu
        A[p] = 0.0
        V = V.copy()
        V[p] = 0.0
        return np.concatenate([V.ravel(), A.ravel()])

    sol = solve_ivp(rhs, (0.0, t_final), np.concatenate([R0.ravel(), np.zeros(n)]), method="DOP853",
                    rtol=1e-12, atol=1e-12, max_step=max_step)
    assert sol.success, sol.message
    work.destroy()
    sim.destroy()
    return sol.y[:n, -1].reshape(N, M, 3)


@pytest.fixture(scope="module")
def ref():
    return reference(SCENE, T)


def final_error(tokens, ref, tmp_path, name="c.h5"):
    stats = run_inprocess(SCENE + ["-integrator", "ts", "-t_final", str(T), "-output_every", "100000"] + tokens,
                          output=tmp_path / name, check=True)
    d = read_h5(tmp_path / name)
    return float(np.abs(d["position"][-1] - ref).max()), stats, d


@pytest.mark.parametrize("ts, dts, order", [
    (["-ts_type", "alpha2"], (0.01, 0.005, 0.0025), 1.8),
    # PETSc 3.18's TSALPHA2 starts from an acceleration of two backward Euler half steps;
    # with rho < 1 that makes it first order (docs/ts.md: also on x'' = -x - x^3 with TSSolve)
    (["-ts_type", "alpha2", "-ts_alpha_radius", "0.5"], (0.01, 0.005, 0.0025), 0.9),
    (["-ts_type", "bdf", "-ts_bdf_order", "2"], (0.01, 0.005, 0.0025), 1.8),
    (["-ts_type", "theta", "-ts_theta_theta", "0.5"], (0.01, 0.005, 0.0025), 1.8),
    (["-ts_type", "cn"], (0.01, 0.005, 0.0025), 1.8),
    (["-ts_type", "beuler"], (0.005, 0.0025, 0.00125), 0.9),
], ids=["alpha2", "alpha2-rho0.5", "bdf2", "midpoint", "cn", "beuler"])
def test_order_against_an_independent_reference(ref, tmp_path, ts, dts, order):
    """Fixed dt (-ts_adapt_type none), three dt halvings: the observed order of the
    final-time error over the last halving is at least 1.8 for the second-order
    methods (measured 1.9-2.0) and 0.9 for backward Euler (measured 0.91-0.95,
    first order), and the errors fall monotonically."""
    errs = []
    for dt in dts:
        e, stats, d = final_error(ts + ["-ts_adapt_type", "none", "-dt", str(dt)], ref, tmp_path)
        assert stats.steps == round(T / dt) and d["time"][-1] == T
        errs.append(e)
    observed = np.log2(errs[1] / errs[2])
    assert errs[0] > errs[1] > errs[2], errs
    assert observed >= order, f"observed order {observed:.3f} (errors {errs})"


def test_beuler_is_the_newton_integrator_without_damping(tmp_path):
    """With gamma = 0 the Newton integrator's step (docs/model.md section 5) is
    backward Euler on (r, v): TSBEULER gives the same positions and velocities to
    1e-10 when both Newton solves are converged to roundoff (measured 4e-14).
    (With damping they differ: the Newton integrator averages gamma (V_t + V_t+dt)/2.)"""
    scene = [s if s != "0.2" else "0" for s in SCENE] + ["-dt", "0.01", "-steps", "30"] + LU + \
        ["-snes_rtol", "1e-14", "-snes_atol", "1e-13", "-snes_stol", "1e-16"]
    run_inprocess(scene + ["-integrator", "ts", "-ts_type", "beuler", "-ts_adapt_type", "none"],
                  output=tmp_path / "ts.h5", check=True)
    run_inprocess(scene + ["-integrator", "implicit", "-implicit_globalization", "snes"],
                  output=tmp_path / "newton.h5", check=True)
    a, b = read_h5(tmp_path / "ts.h5"), read_h5(tmp_path / "newton.h5")
    assert a["position"].shape == b["position"].shape
    assert np.abs(a["position"] - b["position"]).max() < 1e-10
    assert np.abs(a["velocity"] - b["velocity"]).max() < 1e-10


@pytest.mark.parametrize("ts_type", ["alpha2", "cn"])
def test_error_follows_the_tolerance(ref, tmp_path, ts_type):
    """-ts_adapt_type basic (the default): -ts_rtol = -ts_atol 1e-2 and 1e-4; the
    final-time error falls by at least 30x (measured ~100x: error/tol 0.7-0.9 for
    both), the run lands on t_final to 1e-12, /dt records the steps taken (they
    sum to t_final; every frame written at 1e-2) and the step count grows with
    the tolerance.  (bdf2 and beuler follow it with -ts_error_per unit_step, their
    default: test_error_per_unit_step_follows_the_tolerance; docs/ts.md.)"""
    out = {}
    for tol, every in ((1e-2, "1"), (1e-4, "100000")):
        e, stats, d = final_error(["-ts_type", ts_type, "-ts_rtol", str(tol), "-ts_atol", str(tol),
                                   "-dt", "0.01", "-output_every", every], ref, tmp_path)
        assert abs(d["time"][-1] - T) <= 1e-12
        assert d["attrs"]["rejected_steps"] == stats.rejected_steps
        if every == "1":
            assert len(d["time"]) == stats.steps + 1
            assert abs(d["dt"][1:].sum() - T) <= 1e-12
            assert np.allclose(np.diff(d["time"]), d["dt"][1:], rtol=1e-9, atol=1e-15)
            assert len(set(np.round(d["dt"][1:], 12))) > 3          # TSAdapt varies it
        out[tol] = (e, stats.steps)
    (e2, n2), (e4, n4) = out[1e-2], out[1e-4]
    assert e2 / e4 >= 30, f"error {e2:.3g} at 1e-2, {e4:.3g} at 1e-4"
    assert e4 < 1e-3 and n4 > 3 * n2


def test_blowup_check_rejects_and_retries_smaller(tmp_path):
    """A constructed case: theta = 0.3 is unstable for the stiff, overdamped modes
    of a stiff sheet (eta 30, gamma 200: eigenvalues down to about -200/s) when
    dt |lambda| > 5, so at dt = 0.1 the stiffest mode grows by ~1.9x a step and
    an edge reaches 1.4x its rest length at t = 1 (the true stretch is 1.02).
    With -max_stretch 1.2 the step that crosses it is rejected through the check,
    rolled back (TSRollBack) and retried at dt/2, again, and then taken at 0.025:
    the run completes with 2 rejected steps, no frame above 1.2."""
    scene = ["-da_grid_x", "7", "-da_grid_y", "6", "-sheet_plane", "xz", "-pin", "0,-1,-1,-1", "-mass", "1",
             "-damping", "200", "-eta", "30", "-integrator", "ts", "-ts_type", "theta", "-ts_theta_theta", "0.3",
             "-ts_adapt_type", "none", "-dt", "0.1", "-t_final", "1"] + LU

    def stretch(pos):
        e1 = np.linalg.norm(np.diff(pos, axis=2), axis=-1).max(axis=(1, 2)) * 6
        e2 = np.linalg.norm(np.diff(pos, axis=1), axis=-1).max(axis=(1, 2)) * 5
        return np.maximum(e1, e2)

    free = run_inprocess(scene, output=tmp_path / "free.h5", check=True)
    d = read_h5(tmp_path / "free.h5")
    assert free.rejected_steps == 0 and stretch(d["position"]).max() > 1.3
    stats = run_inprocess(scene + ["-max_stretch", "1.2"], output=tmp_path / "checked.h5", check=True)
    d = read_h5(tmp_path / "checked.h5")
    assert stats.rejected_steps >= 1 and d["attrs"]["rejected_steps"] == stats.rejected_steps
    assert d["dt"].min() < 0.1 and d["time"][-1] == 1.0
    assert stretch(d["position"]).max() <= 1.2


def test_tolerance_unreachable_above_dt_min_fails(tmp_path):
    """-ts_rtol 1e-12 with -ts_adapt_dt_min 1e-3: TSAdapt would need far smaller
    steps; the run stops with exit 3 and a message naming -ts_adapt_dt_min, and
    the frames written before stay finite and readable."""
    proc = run(SCENE + ["-integrator", "ts", "-ts_rtol", "1e-12", "-ts_atol", "1e-12", "-ts_adapt_dt_min", "1e-3",
                        "-t_final", "0.3", "-output", "f.h5"], cwd=tmp_path, check=False)
    assert proc.returncode == 3, proc.stderr
    assert "-ts_adapt_dt_min" in proc.stderr and "Traceback" not in proc.stderr
    d = read_h5(tmp_path / "f.h5")
    assert d["attrs"]["status"].startswith("failed") and np.isfinite(d["position"]).all()


@pytest.mark.parametrize("ts", [["-ts_type", "alpha2"], ["-ts_type", "cn"], ["-ts_type", "beuler"]],
                         ids=["alpha2", "cn", "beuler"])
def test_restart_equals_uninterrupted(tmp_path, ts):
    """Fixed dt: 0.3 s, then -restart to 0.6 s appending to the same file, equals
    0.6 s in one go to 1e-12: the state of these methods is (r, v) only (alpha2
    with rho = 1 is the trapezoidal rule: its acceleration drops out of the step).
    docs/ts.md says what restart does for bdf, alpha2 with rho < 1 and error control."""
    base = SCENE + LU + ["-integrator", "ts", "-ts_adapt_type", "none", "-dt", "0.01", "-output_every", "10"] + ts
    run_inprocess(base + ["-t_final", "0.6"], output=tmp_path / "u.h5", check=True)
    run_inprocess(base + ["-t_final", "0.3"], output=tmp_path / "r.h5", check=True)
    run_inprocess(base + ["-t_final", "0.6", "-restart", str(tmp_path / "r.h5")], output=tmp_path / "r.h5",
                  check=True)
    u, r = read_h5(tmp_path / "u.h5"), read_h5(tmp_path / "r.h5")
    assert np.allclose(u["time"], r["time"], rtol=0, atol=1e-12)
    assert np.abs(u["position"] - r["position"]).max() < 1e-12
    assert np.abs(u["velocity"] - r["velocity"]).max() < 1e-10


def test_moving_pins_hold_exactly(tmp_path):
    """-pin_velocity: the pinned nodes are exactly on their paths (start + v t)
    at every frame, and their velocity is v, for a first- and a second-order form."""
    for ts in ("alpha2", "bdf"):
        run_inprocess(SCENE + ["-integrator", "ts", "-ts_type", ts, "-pin_velocity", "0.5,0,0", "-dt", "0.01",
                               "-t_final", "0.2", "-output_every", "5"], output=tmp_path / "m.h5", check=True)
        d = read_h5(tmp_path / "m.h5")
        p0 = d["position"][0, -1, 0]
        for k, t in enumerate(d["time"]):
            assert np.array_equal(d["position"][k, -1, 0], p0 + np.array([0.5, 0, 0]) * t)
        assert np.array_equal(d["velocity"][1:, -1, 0], np.broadcast_to([0.5, 0, 0], d["velocity"][1:, -1, 0].shape))


@pytest.mark.parametrize("extra", [["-scene", "cylinder", "-seam", "open", "-beta", "0.001", "-pin", "0,0,0,-1"],
                                   ["-scene", "cylinder", "-xi", "0.002", "-pin", "0,0,0,-1", "-constraint_method",
                                    "celniker"],
                                   ["-scene", "torus", "-pin", "0,0", "-constraint_method", "symmetric"]],
                         ids=["beta-open-seam", "xi-welded-celniker", "torus-symmetric"])
def test_bending_seams_and_pin_methods_converge(tmp_path, extra):
    """beta, xi, seams and the three pin methods through the TS: alpha2 at dt and
    dt/2 against the DOP853 reference of the same scene (12 x 6 nodes, 0.2 s):
    the error falls at second order (>= 1.8; measured 2.0 on the torus)."""
    scene = ["-da_grid_x", "12", "-da_grid_y", "6", "-mass", "1", "-damping", "0.1", "-eta", "1"] + extra
    exact = reference(scene, 0.2)
    errs = []
    for dt in (0.02, 0.01):
        run_inprocess(scene + ["-integrator", "ts", "-ts_type", "alpha2", "-ts_adapt_type", "none", "-dt", str(dt),
                               "-t_final", "0.2", "-output_every", "1000"], output=tmp_path / "b.h5", check=True)
        errs.append(float(np.abs(read_h5(tmp_path / "b.h5")["position"][-1] - exact).max()))
    assert np.log2(errs[0] / errs[1]) >= 1.8, errs


def test_obstacle_force_in_the_residual(tmp_path):
    """The paper's contact force (eq. 26) is part of the TS residual (with its
    dependence on the clearance in the Jacobian): a 7 x 7 sheet, pinned at two
    near corners, falls onto a sphere (eps 0.02, strength 2) and rests on it;
    alpha2 and bdf2 at dt 0.01 and 0.005 against the DOP853 reference with the
    same force converge at second order (measured 1.99, 2.05)."""
    scene = ["-da_grid_x", "7", "-da_grid_y", "7", "-sheet_plane", "xz", "-mass", "1", "-damping", "0.2", "-eta", "1",
             "-obstacle", "sphere", "-obstacle_center", "0.5,-0.3,0.5", "-obstacle_radius", "0.25",
             "-obstacle_epsilon", "0.02", "-obstacle_strength", "2", "-pin", "0,0,-1,0", "-contact", "paper"]
    exact = reference(scene, 0.4)
    for ts in ("alpha2", "bdf"):
        errs = []
        for dt in (0.01, 0.005):
            run_inprocess(scene + ["-integrator", "ts", "-ts_type", ts, "-ts_adapt_type", "none", "-dt", str(dt),
                                   "-t_final", "0.4", "-output_every", "1000"], output=tmp_path / "o.h5")
            d = read_h5(tmp_path / "o.h5")
            assert d["min_clearance"][-1] < 0.05          # it did reach the sphere
            errs.append(float(np.abs(d["position"][-1] - exact).max()))
        assert np.log2(errs[0] / errs[1]) >= 1.8, (ts, errs)


def test_wind_in_the_residual(tmp_path):
    """-wind: the drag c ((w - v) . n) n is part of the TS residual with its exact
    Jacobian (the Newton integrator's wind blocks with v the TS's velocity, and in
    the first-order form the v-block c n n^T kept in the elimination of v): a
    hanging sheet in a side wind, alpha2 and cn at dt 0.01, 0.005 against DOP853
    with the same force: second order."""
    scene = SCENE + ["-wind", "0,0,3", "-wind_drag", "0.5"]
    exact = reference(scene, 0.4)
    for ts in ("alpha2", "cn"):
        errs = []
        for dt in (0.01, 0.005):
            run_inprocess(scene + ["-integrator", "ts", "-ts_type", ts, "-ts_adapt_type", "none", "-dt", str(dt),
                                   "-t_final", "0.4", "-output_every", "1000"], output=tmp_path / "w.h5", check=True)
            errs.append(float(np.abs(read_h5(tmp_path / "w.h5")["position"][-1] - exact).max()))
        assert np.log2(errs[0] / errs[1]) >= 1.8, (ts, errs)


def _built(tokens, tmp_path):
    from petscdeform.app import build
    opts = PETSc.Options()
    pairs = list(zip(tokens[0::2], tokens[1::2])) + [("-quiet", ""), ("-output", str(tmp_path / "fd.h5"))]
    for k, v in pairs:
        opts.setValue(k[1:], v)
    try:
        return build(PETSc, "fd.h5")
    finally:
        for k, _ in pairs:
            opts.delValue(k[1:])


@pytest.mark.parametrize("ts", ["alpha2", "cn"])
@pytest.mark.parametrize("extra", [["-wind", "0,0,3", "-wind_drag", "0.5"], ["-xi", "0.01", "-constraint_method",
                                                                            "celniker"],
                                   # -contact barrier (the ts default): the sphere's exact Hessian blocks,
                                   # most nodes within d
                                   ["-obstacle", "sphere", "-obstacle_center", "0.5,-0.6,0.5", "-obstacle_radius",
                                    "0.5", "-contact_distance", "0.3", "-contact_stiffness", "50"]],
                         ids=["wind", "xi", "barrier"])
def test_jacobians_match_finite_differences(tmp_path, ts, extra):
    """The TS's Jacobian (second-order form: J; first-order form: the 6N shell)
    applied to a random vector against central differences of its residual at a
    perturbed state with random velocities and accelerations, the shifts of a
    step: dF/du + s dF/du' (+ s^2 dF/du'' for alpha2), free nodes perturbed:
    1e-8 relative (measured 1e-11 to 5e-10); and the first-order form's
    preconditioner inverts its shell (measured 4e-11)."""
    sim = _built(["-da_grid_x", "7", "-da_grid_y", "6", "-sheet_plane", "xz", "-pin", "0,-1,-1,-1",
                  "-integrator", "ts", "-ts_type", ts, "-damping", "0.3"] + extra, tmp_path)
    try:
        integ = sim.integrator
        rng = np.random.default_rng(1)
        R0 = sim.R.getArray().reshape(-1, 3).copy()
        integ.pin_pos = R0[integ._pin_nodes]      # (the pinned rows, as load() sets them)
        R = R0 + 0.02 * rng.standard_normal(R0.shape)
        sv, sa, h = 40.0, 1600.0, 1e-6
        # symmetric and celniker pins drop the free rows' pinned columns (exact while
        # the pins' updates are 0, docs/implicit.md): perturb the free nodes only
        pinned = integ.pinned
        if ts == "alpha2":
            da = integ.grid.da
            x, xd, xdd, f, ev, Je = [da.createGlobalVec() for _ in range(6)]
            V, A, e = (rng.standard_normal(R0.shape) for _ in range(3))
            e[pinned] = 0.0

            def F(Rx, Vx, Ax):
                x.setArray(Rx.ravel())
                xd.setArray(Vx.ravel())
                xdd.setArray(Ax.ravel())
                integ._i2function(None, 0.0, x, xd, xdd, f)
                return f.getArray().copy()
            x.setArray(R.ravel())
            xd.setArray(V.ravel())
            xdd.setArray(A.ravel())
            integ._i2jacobian(None, 0.0, x, xd, xdd, sv, sa, integ.system.J, integ.system.J)
            ev.setArray(e.ravel())
            integ.system.J.mult(ev, Je)
            fd = (F(R + h * e, V + sv * h * e, A + sa * h * e) - F(R - h * e, V - sv * h * e, A - sa * h * e)) / (2 * h)
        else:
            from petscdeform.timestep.ts import _SchurPC
            u, ud, f, ev, Je, y = [integ.U.duplicate() for _ in range(6)]
            n3 = R0.size
            e = rng.standard_normal(2 * n3)
            e[:n3].reshape(-1, 3)[pinned] = 0.0
            u0 = np.concatenate([R.ravel(), rng.standard_normal(n3)])
            ud0 = rng.standard_normal(2 * n3)

            def F(uu, uud):
                u.setArray(uu)
                ud.setArray(uud)
                integ._ifunction(None, 0.0, u, ud, f)
                return f.getArray().copy()
            u.setArray(u0)
            ud.setArray(ud0)
            integ._ijacobian(None, 0.0, u, ud, sv, integ.J6, integ.J6)
            ev.setArray(e)
            integ.J6.mult(ev, Je)
            fd = (F(u0 + h * e, ud0 + sv * h * e) - F(u0 - h * e, ud0 - sv * h * e)) / (2 * h)
            integ.ksp.setTolerances(rtol=1e-12)
            _SchurPC(integ).apply(None, Je, y)
            assert np.abs(y.getArray() - e).max() < 1e-8 * np.abs(e).max()
        assert np.abs(Je.getArray() - fd).max() < 1e-8 * np.abs(fd).max()
    finally:
        sim.destroy()


def test_bad_input(tmp_path):
    """One line, exit 2, naming the option: unknown -ts_type, an explicit one,
    -ts_rtol <= 0, -ts_* without -integrator ts, -adapt/-dt_min with it, an obstacle."""
    proc = run(["-integrator", "ts", "-ts_type", "rk"], cwd=tmp_path, check=False)
    check_exit_2(proc, names=["-ts_type"], contains=["not supported", "explicit"], cwd=tmp_path)
    input_error(["-integrator", "ts", "-ts_type", "nope"], names=["-ts_type"], contains=["alpha2, bdf"])
    input_error(["-integrator", "ts", "-ts_type", "euler"], names=["-ts_type"], contains=["not supported"])
    input_error(["-integrator", "ts", "-ts_rtol", "0"], names=["-ts_rtol"], contains=["> 0"])
    input_error(["-integrator", "ts", "-ts_rtol", "-1e-3"], names=["-ts_rtol"])
    input_error(["-ts_rtol", "1e-3"], names=["-ts_rtol", "-integrator"])
    input_error(["-integrator", "implicit", "-ts_type", "bdf"], names=["-ts_type"])
    input_error(["-integrator", "ts", "-ts_type", "bdf", "-ts_theta_theta", "0.5"], names=["-ts_theta_theta"])
    input_error(["-integrator", "ts", "-adapt"], names=["-adapt"], contains=["-ts_adapt_type"])
    input_error(["-integrator", "ts", "-dt_min", "1e-3"], names=["-dt_min"])
    input_error(["-integrator", "ts", "-ts_error_per", "foo"], names=["-ts_error_per"], contains=["unit_step"])
    input_error(["-ts_error_per", "step"], names=["-ts_error_per", "-integrator"])
    input_error(["-integrator", "ts", "-obstacle", "sphere", "-adapt_contact"], names=["-adapt_contact"])


def _killed_copy(src, dst, frames):
    """dst: src cut to its first `frames` frames, as a run killed there leaves it."""
    import shutil
    import h5py
    shutil.copy(src, dst)
    with h5py.File(dst, "r+") as f:
        f.attrs["frames"] = frames
        f.attrs["status"] = "running"


@pytest.mark.parametrize("ts", [["-ts_type", "cn"], ["-ts_type", "alpha2"], ["-ts_type", "bdf"],
                                ["-ts_type", "bdf", "-ts_adapt_type", "none"]],
                         ids=["cn-adapt", "alpha2-adapt", "bdf2-adapt", "bdf2-fixed"])
def test_restart_replays_the_history(tmp_path, ts):
    """-restart of a run killed at frame k of an error-controlled (or bdf) run written
    every step: the TS replays the stored steps before the frame (TSBDF's history,
    the previous state of TSTHETA's and TSALPHA2's error estimates), so the
    continuation takes the same steps and ends at the same state (measured: bitwise,
    0.0) and the file says restart1:exact = yes.  Written every 3 steps and cut at
    half its frames, the file's /restart_history belongs to its last frame (as after
    a run killed between writing the history and completing the next frame): the run
    says so (attribute "no: ..." naming -output_every) and ends within the tolerance
    (measured 9e-10 for cn at tol 1e-4; bdf2 at fixed dt: its history starts again);
    test_restart_from_restart_history: killed there, it is exact."""
    import h5py
    base = SCENE + LU + ["-integrator", "ts", "-dt", "0.01", "-t_final", "0.3", "-ts_rtol", "1e-4",
                         "-ts_atol", "1e-4"] + ts
    for every in ("1", "3") if ts[1] == "cn" or "none" in ts else ("1",):
        u, r = tmp_path / f"u{every}.h5", tmp_path / f"r{every}.h5"
        run_inprocess(base + ["-output_every", every], output=u, check=True)
        n = read_h5(u)["time"].shape[0]
        _killed_copy(u, r, n // 2)
        run_inprocess(base + ["-output_every", every, "-restart", str(r)], output=r, check=True)
        a, b = read_h5(u), read_h5(r)
        with h5py.File(r, "r") as f:
            note = str(f.attrs["restart1:exact"])
        diff = np.abs(a["position"][-1] - b["position"][-1]).max()
        if every == "1":
            assert note == "yes", note
            assert a["time"].shape == b["time"].shape and np.abs(a["time"] - b["time"]).max() <= 1e-12
            assert diff <= 1e-12 and np.abs(a["velocity"][-1] - b["velocity"][-1]).max() <= 1e-10
        elif "none" in ts:
            assert note.startswith("no: TSBDF") and "-output_every 1" in note, note
            assert diff < 1e-3
        else:
            assert note.startswith("no: ") and "-output_every 1" in note, note
            assert 0 < diff < 1e-4
    if ts[1] == "cn":
        # extending a completed error-controlled run: its last step was cut to land on
        # the old -t_final, so the continuation cannot equal a run straight to the new one
        done = tmp_path / "u1.h5"
        run_inprocess(base + ["-t_final", "0.32", "-output_every", "1", "-restart", str(done)], output=done,
                      check=True)
        with h5py.File(done, "r") as f:
            assert str(f.attrs["restart1:exact"]).startswith("no: the stored run completed")


class _Killed(Exception):
    pass


def killed_run(tokens, output, frames):
    """Run `tokens` in-process and stop it right after its `frames`-th frame, as a kill
    there leaves the file (status 'running', /restart_history of that frame)."""
    from petscdeform.app import run_case

    def prepare(sim):
        frame = sim._frame

        def stop_after(*args):
            frame(*args)
            if sim.writer.frames >= frames:
                raise _Killed()
        sim._frame = stop_after
    with pytest.raises(_Killed):
        run_case(PETSc, [str(t) for t in tokens] + ["-quiet"], output=str(output), prepare=prepare)


@pytest.mark.parametrize("ts", [["-ts_type", "bdf"], ["-ts_type", "cn"]], ids=["bdf2-adapt", "cn-adapt"])
def test_restart_from_restart_history(tmp_path, ts):
    """Error control written every 3 steps: the file holds no consecutive frames, but each
    frame writes /restart_history (the m steps before it: bdf2 2, cn 1).  A run killed
    at half its frames and restarted takes the same steps to the same state as the
    uninterrupted run (measured: bitwise, 0.0), and says restart1:exact = yes."""
    import h5py
    base = SCENE + LU + ["-integrator", "ts", "-dt", "0.01", "-t_final", "0.3", "-ts_rtol", "1e-4",
                         "-ts_atol", "1e-4", "-output_every", "3"] + ts
    u, r = tmp_path / "u.h5", tmp_path / "r.h5"
    run_inprocess(base, output=u, check=True)
    n = read_h5(u)["time"].shape[0]
    killed_run(base, r, n // 2)
    m = 2 if ts[1] == "bdf" else 1
    with h5py.File(r, "r") as f:
        assert int(f.attrs["frames"]) == n // 2 and f.attrs["status"] == "running"
        g = f["restart_history"]
        k = int(f["step"][n // 2 - 1])
        assert g.attrs["frame"] == n // 2 - 1 and g.attrs["step"] == k
        assert list(g["step"][:]) == list(range(k - m, k)) and k % 3 == 0
    if ts[1] == "bdf":
        # killed while rewriting the history (its `frame` is -1 then): not used, said so
        import shutil
        torn = tmp_path / "torn.h5"
        shutil.copy(r, torn)
        with h5py.File(torn, "r+") as f:
            f["restart_history"].attrs["frame"] = -1
        run_inprocess(base + ["-restart", str(torn)], output=torn, check=True)
        with h5py.File(torn, "r") as f:
            note = str(f.attrs["restart1:exact"])
        assert note.startswith("no: TSBDF") and "/restart_history" in note, note
    run_inprocess(base + ["-restart", str(r)], output=r, check=True)
    a, b = read_h5(u), read_h5(r)
    with h5py.File(r, "r") as f:
        assert str(f.attrs["restart1:exact"]) == "yes"
        assert f["restart_history"].attrs["frame"] == n - 1
    assert a["time"].shape == b["time"].shape and np.abs(a["time"] - b["time"]).max() <= 1e-12
    assert np.abs(a["position"][-1] - b["position"][-1]).max() <= 1e-12
    assert np.abs(a["velocity"][-1] - b["velocity"][-1]).max() <= 1e-10


def test_restart_alpha2_rho_below_1_says_not_exact(tmp_path, capsys):
    """alpha2 with -ts_alpha_radius < 1: its acceleration cannot be handed to TSALPHA2
    through petsc4py, so a restart says so (stderr, one line; attribute) and differs
    from the uninterrupted run at the level of alpha2's own (first-order) error."""
    import h5py
    base = SCENE + LU + ["-integrator", "ts", "-ts_type", "alpha2", "-ts_alpha_radius", "0.5", "-ts_adapt_type",
                         "none", "-dt", "0.01", "-output_every", "1"]
    run_inprocess(base + ["-t_final", "0.3"], output=tmp_path / "u.h5", check=True)
    run_inprocess(base + ["-t_final", "0.15"], output=tmp_path / "r.h5", check=True)
    capsys.readouterr()
    run_inprocess(base + ["-t_final", "0.3", "-restart", str(tmp_path / "r.h5")], output=tmp_path / "r.h5",
                  check=True)
    err = capsys.readouterr().err
    assert "warning: -restart is not exact" in err and "-ts_alpha_radius" in err
    with h5py.File(tmp_path / "r.h5", "r") as f:
        assert str(f.attrs["restart1:exact"]).startswith("no: TSALPHA2")
    diff = np.abs(read_h5(tmp_path / "u.h5")["position"][-1] - read_h5(tmp_path / "r.h5")["position"][-1]).max()
    assert 0 < diff < 1e-2


@pytest.mark.parametrize("ts, tols", [(["-ts_type", "bdf"], (1e-2, 1e-3)), (["-ts_type", "beuler"], (1e-2,))],
                         ids=["bdf2", "beuler"])
def test_error_per_unit_step_follows_the_tolerance(ref, tmp_path, ts, tols):
    """-ts_error_per unit_step (the default for bdf and beuler): TSAdapt gets the
    tolerances times dt/t_final, so the local errors add up to the tolerance and the
    final error follows it: error/tol within [0.3, 3] (measured 0.83-0.96 for bdf2 over
    1e-3..1e-6, 0.80-0.83 for beuler), against 17-190 with PETSc's per-step control
    (-ts_error_per step, checked at 1e-3 for bdf2).  First step 0.001: theta, bdf and
    beuler take their first step unchecked (docs/ts.md)."""
    for tol in tols:
        e, stats, d = final_error(ts + ["-ts_rtol", str(tol), "-ts_atol", str(tol), "-dt", "0.001"], ref, tmp_path)
        assert 0.3 <= e / tol <= 3, (tol, e)
        assert abs(d["time"][-1] - T) <= 1e-12
    if ts[1] == "bdf":
        e, stats, d = final_error(ts + ["-ts_rtol", "1e-3", "-ts_atol", "1e-3", "-dt", "0.001", "-ts_error_per",
                                        "step"], ref, tmp_path)
        assert e / 1e-3 > 5, e


def test_beta_plate_second_order(tmp_path):
    """The beta plate whose second-order range is reachable (runs/ts/plate_beta1200.opts:
    Figure 6's plate on 11 x 11 with beta 1200, beta/h^4 = 75, T = 0.3 s) against
    DOP853: alpha2 at dt 0.001875 -> 0.0009375 and bdf2 at 0.0009375 -> 0.00046875
    converge at order >= 1.8 (measured 2.34, 2.28; cn and theta equal alpha2 to 3
    digits here, runs/ts/README.md; the paper's
    beta 12000 on this grid needs dt ~ 1e-4 for that, runs/solver_study/accuracy.md)."""
    from petscdeform.io.argv import option_pairs
    opts = os.path.join(os.path.dirname(__file__), "..", "runs", "ts", "plate_beta1200.opts")
    scene = [x for k, v in option_pairs(["-options_file", opts]) if k not in ("steps", "dt") for x in ("-" + k, v)]
    exact = reference(scene, 0.3)
    for ts, dts in ((["-ts_type", "alpha2"], (0.001875, 0.0009375)), (["-ts_type", "bdf"], (0.0009375, 0.00046875))):
        errs = []
        for dt in dts:
            run_inprocess(scene + LU + ["-integrator", "ts", "-ts_adapt_type", "none", "-dt", str(dt), "-t_final",
                                        "0.3", "-output_every", "100000"] + ts, output=tmp_path / "p.h5", check=True)
            errs.append(float(np.abs(read_h5(tmp_path / "p.h5")["position"][-1] - exact).max()))
        assert np.log2(errs[0] / errs[1]) >= 1.8, (ts, errs)


def test_restart_history_across_two_restarts(tmp_path):
    """bdf3 with error control written every 2 steps: the frame written 2 steps after an
    exact restart needs a step from before it in its /restart_history (the restart
    seeds the ring buffer with the steps it replayed), so a second kill there and a
    second restart are exact too (measured: bitwise, 0.0)."""
    import h5py
    base = SCENE + LU + ["-integrator", "ts", "-dt", "0.01", "-t_final", "0.3", "-ts_rtol", "1e-4", "-ts_atol",
                         "1e-4", "-output_every", "2", "-ts_type", "bdf", "-ts_bdf_order", "3"]
    u, r = tmp_path / "u.h5", tmp_path / "r.h5"
    run_inprocess(base, output=u, check=True)
    n = read_h5(u)["time"].shape[0]
    killed_run(base, r, n // 3)
    killed_run(base + ["-restart", str(r)], r, n // 3 + 1)     # right after the restart's first frame
    with h5py.File(r, "r") as f:
        k = int(f["step"][n // 3])
        first = int(f["step"][n // 3 - 1])                         # the first restart's step
        assert list(f["restart_history/step"][:]) == [k - 3, k - 2, k - 1] and k - 3 < first
    run_inprocess(base + ["-restart", str(r)], output=r, check=True)
    a, b = read_h5(u), read_h5(r)
    with h5py.File(r, "r") as f:
        assert str(f.attrs["restart1:exact"]) == "yes" and str(f.attrs["restart2:exact"]) == "yes"
    assert a["time"].shape == b["time"].shape and np.abs(a["time"] - b["time"]).max() <= 1e-12
    assert np.abs(a["position"][-1] - b["position"][-1]).max() <= 1e-12
