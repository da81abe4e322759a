"""The band-wise Jacobian against the whole-patch one on 1 rank: the tests of
tests/mpi/test_jacobian_bands.py (which runs them on 2 ranks under tests/mpi/run.py),
loaded here under their own module name."""
import importlib.util
import os
import sys

_here = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(_here, "mpi"))          # its imports: test_jacobian, test_model
_spec = importlib.util.spec_from_file_location("jacobian_bands_1rank", os.path.join(_here, "mpi", "test_jacobian_bands.py"))
_one_rank = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_one_rank)
test_bands_give_the_whole_patch_values = _one_rank.test_bands_give_the_whole_patch_values
test_bands_with_pin_scale_and_diagonal_blocks = _one_rank.test_bands_with_pin_scale_and_diagonal_blocks
test_bands_with_the_wind = _one_rank.test_bands_with_the_wind
test_positive_part_from_the_bands = _one_rank.test_positive_part_from_the_bands
test_control_a_halo_row_short_is_seen = _one_rank.test_control_a_halo_row_short_is_seen
test_membrane_force_bands_are_the_terms = _one_rank.test_membrane_force_bands_are_the_terms
test_runs_of_whole_rows_give_the_block_by_block_values = _one_rank.test_runs_of_whole_rows_give_the_block_by_block_values
test_add_diagonal_is_the_assembly_with_the_blocks = _one_rank.test_add_diagonal_is_the_assembly_with_the_blocks
test_the_probes_see_values_written_in_place_and_not_a_copy = _one_rank.test_the_probes_see_values_written_in_place_and_not_a_copy
test_residual_energy_is_the_step_potential = _one_rank.test_residual_energy_is_the_step_potential
test_residual_stretch_is_the_checks = _one_rank.test_residual_stretch_is_the_checks
test_block_layout_holds_the_aij_values = _one_rank.test_block_layout_holds_the_aij_values
