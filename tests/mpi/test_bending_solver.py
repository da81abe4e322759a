"""The semi-implicit bending default (Richardson + geometric multigrid on the DMDA,
solvers/multigrid.py, the `mg` preset) and its reuse policy (solvers/linear.py),
in-process.  Collective: runs on 2 ranks under `mpiexec -n 2 python tests/mpi/run.py`
and on 1 rank in the serial suite (tests/test_bending_solver.py loads this file).

- The default on bending scenes is the multigrid, and it gives the positions of a
  direct solve (MUMPS, a fresh factorisation every step) within its tolerance:
  Figure 6's plate (row pins, and -constraint_method symmetric), a welded
  (periodic) cylinder with -beta and with -xi.  (Not the open sphere with -xi:
  there two direct solvers, MUMPS and SuperLU_DIST, already differ by 4e-4.)  Tolerance, relative to
  the bounding-box diagonal L: each solve stops when its a-posteriori bound of the
  error's max norm (rho / (1 - rho) times the last V-cycle's correction) is below
  error_tol L (1e-7 L), so no node's error exceeds that; the errors add up over
  the steps, which the motion may amplify: 10 * steps * error_tol.
- A membrane scene keeps its default (GMRES + block Jacobi ILU).
- A fresh multigrid whose Richardson iteration counts as failing (constructed: any
  measured contraction counts as a failure) hands the solve to GMRES on the same
  preconditioner, which gives a direct solve's positions: no failed run.
- A constructed failure of the kept preconditioner (A_t's diagonal grows 11-fold
  at a random half of the nodes while the multigrid still holds the old A_t; a
  smaller dt, even 1000-fold, does not make it fail): the solve reaches the
  iteration bound, the preconditioner is rebuilt and the solve succeeds with a
  direct solve's answer.
"""
import os
import shutil

import numpy as np
import pytest
from mpi4py import MPI

from conftest import OPTIONS_DIR, PETSc, read_h5, shared_tmpdir, size_of
from petscdeform import app
from petscdeform.app import run_case
from petscdeform.solvers.presets import PRESETS

STEPS = 20
TOL = 10 * STEPS * PRESETS["mg"].error_tol
FIG6 = os.path.join(OPTIONS_DIR, "fig6_plate.opts")
PLATE = ["-options_file", FIG6, "-da_grid_x", "33", "-da_grid_y", "33", "-steps", str(STEPS),
         "-output_every", "5", "-quiet"]
CYLINDER = ["-options_file", os.path.join(OPTIONS_DIR, "fig4_cylinder_welded.opts"), "-beta", "50",
            "-steps", str(STEPS), "-output_every", "5", "-quiet"]
CYLINDER_XI = CYLINDER[:2] + ["-xi", "50"] + CYLINDER[4:]
NRANKS = PETSc.COMM_WORLD.getSize()


def comm():
    return PETSc.COMM_WORLD.tompi4py()


@pytest.fixture(scope="module")
def workdir():
    d = shared_tmpdir("bending_")
    yield d
    comm().Barrier()
    if comm().Get_rank() == 0:
        shutil.rmtree(d, ignore_errors=True)


def run(workdir, name, tokens):
    path = os.path.join(workdir, name + ".h5")
    stats = run_case(PETSc, tokens + ["-output", path])
    assert stats.status == "ok", f"{name}: {stats.status}"
    comm().Barrier()
    return stats, read_h5(path)


@pytest.mark.parametrize("case", ["plate", "plate_symmetric", "cylinder_beta", "cylinder_xi", "plate_gmres"])
def test_default_matches_direct_solve(workdir, case):
    """plate_gmres: -ksp_type gmres on the same hierarchy is PETSc's GMRES with the
    2-norm error stop (the default before the Richardson iteration)."""
    tokens = {"plate": PLATE, "plate_symmetric": PLATE + ["-constraint_method", "symmetric"],
              "cylinder_beta": CYLINDER, "cylinder_xi": CYLINDER_XI,
              "plate_gmres": PLATE + ["-ksp_type", "gmres"]}[case]
    stats, d = run(workdir, case, tokens)
    ref_tokens = PLATE if case == "plate_gmres" else tokens
    _, ref = run(workdir, case + "_lu", ref_tokens + ["-solver", "mumps"])
    P, P0 = d["position"], ref["position"]
    L = size_of(P0)
    assert np.abs(P0[-1] - P0[0]).max() > 1e-3 * L          # the scene moves
    kind = "gmres" if case in ("plate_gmres", "cylinder_xi") else "richardson"
    assert d["attrs"]["solver"].startswith(kind + "+mg("), d["attrs"]["solver"]
    assert ref["attrs"]["solver"].startswith("preonly+lu(mumps)")
    err = np.abs(P - P0).max() / L
    assert err <= TOL, f"{case} on {NRANKS} rank(s): {err:.3e} > {TOL:.1e}"
    assert stats.linear_its > 0


def test_membrane_default_unchanged(workdir):
    _, d = run(workdir, "membrane", ["-options_file", os.path.join(OPTIONS_DIR, "fig1_two_pins.opts"),
                                     "-da_grid_x", "9", "-da_grid_y", "7", "-steps", "2", "-quiet"])
    assert d["attrs"]["solver"].startswith("gmres+bjacobi")


def test_grid_that_does_not_coarsen_falls_back_to_direct(workdir):
    _, d = run(workdir, "even", PLATE[:2] + ["-da_grid_x", "32", "-da_grid_y", "32", "-steps", "2", "-quiet"])
    assert d["attrs"]["solver"].startswith("preonly+lu(mumps) [no multigrid: 32 x 32 does not coarsen")


def test_stale_preconditioner_is_rebuilt_not_a_failed_solve(workdir):
    """Constructed: after 3 steps (the multigrid built once and kept), A_t's diagonal
    grows 11-fold at a random half of the nodes; the kept multigrid reaches its
    iteration bound, is rebuilt, and the solve succeeds with a direct solve's answer."""
    opts = PETSc.Options()
    pairs = app.option_pairs(["-options_file", FIG6, "-da_grid_x", "33", "-da_grid_y", "33", "-steps", "3",
                              "-quiet", "-output", os.path.join(workdir, "stale.h5")])
    before = dict(opts.getAll())
    for k, v in pairs:
        opts.setValue(k, v)
    try:
        sim = app.build(PETSc, "stale.h5")
        assert sim.run().status == "ok"
        solver, A = sim.integrator.solver, sim.integrator.assembler.A
        assert solver.mg is not None and solver.rebuilds == 1     # built once, kept for 3 steps
        assert solver.own_richardson and solver.mg.smoothing.startswith("SOR forward on the finest level, l1-Jacobi")
        bound = solver.rebuild_its
        R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
        d = A.getDiagonal()
        grow = np.random.default_rng(comm().Get_rank()).random(R.shape[0]) > 0.5
        d.setArray(d.getArray() * np.where(grow, 11.0, 1.0))
        A.setDiagonal(d)
        b = np.empty_like(R)
        x, y = A.createVecRight(), A.createVecLeft()
        for k in range(3):                     # the right-hand side of a displaced R
            x.setArray(R[:, k] + 1e-2 * np.sin(R[:, k]))
            A.mult(x, y)
            b[:, k] = y.getArray(readonly=True)
        X = solver.solve(b, guess=R)                     # no SolveFailure
        assert solver.rebuilds == 2
        assert solver.iterations[0] > bound             # the kept multigrid ran into its bound
        ref = np.empty_like(R)                          # a fresh factorisation of the same A
        lu = PETSc.KSP().create(comm=A.getComm())
        lu.setOperators(A)
        lu.setType("preonly")
        lu.getPC().setType("lu")
        lu.getPC().setFactorSolverType("mumps")
        for k in range(3):
            y.setArray(b[:, k])
            lu.solve(y, x)
            ref[:, k] = x.getArray(readonly=True)
        lu.destroy()
        # the solver's guarantee: no node's error exceeds error_tol L (the bound it
        # tests is rho / (1 - rho) times the last correction, a V-cycle's estimate of
        # the error, with rho the measured contraction)
        L = size_of(np.concatenate(comm().allgather(R)))
        err = comm().allreduce(float(np.abs(X - ref).max()), op=MPI.MAX)
        assert err <= 1.5 * PRESETS["mg"].error_tol * L, f"{err:.3e}"
        sim.destroy()
    finally:
        for k, _ in pairs:
            if k not in before:
                opts.delValue(k)


def test_multigrid_preset_is_refused_with_the_implicit_integrator(workdir):
    from petscdeform.io.options import InputError
    with pytest.raises(InputError) as exc:
        run_case(PETSc, PLATE[:6] + ["-steps", "1", "-quiet", "-integrator", "implicit", "-solver", "mg",
                                     "-output", os.path.join(workdir, "implicit.h5")])
    msg = str(exc.value)
    assert "-solver: 'mg'" in msg and "implicit" in msg and "mumps" in msg


def test_failing_richardson_with_a_fresh_hierarchy_continues_with_gmres(workdir, monkeypatch):
    """Constructed: RHO_FAIL = 0 makes every second Richardson iteration count as not
    contracting, so each solve that needs more than one V-cycle, kept or fresh, ends in
    GMRES on the rebuilt hierarchy; the run completes with MUMPS's positions."""
    from petscdeform.solvers import linear
    tokens = PLATE[:6] + ["-steps", "5", "-quiet"]
    monkeypatch.setattr(linear, "RHO_FAIL", 0.0)
    calls = []
    real = linear.LinearSolver._gmres_solve

    def counted(self):
        calls.append(1)
        return real(self)
    monkeypatch.setattr(linear.LinearSolver, "_gmres_solve", counted)
    stats, d = run(workdir, "fallback", tokens)
    monkeypatch.undo()
    _, ref = run(workdir, "fallback_lu", tokens + ["-solver", "mumps"])
    assert calls, "the GMRES fallback never ran"
    P, P0 = d["position"], ref["position"]
    L = size_of(P0)
    assert np.abs(P - P0).max() / L <= 10 * 5 * PRESETS["mg"].error_tol
