"""-implicit_matrix (issue 14): the implicit step's Jacobian in PETSc's BAIJ layout (block
size 3: solvers/jacobian.py BlockStructure(layout='baij'), its MatMult 1.25x faster at 1M
nodes and 4 bytes per entry less), chosen by `auto` where the solve's preconditioner reads
only the diagonal blocks of the matrix it is given (Implicit._matrix_layout).  The
entry-level equality of the two layouts is tests/mpi/test_jacobian_bands.py's
(test_block_layout_holds_the_aij_values, 1 and 2 ranks); here: the choice, whole runs on
1 and 2 ranks against AIJ, and the refusals.
"""
import os

import numpy as np
import pytest

from conftest import OPTIONS_DIR, PETSc, check_exit_2, input_error, read_h5, run
from petscdeform.app import run_case

SCENE = ["-options_file", os.path.join(OPTIONS_DIR, "bench_1m.opts"), "-da_grid_x", "33", "-da_grid_y", "33",
         "-sheet_size", "320,320", "-quiet"]
JACOBI = ["-ksp_type", "richardson", "-pc_type", "jacobi", "-ksp_norm_type", "unpreconditioned"]
FLOOR = ["-obstacle", "plane", "-obstacle_point", "0,-3,0", "-obstacle_normal", "0,1,0"]
PATHS = {
    "snes": ["-integrator", "implicit", "-implicit_globalization", "snes"],
    "trust": ["-integrator", "implicit"],
    "barrier": ["-integrator", "implicit"] + FLOOR,
    "alpha2": ["-integrator", "ts", "-ts_type", "alpha2", "-ts_adapt_type", "none"],
    "bdf2": ["-integrator", "ts", "-ts_type", "bdf", "-ts_bdf_order", "2", "-ts_adapt_type", "none"],
    "bdf2_floor": ["-integrator", "ts", "-ts_type", "bdf", "-ts_bdf_order", "2"] + FLOOR,
}


def final(tmp_path, name, extra, steps=20):
    seen = {}

    def prepare(sim):
        seen["integ"] = sim.integrator
        seen["layout"] = sim.integrator.system.layout
        seen["type"] = sim.integrator.system.J.getType()
    out = tmp_path / f"{name}.h5"
    stats = run_case(PETSc, [str(t) for t in SCENE + ["-steps", steps, "-output_every", steps] + extra],
                     output=str(out), prepare=prepare)
    assert stats.status == "ok", stats.status
    return seen, read_h5(out)["position"][-1]


@pytest.mark.parametrize("path", list(PATHS))
def test_auto_takes_baij_with_point_jacobi_and_gives_the_aij_run(tmp_path, path):
    """The benchmark scene's Richardson + point Jacobi (bench_1m.opts): auto makes J BAIJ
    on the implicit paths and TS (alpha2's Newton solve; the first-order form's 3N inner
    solve), and 20 steps end where the AIJ run ends to roundoff (1e-12 of the sheet's size;
    the two products sum the same terms in the same order, so often bitwise); the barrier
    path's refreshed operator J + B, and TS with the barrier, too."""
    s_auto, P_auto = final(tmp_path, "auto", PATHS[path])
    s_aij, P_aij = final(tmp_path, "aij", PATHS[path] + ["-implicit_matrix", "aij"])
    assert (s_auto["layout"], s_aij["layout"]) == ("baij", "aij")
    assert s_auto["type"] == "seqbaij" and s_aij["type"] == "seqaij"
    size = np.ptp(P_aij.reshape(-1, 3), axis=0).max()
    assert np.abs(P_auto - P_aij).max() < 1e-12 * size, np.abs(P_auto - P_aij).max() / size


@pytest.mark.parametrize("extra", [[], ["-implicit_globalization", "snes"],
                                   ["-implicit_globalization", "snes", "-pc_type", "bjacobi"],
                                   ["-pc_type", "ilu"]])
def test_auto_keeps_aij_where_the_preconditioner_reads_rows(tmp_path, extra):
    """The defaults (the trust path's Cholesky of its positive part, SNES's GMRES + block
    Jacobi ILU) and any preconditioner that reads more than the diagonal blocks: AIJ."""
    opts = ["-options_file", os.path.join(OPTIONS_DIR, "fig1_two_pins.opts"), "-quiet", "-integrator", "implicit"]
    seen = {}

    def prepare(sim):
        seen["layout"] = sim.integrator.system.layout
    stats = run_case(PETSc, opts + extra + ["-steps", "3"], output=str(tmp_path / "x.h5"), prepare=prepare)
    assert stats.status == "ok" and seen["layout"] == "aij"


def test_baij_asked_for_with_the_default_trust_solver(tmp_path):
    """-implicit_matrix baij with the trust path's default (MUMPS Cholesky of the positive
    part, which refuses BAIJ): the positive part is an AIJ of its own and J, the operator
    alone, is BAIJ; the run ends where the AIJ one does to roundoff."""
    opts = ["-options_file", os.path.join(OPTIONS_DIR, "fig1_two_pins.opts"), "-quiet", "-integrator", "implicit",
            "-steps", "30"]
    seen = {}

    def prepare(sim):
        seen["layout"] = sim.integrator.system.layout
        seen["P"] = sim.integrator.min_pc_matrix.getType()
    a = run_case(PETSc, opts + ["-implicit_matrix", "baij"], output=str(tmp_path / "b.h5"), prepare=prepare)
    b = run_case(PETSc, opts, output=str(tmp_path / "a.h5"))
    assert a.status == b.status == "ok" and seen["layout"] == "baij" and seen["P"] == "seqaij"
    Pa, Pb = read_h5(tmp_path / "b.h5")["position"][-1], read_h5(tmp_path / "a.h5")["position"][-1]
    assert np.abs(Pa - Pb).max() < 1e-12 * np.ptp(Pb.reshape(-1, 3), axis=0).max()


def test_two_ranks_baij_against_aij(tmp_path):
    """2 ranks (MPIBAIJ: the diagonal and off-diagonal parts' arrays written in place), the
    benchmark scene with the barrier: frames within 1e-12 of the size of the AIJ run's."""
    args = SCENE + PATHS["barrier"] + ["-steps", "12", "-output_every", "4"]
    run(args + ["-output", str(tmp_path / "auto.h5")], nranks=2)
    run(args + ["-implicit_matrix", "aij", "-output", str(tmp_path / "aij.h5")], nranks=2)
    A, B = read_h5(tmp_path / "auto.h5")["position"], read_h5(tmp_path / "aij.h5")["position"]
    assert A.shape == B.shape
    assert np.abs(A - B).max() < 1e-12 * np.ptp(B[-1].reshape(-1, 3), axis=0).max()


def test_refusals(tmp_path):
    """-implicit_matrix: an unknown value; baij with -self_collision (its operator adds
    AIJ contact blocks to J); baij where the preconditioner reading J is one PETSc has for
    AIJ only (GAMG, MUMPS's Cholesky; SNES and TS): one-line errors naming the option,
    exit 2."""
    fig1 = ["-options_file", os.path.join(OPTIONS_DIR, "fig1_two_pins.opts"), "-steps", "1", "-implicit_matrix", "baij"]
    for extra in (["-integrator", "implicit", "-implicit_globalization", "snes", "-pc_type", "gamg"],
                  ["-integrator", "implicit", "-implicit_globalization", "snes", "-constraint_method", "symmetric",
                   "-ksp_type", "preonly", "-pc_type", "cholesky", "-pc_factor_mat_solver_type", "mumps"],
                  ["-integrator", "ts", "-pc_type", "gamg"]):
        input_error(fig1 + extra, ["-implicit_matrix"], contains=["aij"])
    proc = run(fig1 + ["-integrator", "ts", "-pc_type", "gamg"], check=False, cwd=tmp_path)
    check_exit_2(proc, ["-implicit_matrix"], cwd=tmp_path)
    input_error(SCENE + ["-integrator", "implicit", "-implicit_matrix", "bsr", "-steps", "1"], ["-implicit_matrix"],
                contains=["aij", "baij"])
    sc = ["-options_file", os.path.join(OPTIONS_DIR, "self_folds_floor.opts"), "-steps", "1"]
    input_error(sc + ["-implicit_matrix", "baij"], ["-implicit_matrix"], contains=["-self_collision"])
    proc = run(sc + ["-implicit_matrix", "baij"], check=False, cwd=tmp_path)
    check_exit_2(proc, ["-implicit_matrix"], cwd=tmp_path)
