"""Wind: the force c ((w - v) . n) n on a tilted flat sheet equals the formula,
the implicit step's Jacobian with wind matches finite differences of its
residual, and bad input is refused."""
import numpy as np
import pytest

from conftest import PETSc
from petscdeform.app import run_case
from petscdeform.errors import InputError
from petscdeform.model.forces import Wind


def build(tokens):
    """The Simulation of `tokens` (options set as run_case sets them), and a cleanup."""
    from petscdeform.app import build as _build
    from petscdeform.io.argv import option_pairs
    opts = PETSc.Options()
    before = dict(opts.getAll())
    for k, v in option_pairs(tokens):
        opts.setValue(k, v)
    try:
        return _build(PETSc, "wind.h5")
    finally:
        for k in list(opts.getAll()):
            if k not in before:
                opts.delValue(k)


TILTED = ["-da_grid_x", "7", "-da_grid_y", "5", "-sheet_size", "1,1", "-sheet_plane", "xy", "-quiet",
          "-pin", "0,0"]


def test_force_on_a_tilted_sheet_equals_the_formula(tmp_path):
    """The sheet rotated about x by 30 degrees (its normal n = (0, -sin, cos)),
    moving at v: every free node gets c ((w - v) . n) n; pinned nodes none."""
    w, c, v = np.array([1.0, -2.0, 3.0]), 0.7, np.array([0.2, 0.1, -0.4])
    sim = build(TILTED + ["-wind", "1,-2,3", "-wind_drag", "0.7", "-initial_velocity", "0.2,0.1,-0.4",
                          "-output", str(tmp_path / "w.h5")])
    th = np.radians(30.0)
    rot = np.array([[1, 0, 0], [0, np.cos(th), -np.sin(th)], [0, np.sin(th), np.cos(th)]])
    R = sim.R.getArray().reshape(-1, 3) @ rot.T
    sim.R.setArray(R.reshape(-1))
    V = sim.V.getArray(readonly=True).reshape(-1, 3)
    F = sim.forces(sim.grid.ghosted(sim.R), R, V)
    n = rot @ np.array([0.0, 0.0, 1.0])
    want = sim.cfg.mass * np.array(sim.cfg.gravity) + c * np.dot(w - v, n) * n
    pinned = sim.pins.owned_mask.reshape(-1)
    np.testing.assert_allclose(F[~pinned], np.broadcast_to(want, F[~pinned].shape), rtol=0, atol=1e-12)
    assert np.all(F[pinned] == 0.0)
    assert np.allclose(Wind(w, c).force(n[None], v[None])[0], c * np.dot(w - v, n) * n)
    sim.destroy()


@pytest.mark.parametrize("extra", [[], ["-pin", "0,0,-1,0", "-constraint_method", "symmetric"]])
def test_jacobian_with_wind_matches_finite_differences(tmp_path, extra):
    sim = build(["-da_grid_x", "7", "-da_grid_y", "6", "-sheet_plane", "xz", "-mass", "0.05", "-quiet",
                 "-integrator", "implicit", "-wind", "2,1,-3", "-wind_drag", "0.5", "-output",
                 str(tmp_path / "j.h5")] + extra)
    integ = sim.integrator
    assert integ.globalization == "snes" and not integ.symmetric
    rng = np.random.default_rng(3)
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    R += 0.02 * rng.standard_normal(R.shape)
    Vt = 0.3 * rng.standard_normal(R.shape)
    integ.prepare(R, Vt, np.zeros_like(R), 0.02)
    X = R + 0.01 * rng.standard_normal(R.shape)
    X[integ.pinned] = integ.Rt[integ.pinned]
    x = sim.R.duplicate()
    x.setArray(X.reshape(-1))
    integ.assemble_jacobian(sim.grid.ghosted(x))
    dx = x.duplicate()
    d = rng.standard_normal(X.shape)
    d[integ.pinned] = 0.0
    dx.setArray(d.reshape(-1))
    Jd = x.duplicate()
    integ.J.mult(dx, Jd)
    eps = 1e-6
    xp, xm = x.copy(), x.copy()
    xp.axpy(eps, dx)
    xm.axpy(-eps, dx)
    fd = (integ.residual(sim.grid.ghosted(xp)) - integ.residual(sim.grid.ghosted(xm))) / (2 * eps)
    Jd = Jd.getArray(readonly=True).reshape(-1, 3)
    assert np.abs(Jd - fd).max() <= 1e-6 * np.abs(fd).max()
    # and without the wind's blocks the comparison fails (the test can fail)
    wind, integ.system.wind = integ.system.wind, None
    integ.assemble_jacobian(sim.grid.ghosted(x))
    integ.system.wind = wind
    integ.J.mult(dx, x.duplicate())
    J0 = x.duplicate()
    integ.J.mult(dx, J0)
    assert np.abs(J0.getArray(readonly=True).reshape(-1, 3) - fd).max() > 1e-3 * np.abs(fd).max()
    sim.destroy()


def test_wind_flag_runs_implicitly(tmp_path):
    stats = run_case(PETSc, ["-da_grid_x", "15", "-da_grid_y", "11", "-sheet_size", "1.4,1", "-mass", "0.1",
                             "-eta", "10", "-damping", "0.05", "-dt", "0.01", "-pin", "0,0,0,-1",
                             "-wind", "5,0,1", "-wind_drag", "0.2", "-integrator", "implicit", "-steps", "30",
                             "-quiet"], output=tmp_path / "f.h5")
    assert stats.status == "ok" and stats.newton_its > 0


@pytest.mark.parametrize("extra,match", [
    (["-wind_drag", "-1", "-wind", "1,0,0"], "^-wind_drag: '-1' is out of range"),
    (["-wind_drag", "2"], "^-wind_drag: '2' given without -wind"),
    (["-wind", "1,0"], "^-wind: got 2 value"),
    (["-wind", "1,0,0", "-integrator", "implicit", "-implicit_globalization", "trust"],
     "^-implicit_globalization: 'trust' minimises the step's potential"),
])
def test_wind_bad_input(tmp_path, extra, match):
    with pytest.raises(InputError, match=match):
        run_case(PETSc, TILTED + ["-steps", "1"] + extra, output=tmp_path / "x.h5")
