"""petscdeform/reference.py, the converged solution of the semi-discrete model
(mu r'' + gamma r' + K(r) r = mu g, pins fixed) that the accuracy studies measure
every integrator against: the analytic damped free fall (K r = 0 for a rigid
motion, docs/model.md section 9), two independent scipy methods agreeing on a
pinned sheet, the program's integrators converging to it at first order, and the
scenes it refuses."""
import numpy as np
import pytest

from conftest import FIG1, PETSc, input_error, run_inprocess  # noqa: F401
from petscdeform.errors import InputError
from petscdeform.reference import solve

SHEET = ["-options_file", FIG1, "-da_grid_x", "7", "-da_grid_y", "7", "-mass", "1e-3"]


def test_damped_free_fall_is_analytic():
    """No pins: every node falls with r'' = g - (gamma/mu) r' from rest."""
    mu, gamma = 2e-3, 3e-3
    toks = ["-options_file", "options/base.opts", "-da_grid_x", "5", "-da_grid_y", "4",
            "-mass", str(mu), "-damping", str(gamma), "-gravity", "0.5,-9.8,1"]
    times = np.array([0.25, 0.5, 1.0])
    ref = solve(PETSc, toks, times)
    g = np.array([0.5, -9.8, 1.0])
    k = gamma / mu
    disp = (g / k)[None, :] * (times - (1 - np.exp(-k * times)) / k)[:, None]     # (T, 3)
    vel = (g / k)[None, :] * (1 - np.exp(-k * times))[:, None]
    want = ref.rest[None] + disp[:, None, None, :]
    assert np.abs(ref.position - want).max() <= 1e-10 * max(1.0, np.abs(disp).max())
    assert np.abs(ref.velocity - vel[:, None, None, :]).max() <= 1e-9 * np.abs(vel).max()


def test_two_methods_agree_and_pins_stay():
    T = 0.3
    a = solve(PETSc, SHEET, [T], rtol=1e-12, atol=1e-12, method="DOP853")
    b = solve(PETSc, SHEET, [T], rtol=1e-9, atol=1e-9, method="Radau")
    assert np.abs(a.position - b.position).max() <= 1e-8 * a.L
    moved = np.linalg.norm(a.position[-1] - a.rest, axis=-1)
    assert moved[-1, 0] == 0.0 and moved[-1, -1] == 0.0        # pins 0,-1 and -1,-1 (n = N-1)
    assert moved.max() > 1e-3 * a.L                               # the rest falls


def test_integrators_converge_to_it_at_first_order(in_tmp):
    """The semi-implicit and Newton integrators against the reference: error ~ dt."""
    T = 0.3
    ref = solve(PETSc, SHEET, [T])
    for integ in ("semi-implicit", "implicit"):
        errs = []
        for dt, steps in ((0.03, 10), (0.015, 20)):
            run_inprocess(SHEET + ["-integrator", integ, "-dt", dt, "-steps", steps, "-output_every", steps],
                          output=in_tmp / "c.h5", check=True)
            from petscdeform import load
            r = load(str(in_tmp / "c.h5"))
            assert abs(r.time[-1] - T) < 1e-12
            errs.append(np.linalg.norm(r.position[-1] - ref.position[-1], axis=-1).max() / ref.L)
        order = np.log2(errs[0] / errs[1])
        assert 0.85 < order < 1.15, (integ, errs)


@pytest.mark.parametrize("extra,words", [
    (["-obstacle", "sphere"], "-obstacle sphere"),
    (["-pin_velocity", "0,1,0"], "moving pins"),
])
def test_refuses_what_it_does_not_model(extra, words):
    with pytest.raises(InputError) as info:
        solve(PETSc, SHEET + extra, [0.1])
    assert words in str(info.value) and "accepted" in str(info.value)


@pytest.mark.parametrize("glob", ["snes", "trust"])
def test_newton_solves_every_step_at_small_dt(in_tmp, glob):
    """At dt = 0.03/64 the predictor R_t + dt V_t used to pass for converged on the SNES
    path (a KSP stop sized for forces, tested on GMRES's preconditioned residual, gave a
    zero Newton direction): 0 iterations per step and 160x the first-order error.  Each
    step now takes at least one Newton iteration and the error stays first order
    (2.4e-6 of the size here, 9.6e-6 at dt 0.03/16)."""
    T, k = 0.3, 64
    ref = solve(PETSc, SHEET, [T])
    st = run_inprocess(SHEET + ["-integrator", "implicit", "-implicit_globalization", glob,
                                "-dt", 0.03 / k, "-steps", 10 * k, "-output_every", 10 * k],
                       output=in_tmp / "s.h5", check=True)
    from petscdeform import load
    r = load(str(in_tmp / "s.h5"))
    err = np.linalg.norm(r.position[-1] - ref.position[-1], axis=-1).max() / ref.L
    assert st.newton_its >= st.steps
    assert err < 5e-6, err
