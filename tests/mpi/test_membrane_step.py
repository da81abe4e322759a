"""The membrane step's fused passes (issue 14 item 3), collective: the metric computed
strip by strip equals the metric from the whole difference arrays, the check's
largest stretch equals the largest value of the stretch fields, and a non-finite
position anywhere propagates into both (the step check's finiteness test rests on
it).  Runs under `mpiexec -n 2 python tests/mpi/run.py` (and on 1 rank)."""
import os

import numpy as np
import pytest

from test_model import PETSc, Setup, comm, perturbed


def all_ranks(flag):
    return all(comm().allgather(bool(flag)))


@pytest.mark.parametrize("grid", [(7, 6), (40, 33)])
def test_metric_strips_equal_the_difference_path(grid):
    s = Setup("xz", "membrane", grid=grid)
    s.ops.STRIP_NODES = 16          # several strips even on the small patch
    Rg = s.ghosted(perturbed(s.rest, 11, 0.05))
    G = s.ops.metric(Rg)
    want = s.ops.metric(Rg, s.ops.differences(Rg))
    assert all_ranks(np.abs(G - want).max() <= 1e-15 * np.abs(want).max())
    out = np.full_like(G, 7.0)
    assert all_ranks(s.ops.metric(Rg, out=out) is out and np.array_equal(out, G))


def test_largest_stretch_and_nan():
    s = Setup("xz", "membrane", grid=(40, 33))
    model, owned = s.model, s.patch.owned
    rest = model.rest_lengths(s.rest_g)
    full = perturbed(s.rest, 12, 0.05)
    Rg = s.ghosted(full)
    l1, l2 = model.max_stretch(Rg, rest, owned)
    want = max(l1.max(), l2.max())
    got = model.largest_stretch(Rg, rest, owned)          # from the metric max_stretch left cached
    assert all_ranks(abs(got - want) <= 1e-15 * want)
    s.ops.STRIP_NODES = 16                                 # several strips on the small patch
    model.forget_metric(Rg)                                # the metric and its maxima in one pass
    fused = model.largest_stretch(Rg, rest, owned)
    assert all_ranks(fused == got and model.metric(Rg, keep=True) is not None)
    # without keeping the metric (the check of an implicit integrator): G11 and G22 alone,
    # bit for bit the same, and nothing cached
    model.forget_metric(Rg)
    alone = model.largest_stretch(Rg, rest, owned, keep=False)
    assert all_ranks(alone == got and model._metric_cache is None)
    # a NaN at any node of the grid but the far corner makes some owned edge's stretch NaN
    # on the rank that owns the edge: the largest over the ranks is NaN
    for j, i in ((0, 0), (20, 17), (32, 38), (32, 0), (0, 39)):
        bad = full.copy()
        bad[j, i, 1] = np.nan
        Rb = s.ghosted(bad)
        for keep in (True, False):
            got = model.largest_stretch(Rb, rest, owned, keep=keep)
            assert not all_ranks(np.isfinite(got)), (j, i, keep)
            model.forget_metric(Rb)


# ---- the three coordinates' Richardson + Jacobi solve (solvers/linear.py _solve_jacobi3) ----
JACOBI = ["-ksp_type", "richardson", "-pc_type", "jacobi", "-ksp_norm_type", "unpreconditioned"]


def _fig1_case(extra, prepare):
    from conftest import FIG1, shared_tmpdir
    from petscdeform.app import run_case
    d = shared_tmpdir("jacobi3_")
    tokens = ["-options_file", FIG1, "-da_grid_x", "17", "-da_grid_y", "13", "-steps", "3",
              "-output_every", "1", "-quiet"] + JACOBI + extra
    return run_case(PETSc, tokens, output=os.path.join(d, "out.h5"), prepare=prepare)


def _two_ways(sim, rtol=None, max_it=None, moving=True):
    """One step from the scene's state through the integrator, by _solve_jacobi3 and by
    PETSc's KSP: (results, iterations, SolveFailure messages) of each."""
    from petscdeform.errors import SolveFailure
    integ = sim.integrator
    solver = integ.solver
    assert solver.jacobi3
    ksp = solver.ksp
    r0, a0, d0, m0 = ksp.getTolerances()
    ksp.setTolerances(rtol=rtol if rtol is not None else r0, max_it=max_it if max_it is not None else m0)
    Rg = sim.grid.ghosted(sim.R)
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    V = R * 0.0
    if moving:
        V += np.array([0.3, -0.2, 0.1]) * np.arange(len(R))[:, None] / max(len(R), 1)
    F = sim.forces(Rg, R, V)
    out = []
    for fused in (True, False):
        solver.jacobi3 = fused
        try:
            res = integ.step(Rg, R, V, F, sim.cfg.dt)
            out.append((res.R.copy(), list(solver.iterations), None))
        except SolveFailure as exc:
            out.append((None, list(solver.iterations), str(exc)))
    solver.jacobi3 = True
    ksp.setTolerances(rtol=r0, max_it=m0)
    return out


def test_jacobi3_equals_ksp_richardson():
    """The same iterations and, bitwise, the same positions as PETSc's KSPRICHARDSON +
    PCJACOBI (1 rank: MatMatMult; more: the on-rank block's MatMatMult and the off-rank
    terms added by the program), at the default
    rtol, a tight one, from rest, and with max_it reached (the same DIVERGED_MAX_IT)."""
    got = {}

    def prepare(sim):
        got["default"] = _two_ways(sim)
        got["at rest"] = _two_ways(sim, moving=False)
        got["tight"] = _two_ways(sim, rtol=1e-15)
        got["max_it"] = _two_ways(sim, rtol=1e-300, max_it=1)         # below roundoff: never converges

    stats = _fig1_case([], prepare)
    assert stats.status == "ok"
    for case, ((Rf, itf, ef), (Rk, itk, ek)) in got.items():
        assert itf == itk, (case, itf, itk)
        assert ef == ek, (case, ef, ek)
        if Rf is not None:
            assert all_ranks(np.array_equal(Rf, Rk)), (case, np.abs(Rf - Rk).max())
    # both residual paths ran: all three coordinates iterating (the product), and one alone (MatMult)
    assert min(got["tight"][0][1]) >= 1, got["tight"][0][1]
    assert sorted(got["at rest"][0][1])[:2] == [0, 0] and max(got["at rest"][0][1]) >= 1, got["at rest"][0][1]
    assert "DIVERGED_MAX_IT" in got["max_it"][0][2] and "after 1 iterations" in got["max_it"][0][2]


def test_jacobi3_steps_aside_for_other_options():
    """An option _solve_jacobi3 does not reproduce (here a Richardson scale) leaves the
    solve to PETSc's KSP."""
    seen = {}

    def prepare(sim):
        seen["jacobi3"] = sim.integrator.solver.jacobi3

    assert _fig1_case(["-ksp_richardson_scale", "0.9"], prepare).status == "ok"
    assert seen["jacobi3"] is False


@pytest.mark.parametrize("n", [524800, 525825, 7, 1])
def test_padded_planes_layout(n):
    """The product's operands keep their columns apart modulo a page (4K aliasing made
    A_t X 3.5-4.5x slower when X's and AX's columns shared their offsets): X's rows at
    0, 2 s, 4 s bytes and AX's at s, 3 s, 5 s past a page (s = LAYOUT_STEP), rows
    contiguous, and a dense Mat on them reads and writes them in place."""
    from petscdeform.solvers.linear import LAYOUT_STEP, PAGE, _dense_on, padded_planes
    X = padded_planes(3, n)
    AX = padded_planes(3, n, offset=(X.ctypes.data + LAYOUT_STEP) % PAGE)
    assert X.shape == AX.shape == (3, n)
    assert X.flags.writeable and all(X[k].flags.c_contiguous for k in range(3))
    offs = [a[k].ctypes.data % PAGE for a in (X, AX) for k in range(3)]
    assert sorted(offs) == [k * LAYOUT_STEP for k in range(6)], offs
    rng = np.random.default_rng(3)
    X[...] = rng.standard_normal((3, n))
    A = PETSc.Mat().createAIJ((n, n), nnz=1, comm=PETSc.COMM_SELF)
    for i in range(n):
        A.setValue(i, i, 2.0 + i)
    A.assemble()
    Xd, AXd = _dense_on(PETSc, X, PETSc.COMM_SELF), _dense_on(PETSc, AX, PETSc.COMM_SELF)
    A.matMult(Xd, AXd)
    assert np.array_equal(AX, X * (2.0 + np.arange(n)))
    X[1] *= -1.0                            # in place: the Mat reads the planes as they are now
    A.matMult(Xd, AXd)
    assert np.array_equal(AX, X * (2.0 + np.arange(n)))


def _adapt_run(placeable):
    """The blow-up case of test_restart_adapt.py with -adapt (steps rejected and retried
    at dt/2) by the semi-implicit Richardson + Jacobi step, in-process: (final R, final V,
    the run's dt reductions), with the loop placing the results under its state Vecs
    (results_placeable) or copying them."""
    from conftest import shared_tmpdir
    from petscdeform.app import build, option_pairs
    d = shared_tmpdir("placed_")
    tokens = ["-sheet_size", "1,1", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "0.3", "-dt", "0.03",
              "-pin", "0,-1,-1,-1", "-gravity", "0,0,-9.8", "-damping", "0", "-t_final", "0.45",
              "-adapt", "-dt_min", "1e-4", "-output_every", "3", "-quiet",
              "-output", os.path.join(d, f"p{int(placeable)}.h5")] + JACOBI
    opts = PETSc.Options()
    before = dict(opts.getAll())
    for k, v in option_pairs(tokens):
        opts.setValue(k, v)
    try:
        sim = build(PETSc, "petscdeform.h5")
        sim.integrator.results_placeable = placeable
        stats = sim.run()
        R = sim.R.getArray(readonly=True).copy()
        V = sim.V.getArray(readonly=True).copy()
        own = sim.R.getArray(readonly=True)
        # after the run the Vecs hold their own arrays again: another step does not touch them
        bufs = sim.integrator._result_bufs if placeable else []
        detached = not any(np.shares_memory(own, b[0]) for b in bufs)
        sim.destroy()
    finally:
        for k in opts.getAll():
            if k not in before:
                opts.delValue(k)
    return R, V, stats.reductions, stats.status, detached


def test_placed_results_equal_copied_ones_with_rejections():
    """The loop places each accepted semi-implicit result under its state Vecs instead of
    copying it (results_placeable): with rejected steps retried at dt/2 (the retry writes
    the result arrays that do not hold R_t) the same states bitwise as copying, and the
    Vecs own their arrays again after the run."""
    Rp, Vp, red_p, status_p, detached = _adapt_run(True)
    Rc, Vc, red_c, status_c, _ = _adapt_run(False)
    assert status_p == status_c == "ok", (status_p, status_c)
    assert red_p == red_c and red_p > 0, (red_p, red_c)
    assert all_ranks(np.array_equal(Rp, Rc) and np.array_equal(Vp, Vc))
    assert all_ranks(detached)


@pytest.mark.parametrize("block", [(slice(0, 4), slice(0, 5)), (slice(1, 4), slice(1, 5)), (slice(0, 5), slice(2, 6))])
def test_window_split_is_window(block):
    """stencil.window_split: the view and the zero regions make up stencil.window (the
    membrane stencil's W and S neighbours without zero-filled copies)."""
    from petscdeform.mesh.stencil import window, window_split
    X = np.arange(30.0).reshape(5, 6) + 1.0
    for dm, dn in ((-1, 0), (0, -1), (1, 0), (0, 1), (-1, 1), (3, 0), (-7, 0)):
        ref = window(X, dm, dn, block)
        dst, view, rest = window_split(X, dm, dn, block)
        got = np.full(ref.shape, np.nan)
        if view is not None:
            assert np.shares_memory(view, X)
            got[dst] = view
        for r in rest:
            got[r] = 0.0
        assert np.array_equal(got, ref), (block, dm, dn)


@pytest.mark.parametrize("material", ["membrane", "beta", "xi"])
def test_check_alpha_equals_the_assembly_own(material):
    """The scaled alpha the check's metric pass leaves (largest_stretch with keep,
    several strips) gives the assembly bitwise the stencil it forms itself; it is taken
    once, a metric read of the same state does not see it, and a state written since
    (forget_metric) does not use it."""
    s = Setup("xz", material, grid=(40, 33))
    s.ops.STRIP_NODES = 16
    model, owned = s.model, s.patch.owned
    rest = model.rest_lengths(s.rest_g)
    Rg = s.ghosted(perturbed(s.rest, 21, 0.05))
    want = model.stencil_slots(Rg, owned)
    G = s.ops.metric(Rg)
    model.largest_stretch(Rg, rest, owned, keep=True)
    assert model._alpha_cache is not None and model._metric_cache is None
    assert all_ranks(np.array_equal(model.metric(Rg), G))         # the metric itself, not alpha
    got = model.stencil_slots(Rg, owned)
    assert all_ranks(np.array_equal(got, want)) and model._alpha_cache is None
    model.largest_stretch(Rg, rest, owned, keep=True)
    model.forget_metric(Rg)
    assert model._alpha_cache is None
