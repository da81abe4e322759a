"""Named solver presets (`-solver NAME`): every preset on 1 rank in-process, the
errors a user sees and the documentation table.

tests/mpi/test_presets_inprocess.py runs every preset in-process through run_case
against MUMPS, on 2 ranks (the serial presets must be refused there); its
test_preset_same_positions runs here too, on 1 rank, where the serial presets
(petsc_lu, umfpack, cholmod) really solve: this is their only coverage.  The
refusals are in-process: a serial preset on 2 ranks in tests/mpi (the exit
status and stderr of a refused 2-rank run: test_runs.py), the others here.
"""
import importlib.util
import os

from conftest import FIG1, input_error

from petscdeform.solvers.presets import PRESETS, preset_table

STEPS = 15
SCENE = ["-options_file", FIG1, "-da_grid_x", "9", "-da_grid_y", "7",
         "-mass", "1e-3", "-steps", str(STEPS), "-output_every", "1"]

SERIAL = [p.name for p in PRESETS.values() if p.serial]

# tests/mpi/test_presets_inprocess.py, loaded under its own name: its test and
# fixtures, collected here, run on this process's single rank
_spec = importlib.util.spec_from_file_location(
    "presets_inprocess_1rank", os.path.join(os.path.dirname(os.path.abspath(__file__)), "mpi",
                                            "test_presets_inprocess.py"))
_one_rank = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_one_rank)
workdir, reference = _one_rank.workdir, _one_rank.reference
test_preset_same_positions = _one_rank.test_preset_same_positions


def test_every_preset_runs_on_one_rank_here():
    """The 1-rank run above really covers every preset, the serial ones included."""
    assert _one_rank.NRANKS == 1 and SERIAL
    names = [m.args[1] for m in test_preset_same_positions.pytestmark if m.name == "parametrize"][0]
    assert list(names) == list(PRESETS)


def test_explicit_constraint_method_wins_and_is_checked(in_tmp):
    """A symmetric preset with an explicit -constraint_method row is refused (CG on
    the non-symmetric pin rows would silently be wrong)."""
    input_error(SCENE + ["-solver", "cg_gamg", "-constraint_method", "row", "-output", "out.h5"],
                ["-constraint_method"], ["symmetric"], cwd=in_tmp)


def test_unknown_preset(in_tmp):
    msg = input_error(SCENE + ["-solver", "lu_magic", "-output", "out.h5"], ["-solver"], ["'lu_magic'"],
                      cwd=in_tmp)
    assert all(name in msg for name in PRESETS)       # lists what is accepted


def test_preset_table_documents_every_preset():
    table = preset_table()
    for p in PRESETS.values():
        row = [ln for ln in table.splitlines() if ln.startswith(f"| `{p.name}` ")]
        assert len(row) == 1
        for k, v in p.options.items():
            assert f"-{k} {v}" in row[0]
        assert ("constraint_method symmetric" in row[0]) == p.symmetric
        assert ("1 rank only" in row[0]) == p.serial
