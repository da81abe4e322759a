"""In-process checks of the closed scenes (docs/model.md sections 1-4 and 7,
docs/interface.md 'Scene'): cylinder and sphere with an open or a welded seam, and
the torus (welded both ways).

These tests are collective: `make test` runs them once, under `mpiexec -n 2
python tests/mpi/run.py` (every rank runs every test, with the same PETSc
calls; `pytest tests/mpi` runs them on 1 rank too).  Every array that is asserted on is gathered to all ranks
(allgather) or built identically on every rank (random data is made on rank 0
and broadcast), so every rank asserts on the same data.

On 2 ranks the DMDA splits these grids along a1 (2 x 1), so a welded seam,
m = M-1 -> m = 0, is then also a rank boundary: its differences read ghosts
that come from the other rank through the periodic wrap.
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
from petscdeform.errors import GridError
from petscdeform.mesh.grid import Grid
from petscdeform.mesh.restshape import make_rest_shape
from test_model import perturbed, rotation  # noqa: E402  (tests/mpi is on sys.path)

PETSc = _petsc.init([sys.argv[0]])

ETA = (0.3, 0.2, 0.4)
XI = (0.7, 0.3, 0.5)
MATERIALS = {"membrane": (0.0, 0.0, 0.0), "xi": XI}
ORIGIN = (0.5, 0.25, -0.75)

# (scene, seam) -> grid and the scene's own parameters
SCENES = {
    ("cylinder", "open"): dict(grid=(12, 6), cylinder_radius=1.5, cylinder_length=2.0),
    ("cylinder", "welded"): dict(grid=(12, 6), cylinder_radius=1.5, cylinder_length=2.0),
    ("sphere", "open"): dict(grid=(12, 7), sphere_radius=1.2),
    ("sphere", "welded"): dict(grid=(12, 7), sphere_radius=1.2),
    ("torus", "welded"): dict(grid=(12, 8), torus_radii=(1.0, 0.4)),
}
CLOSED = [(scene, seam, mat) for (scene, seam) in SCENES for mat in MATERIALS]
CLOSED_IDS = [f"{scene}-{seam}-{mat}" for scene, seam, mat in CLOSED]


def comm():
    return PETSc.COMM_WORLD.tompi4py()


class Closed:
    """The package objects for one closed scene, exactly as simulation.py builds them."""

    def __init__(self, scene, seam, material, origin=ORIGIN, grid=None):
        params = dict(SCENES[(scene, seam)])
        own = params.pop("grid")
        grid = own if grid is None else grid
        self.cfg = Config(scene=scene, seam=seam, grid=grid, origin=origin, eta=ETA,
                          xi=MATERIALS[material], beta=None, **params)
        self.M, self.N = M, N = grid
        self.shape = shape = make_rest_shape(self.cfg, M, N)
        # the model decides the stencil width (2 with xi); the grid must carry it
        probe_width = 2 if any(x != 0.0 for x in self.cfg.xi) else 1
        self.grid = Grid(PETSc, M, N, probe_width, shape.periodic)
        p = self.patch = self.grid.patch
        self.ops = Operators(p, M, N, shape.periodic, shape.h1, shape.h2)
        self.rest_g = shape.positions(p.global_m(), p.global_n())
        self.model = ElasticModel(self.ops, self.rest_g, self.cfg.eta, self.cfg.xi, self.cfg.beta)
        assert self.model.width == probe_width == self.cfg.stencil_width
        self.asm = StiffnessAssembler(PETSc, self.grid, self.model, PinSet(p, (), M, N), "row", 0.0)
        # the whole rest shape, natural order (N, M, 3), identical on every rank
        self.rest = shape.positions(np.arange(M), np.arange(N))
        self.h = min(shape.h1, shape.h2)

    def ghosted(self, full):
        """The ghosted patch (gny, gnx, 3) of a natural (N, M, 3) array (periodic
        ghosts wrap onto their node)."""
        p = self.patch
        return full[np.ix_(p.global_n() % self.N, p.global_m() % self.M)]

    def gather_owned(self, arr):
        """(n_own, k) or (n_own_y, n_own_x, k) owned array -> natural (N, M, k) on every rank."""
        p = self.patch
        a = np.asarray(arr).reshape(p.owned_shape + (-1,))
        out = np.zeros((self.N, self.M, a.shape[-1]))
        for ys, ye, xs, xe, b in comm().allgather((p.ys, p.ye, p.xs, p.xe, a)):
            out[ys:ye, xs:xe] = b
        return out

    def product(self, full):
        """multiply_K(r) r at the natural state `full`, gathered (N, M, 3)."""
        return self.gather_owned(self.asm.multiply_K(self.ghosted(full)))

    def force_scale(self):
        """1e-10 * eta * (typical |r0| / h^2): the roundoff tolerance on a force."""
        return 1e-10 * max(ETA) * np.abs(self.rest).max() / self.h ** 2




def all_ranks(flag):
    """True on every rank iff true on every rank (rank-identical assert input)."""
    return all(comm().allgather(bool(flag)))


# --------------------------------------------------------------------------
# the rest state and rigid motions are force-free
# --------------------------------------------------------------------------
@pytest.mark.parametrize("scene,seam,material", CLOSED, ids=CLOSED_IDS)
def test_closed_rest_state_is_force_free(scene, seam, material):
    """G0 (and B0 with xi) are the discrete formulas applied to the discrete rest
    shape, across the welded seams too, so K(r0) r0 = 0 to roundoff:
    |K(r0) r0| <= 1e-10 eta |r0|/h^2.  A control state (0.1 h noise) has a
    force far above that tolerance, so the check can fail."""
    s = Closed(scene, seam, material)
    tol = s.force_scale()
    e = s.product(s.rest)
    assert np.all(np.isfinite(e))
    assert np.abs(e).max() <= tol, f"rest force {np.abs(e).max():.3g} (tolerance {tol:.3g})"
    control = s.product(perturbed(s.rest, 11, 0.1 * s.h))
    assert np.abs(control).max() > 1e6 * tol, "a perturbed state should carry a force"


@pytest.mark.parametrize("scene,seam,material", CLOSED, ids=CLOSED_IDS)
def test_closed_rigid_motion_is_force_free(scene, seam, material):
    """A rotated (proper 3-D rotation Q: the normal rotates with the surface and
    flips sign nowhere, so B = B0) and shifted copy Q r0 + s of the rest shape is
    force-free to roundoff; a copy stretched by 2% is not (by a wide margin)."""
    s = Closed(scene, seam, material)
    tol = s.force_scale()
    Q = rotation(7)
    shift = np.array([0.7, -0.4, 1.1]) * np.abs(s.rest).max()
    moved = s.rest @ Q.T + shift
    e = s.product(moved)
    assert np.all(np.isfinite(e))
    assert np.abs(e).max() <= tol, f"rigid motion gives force {np.abs(e).max():.3g} (tolerance {tol:.3g})"
    centroid = s.rest.reshape(-1, 3).mean(axis=0)
    stretched = (centroid + 1.02 * (s.rest - centroid)) @ Q.T + shift
    assert np.abs(s.product(stretched)).max() > 1e3 * tol, "a stretched copy should be far from force-free"


# --------------------------------------------------------------------------
# the welded seam against a periodic transcription of docs/model.md section 4
# --------------------------------------------------------------------------
def periodic_force(r, r0, h1, h2, eta, xi, periodic2=False):
    """e = K(r) r (docs/model.md 2-4) for a surface periodic in a1 (welded seam) and
    open in a2 (or periodic in a2 too: the torus), written with np.roll: r and
    r0 are natural (N, M, 3) arrays (axis 0 = a2 index n, axis 1 = a1 index m)."""
    N = r.shape[0]
    n_idx = np.arange(N)[:, None]
    has_next2 = (n_idx < N - 1) | periodic2            # node n+1 exists
    has_prev2 = (n_idx > 0) | periodic2
    has_next2, has_prev2 = has_next2.astype(float), has_prev2.astype(float)
    has_both2 = has_next2 * has_prev2

    def next1(u):                     # u[m+1], wrapping across the seam
        return np.roll(u, -1, axis=1)

    def prev1(u):                     # u[m-1]
        return np.roll(u, 1, axis=1)

    def next2(u):                     # u[n+1], 0 past the last row (open a2)
        if periodic2:
            return np.roll(u, -1, axis=0)
        out = np.zeros_like(u)
        out[:-1] = u[1:]
        return out

    def prev2(u):                     # u[n-1], 0 before the first row (open a2)
        if periodic2:
            return np.roll(u, 1, axis=0)
        out = np.zeros_like(u)
        out[1:] = u[:-1]
        return out

    def mask(u, m):
        return u * (m[..., None] if u.ndim == 3 else m)

    def dot(a, b):
        return np.einsum("...k,...k->...", a, b)

    def differences(x):
        D1 = (next1(x) - x) / h1                                         # defined everywhere
        D2 = mask((next2(x) - x) / h2, has_next2)
        D11 = (next1(x) - 2 * x + prev1(x)) / h1 ** 2                     # everywhere
        D22 = mask((next2(x) - 2 * x + prev2(x)) / h2 ** 2, has_both2)
        D12 = mask((next1(next2(x)) - next1(x) - next2(x) + x) / (h1 * h2), has_next2)
        return D1, D2, D11, D12, D22

    def normal(x):
        t1 = (next1(x) - prev1(x)) / (2 * h1)                            # always central in a1
        if periodic2:
            t2 = (next2(x) - prev2(x)) / (2 * h2)
        else:
            t2 = np.empty_like(x)
            t2[1:-1] = (x[2:] - x[:-2]) / (2 * h2)
            t2[0] = (x[1] - x[0]) / h2                                   # forward
            t2[-1] = (x[-1] - x[-2]) / h2                                # backward
        c = np.cross(t1, t2)
        norm = np.linalg.norm(c, axis=-1, keepdims=True)
        return np.where(norm > 0, c / np.where(norm > 0, norm, 1.0), 0.0)

    def tensors(x):
        D1, D2, D11, D12, D22 = differences(x)
        G = (dot(D1, D1), mask(dot(D1, D2), has_next2), mask(dot(D2, D2), has_next2))
        nrm = normal(x)
        B = (dot(nrm, D11), mask(dot(nrm, D12), has_next2), mask(dot(nrm, D22), has_both2))
        return (D1, D2, D11, D12, D22), G, B

    (D1, D2, D11, D12, D22), G, B = tensors(r)
    _, G0, B0 = tensors(r0)
    a11, a12, a22 = (eta[k] * (G[k] - G0[k]) for k in range(3))
    b11, b12, b22 = (xi[k] * (B[k] - B0[k]) for k in range(3))
    # p_ij = alpha_ij D_j+ r where D_i+ and D_j+ are defined
    p11 = a11[..., None] * D1
    p12 = mask(a12[..., None] * D2, has_next2)       # i = 1, j = 2
    p21 = mask(a12[..., None] * D1, has_next2)       # i = 2, j = 1
    p22 = mask(a22[..., None] * D2, has_next2)
    # q_ij = beta_ij D_ij+ r where D_ij+ is defined (q21 = q12)
    q11 = b11[..., None] * D11
    q12 = mask(b12[..., None] * D12, has_next2)
    q22 = mask(b22[..., None] * D22, has_both2)

    def Dm1(u):
        return (u - prev1(u)) / h1

    def Dm2(u):
        return (u - prev2(u)) / h2

    e = -Dm1(p11) - Dm1(p12) - Dm2(p21) - Dm2(p22)
    e += (next1(q11) - 2 * q11 + prev1(q11)) / h1 ** 2
    e += (next2(q22) - 2 * q22 + prev2(q22)) / h2 ** 2
    e += 2.0 * Dm1(Dm2(q12))                          # the 12 and 21 terms, D12- = D1- D2-
    return e


@pytest.mark.parametrize("material", list(MATERIALS))
def test_welded_seam_force_matches_periodic_model(material):
    """At a randomly perturbed state of the welded cylinder (non-uniform
    stretch, shear and bending), multiply_K's force at every node, in
    particular at the seam columns m = 0 and m = M-1 whose differences read
    across the seam (and, on 2 ranks, across the rank boundary), equals docs/model.md
    section 4 written out with np.roll (periodic a1, open a2) to 1e-10 of max|e|.
    The same formula with the seam cut open gives a clearly different seam
    force, so the comparison sees the weld."""
    s = Closed("cylinder", "welded", material)
    M = s.M
    r = perturbed(s.rest, 21, 0.1 * s.h)
    e_ref = periodic_force(r, s.rest, s.shape.h1, s.shape.h2, ETA, MATERIALS[material])
    emax = np.abs(e_ref).max()
    assert emax > 0 and np.all(np.isfinite(e_ref))
    e = s.product(r)
    seam = [0, M - 1]
    d_seam = np.abs(e[:, seam] - e_ref[:, seam]).max()
    d_all = np.abs(e - e_ref).max()
    assert d_seam <= 1e-10 * emax, f"seam-column force differs by {d_seam:.3g} (max |e| {emax:.3g})"
    assert d_all <= 1e-10 * emax, f"force differs by {d_all:.3g} (max |e| {emax:.3g})"
    assert np.abs(e_ref[:, seam]).max() > 0.1 * emax, "the seam columns should carry a real force"
    # control: the package's own operators with a1 treated as open (the seam cut:
    # no differences across m = M-1 -> 0) give a clearly different seam force
    ops = Operators(s.patch, M, s.N, (False, False), s.shape.h1, s.shape.h2)
    cut_model = ElasticModel(ops, s.rest_g, ETA, MATERIALS[material], None)
    cut = StiffnessAssembler(PETSc, s.grid, cut_model, PinSet(s.patch, (), M, s.N), "row", 0.0)
    e_cut = s.gather_owned(cut.multiply_K(s.ghosted(r)))
    assert np.abs(e_cut[:, seam] - e_ref[:, seam]).max() > 1e-3 * emax, "the control should see the seam"
    assert np.abs(e_cut[:, 3:M - 3] - e_ref[:, 3:M - 3]).max() <= 1e-10 * emax, \
        "away from the seam the cut and welded forces agree"


TORUS_GRIDS = [(12, 8), (5, 4), (4, 4)]


@pytest.mark.parametrize("material", list(MATERIALS))
@pytest.mark.parametrize("grid", TORUS_GRIDS, ids=[f"{m}x{n}" for m, n in TORUS_GRIDS])
def test_torus_force_matches_doubly_periodic_model(material, grid):
    """The torus is welded both ways: at a perturbed state multiply_K equals the
    np.roll transcription periodic in a1 and a2, to 1e-10 of max|e|, also on
    grids so small (4 x 4, 5 x 4) that the 5 x 5 bending stencil of a node wraps
    onto itself (the assembler must add, not drop or overwrite, the duplicated
    periodic couplings)."""
    M, N = grid
    try:
        s = Closed("torus", "welded", material, grid=grid)
    except GridError:           # raised on every rank alike: too many ranks for a tiny grid
        pytest.skip(f"{M} x {N} cannot be split over {comm().size} ranks with stencil width 2")
    r = perturbed(s.rest, 41, 0.1 * s.h)
    e_ref = periodic_force(r, s.rest, s.shape.h1, s.shape.h2, ETA, MATERIALS[material], periodic2=True)
    emax = np.abs(e_ref).max()
    assert emax > 0 and np.all(np.isfinite(e_ref))
    d = np.abs(s.product(r) - e_ref).max()
    assert d <= 1e-10 * emax, f"torus {M} x {N}: force differs by {d:.3g} (max |e| {emax:.3g})"


# --------------------------------------------------------------------------
# the sphere's poles
# --------------------------------------------------------------------------
SPHERES = [(seam, mat) for seam in ("open", "welded") for mat in MATERIALS]


def pole_states(s):
    """Rest; a perturbed state whose pole rows stay collapsed (each pole row moved
    to one common point); and a fully perturbed state (poles spread out)."""
    amp = 0.1 * s.h
    collapsed = perturbed(s.rest, 31, amp)
    for row, seed in ((0, 32), (s.N - 1, 33)):
        collapsed[row] = perturbed(np.zeros(3), seed, amp) + s.rest[row, 0]
    return {"rest": s.rest, "collapsed": collapsed, "perturbed": perturbed(s.rest, 34, amp)}


@pytest.mark.parametrize("seam,material", SPHERES, ids=[f"{a}-{b}" for a, b in SPHERES])
def test_sphere_poles_are_finite(seam, material):
    """The pole rows n = 0 and N-1 are coincident nodes: at rest (and at any
    state that keeps them coincident) t1 = 0 there, so the normal is exactly 0
    (docs/model.md 3), the pole rows' a1 rest lengths are 0 and nothing divides by
    them: alpha, beta, the stencil of K and multiply_K are finite everywhere, at
    rest, at a perturbed state with collapsed poles and at a fully perturbed
    state.  The normal is a unit vector at every other node."""
    s = Closed("sphere", seam, material)
    N, M = s.N, s.M
    p = s.patch
    # the pole rows of the rest shape really are single points
    assert np.array_equal(s.rest[0], np.broadcast_to(s.rest[0, 0], s.rest[0].shape))
    assert np.array_equal(s.rest[N - 1], np.broadcast_to(s.rest[N - 1, 0], s.rest[N - 1].shape))
    o = p.owned
    for name, state in pole_states(s).items():
        Rg = s.ghosted(state)
        nrm = s.ops.normal(Rg)
        alpha = s.model.alpha(Rg)
        betas = s.model.beta_coeffs(Rg) if s.model.bending else np.zeros(1)
        st = s.model.stencil(Rg, o)
        e = s.asm.multiply_K(Rg)
        finite = all(np.all(np.isfinite(a)) for a in (nrm, alpha, betas, st, e))
        assert all_ranks(finite), f"{name}: non-finite normal, alpha, beta, stencil or K r"
        nrm_nat = s.gather_owned(nrm[o])
        lengths = np.linalg.norm(nrm_nat, axis=-1)
        if name != "perturbed":
            assert np.all(nrm_nat[[0, N - 1]] == 0.0), f"{name}: the pole normal is not exactly 0"
            assert np.allclose(lengths[1:N - 1], 1.0, rtol=0, atol=1e-12), f"{name}: a non-pole normal is not unit"
        else:
            assert np.allclose(lengths, 1.0, rtol=0, atol=1e-12)
        e_nat = s.gather_owned(e)
        if name == "rest":
            assert np.abs(e_nat).max() <= s.force_scale()
        else:
            assert np.abs(e_nat).max() > 0.0
