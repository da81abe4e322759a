"""The implicit integrator's Jacobian (petscdeform/solvers/jacobian.py) against central finite
differences of its own residual, and Newton's quadratic convergence.

Collective: `make test` runs it once, under `mpiexec -n 2 python
tests/mpi/run.py` (2 ranks; 7 x 6 and the closed grids split along a1, 5 x 8 along
a2, so ghosts in both directions and across the welded seams are exercised).  The
finite differences are computed by every rank for its own rows from the whole state
(identical on every rank), so no communication happens inside the loop; the errors
are reduced with MPI MAX, so every rank asserts on the same numbers.

The residual is F(R) = K(R) R + c R - G_t with pinned rows c (R_i - R_t,i)
(docs/model.md sections 5-6).  Materials: membrane (distinct eta_ij), constant beta and
xi (eq. 17, whose Jacobian includes d n / d R), each scaled so that its part of J
is comparable to the membrane's (otherwise one term would hide the others' errors
under the relative tolerance).  The states are stretched by 10% and perturbed
by 0.2 h out of plane, so alpha, beta_ij and the bending all matter.
"""
import sys

import numpy as np
import pytest

from petscdeform import _petsc
from petscdeform.model.constraints import PinSet
from petscdeform.solvers.assembly import StiffnessAssembler
from petscdeform.io.options import Config
from petscdeform.mesh.stencil import Operators
from petscdeform.model.elastic import ElasticModel
from petscdeform.mesh.grid import Grid
from petscdeform.timestep.newton import Implicit
from petscdeform.solvers.jacobian import ImplicitSystem
from petscdeform.mesh.restshape import make_rest_shape
from test_model import perturbed  # noqa: E402  (tests/mpi is on sys.path)

PETSc = _petsc.init([sys.argv[0]])

ETA = (0.3, 0.2, 0.4)
FD_TOL = 1e-6          # |J - J_fd| <= FD_TOL * max |J_fd| (measured: 2e-11 .. 2e-10)


def comm():
    return PETSc.COMM_WORLD.tompi4py()


def allmax(x):
    from mpi4py import MPI
    return comm().allreduce(float(x), op=MPI.MAX)


SCENES = {
    "sheet": dict(scene="sheet", grid=(7, 6), sheet_size=(1.3, 0.9), sheet_plane="xz"),
    "sheet58": dict(scene="sheet", grid=(5, 8), sheet_size=(0.9, 1.3), sheet_plane="xy"),
    "cylinder": dict(scene="cylinder", seam="welded", grid=(8, 5), cylinder_radius=1.0, cylinder_length=1.5),
    "torus": dict(scene="torus", grid=(6, 6), torus_radii=(1.0, 0.4)),
    # 4 nodes around a periodic a1 with the 5x5 stencil: offsets -2 and +2 are the same
    # node, so the Jacobian's duplicate columns are merged
    "torus4": dict(scene="torus", grid=(4, 5), torus_radii=(1.0, 0.4)),
    "sphere": dict(scene="sphere", seam="open", grid=(8, 5), sphere_radius=1.0),
}


class Case:
    """The package objects of one scene, as simulation.py builds them, and Implicit."""

    def __init__(self, scene, material="membrane", pins=(), method="row", mass=1e-3, dt=0.05,
                 damping=0.0, integrator=Implicit):
        kw = dict(SCENES[scene])
        cfg0 = Config(**kw)
        M, N = cfg0.grid
        shape0 = make_rest_shape(cfg0, M, N)
        h = min(shape0.h1, shape0.h2)
        self.h = h
        mat = {"membrane": {}, "beta": dict(beta=0.3 * h ** 2),
               "xi": dict(xi=(0.2 * h ** 2, 0.1 * h ** 2, 0.3 * h ** 2))}[material]
        self.cfg = cfg = Config(eta=ETA, pins=tuple(pins), constraint_method=method, mass=mass, dt=dt,
                                damping=damping, integrator="implicit", **mat, **kw)
        self.M, self.N = M, N
        self.shape = shape = make_rest_shape(cfg, M, N)
        self.grid = grid = Grid(PETSc, M, N, cfg.stencil_width, shape.periodic)
        p = self.patch = grid.patch
        ops = Operators(p, M, N, shape.periodic, shape.h1, shape.h2)
        self.model = ElasticModel(ops, shape.positions(p.global_m(), p.global_n()), cfg.eta, cfg.xi, cfg.beta)
        self.pins = PinSet(p, cfg.pins, M, N)
        self.integ = integrator(PETSc, grid, self.model, self.pins, cfg)
        self.rest = shape.positions(np.arange(M), np.arange(N))          # natural (N, M, 3)
        ao = grid.da1.getAO()
        self.petsc2nat = np.asarray(ao.petsc2app(np.arange(M * N, dtype=PETSc.IntType)))
        self.pinned_nat = np.zeros(3 * M * N, bool)
        for (i, j) in cfg.pins:
            self.pinned_nat[3 * (j * M + i):3 * (j * M + i) + 3] = True

    def ghosted(self, full):
        p = self.patch
        return full[np.ix_(p.global_n() % self.N, p.global_m() % self.M)]

    def owned(self, full):
        return np.ascontiguousarray(self.ghosted(full)[self.patch.owned]).reshape(-1, 3)

    def states(self, seed=1):
        """(R, R_t, V, F): R stretched 10% + 0.2 h noise; R_t, V random; pins hold."""
        h = self.h
        R = perturbed(self.rest * 1.1, seed, 0.2 * h)
        Rt = perturbed(self.rest, seed + 1, 0.1 * h)
        V = perturbed(np.zeros_like(self.rest), seed + 2, 1.0)
        F = np.broadcast_to(self.cfg.mass * np.array([0.0, -9.8, 0.0]), self.rest.shape).copy()
        for (i, j) in self.cfg.pins:
            R[j, i] = Rt[j, i]
            V[j, i] = 0.0
            F[j, i] = 0.0
        return R, Rt, V, F

    def prepare(self, Rt, V, F):
        self.integ.prepare(self.owned(Rt), self.owned(V), self.owned(F), self.cfg.dt)

    def dense_rows(self, indptr, indices, data):
        """This rank's rows (3 n_own, 3 M N) with natural-order columns 3 (n M + m) + a."""
        nrow = len(indptr) - 1
        out = np.zeros((nrow, 3 * self.M * self.N))
        rows = np.repeat(np.arange(nrow), np.diff(indptr))
        cols = 3 * self.petsc2nat[np.asarray(indices) // 3] + np.asarray(indices) % 3
        np.add.at(out, (rows, cols), data)
        return out

    def row_dofs(self):
        """The natural dof 3 (n M + m) + a of each of this rank's rows of J."""
        r0, r1 = self.integ.J.getOwnershipRange()
        r = np.arange(r0, r1)
        return 3 * self.petsc2nat[r // 3] + r % 3

    def assembled(self, R):
        """J at R as PETSc holds it (MatGetValuesCSR of the assembled matrix)."""
        self.integ.assemble_jacobian(self.ghosted(R))
        return self.dense_rows(*self.integ.J.getValuesCSR())

    def fd(self, R, eps=None):
        """Central differences of the residual, column by natural dof."""
        eps = eps or 1e-6 * np.abs(self.rest).max()
        n = 3 * self.M * self.N
        out = np.zeros((3 * self.patch.owned_shape[0] * self.patch.owned_shape[1], n))
        for d in range(n):
            Rp = R.copy()
            Rp.reshape(-1)[d] += eps
            Rm = R.copy()
            Rm.reshape(-1)[d] -= eps
            out[:, d] = (self.integ.residual(self.ghosted(Rp)).reshape(-1)
                         - self.integ.residual(self.ghosted(Rm)).reshape(-1)) / (2 * eps)
        return out


def fd_error(case, R, J):
    """(max |J - J_fd| over the compared columns, max |J_fd|), reduced over the ranks.
    'symmetric' and 'celniker' zero the pinned columns of the free rows (the Newton
    updates are 0 there), so only the free columns are compared for them."""
    Jf = case.fd(R)
    cols = np.ones(Jf.shape[1], bool) if case.cfg.constraint_method == "row" else ~case.pinned_nat
    return allmax(np.abs(J - Jf)[:, cols].max()), allmax(np.abs(Jf).max())


SHEET_PINS = ((0, 5), (6, 5), (3, 2))
FD_CASES = [
    ("sheet", "membrane", (), "row"),
    ("sheet", "membrane", SHEET_PINS, "row"),
    ("sheet", "membrane", SHEET_PINS, "symmetric"),
    ("sheet", "membrane", SHEET_PINS, "celniker"),
    ("sheet", "beta", SHEET_PINS, "row"),
    ("sheet", "xi", SHEET_PINS, "row"),
    ("sheet", "xi", SHEET_PINS, "celniker"),
    ("sheet58", "membrane", ((0, 7), (4, 7)), "row"),
    ("sheet58", "xi", ((0, 7), (4, 7)), "symmetric"),
    ("cylinder", "membrane", ((0, 4),), "row"),
    ("cylinder", "xi", ((0, 4), (4, 4)), "row"),
    ("torus", "xi", (), "row"),
    ("torus4", "xi", ((1, 2),), "row"),
    ("sphere", "xi", ((0, 2),), "row"),
]
FD_IDS = [f"{s}-{m}-{'pins' if p else 'free'}-{meth}" for s, m, p, meth in FD_CASES]


@pytest.mark.parametrize("scene,material,pins,method", FD_CASES, ids=FD_IDS)
def test_jacobian_matches_finite_differences(scene, material, pins, method):
    """The assembled AIJ Jacobian equals central finite differences of the residual
    to FD_TOL of its largest entry, on every row and every (compared) column; its
    pinned rows are exactly c I; with 'symmetric'/'celniker' its pinned columns of
    free rows are exactly 0."""
    case = Case(scene, material, pins, method)
    R, Rt, V, F = case.states()
    case.prepare(Rt, V, F)
    J = case.assembled(R)
    err, scale = fd_error(case, R, J)
    assert scale > 0
    assert err <= FD_TOL * scale, f"|J - J_fd| = {err:.3g}, max |J_fd| = {scale:.3g}"
    if pins:
        c = case.integ.c
        nat = case.row_dofs()
        rows = case.pinned_nat[nat]
        expect = np.zeros((int(rows.sum()), J.shape[1]))
        expect[np.arange(len(expect)), nat[rows]] = c
        assert np.array_equal(J[rows], expect), "a pinned row is not c I"
        if method != "row":
            assert allmax(np.abs(J[~rows][:, case.pinned_nat]).max(initial=0.0)) == 0.0


def _without(keys_to_drop):
    """An Implicit whose d w/dR blocks lack some keys (controls: the FD test must see it)."""
    class PartialSystem(ImplicitSystem):
        def _derivative_blocks(self, Rg, dR, dX):
            full = super()._derivative_blocks(Rg, dR, dX)
            return {k: v for k, v in full.items() if not keys_to_drop(k)}

    class Partial(Implicit):
        system_class = PartialSystem
    return Partial


@pytest.mark.parametrize("material,drop,what", [
    ("membrane", lambda k: True, "d alpha/dR"),
    ("xi", lambda k: k[1] in ("t1", "t2"), "d n/dR"),
    ("xi", lambda k: k[0] in ("11", "12", "22") and k[1] == k[0], "n . D_ij dR"),
])
def test_controls_each_derivative_term_is_seen(material, drop, what):
    """Controls: dropping a part of the derivative (all of d alpha/dR, or xi's d n/dR,
    or xi's n . D_ij dR) makes the same comparison fail by far more than FD_TOL, so
    the test above checks every part and is not passing by the K (x) I3 part alone."""
    case = Case("sheet", material, SHEET_PINS, "row", integrator=_without(drop))
    R, Rt, V, F = case.states()
    case.prepare(Rt, V, F)
    err, scale = fd_error(case, R, case.assembled(R))
    assert err > 1e3 * FD_TOL * scale, f"dropping {what} left |J - J_fd| = {err:.3g} (scale {scale:.3g})"


@pytest.mark.parametrize("scene,material", [("sheet", "membrane"), ("sheet", "beta"), ("sheet", "xi"),
                                            ("cylinder", "xi")])
def test_residual_is_the_model(scene, material):
    """The residual's K(R) R is the semi-implicit assembler's K(R) R (an independent
    implementation, tests/mpi/test_model.py checks it against docs/model.md's loops):
    F = K(R) R + c R - G_t with G_t = F_t + c R_t + (mu/dt - gamma/2) V_t (eq. 24),
    pinned rows c (R - R_t)."""
    pins = ((0, 4),) if scene == "cylinder" else SHEET_PINS
    case = Case(scene, material, pins, "row", mass=0.7, dt=0.02, damping=0.4)
    R, Rt, V, F = case.states(seed=4)
    case.prepare(Rt, V, F)
    asm = StiffnessAssembler(PETSc, case.grid, case.model, case.pins, "row", 0.0)
    c = case.integ.c
    mu, gamma, dt = 0.7, 0.4, 0.02
    assert c == mu / dt ** 2 + gamma / (2 * dt)
    KR = asm.multiply_K(case.ghosted(R))
    G = case.owned(F) + c * case.owned(Rt) + (mu / dt - gamma / 2) * case.owned(V)
    want = KR + c * case.owned(R) - G
    pinned = case.pins.owned_mask.reshape(-1)
    want[pinned] = c * (case.owned(R) - case.owned(Rt))[pinned]
    got = case.integ.residual(case.ghosted(R))
    assert allmax(np.abs(got - want).max(initial=0.0)) <= 1e-12 * allmax(np.abs(KR).max(initial=0.0) + c)


@pytest.mark.parametrize("material", ["membrane", "beta"])
def test_symmetric_elimination_keeps_J_symmetric(material):
    """With -constraint_method symmetric the membrane and constant-beta Jacobians
    (the Hessian of the energy + c I, pinned rows and columns c I) are symmetric, and
    PETSc is told so; 'row' is not symmetric (pinned rows only); xi never is."""
    case = Case("sheet", material, SHEET_PINS, "symmetric")
    R, Rt, V, F = case.states()
    case.prepare(Rt, V, F)
    case.integ.assemble_jacobian(case.ghosted(R))
    J = case.integ.J
    assert case.integ.symmetric and J.isSymmetricKnown() == (True, True)
    Jt = J.duplicate(copy=True)
    Jt.transpose()
    Jt.axpy(-1.0, J)
    assert Jt.norm(PETSc.NormType.INFINITY) <= 1e-13 * J.norm(PETSc.NormType.INFINITY)
    row = Case("sheet", material, SHEET_PINS, "row")
    assert not row.integ.symmetric
    assert not Case("sheet", "xi", (), "symmetric").integ.symmetric


# --------------------------------------------------------------------------
# Newton's convergence
# --------------------------------------------------------------------------
def newton_history(material, integrator=Implicit, scale=1.2, dt=0.05, mass=0.05):
    """One step from a uniformly stretched sheet (R_t = scale x rest, V_t = 0,
    gravity), exact linear solves (MUMPS LU), tolerances at roundoff; returns the
    residual norms ||F_k|| and the SNES reason."""
    case = Case("sheet", material, ((0, 5), (6, 5)), "row", mass=mass, dt=dt, integrator=integrator)
    integ = case.integ
    integ.ksp.setType("preonly")
    integ.ksp.getPC().setType("lu")
    integ.ksp.getPC().setFactorSolverType("mumps")
    integ.user_atol = True                     # keep the roundoff-level tolerances below
    integ.snes.setTolerances(rtol=1e-14, atol=1e-50, stol=1e-16, max_it=40)
    Rt = case.rest * scale
    for (i, j) in case.cfg.pins:
        Rt[j, i] = case.rest[j, i]
    V = np.zeros_like(Rt)
    F = np.broadcast_to(mass * np.array([0.0, -9.8, 0.0]), Rt.shape).copy()
    for (i, j) in case.cfg.pins:
        F[j, i] = 0.0
    from petscdeform.errors import SolveFailure
    try:
        integ.step(case.ghosted(Rt), case.owned(Rt), case.owned(V), case.owned(F), dt)
    except SolveFailure:
        pass
    return np.array(integ.fnorms), integ.snes.getConvergedReason()


def orders(fn, floor=1e-12):
    """Observed orders q_k = log(e_{k+1}/e_k) / log(e_k/e_{k-1}), e = ||F_k||/||F_0||,
    over the iterates above the roundoff floor."""
    e = fn / fn[0]
    q = []
    for k in range(1, len(e) - 1):
        if e[k + 1] > floor and e[k] < e[k - 1] and e[k + 1] < e[k]:
            q.append(np.log(e[k + 1] / e[k]) / np.log(e[k] / e[k - 1]))
    return q


def reach(fn, factor):
    """The first iteration with ||F_k|| <= factor ||F_0|| (inf if none)."""
    k = np.nonzero(fn <= factor * fn[0])[0]
    return int(k[0]) if len(k) else np.inf


@pytest.mark.parametrize("material", ["membrane", "beta", "xi"])
def test_newton_converges_quadratically(material):
    """From a 20%-stretched start Newton with the exact Jacobian reaches roundoff in a
    few iterations and its observed order reaches 2 (>= 1.8); the control with the d
    w/dR blocks removed (a Picard iteration on K(R) (x) I3 + c I) converges only
    linearly: it needs at least 3 times as many iterations to reduce ||F|| by 1e-8
    (or never does).  (Measured: membrane 5 iterations, beta 5, xi 14 (its first
    ones line-searched); Picard 30-40, or a line-search failure with xi.)"""
    fn, reason = newton_history(material)
    assert reason > 0, f"Newton did not converge: reason {reason}, ||F|| {fn}"
    assert len(fn) - 1 <= 20 and fn[-1] <= 1e-12 * fn[0], fn
    q = orders(fn)
    assert q and max(q[-3:]) >= 1.8, f"orders {q} from ||F|| {fn}"
    fp, _ = newton_history(material, integrator=_without(lambda k: True))
    assert reach(fp, 1e-8) >= 3 * reach(fn, 1e-8), f"Newton ||F|| {fn}, Picard ||F|| {fp}"
