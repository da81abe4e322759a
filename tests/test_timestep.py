"""The time loop's parts, in-process: the step controller (halving, growth,
ceilings, landing on t_end) and the step check (finite, blow-up, change,
contact), and the pins resolved on the refined grid."""
import math

import numpy as np
import pytest

from conftest import PETSc
from petscdeform.errors import InputError
from petscdeform.io.options import refined_size, resolve_pins
from petscdeform.timestep.base import StepResult
from petscdeform.timestep.checks import Rejected, StepCheck
from petscdeform.timestep.controller import GROW_AFTER, RELAX_AFTER, StepController


def test_controller_fixed_steps_land_on_t_end():
    c = StepController(0.03, 0.6, 0.03 / 1024)
    n = 0
    while not c.done:
        assert c.step_size() == 0.03
        c.accept(c.step_size())
        n += 1
    assert n == 20 and c.t == 0.6 and c.k == 20


def test_controller_shortens_the_last_step():
    """-t_final 0.1 with dt 0.03: three full steps and one of 0.01, ending at 0.1 exactly."""
    c = StepController(0.03, 0.1, 0.03 / 1024)
    sizes = []
    while not c.done:
        sizes.append(c.step_size())
        c.accept(sizes[-1])
    assert np.allclose(sizes, [0.03, 0.03, 0.03, 0.01], rtol=0, atol=1e-15)
    assert c.t == 0.1


def test_controller_halves_grows_and_keeps_the_ceiling():
    dt = 0.04
    c = StepController(dt, 100.0, dt / 16, adapt=True)
    assert c.reject("failure", dt) and c.dt == dt / 2 and c.ceiling == dt / 2
    assert c.reject("failure", dt / 2) and c.dt == dt / 4 and c.reductions == 2
    for _ in range(GROW_AFTER):                   # no growth: dt is at the ceiling
        c.accept(c.step_size())
    assert c.dt == dt / 4                         # the ceiling after the failure at dt/2
    for _ in range(RELAX_AFTER):
        c.accept(c.step_size())
    assert c.ceiling > dt / 4                     # relaxed after RELAX_AFTER calm steps
    for _ in range(20 * GROW_AFTER + 2 * RELAX_AFTER):
        c.accept(c.step_size())
    assert c.dt == dt and c.ceiling == dt


def test_controller_floor_and_kinds():
    c = StepController(0.01, 1.0, 0.005, adapt=True)
    assert c.reject("change", 0.01) and c.dt == 0.005
    assert not c.reject("change", 0.005)          # dt/2 would go below dt_min
    assert not StepController(0.01, 1.0, 0.001).reject("failure", 0.01)   # no -adapt
    cc = StepController(0.01, 1.0, 0.001, adapt_contact=True)
    assert not cc.reject("failure", 0.01)
    assert cc.reject("contact", 0.01) and cc.contact_reductions == 1
    assert cc.ceiling == 0.01                     # contact does not lower the ceiling


class _Setup:
    """A 6 x 5 sheet's grid and model, as the program builds them."""

    def __init__(self):
        from petscdeform.io.options import Config
        from petscdeform.mesh.grid import Grid
        from petscdeform.mesh.restshape import make_rest_shape
        from petscdeform.mesh.stencil import Operators
        from petscdeform.model.elastic import ElasticModel
        cfg = Config(grid=(6, 5))
        shape = make_rest_shape(cfg, 6, 5)
        self.grid = g = Grid(PETSc, 6, 5, 1, shape.periodic)
        p = g.patch
        ops = Operators(p, 6, 5, shape.periodic, shape.h1, shape.h2)
        self.rest = shape.positions(p.global_m(), p.global_n())
        self.model = ElasticModel(ops, self.rest, cfg.eta)
        self.owned = self.rest[p.owned].reshape(-1, 3).copy()
        self.comm = g.comm.tompi4py()

    def check(self, **kw):
        return StepCheck(self.comm, self.grid, self.model, self.model.rest_lengths(self.rest), **kw)


@pytest.fixture(scope="module")
def setup():
    return _Setup()


def test_check_accepts_rest_and_rejects_nan_and_blowup(setup):
    chk = setup.check(max_stretch=3.0)
    R = setup.owned
    st, Rg = chk.evaluate(StepResult(R.copy(), np.zeros_like(R)))
    assert abs(st - 1.0) < 1e-12
    assert np.array_equal(Rg[setup.grid.patch.owned].reshape(-1, 3), R)
    bad = R.copy()
    bad[3, 1] = np.nan
    with pytest.raises(Rejected) as e:
        chk.evaluate(StepResult(bad, np.zeros_like(R)))
    assert e.value.kind == "failure" and "not finite" in e.value.reason
    with pytest.raises(Rejected) as e:
        chk.evaluate(StepResult(4.0 * R, np.zeros_like(R)))      # every edge 4x its rest length
    assert e.value.kind == "failure" and "-max_stretch 3" in e.value.reason


def test_check_change_and_contact(setup):
    R = setup.owned
    chk = setup.check(adapt_max_change=0.1)
    assert chk.tracks_change
    Rg0 = chk.evaluate(StepResult(R.copy(), np.zeros_like(R)))[1]
    before = chk.stretch_fields(Rg0)
    chk.evaluate(StepResult(1.05 * R, np.zeros_like(R)), before)  # stretch 1.05: a change of 0.05
    with pytest.raises(Rejected) as e:
        chk.evaluate(StepResult(1.2 * R, np.zeros_like(R)), before)
    assert e.value.kind == "change"
    st, _ = chk.evaluate(StepResult(1.2 * R, np.zeros_like(R)), before, check_change=False)
    assert abs(st - 1.2) < 1e-12
    assert not setup.check().tracks_change
    seen = []

    def clearance(X):
        seen.append(X.shape)
        return float(X[:, 1].min()) - 0.5, int(np.count_nonzero(X[:, 1] < 0.5))
    chk = setup.check(clearance=clearance, contact_clearance=0.0, adapt_contact=True)
    with pytest.raises(Rejected) as e:
        chk.evaluate(StepResult(R.copy(), np.zeros_like(R)))
    assert e.value.kind == "contact" and seen
    chk.evaluate(StepResult(R + [0.0, 1.0, 0.0], np.zeros_like(R)))
    chk.evaluate(StepResult(R.copy(), np.zeros_like(R)), check_contact=False)


def test_pins_resolve_on_the_refined_grid():
    """-da_grid_x 5 -da_grid_y 5 -da_refine 1: the grid is 9 x 9 and -pin -1,-1,0,-1
    names (8,8) and (0,8); the same pins on the unrefined grid would be (4,4), (0,4)."""
    M = refined_size(5, False, 1, 2)
    assert M == 9 and refined_size(32, True, 1, 2) == 64
    assert resolve_pins(((-1, -1), (0, -1)), M, M) == ((0, 8), (8, 8))
    with pytest.raises(InputError, match="-pin"):
        resolve_pins(((9, 0),), M, M)


def test_refined_pins_in_the_program(tmp_path):
    from conftest import read_h5, run
    run(["-da_grid_x", "5", "-da_grid_y", "5", "-da_refine", "1", "-pin", "-1,-1,0,-1", "-steps", "3",
         "-output", "r.h5"], cwd=tmp_path)
    d = read_h5(tmp_path / "r.h5")
    assert list(d["attrs"]["grid"]) == [9, 9]
    assert sorted(map(tuple, d["attrs"]["pins"].tolist())) == [(0, 8), (8, 8)]
    p = d["position"]
    assert np.array_equal(p[-1, 8, 8], p[0, 8, 8]) and np.array_equal(p[-1, 8, 0], p[0, 8, 0])
    assert not np.array_equal(p[-1, 4, 4], p[0, 4, 4])
    assert not math.isnan(float(p.sum()))
