"""Named solver presets (`-solver NAME`, petscdeform/presets.py), in-process through
petscdeform.app.run_case: every preset gives the same positions as MUMPS (plain
PETSc options, no preset) on a small two-pin sheet, within its tolerance, and
records what it ran; the symmetric presets switch to -constraint_method
symmetric themselves; a serial preset on 2 ranks is an InputError naming it.

Collective: under `mpiexec -n 2 python tests/mpi/run.py` (2 ranks: the parallel
presets run, the serial ones must be refused); tests/test_presets.py runs
test_preset_same_positions from here on 1 rank in the serial suite (every
preset, the serial ones included).  Every rank reads the same HDF5 files.

Tolerances, relative to the sheet's bounding-box diagonal L:
- direct (LU/Cholesky): 1e-12 (roundoff; measured <= 1.1e-14 on 1 and 2 ranks).
- Krylov, rtol 1e-10 per solve: each solve is accurate to about cond(A_t) rtol
  with cond(A_t) = O(1) here (c = mu/dt^2 dominates K), and the errors add up
  over the steps: 10 * steps * rtol (measured <= 1.9e-9 after 15 steps); a
  preset with an error tolerance (mumps_reuse: 1e-7 L per solve):
  10 * steps * error_tol.
"""
import os
import shutil

import numpy as np
import pytest

from conftest import DIRECT, FIG1, PETSc, read_h5, shared_tmpdir, size_of  # tests/conftest.py (loaded by both runs)
from petscdeform.app import run_case
from petscdeform.io.options import InputError
from petscdeform.solvers.presets import PRESETS

STEPS = 15
RTOL = 1e-10           # LinearSolver's default relative tolerance
SCENE = ["-options_file", FIG1, "-da_grid_x", "9", "-da_grid_y", "7", "-mass", "1e-3",
         "-steps", str(STEPS), "-output_every", "1", "-quiet"]
EXPECTED_TYPE = {
    "mumps": "preonly+lu(mumps)", "superlu_dist": "preonly+lu(superlu_dist)",
    "petsc_lu": "preonly+lu(petsc)", "umfpack": "preonly+lu(umfpack)",
    "cholmod": "preonly+cholesky(cholmod)", "mumps_cholesky": "preonly+cholesky(mumps)",
    "gmres_ilu": "gmres+bjacobi", "gmres_asm": "gmres+asm", "cg_jacobi": "cg+jacobi",
    "cg_gamg": "cg+gamg", "cg_hypre": "cg+hypre",
    # the 9 x 7 sheet does not coarsen to a multigrid (7 -> 4 nodes): the preset says so
    # and solves directly (its multigrid: tests/mpi/test_bending_solver.py)
    "mg": "preonly+lu(mumps) [no multigrid", "mumps_reuse": "gmres+lu(mumps)",
}
NRANKS = PETSc.COMM_WORLD.getSize()


def comm():
    return PETSc.COMM_WORLD.tompi4py()


@pytest.fixture(scope="module")
def workdir():
    d = shared_tmpdir("presets_")
    yield d
    comm().Barrier()
    if comm().Get_rank() == 0:
        shutil.rmtree(d, ignore_errors=True)


def read(path):
    comm().Barrier()
    d = read_h5(path)
    return d["position"], d["attrs"]


@pytest.fixture(scope="module")
def reference(workdir):
    path = os.path.join(workdir, "ref.h5")
    stats = run_case(PETSc, SCENE + DIRECT + ["-output", path])
    assert stats.status == "ok" and stats.steps == STEPS
    P, _ = read(path)
    assert P.shape == (STEPS + 1, 7, 9, 3)
    # the sheet moves: a solver that returned R_t would not pass
    assert np.abs(P[-1] - P[0]).max() > 1e-3 * size_of(P)
    return P


def tolerance(name):
    """A preset with an error tolerance (linear.py) stops at an RMS error of error_tol L."""
    if PRESETS[name].direct:
        return 1e-12
    return 10 * STEPS * max(RTOL, PRESETS[name].error_tol)


@pytest.mark.parametrize("name", list(PRESETS))
def test_preset_same_positions(workdir, reference, name):
    p = PRESETS[name]
    path = os.path.join(workdir, f"{name}.h5")
    if p.serial and NRANKS > 1:
        with pytest.raises(InputError) as exc:
            run_case(PETSc, SCENE + ["-solver", name, "-output", path])
        msg = str(exc.value)
        assert f"-solver: '{name}'" in msg and "1 rank only" in msg and f"{NRANKS} ranks" in msg
        assert "mumps" in msg              # names what is accepted instead
        return
    stats = run_case(PETSc, SCENE + ["-solver", name, "-output", path])
    assert stats.status == "ok", stats.status
    P, attrs = read(path)
    err = np.abs(P - reference).max() / size_of(reference)
    assert err <= tolerance(name), f"{name} on {NRANKS} rank(s): {err:.3e} > {tolerance(name):.1e}"
    assert attrs["solver"].startswith(EXPECTED_TYPE[name]), attrs["solver"]
    assert attrs["option:-solver"] == name
    assert attrs["option:-constraint_method"] == ("symmetric" if p.symmetric else "row")
    if p.direct:
        assert stats.linear_its == 3 * STEPS      # preonly: one application per coordinate
    else:   # started from R_t + dt V_t, a solve may need 0 iterations, but not all of them
        assert stats.linear_its > 0


def test_symmetric_preset_with_row_pins_is_refused(workdir):
    """An explicit -constraint_method wins over the preset's switch, and CG on the
    non-symmetric pin rows would be silently wrong: InputError."""
    with pytest.raises(InputError) as exc:
        run_case(PETSc, SCENE + ["-solver", "cg_gamg", "-constraint_method", "row",
                                 "-output", os.path.join(workdir, "x.h5")])
    assert "-constraint_method" in str(exc.value) and "symmetric" in str(exc.value)


def test_explicit_options_override_the_preset(workdir):
    path = os.path.join(workdir, "override.h5")
    stats = run_case(PETSc, SCENE + ["-solver", "gmres_ilu", "-pc_type", "jacobi", "-output", path])
    assert stats.status == "ok"
    assert read(path)[1]["solver"].startswith("gmres+jacobi")


def test_options_do_not_leak_between_cases(workdir):
    """run_case removes what a case set: a preset's -pc_type must not reach the next case."""
    run_case(PETSc, SCENE + ["-solver", "cg_hypre", "-output", os.path.join(workdir, "a.h5")])
    path = os.path.join(workdir, "b.h5")
    run_case(PETSc, SCENE + ["-solver", "gmres_ilu", "-output", path])
    _, attrs = read(path)
    assert attrs["solver"].startswith("gmres+bjacobi") and attrs["option:-constraint_method"] == "row"
    for k in ("solver", "pc_type", "ksp_type", "pc_hypre_type", "constraint_method"):
        assert not PETSc.Options().hasName(k)
