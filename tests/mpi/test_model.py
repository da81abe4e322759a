"""In-process checks of the discrete model (docs/model.md sections 2-6) against an
independent, plain-loop transcription of docs/model.md written out here.

These tests are collective: `make test` runs them once, under `mpiexec -n 2
python tests/mpi/run.py` (every rank runs every test; `pytest tests/mpi` runs
them on 1 rank too).  Every
quantity that is asserted on is first gathered to all ranks (allgather), so
each rank asserts on identical data and the ranks never diverge.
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
from petscdeform.mesh.restshape import make_rest_shape

PETSc = _petsc.init([sys.argv[0]])

M, N = 7, 6
SIZE = (1.3, 0.9)
ETA = (0.3, 0.2, 0.4)
MATERIALS = {
    "membrane": dict(xi=(0.0, 0.0, 0.0), beta=None),
    "beta": dict(xi=(0.0, 0.0, 0.0), beta=5.0),
    "xi": dict(xi=(0.7, 0.3, 0.5), beta=None),
}
CASES = [(plane, mat) for plane in ("xy", "xz") for mat in MATERIALS]
# 7 x 6 splits along a1 on 2 ranks, 5 x 8 along a2: both ghost directions get exercised
GRID_CASES = [(plane, mat, (M, N)) for plane, mat in CASES] + [("xy", "beta", (5, 8)),
                                                               ("xz", "xi", (5, 8))]
IJ = ((1, 1), (1, 2), (2, 1), (2, 2))
COMP = {(1, 1): 0, (1, 2): 1, (2, 1): 1, (2, 2): 2}      # eta_ij, xi_ij component


def comm():
    return PETSc.COMM_WORLD.tompi4py()


# --------------------------------------------------------------------------
# the package objects for one case
# --------------------------------------------------------------------------
class Setup:
    def __init__(self, plane, material, pins=(), method="row", c=0.0, origin=(0.0, 0.0, 0.0),
                 grid=(M, N), size=SIZE):
        mat = MATERIALS[material]
        self.cfg = Config(grid=grid, sheet_size=size, sheet_plane=plane, origin=origin, eta=ETA,
                          xi=mat["xi"], beta=mat["beta"], pins=tuple(pins), constraint_method=method)
        self.M, self.N = grid
        self.shape = make_rest_shape(self.cfg, self.M, self.N)
        self.grid = Grid(PETSc, self.M, self.N, self.cfg.stencil_width, self.shape.periodic)
        p = self.patch = self.grid.patch
        self.ops = Operators(p, self.M, self.N, self.shape.periodic, self.shape.h1, self.shape.h2)
        self.rest_g = self.shape.positions(p.global_m(), p.global_n())
        self.model = ElasticModel(self.ops, self.rest_g, self.cfg.eta, self.cfg.xi, self.cfg.beta)
        self.pins = PinSet(p, self.cfg.pins)
        self.asm = StiffnessAssembler(PETSc, self.grid, self.model, self.pins, method, c)
        # the whole rest shape in natural order (N, M, 3), identical on every rank
        self.rest = self.shape.positions(np.arange(self.M), np.arange(self.N))
        ao = self.grid.da1.getAO()
        self.perm = np.asarray(ao.app2petsc(np.arange(self.M * self.N, dtype=PETSc.IntType)))

    def ghosted(self, full):
        """The ghosted patch (gny, gnx, 3) of a natural (N, M, 3) array."""
        p = self.patch
        return full[np.ix_(p.global_n() % self.N, p.global_m() % self.M)]

    def dense(self, Rg_full, c=None):
        """Assemble at the natural state Rg_full; the whole matrix, natural order (MN, MN)."""
        if c is not None:
            self.asm.c = c
        corr = self.asm.assemble(self.ghosted(Rg_full))
        A = self.asm.A
        r0, r1 = A.getOwnershipRange()
        indptr, indices, data = A.getValuesCSR()
        n = self.M * self.N
        block = np.zeros((r1 - r0, n))
        for i in range(r1 - r0):
            block[i, indices[indptr[i]:indptr[i + 1]]] = data[indptr[i]:indptr[i + 1]]
        full = np.zeros((n, n))
        for s, b in comm().allgather((r0, block)):
            full[s:s + b.shape[0]] = b
        corr_nat = None if corr is None else self.gather_owned(corr).reshape(-1, 3)
        return full[np.ix_(self.perm, self.perm)], corr_nat

    def gather_owned(self, arr):
        """(n_own, 3) owned array -> natural (N, M, 3) on every rank."""
        p = self.patch
        out = np.zeros((self.N, self.M, 3))
        for ys, ye, xs, xe, a in comm().allgather((p.ys, p.ye, p.xs, p.xe,
                                                   np.asarray(arr).reshape(p.owned_shape + (3,)))):
            out[ys:ye, xs:xe] = a
        return out

    def product(self, full):
        """multiply_K at the natural state `full`, gathered (N, M, 3)."""
        return self.gather_owned(self.asm.multiply_K(self.ghosted(full)))


def perturbed(rest, seed, amp):
    """rest + amp * N(0,1) noise in all three coordinates (out of plane too), the
    same array on every rank (generated on rank 0 and broadcast)."""
    noise = np.random.default_rng(seed).standard_normal(rest.shape) if comm().rank == 0 else None
    return rest + amp * comm().bcast(noise, root=0)


def rotation(seed):
    q, r = np.linalg.qr(np.random.default_rng(seed).standard_normal((3, 3)))
    q = q * np.sign(np.diag(r))
    if np.linalg.det(q) < 0:
        q[:, 0] = -q[:, 0]
    return q


# --------------------------------------------------------------------------
# docs/model.md sections 2-4, transcribed in plain loops over nodes
# --------------------------------------------------------------------------
class Reference:
    """docs/model.md's formulas for an open sheet, node by node.  r is (N, M, 3), r[n, m]."""

    def __init__(self, h1, h2, eta, xi, beta, r0):
        self.h = {1: h1, 2: h2}
        self.eta, self.xi, self.beta = eta, xi, beta
        self.N, self.M = r0.shape[:2]
        self.G0 = self.metric(r0)
        self.B0 = self.curvature(r0)

    def exists(self, m, n):
        return 0 <= m < self.M and 0 <= n < self.N

    def step(self, i):
        return (1, 0) if i == 1 else (0, 1)

    def D_plus(self, r, i, m, n):
        """D_i+ r at (m, n), or None where node +1 is missing."""
        dm, dn = self.step(i)
        if not self.exists(m + dm, n + dn):
            return None
        return (r[n + dn, m + dm] - r[n, m]) / self.h[i]

    def D2_plus(self, r, ij, m, n):
        """D_ij+ r at (m, n), or None where a node it reads is missing."""
        h1, h2 = self.h[1], self.h[2]
        if ij == (1, 1):
            if not (self.exists(m - 1, n) and self.exists(m + 1, n)):
                return None
            return (r[n, m + 1] - 2 * r[n, m] + r[n, m - 1]) / h1 ** 2
        if ij == (2, 2):
            if not (self.exists(m, n - 1) and self.exists(m, n + 1)):
                return None
            return (r[n + 1, m] - 2 * r[n, m] + r[n - 1, m]) / h2 ** 2
        if not self.exists(m + 1, n + 1):
            return None
        return (r[n + 1, m + 1] - r[n, m + 1] - r[n + 1, m] + r[n, m]) / (h1 * h2)

    def tangent(self, r, i, m, n):
        dm, dn = self.step(i)
        nxt, prv = self.exists(m + dm, n + dn), self.exists(m - dm, n - dn)
        if nxt and prv:
            return (r[n + dn, m + dm] - r[n - dn, m - dm]) / (2 * self.h[i])
        if nxt:
            return (r[n + dn, m + dm] - r[n, m]) / self.h[i]
        return (r[n, m] - r[n - dn, m - dm]) / self.h[i]

    def normal(self, r, m, n):
        c = np.cross(self.tangent(r, 1, m, n), self.tangent(r, 2, m, n))
        norm = np.sqrt(c @ c)
        return c / norm if norm > 0 else np.zeros(3)

    def metric(self, r):
        """G_ij[n][m] (None where D_i+ or D_j+ is undefined); keys 11, 12, 22."""
        G = {}
        for ij in ((1, 1), (1, 2), (2, 2)):
            G[ij] = [[None] * self.M for _ in range(self.N)]
            for n in range(self.N):
                for m in range(self.M):
                    a, b = self.D_plus(r, ij[0], m, n), self.D_plus(r, ij[1], m, n)
                    if a is not None and b is not None:
                        G[ij][n][m] = float(a @ b)
        return G

    def curvature(self, r):
        B = {}
        for ij in ((1, 1), (1, 2), (2, 2)):
            B[ij] = [[None] * self.M for _ in range(self.N)]
            for n in range(self.N):
                for m in range(self.M):
                    d = self.D2_plus(r, ij, m, n)
                    if d is not None:
                        B[ij][n][m] = float(self.normal(r, m, n) @ d)
        return B

    @staticmethod
    def sym(ij):
        return (1, 2) if ij == (2, 1) else ij

    def alpha(self, r):
        G = self.metric(r)
        out = {}
        for ij in IJ:
            k = self.sym(ij)
            out[ij] = np.zeros((self.N, self.M))
            for n in range(self.N):
                for m in range(self.M):
                    if G[k][n][m] is not None:
                        out[ij][n, m] = self.eta[COMP[ij]] * (G[k][n][m] - self.G0[k][n][m])
        return out

    def beta_ij(self, r):
        B = self.curvature(r)
        out = {}
        for ij in IJ:
            k = self.sym(ij)
            out[ij] = np.zeros((self.N, self.M))
            for n in range(self.N):
                for m in range(self.M):
                    if B[k][n][m] is None:
                        continue
                    if self.beta is not None:
                        out[ij][n, m] = self.beta
                    else:
                        out[ij][n, m] = self.xi[COMP[ij]] * (B[k][n][m] - self.B0[k][n][m])
        return out

    def force(self, r):
        """e = sum_ij [-D_i-(p_ij) + D_ij-(q_ij)], p and q zero outside the grid."""
        alpha, beta = self.alpha(r), self.beta_ij(r)
        h1, h2 = self.h[1], self.h[2]
        zero = np.zeros(3)
        e = np.zeros((self.N, self.M, 3))
        for ij in IJ:
            i, j = ij
            p = np.zeros((self.N, self.M, 3))
            q = np.zeros((self.N, self.M, 3))
            for n in range(self.N):
                for m in range(self.M):
                    dj = self.D_plus(r, j, m, n)
                    if dj is not None and self.D_plus(r, i, m, n) is not None:
                        p[n, m] = alpha[ij][n, m] * dj
                    dij = self.D2_plus(r, ij, m, n)
                    if dij is not None:
                        q[n, m] = beta[ij][n, m] * dij

            def P(a, m, n):
                return a[n, m] if self.exists(m, n) else zero

            for n in range(self.N):
                for m in range(self.M):
                    dm, dn = self.step(i)
                    e[n, m] -= (P(p, m, n) - P(p, m - dm, n - dn)) / self.h[i]
                    if ij == (1, 1):
                        e[n, m] += (P(q, m + 1, n) - 2 * P(q, m, n) + P(q, m - 1, n)) / h1 ** 2
                    elif ij == (2, 2):
                        e[n, m] += (P(q, m, n + 1) - 2 * P(q, m, n) + P(q, m, n - 1)) / h2 ** 2
                    else:   # D12- q = D1-(D2- q)
                        e[n, m] += (P(q, m, n) - P(q, m, n - 1) - P(q, m - 1, n)
                                    + P(q, m - 1, n - 1)) / (h1 * h2)
        return e

    # the "equivalently" form: sparse operators with undefined rows zeroed
    def operator(self, kind):
        n_nodes = self.M * self.N
        D = np.zeros((n_nodes, n_nodes))
        for n in range(self.N):
            for m in range(self.M):
                row = n * self.M + m
                basis = np.zeros((self.N, self.M, 1))
                for nn in range(self.N):
                    for mm in range(self.M):
                        basis[:] = 0.0
                        basis[nn, mm] = 1.0
                        if kind in (1, 2):
                            v = self.D_plus(basis, kind, m, n)
                        else:
                            v = self.D2_plus(basis, kind, m, n)
                        if v is not None:
                            D[row, nn * self.M + mm] = v[0]
        return D

    def matrix(self, r):
        """K = sum_ij D_i+^T diag(alpha_ij) D_j+ + sum_ij D_ij+^T diag(beta_ij) D_ij+."""
        alpha, beta = self.alpha(r), self.beta_ij(r)
        D = {1: self.operator(1), 2: self.operator(2)}
        K = np.zeros((self.M * self.N,) * 2)
        for ij in IJ:
            K += D[ij[0]].T @ np.diag(alpha[ij].reshape(-1)) @ D[ij[1]]
        if self.beta is not None or any(x != 0 for x in self.xi):
            for ij in IJ:
                Dij = self.operator(self.sym(ij))
                K += Dij.T @ np.diag(beta[ij].reshape(-1)) @ Dij
        return K


def reference_for(s):
    return Reference(s.shape.h1, s.shape.h2, s.cfg.eta, s.cfg.xi, s.cfg.beta, s.rest)


def state_for(s, seed=1):
    """A random state near rest: amplitude 0.1 min(h1, h2), out of plane too."""
    return perturbed(s.rest, seed, 0.1 * min(s.shape.h1, s.shape.h2))


# --------------------------------------------------------------------------
# 1. K is symmetric, and K(r) and K(r) r are docs/model.md's
# --------------------------------------------------------------------------
@pytest.mark.parametrize("plane,material,grid", GRID_CASES)
def test_stiffness_symmetric_and_matches_model(plane, material, grid):
    """K(r) (c = 0, no pins) is symmetric, its entries are docs/model.md section 4's
    sum_ij D_i+^T diag(alpha_ij) D_j+ + sum_ij D_ij+^T diag(beta_ij) D_ij+ and
    K(r) r equals the loop formula e = sum_ij [-D_i-(p_ij) + D_ij-(q_ij)] at a
    randomly perturbed (non-flat, B != 0) state, with distinct eta_ij and each
    material: membrane only, constant beta, and xi (eq. 17)."""
    s = Setup(plane, material, grid=grid)
    r = state_for(s)
    ref = reference_for(s)
    # the state really is bent and stretched, so beta_ij (xi case) and alpha_ij are nonzero
    B = ref.curvature(r)
    assert max(abs(v) for row in B[(1, 1)] for v in row if v is not None) > 1e-3
    K, _ = s.dense(r, c=0.0)
    kmax = np.abs(K).max()
    assert kmax > 0
    assert np.abs(K - K.T).max() <= 1e-12 * kmax, "K is not symmetric"

    Kref = ref.matrix(r)
    assert np.abs(K - Kref).max() <= 1e-10 * np.abs(Kref).max(), \
        f"K's entries differ from docs/model.md by {np.abs(K - Kref).max():.3g} (max |K| {np.abs(Kref).max():.3g})"

    e_ref = ref.force(r)
    emax = np.abs(e_ref).max()
    assert emax > 0
    e_mat = (K @ r.reshape(-1, 3)).reshape(r.shape)
    e_mul = s.product(r)
    assert np.abs(e_mat - e_ref).max() <= 1e-10 * emax, \
        f"assembled K(r) r differs from docs/model.md's e by {np.abs(e_mat - e_ref).max():.3g} (max |e| {emax:.3g})"
    assert np.abs(e_mul - e_ref).max() <= 1e-10 * emax, \
        f"multiply_K differs from docs/model.md's e by {np.abs(e_mul - e_ref).max():.3g} (max |e| {emax:.3g})"


# --------------------------------------------------------------------------
# 2. rigid motions are force-free
# --------------------------------------------------------------------------
@pytest.mark.parametrize("plane,material", CASES)
def test_rigid_motion_is_force_free(plane, material):
    """A rotated (arbitrary 3-D rotation Q) and shifted copy Q r0 + s of the rest
    shape has G = G0 and B = B0 (and, for a flat rest shape, zero second
    differences), so K(Q r0 + s)(Q r0 + s) = 0 to roundoff for every material.
    The tolerance is relative to the force of a small (0.1 h) random deformation;
    a control copy stretched by 2% must exceed it a thousandfold."""
    s = Setup(plane, material, origin=(0.2, -0.1, 0.3))
    e_scale = np.abs(s.product(state_for(s))).max()
    Q = rotation(7)
    shift = np.array([0.7, -0.4, 1.1])
    moved = s.rest @ Q.T + shift
    e = s.product(moved)
    assert np.abs(e).max() <= 1e-10 * e_scale, \
        f"rigid motion gives force {np.abs(e).max():.3g} (scale {e_scale:.3g})"
    K, _ = s.dense(moved, c=0.0)
    assert np.abs(K @ moved.reshape(-1, 3)).max() <= 1e-10 * e_scale
    stretched = (s.rest * 1.02) @ Q.T + shift
    assert np.abs(s.product(stretched)).max() > 1e3 * 1e-10 * e_scale, \
        "a stretched copy should be far from force-free"


# --------------------------------------------------------------------------
# 3. the rest state is force-free
# --------------------------------------------------------------------------
@pytest.mark.parametrize("plane,material", CASES)
def test_rest_state_is_force_free(plane, material):
    """G0, B0 come from the same discrete formulas as G, B, so the rest shape has
    alpha = 0 (and beta = 0 for xi) exactly, and K(r0) r0 = 0 to roundoff; for the
    membrane K(r0) itself is the zero matrix."""
    s = Setup(plane, material, origin=(0.5, 0.25, -0.75))
    e_scale = np.abs(s.product(state_for(s))).max()
    e = s.product(s.rest)
    assert np.abs(e).max() <= 1e-12 * e_scale, f"rest force {np.abs(e).max():.3g} (scale {e_scale:.3g})"
    K, _ = s.dense(s.rest, c=0.0)
    assert np.abs(K @ s.rest.reshape(-1, 3)).max() <= 1e-12 * e_scale
    if material == "membrane":
        assert np.abs(K).max() == 0.0


# --------------------------------------------------------------------------
# fixed points (docs/model.md section 6)
# --------------------------------------------------------------------------
PINS = ((0, N - 1), (M - 1, N - 1), (3, 2))


@pytest.mark.parametrize("method", ["row", "symmetric", "celniker"])
def test_constraint_matrix(method):
    """A = K + cI with the pins applied as docs/model.md section 6 says: 'row' replaces
    each pinned row by c on the diagonal; 'symmetric' also zeroes the pinned
    columns and returns K[free, pinned] R_pinned as the right-hand-side
    correction (so A stays symmetric and the solution is the row method's);
    'celniker' drops row and column without the correction."""
    c = 50.0
    s = Setup("xz", "beta", pins=PINS, method=method)
    r = state_for(s, seed=3)
    K, _ = Setup("xz", "beta").dense(r, c=0.0)         # unconstrained K(r)
    A, corr = s.dense(r, c=c)
    n = M * N
    pinned = np.zeros(n, bool)
    for (i, j) in PINS:
        pinned[j * M + i] = True
    expect = K + c * np.eye(n)
    expect[pinned] = 0.0
    expect[pinned, pinned] = c
    if method != "row":
        expect[:, pinned] = 0.0          # pinned columns of the free rows
        expect[pinned, pinned] = c
    scale = np.abs(expect).max()
    assert np.abs(A - expect).max() <= 1e-12 * scale
    if method == "symmetric":
        assert np.abs(A - A.T).max() <= 1e-12 * scale
        Rn = r.reshape(-1, 3)
        want = np.where(pinned[:, None], 0.0, K[:, pinned] @ Rn[pinned])
        assert corr is not None and np.abs(corr - want).max() <= 1e-12 * np.abs(want).max()
        # same solution as the row method for any right-hand side with G_pin = c R_pin
        G = perturbed(np.zeros((N, M, 3)), 4, 1.0).reshape(-1, 3)
        G[pinned] = c * Rn[pinned]
        A_row = K + c * np.eye(n)
        A_row[pinned] = 0.0
        A_row[pinned, pinned] = c
        x_row = np.linalg.solve(A_row, G)
        x_sym = np.linalg.solve(A, G - corr)
        assert np.abs(x_row - x_sym).max() <= 1e-10 * np.abs(x_row).max()
    elif method == "celniker":
        assert corr is None


# --------------------------------------------------------------------------
# one semi-implicit step (docs/model.md section 5)
# --------------------------------------------------------------------------
@pytest.mark.parametrize("material", ["membrane", "beta"])
def test_semi_implicit_step(material):
    """One SemiImplicit.step from a perturbed state with a random velocity,
    damping and pins equals a dense solve of eqs. 22-25: (K(R_t) + cI) R' =
    F + c R_t + (mu/dt - gamma/2) V_t with pinned rows c R' = c R_t, and
    V' = (R' - R_t)/dt; pinned nodes keep R_t exactly."""
    from dataclasses import replace
    from petscdeform.timestep.semi_implicit import SemiImplicit
    s = Setup("xz", material, pins=PINS)
    mu, gamma, dt = 0.7, 0.4, 0.02
    cfg = replace(s.cfg, mass=mu, damping=gamma, dt=dt)
    integ = SemiImplicit(PETSc, s.grid, s.model, s.pins, cfg)
    r = state_for(s, seed=5)
    v = perturbed(np.zeros_like(r), 6, 0.5)
    f = np.broadcast_to(mu * np.array([0.0, -9.8, 0.0]), r.shape).copy()
    n = M * N
    pinned = np.zeros(n, bool)
    for (i, j) in PINS:
        pinned[j * M + i] = True
    f.reshape(-1, 3)[pinned] = 0.0
    o = s.patch.owned
    own = lambda a: np.ascontiguousarray(s.ghosted(a)[o]).reshape(-1, 3)  # noqa: E731
    res = integ.step(s.ghosted(r), own(r), own(v), own(f), dt)
    Rn, Vn = res.R, res.V
    Rn, Vn = s.gather_owned(Rn).reshape(-1, 3), s.gather_owned(Vn).reshape(-1, 3)

    c = mu / dt ** 2 + gamma / (2 * dt)
    K = reference_for(s).matrix(r)
    A = K + c * np.eye(n)
    A[pinned] = 0.0
    A[pinned, pinned] = c
    R, V = r.reshape(-1, 3), v.reshape(-1, 3)
    G = f.reshape(-1, 3) + c * R + (mu / dt - gamma / 2) * V
    G[pinned] = c * R[pinned]
    want = np.linalg.solve(A, G)
    L = np.abs(R).max()
    assert np.abs(Rn - want).max() <= 1e-10 * L
    assert np.abs(Vn - (want - R) / dt).max() <= 1e-10 * L / dt
    assert np.array_equal(Rn[pinned], R[pinned])
    assert np.all(Vn[pinned] == 0.0)
