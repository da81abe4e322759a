"""The semi-implicit bending default (geometric multigrid) against a direct solve,
and its rebuild of a stale preconditioner, on 1 rank: the tests of
tests/mpi/test_bending_solver.py (which runs them on 2 ranks under
tests/mpi/run.py), loaded here under their own module name."""
import importlib.util
import os

_spec = importlib.util.spec_from_file_location(
    "bending_solver_1rank", os.path.join(os.path.dirname(os.path.abspath(__file__)), "mpi",
                                         "test_bending_solver.py"))
_one_rank = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_one_rank)
workdir = _one_rank.workdir
test_default_matches_direct_solve = _one_rank.test_default_matches_direct_solve
test_membrane_default_unchanged = _one_rank.test_membrane_default_unchanged
test_grid_that_does_not_coarsen_falls_back_to_direct = _one_rank.test_grid_that_does_not_coarsen_falls_back_to_direct
test_stale_preconditioner_is_rebuilt_not_a_failed_solve = _one_rank.test_stale_preconditioner_is_rebuilt_not_a_failed_solve
test_multigrid_preset_is_refused_with_the_implicit_integrator = _one_rank.test_multigrid_preset_is_refused_with_the_implicit_integrator
