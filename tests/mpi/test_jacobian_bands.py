"""The Jacobian computed one band of owned rows at a time (ImplicitSystem.assemble:
_bands, _band_model, BlockStructure.write_rows) against the whole-patch computation
(ImplicitSystem.jacobian_values + BlockStructure.write): the same values bit for bit.

Collective: runs on 2 ranks under `mpiexec -n 2 python tests/mpi/run.py` and on 1 rank
in the serial suite (tests/test_jacobian_bands.py loads this file).  The scenes are
tests/mpi/test_jacobian.py's (sheets, a welded cylinder, a torus, the 4-node torus whose
duplicate columns make the structure fall back to the whole patch, an open sphere),
with the membrane, constant beta and xi, pins with each constraint method, the wind,
and the TS integrator's pinned rows (pin_scale) and added diagonal blocks; the bands
are 1, 2 and 3 rows (every row a band's first or last: the halos are exercised
everywhere) and the default BAND_NODES (one band on these grids).  The trust path's
positive part (ImplicitSystem.positive, from the same band's values) is compared with
jacobian_values' correction of the Hessian's values (_restressed).  A control: one
halo row short, the comparison fails (the test sees the bands' edges).
"""
import numpy as np
import pytest

from test_jacobian import PETSc, SCENES, SHEET_PINS, Case, allmax, comm  # noqa: E402  (tests/mpi is on sys.path)
from petscdeform.solvers.jacobian import BlockStructure

CASES = [
    ("sheet", "membrane", (), "row"),
    ("sheet", "membrane", SHEET_PINS, "row"),
    ("sheet", "membrane", SHEET_PINS, "symmetric"),
    ("sheet", "membrane", SHEET_PINS, "celniker"),
    ("sheet", "beta", SHEET_PINS, "symmetric"),
    ("sheet", "xi", SHEET_PINS, "row"),
    ("sheet", "xi", SHEET_PINS, "celniker"),
    ("sheet58", "membrane", ((0, 7), (4, 7)), "row"),
    ("sheet58", "xi", ((0, 7), (4, 7)), "symmetric"),
    ("cylinder", "membrane", ((0, 4),), "row"),
    ("cylinder", "xi", ((0, 4), (4, 4)), "row"),
    ("torus", "xi", (), "row"),
    ("torus4", "xi", ((1, 2),), "row"),
    ("sphere", "membrane", ((0, 2),), "symmetric"),
    ("sphere", "xi", ((0, 2),), "row"),
]
IDS = [f"{s}-{m}-{'pins' if p else 'free'}-{meth}" for s, m, p, meth in CASES]


def values(structure):
    """The matrix's value arrays as PETSc holds them (this rank's rows), copied."""
    ip, ix, data = structure.A.getValuesCSR()
    return np.array(data)


def make_case(scene, material, pins, method):
    case = Case(scene, material, pins, method)
    R, Rt, V, F = case.states()
    case.prepare(Rt, V, F)
    return case, case.ghosted(R)


def whole(system, Rg, c, **kw):
    """J through the whole-patch path: jacobian_values over the patch, BlockStructure.write."""
    system._last = None
    system.structure.write(system.jacobian_values(Rg, c, **kw))
    return values(system.structure)


def banded(system, Rg, c, band_nodes, **kw):
    """J through assemble() with bands of band_nodes owned nodes."""
    system.BAND_NODES = band_nodes
    try:
        system.assemble(Rg, c, **kw)
    finally:
        del system.BAND_NODES
    return values(system.structure)


def band_sizes(case):
    nx = case.patch.owned_shape[1]
    return [nx, 2 * nx, 3 * nx, None]          # 1, 2, 3 rows; None: the default


@pytest.mark.parametrize("scene,material,pins,method", CASES, ids=IDS)
def test_bands_give_the_whole_patch_values(scene, material, pins, method):
    case, Rg = make_case(scene, material, pins, method)
    S, c = case.integ.system, case.integ.c
    ref = whole(S, Rg, c)
    assert allmax(np.abs(ref).max(initial=0.0)) > 0
    # the structure writes by rows except where duplicate columns are merged (torus4)
    assert S.structure.banded == (scene != "torus4")
    for nodes in band_sizes(case):
        got = banded(S, Rg, c, nodes if nodes is not None else S.BAND_NODES)
        assert allmax(0.0 if np.array_equal(got, ref) else 1.0) == 0.0, \
            f"band of {nodes} nodes: max |diff| {np.abs(got - ref).max():.3g}"


@pytest.mark.parametrize("scene,material", [("sheet", "membrane"), ("cylinder", "xi"), ("sphere", "xi")])
def test_bands_with_pin_scale_and_diagonal_blocks(scene, material):
    """The TS integrator's form: pinned rows pin_scale I and a per-node 3x3 block added."""
    case, Rg = make_case(scene, material, SHEET_PINS if scene == "sheet" else ((0, 2),), "row")
    S, c = case.integ.system, case.integ.c
    n = int(np.prod(case.patch.owned_shape))
    rng = np.random.default_rng(7 + case.grid.comm.getRank())
    diag = rng.standard_normal((n, 3, 3))
    ref = whole(S, Rg, c, pin_scale=1.0, diagonal=diag)
    for nodes in band_sizes(case)[:3]:
        got = banded(S, Rg, c, nodes, pin_scale=1.0, diagonal=diag)
        assert allmax(0.0 if np.array_equal(got, ref) else 1.0) == 0.0


def test_bands_with_the_wind():
    """The implicit wind's blocks (non-symmetric J) band by band."""
    import petscdeform.model.forces as forces
    case, Rg = make_case("sheet", "membrane", SHEET_PINS, "row")
    S, c = case.integ.system, case.integ.c
    S.wind = forces.Wind((0.3, 0.0, 1.0), 0.7)
    n = int(np.prod(case.patch.owned_shape))
    S.wind_step = (np.asarray(Rg[case.patch.owned]).reshape(n, 3) * 0.99, 0.05)
    S.structure.A.setOption(PETSc.Mat.Option.SYMMETRIC, False)
    ref = whole(S, Rg, c)
    for nodes in band_sizes(case)[:3]:
        got = banded(S, Rg, c, nodes)
        assert allmax(0.0 if np.array_equal(got, ref) else 1.0) == 0.0


@pytest.mark.parametrize("scene,material,method", [("sheet", "membrane", "symmetric"),
                                                   ("sheet", "beta", "celniker"),
                                                   ("cylinder", "xi", "symmetric")])
def test_positive_part_from_the_bands(scene, material, method):
    """The trust path's positive part (ImplicitSystem.positive), written band by band
    from the Hessian's band values, equals the whole-patch path's (jacobian_values with
    project_stress set right after the Hessian's: _restressed) on a compressed,
    perturbed state where the projection changes the values; the Hessian too."""
    case, Rg = make_case(scene, material, SHEET_PINS if scene == "sheet" else ((0, 4),), method)
    Rg = 0.9 * Rg + 1e-3 * np.random.default_rng(3).standard_normal(Rg.shape)
    S, m, c = case.integ.system, case.model, case.integ.c
    P = BlockStructure(PETSc, case.grid, S.offsets, case.pins)
    H_ref = whole(S, Rg, c)
    m.project_stress = True
    try:
        P.write(S.jacobian_values(Rg, c))           # corrected from H's values
    finally:
        m.project_stress = False
    P_ref = values(P)
    assert allmax(np.abs(P_ref - H_ref).max()) > 1e-6 * allmax(np.abs(H_ref).max())
    S.positive = P
    try:
        for nodes in band_sizes(case):
            P.dv[:] = 0.0
            P.ov[:] = 0.0
            H = banded(S, Rg, c, nodes if nodes is not None else S.BAND_NODES)
            same = np.array_equal(H, H_ref) and np.array_equal(values(P), P_ref)
            assert allmax(0.0 if same else 1.0) == 0.0, nodes
    finally:
        S.positive = None


@pytest.mark.parametrize("material", ["membrane", "xi"])
def test_control_a_halo_row_short_is_seen(material):
    """Control: with one halo row fewer than ImplicitSystem.halo the band values differ
    from the whole patch's (so the comparisons above see every band's edge rows)."""
    case, Rg = make_case("sheet", material, SHEET_PINS, "row")
    S, c = case.integ.system, case.integ.c
    ref = whole(S, Rg, c)
    S.halo -= 1
    try:
        got = banded(S, Rg, c, case.patch.owned_shape[1])
    finally:
        S.halo += 1
    assert allmax(0.0 if np.array_equal(got, ref) else 1.0) == 1.0


def term_by_term_force(system, Rg):
    """K(R) X for the owned nodes the generic way (elastic_force's bending branch): each
    of the membrane's ALPHA_TERMS, alpha from Operators.metric of the whole patch's
    differences, applied through the stencils D_a (an implementation independent of
    _membrane_force's fused bands)."""
    from petscdeform.mesh.stencil import window
    m = system.model
    dX, dR = system._differences(Rg, of_r=True)
    e = np.zeros(system.grid.patch.owned_shape + (3,))
    for w, mult, a, b in m.term_weights(Rg, dR):
        P = (mult * w)[..., None] * dX[b]
        for (oa, ca) in m.ops.D[a]:
            e += ca * window(P, -oa[0], -oa[1], system.owned)
    return e.reshape(-1, 3)


MEMBRANE_CASES = [("sheet", (), "row"), ("sheet", SHEET_PINS, "celniker"), ("sheet58", ((0, 7), (4, 7)), "row"),
                  ("cylinder", ((0, 4),), "row"), ("sphere", ((0, 2),), "row")]


@pytest.mark.parametrize("scene,pins,method", MEMBRANE_CASES,
                         ids=[f"{s}-{meth}" for s, _, meth in MEMBRANE_CASES])
@pytest.mark.parametrize("project", [False, True], ids=["stress", "projected"])
def test_membrane_force_bands_are_the_terms(scene, pins, method, project):
    """The membrane residual's fused bands (ImplicitSystem._membrane_force: raw
    differences, precomputed weights, R's differences reused where X is R) equal the
    term-by-term K(R) X to roundoff, for bands of 1, 2 and 3 rows and the default, with
    'celniker' (X is R with its pinned entries 0) and the stress projected (the trust
    path's positive part: the projection of alpha, not of the spacing-scaled b)."""
    case, Rg = make_case(scene, "membrane", pins, method)
    S = case.integ.system
    m = S.model
    if project:         # the stretched state is all tension: a shrunk, noisy one has compression
        rng = np.random.default_rng(3)
        Rg = case.ghosted(0.85 * case.rest + 0.3 * case.h * rng.standard_normal(case.rest.shape))
        plain = term_by_term_force(S, Rg)
    m.project_stress = project
    try:
        ref = term_by_term_force(S, Rg)
        scale = allmax(np.abs(ref).max(initial=0.0))
        assert scale > 0
        if project:     # control: the projection acts on this state
            assert allmax(np.abs(plain - ref).max(initial=0.0)) > 1e-3 * scale
        for rows in (1, 2, 3, None):
            if rows is not None:
                S.BAND = rows
            try:
                got = S._membrane_force(Rg)
            finally:
                S.__dict__.pop("BAND", None)
            err = allmax(np.abs(got - ref).max(initial=0.0))
            assert err <= 1e-12 * scale, f"bands of {rows} rows: max |diff| {err:.3g} of {scale:.3g}"
    finally:
        m.project_stress = False


# a sheet wide enough for runs of interior nodes (of any material) on 1 and 2 ranks
SCENES["sheet_wide"] = dict(scene="sheet", grid=(24, 14), sheet_size=(2.3, 1.3), sheet_plane="xz")
RUN_CASES = [c for c in CASES if c[0] != "torus4"] + [
    ("sheet_wide", "membrane", ((0, 13), (23, 13)), "row"),
    ("sheet_wide", "beta", ((0, 13), (23, 13)), "symmetric"),
    ("sheet_wide", "xi", ((3, 5),), "celniker"),
]


@pytest.mark.parametrize("scene,material,pins,method", RUN_CASES,
                         ids=[f"{s}-{m}-{'pins' if p else 'free'}-{meth}" for s, m, p, meth in RUN_CASES])
def test_runs_of_whole_rows_give_the_block_by_block_values(scene, material, pins, method):
    """BlockStructure._fill's runs (consecutive nodes whose rows hold every slot's block
    in one order, each run written as a block of rows) give the values written block by
    block, bit for bit: runs of any length down to 1 node, against none, whole patch and
    bands of 2 rows (the wide sheet has runs on every rank; the small scenes may have
    none on a rank, where every node is next to an edge)."""
    case, Rg = make_case(scene, material, pins, method)
    S, c = case.integ.system, case.integ.c
    st = S.structure
    nx = case.patch.owned_shape[1]
    got = {}
    n_runs = 0
    for run_min in (10 ** 9, 1):
        st.RUN_MIN = run_min
        st.__dict__.pop("_fill_plans", None)
        try:
            got[run_min] = (whole(S, Rg, c), banded(S, Rg, c, 2 * nx))
            if run_min == 1:
                n_runs = sum(len(p[0]) for p in st._fill_plans.values())
        finally:
            del st.RUN_MIN
            st.__dict__.pop("_fill_plans", None)
    ref, new = got[10 ** 9], got[1]
    assert allmax(np.abs(ref[0]).max(initial=0.0)) > 0
    same = np.array_equal(ref[0], new[0]) and np.array_equal(ref[1], new[1]) and np.array_equal(ref[0], ref[1])
    assert allmax(0.0 if same else 1.0) == 0.0
    if scene == "sheet_wide":
        assert min(comm().allgather(n_runs)) > 0, "no run on some rank: the test would not see them"


@pytest.mark.parametrize("scene,material,pins,method", RUN_CASES[:3] + [("sheet", "membrane", SHEET_PINS, "row")],
                         ids=lambda v: str(v) if not isinstance(v, tuple) else ("pins" if v else "free"))
def test_add_diagonal_is_the_assembly_with_the_blocks(scene, material, pins, method):
    """BlockStructure.add_diagonal (the floor barrier's refresh of a kept J, potential.py)
    adds per-node blocks in place: the values of an assembly given them as its `diagonal`,
    bit for bit, through the runs and through the nodes outside them (RUN_MIN beyond every
    run: all of them), and on BlockDiagonal (the positive part with a Jacobi PC)."""
    from petscdeform.solvers.jacobian import BlockDiagonal
    case, Rg = make_case(scene, material, pins, method)
    S, c = case.integ.system, case.integ.c
    st = S.structure
    n = int(np.prod(case.patch.owned_shape))
    rng = np.random.default_rng(11 + case.grid.comm.getRank())
    D = rng.standard_normal((n, 3, 3))
    D[case.integ.pinned] = 0.0
    ref = whole(S, Rg, c, diagonal=D)
    for run_min in (None, 10 ** 9):
        if run_min is not None:
            st.RUN_MIN = run_min
        st.__dict__.pop("_fill_plans", None)
        try:
            whole(S, Rg, c)
            st.add_diagonal(D)
            got = values(st)
        finally:
            st.__dict__.pop("RUN_MIN", None)
            st.__dict__.pop("_fill_plans", None)
        assert allmax(0.0 if np.array_equal(got, ref) else 1.0) == 0.0
    B = BlockDiagonal.of(PETSc, st.A, st.center)
    B.add_diagonal(D)
    B.add_diagonal(D)
    assert allmax(np.abs(B.values - 2.0 * D.reshape(-1)).max(initial=0.0)) == 0.0


def test_the_probes_see_values_written_in_place_and_not_a_copy():
    """BlockStructure's probes (does PETSc read the value arrays we write?; the full one and
    the column sums, which need the column indices, run at set-up only): the row lengths
    (twin()'s, and the first product of large matrices) say yes on
    the structure's matrix and on its twin, and no on a matrix that holds a copy of the
    values (the control: what a PETSc that copied the arrays would give)."""
    case, Rg = make_case("sheet_wide", "membrane", (), "row")
    st = case.integ.system.structure
    assert st._products_probe(st.A, column_sums=False)
    tw = st.twin(PETSc, case.grid, case.integ.system.pins)
    assert tw.A.handle != st.A.handle and tw._probe_rows(tw.A) and st._probe_rows(st.A)
    copy = st.A.duplicate(copy=True)
    assert not st._probe_rows(copy)
    copy.destroy()
    # the two products at set-up (as a 1M-node matrix is probed): in place
    full = BlockStructure.PROBE_FULL
    BlockStructure.PROBE_FULL = 0
    try:
        assert BlockStructure(PETSc, case.grid, st.offsets, case.integ.system.pins).in_place
    finally:
        BlockStructure.PROBE_FULL = full


ENERGY_CASES = [("sheet", "membrane", (), "row"), ("sheet", "membrane", SHEET_PINS, "row"),
                ("sheet", "membrane", SHEET_PINS, "celniker"), ("sheet58", "membrane", ((0, 7), (4, 7)), "row"),
                ("cylinder", "membrane", ((0, 4),), "row"), ("sphere", "membrane", ((0, 2),), "symmetric"),
                ("sheet", "beta", SHEET_PINS, "symmetric")]


@pytest.mark.parametrize("scene,material,pins,method", ENERGY_CASES,
                         ids=[f"{s}-{m}-{'pins' if p else 'free'}-{meth}" for s, m, p, meth in ENERGY_CASES])
def test_residual_energy_is_the_step_potential(scene, material, pins, method):
    """ImplicitSystem.residual(..., energy=) (the trust path's Phi with its gradient, one
    pass) adds E(R) + c/2 |R - G/c|^2 (pinned rows c/2 |R - R_t|^2) over the owned nodes:
    ElasticModel.energy plus that term formed directly, to roundoff, for bands of 1, 2 and 3
    rows and the default; the residual it returns is the plain one's to roundoff; and
    ImplicitSystem.potential (Phi alone) is the same number bitwise."""
    case, Rg = make_case(scene, material, pins, method)
    S = case.integ.system
    integ = case.integ
    c, G, Rt = integ.c, integ.G.copy(), integ.Rt.copy()
    R = Rg[S.owned].reshape(-1, 3)
    # the pins off their targets and their c R - G nonzero, so that both rules count there
    G[S.pinned] += 0.3 * c * case.h
    Rt[S.pinned] -= 0.2 * case.h
    d = R - G / c
    d[S.pinned] = (R - Rt)[S.pinned]
    ref = comm().allreduce(S.model.energy(Rg, S.owned) + 0.5 * c * float(np.sum(d * d)))
    e_el = comm().allreduce(S.model.energy(Rg, S.owned))
    assert e_el > 1e-3 * ref > 0.0                              # control: both parts count
    plain = S.residual(Rg, c, G, Rt)
    rscale = allmax(np.abs(c * R).max(initial=0.0))
    for rows in (1, 2, 3, None):
        if rows is not None:
            S.BAND = rows
        try:
            acc = [0.0]
            r = S.residual(Rg, c, G, Rt, energy=acc)
            phi = S.potential(Rg, c, G, Rt)
        finally:
            S.__dict__.pop("BAND", None)
        assert phi == acc[0]
        got = comm().allreduce(acc[0])
        assert abs(got - ref) <= 1e-12 * ref, f"bands of {rows} rows: {got!r} against {ref!r}"
        assert allmax(np.abs(r - plain).max(initial=0.0)) <= 1e-13 * rscale


STRETCH_CASES = [("sheet", (), "row"), ("sheet", SHEET_PINS, "celniker"), ("sheet58", ((0, 7), (4, 7)), "row"),
                 ("cylinder", ((0, 4),), "row"), ("sphere", ((0, 2),), "symmetric")]


@pytest.mark.parametrize("scene,pins,method", STRETCH_CASES, ids=[f"{s}-{meth}" for s, _, meth in STRETCH_CASES])
def test_residual_stretch_is_the_checks(scene, pins, method):
    """ImplicitSystem.track_stretch: each membrane residual() leaves the largest edge
    stretch of its state over the rank's owned nodes (last_stretch), equal to the step
    check's own (ElasticModel.largest_stretch) to roundoff, for bands of 1-3 rows and the
    default; a NaN position makes it NaN; Phi alone (potential) and an untracked system
    leave none."""
    from mpi4py import MPI
    case, Rg = make_case(scene, "membrane", pins, method)
    S = case.integ.system
    m = S.model
    integ = case.integ
    rest = m.rest_lengths(case.ghosted(case.rest))
    want = m.largest_stretch(Rg, rest, S.owned, keep=False)
    S.residual(Rg, integ.c, integ.G, integ.Rt)
    assert S.last_stretch is None                               # not tracked
    S.track_stretch(m.stretch_weights(rest))
    for rows in (1, 2, 3, None):
        if rows is not None:
            S.BAND = rows
        try:
            S.residual(Rg, integ.c, integ.G, integ.Rt, energy=[0.0])
        finally:
            S.__dict__.pop("BAND", None)
        assert S.last_stretch is not None
        assert abs(S.last_stretch - want) <= 1e-14 * want, (rows, S.last_stretch, want)
    assert comm().allreduce(want, op=MPI.MAX) > 1.05                # control: the state is stretched
    S.potential(Rg, integ.c, integ.G, integ.Rt)
    assert S.last_stretch is not None                          # (untouched by Phi alone)
    bad = Rg.copy()
    js, is_ = S.owned
    bad[js.start + 1, is_.start + 1, 0] = np.nan
    S.residual(bad, integ.c, integ.G, integ.Rt)
    assert np.isnan(S.last_stretch)


LAYOUT_CASES = CASES + RUN_CASES[-3:]       # (the wide sheet: runs of interior nodes on every rank)


@pytest.mark.parametrize("scene,material,pins,method", LAYOUT_CASES,
                         ids=[f"{s}-{m}-{'pins' if p else 'free'}-{meth}" for s, m, p, meth in LAYOUT_CASES])
def test_block_layout_holds_the_aij_values(scene, material, pins, method):
    """J in the BAIJ layout (ImplicitSystem(layout='baij'): block size 3, the values written
    in place into PETSc's own arrays, 9 per block column-major) holds at every entry
    bitwise the AIJ J's values, assembled band by band, with the barrier's diagonal
    blocks added in place (add_diagonal), and its product equals the AIJ one to roundoff;
    where duplicate columns merge (torus4) the structure stays AIJ.  The membrane's
    blocks are symmetric, xi's and the added ones are not.  (The set-up probe
    writes a pattern that tells a block's (a, b) from its (b, a): a transposed layout
    would fail it and fall back to AIJ; the equality checks that it did not.)"""
    from petscdeform.solvers.jacobian import ImplicitSystem
    case, Rg = make_case(scene, material, pins, method)
    S, c = case.integ.system, case.integ.c
    B = ImplicitSystem(case.grid, case.model, case.pins, S.method, S.wind, layout="baij")
    assert B.layout == ("aij" if scene == "torus4" else "baij")
    assert B.J.getType().endswith("baij") == (B.layout == "baij")
    S.assemble(Rg, c)
    B.assemble(Rg, c)
    ref, got = values(S.structure), values(B.structure)
    assert allmax(0.0 if np.array_equal(got, ref) else 1.0) == 0.0
    if S.structure.banded:
        n = int(np.prod(case.patch.owned_shape))
        D = np.random.default_rng(11 + case.grid.comm.getRank()).standard_normal((n, 3, 3))
        S.structure.add_diagonal(D)
        B.structure.add_diagonal(D)
        assert allmax(0.0 if np.array_equal(values(B.structure), values(S.structure)) else 1.0) == 0.0
    x, y = S.J.createVecs()
    x.setArray(np.random.default_rng(5 + case.grid.comm.getRank()).standard_normal(x.getLocalSize()))
    z = y.duplicate()
    S.J.mult(x, y)
    B.J.mult(x, z)
    scale = allmax(np.abs(y.getArray()).max(initial=0.0))
    assert allmax(np.abs(y.getArray() - z.getArray()).max(initial=0.0)) <= 1e-14 * scale
