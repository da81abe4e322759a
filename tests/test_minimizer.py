"""The potential minimiser (timestep/potential.py) on a small analytic potential:
a step that the trust radius or the step limit cuts short is no evidence of
convergence (found on the 32 x 17 self-colliding sphere: a radius carried over from
a hard step made the next steps stop after one tiny iterate, "converged")."""
import math

import numpy as np
import pytest

from petscdeform import _petsc
from petscdeform.timestep.potential import Minimizer

PETSc = _petsc.init([])

N = 8
A = np.linspace(1.0, 3.0, N)            # Phi(x) = sum a x^2/2 + x^4/4 - b x
B = np.linspace(2.0, 5.0, N)


def _problem(k=0.0):
    """Phi, with a coupling k/2 sum (x_i - x_i+1)^2 (a tridiagonal H) if k > 0."""
    x = PETSc.Vec().createSeq(N)
    H = PETSc.Mat().createAIJ([N, N], nnz=3, comm=PETSc.COMM_SELF)
    H.setUp()
    L = 2.0 * np.eye(N) - np.eye(N, k=1) - np.eye(N, k=-1)
    L[0, 0] = L[-1, -1] = 1.0

    def residual(xv, g):
        a = xv.getArray(readonly=True)
        g.setArray(A * a + a ** 3 - B + k * (L @ a))

    def assemble(xv):
        a = xv.getArray(readonly=True)
        Hd = np.diag(A + 3.0 * a ** 2) + k * L
        for i in range(N):                           # 8 rows: a test, not a hot path
            for j in range(max(0, i - 1), min(N, i + 2)):
                H.setValue(i, j, Hd[i, j])
        H.assemble()

    def potential(xv):
        a = xv.getArray(readonly=True)
        return float(np.sum(0.5 * A * a ** 2 + 0.25 * a ** 4 - B * a) + 0.5 * k * a @ L @ a)

    return x, H, residual, assemble, potential


def _grad_norm(x):
    a = x.getArray(readonly=True)
    return float(np.linalg.norm(A * a + a ** 3 - B))


@pytest.mark.parametrize("method,ksp_type", [("trust", "stcg"), ("trust", "gmres"),
                                             ("linesearch", "gmres")])
def test_a_cut_short_step_is_not_convergence(method, ksp_type):
    x, H, residual, assemble, potential = _problem()
    x.set(1.0)                           # |x| ~ 3: a radius of 1e-13 is below stol |x|
    g0 = _grad_norm(x)
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(H)
    ksp.setType(ksp_type)
    ksp.getPC().setType("jacobi")
    ksp.setTolerances(rtol=1e-12)
    limit = {"t": 1e-11}

    def max_step(xv, p):                 # a step limit that binds hard once, as a CCD cut
        t, limit["t"] = limit["t"], 1.0
        return t

    mz = Minimizer(PETSc, H, ksp, residual, assemble, potential,
                   max_step=None if ksp_type == "stcg" else max_step,
                   method=method, rtol=1e-9, stol=1e-10)
    if ksp_type == "stcg":
        mz.delta = 1e-13                 # the radius a hard previous step left behind
    assert mz.solve(x), mz.reason
    assert mz.reason.startswith("CONVERGED_FNORM"), mz.reason
    assert _grad_norm(x) <= 1e-8 * g0
    assert mz.its > 1 and math.isfinite(potential(x))
    ksp.destroy()
    H.destroy()
    x.destroy()


def _minimise(method, ksp_type, norm, estimate, monkeypatch, x0=1.0, rtol=1e-12, k=0.0):
    """Minimise _problem(k) from x0, the model from the solve's residual where it can be
    (estimate) or always from H p; the end point, every point evaluated, the trace, the
    counts of models taken from the solve's residual and of those formed after all."""
    if not estimate:
        model = Minimizer._model
        monkeypatch.setattr(Minimizer, "_model", lambda self, *a, **kw: model(self, *a, exact=True))
    x, H, residual, assemble, potential = _problem(k)
    x.set(x0)
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(H)
    ksp.setType(ksp_type)
    ksp.getPC().setType("jacobi")
    if ksp_type == "gmres":
        ksp.setPCSide(PETSc.PC.Side.RIGHT)         # GMRES's unpreconditioned norm
    ksp.setNormType(norm)
    ksp.setTolerances(rtol=rtol, atol=0.0, max_it=200)
    seen = []

    def potential_seen(xv):
        seen.append(xv.getArray(readonly=True).copy())
        return potential(xv)

    mz = Minimizer(PETSc, H, ksp, residual, assemble, potential_seen, method=method, rtol=1e-11, stol=1e-14)
    assert mz.solve(x), mz.reason
    out = (x.getArray(readonly=True).copy(), seen, list(mz.trace), mz.model_estimated, mz.model_recomputed)
    monkeypatch.undo()
    ksp.destroy()
    H.destroy()
    x.destroy()
    return out


def _grad_norm_of(a, k=0.0):
    L = 2.0 * np.eye(N) - np.eye(N, k=1) - np.eye(N, k=-1)
    L[0, 0] = L[-1, -1] = 1.0
    return float(np.linalg.norm(A * a + a ** 3 - B + k * (L @ a)))


@pytest.mark.parametrize("method", ["trust", "linesearch"])
def test_the_model_from_the_solve_residual_leaves_every_iterate_as_it_was(method, monkeypatch):
    """Richardson's unpreconditioned residual gives m(p) = g.p / 2 +- |p| |r| / 2 without
    H p (Minimizer._model); where a decision could differ within that, H p is formed
    (_same_verdict).  Every point evaluated, the end point and the trace's decisions are
    those of the H p form, tight and loose solves, from far (rho far from 1, lambda
    raised) and near; the estimate was taken, and somewhere formed after all."""
    U = PETSc.KSP.NormType.UNPRECONDITIONED
    estimated = recomputed = 0
    for x0 in (1.0, -2.0, 4.0, -6.0):
        for rtol in (1e-12, 0.3):
            kw = dict(x0=x0, rtol=rtol, k=0.4)
            xe, seen_e, trace_e, n_est, n_re = _minimise(method, "richardson", U, True, monkeypatch, **kw)
            xm, seen_m, trace_m, n_mult, _ = _minimise(method, "richardson", U, False, monkeypatch, **kw)
            assert n_mult == 0
            estimated += n_est
            recomputed += n_re
            assert np.array_equal(xe, xm)
            assert len(seen_e) == len(seen_m) and all(np.array_equal(a, b) for a, b in zip(seen_e, seen_m))
            assert [(lam, acc) for _, lam, acc in trace_e] == [(lam, acc) for _, lam, acc in trace_m]
            assert _grad_norm_of(xe, 0.4) <= 1e-10 * _grad_norm_of(np.full(N, x0), 0.4)
    assert estimated >= 8
    if method == "trust":
        assert recomputed >= 1


def test_the_model_is_formed_where_the_residual_does_not_decide_it(monkeypatch):
    """A preconditioned residual norm (|r| not known), or another KSP than Richardson
    (GMRES's reported residual is its recurrence's): H p is formed.  Control: the same
    problem with Richardson's unpreconditioned norm takes the estimate."""
    for ksp_type, norm in (("richardson", PETSc.KSP.NormType.PRECONDITIONED),
                           ("gmres", PETSc.KSP.NormType.UNPRECONDITIONED)):
        xe, _, _, n_est, _ = _minimise("trust", ksp_type, norm, True, monkeypatch, k=0.4)
        assert n_est == 0 and _grad_norm_of(xe, 0.4) <= 1e-9
    xe, _, _, n_est, _ = _minimise("trust", "richardson", PETSc.KSP.NormType.UNPRECONDITIONED, True,
                                   monkeypatch, k=0.4)
    assert n_est >= 1 and _grad_norm_of(xe, 0.4) <= 1e-9


def test_same_verdict_sees_every_threshold_inside_the_interval():
    sv = Minimizer._same_verdict
    assert sv(-0.8, -1.0, 0.01, 1.0)                 # rho in [0.79, 0.81]: > 0.75 throughout
    assert not sv(-0.8, -1.0, 0.1, 1.0)              # rho in [0.73, 0.89]: 0.75 inside
    assert not sv(-0.25, -1.0, 0.05, 1.0)            # 0.25 inside
    assert not sv(-1e-4, -1.0, 0.01, 1.0)            # 1e-4 inside
    assert not sv(0.5, -1.0, 2.0, 1.0)               # pred changes sign
    assert sv(0.5, -1.0, 0.5, 1.0)                   # rho < 0 throughout
    assert sv(-1e-12, 1e-12, 1e-11, 1.0)             # all within the roundoff test
    assert not sv(-1.0, -2e-10, 1.5e-10, 1.0)        # partly within it


@pytest.mark.parametrize("good", [True, False])
def test_a_refreshed_hessian_is_replaced_by_a_fresh_one_where_it_fails(good):
    """Minimizer.refresh (the floor barrier's: the last H brought to the iterate in part)
    makes the iterations after the first stale: a good refresh (here: the exact H, its
    assembly counted as a refresh) serves later iterations; a bad one (H negated: no
    descent) is refused, and the iteration is made again with a fresh H; both converge."""
    x, H, residual, assemble, potential = _problem(0.4)
    x.set(3.0)
    counts = {"assemble": 0, "refresh": 0}

    def counted_assemble(xv):
        counts["assemble"] += 1
        assemble(xv)

    def refresh(xv):
        counts["refresh"] += 1
        assemble(xv)
        if not good:
            H.scale(-1.0)
        return True

    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(H)
    ksp.setType("gmres")
    ksp.getPC().setType("none")
    ksp.setTolerances(rtol=1e-12)
    mz = Minimizer(PETSc, H, ksp, residual, counted_assemble, potential, method="trust", rtol=1e-11)
    mz.refresh = refresh
    assert mz.solve(x), mz.reason
    assert _grad_norm_of(x.getArray(readonly=True), 0.4) <= 1e-10 * _grad_norm_of(np.full(N, 3.0), 0.4)
    assert mz.its > 2 and counts["refresh"] >= 1
    if good:
        # (an iteration on a refreshed H that cuts |g| by less than LAGGED_CUT makes the next
        # one fresh: each iteration is one or the other)
        assert mz.refreshed >= 1 and counts["assemble"] + mz.refreshed == mz.its == mz.fresh_its + mz.refreshed
    else:
        assert counts["assemble"] == mz.its and mz.refreshed == 0
    ksp.destroy()
    H.destroy()
    x.destroy()
