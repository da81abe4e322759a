"""Named solver presets (`-solver NAME`) from the command line: the errors a user
sees (exit 2, one line, no traceback, no output file) and the documentation
table.  That every preset gives the same positions, on 1 and 2 ranks, and
switches -constraint_method where it must is tests/mpi/test_presets_inprocess.py
(in-process through run_case: one mpiexec start per preset would cost ~5 s each).
"""
import pytest

from conftest import OPTIONS_DIR, run

from petscdeform.solvers.presets import PRESETS, preset_table

STEPS = 15
SCENE = ["-options_file", f"{OPTIONS_DIR}/fig1_two_pins.opts", "-da_grid_x", "9", "-da_grid_y", "7",
         "-mass", "1e-3", "-steps", str(STEPS), "-output_every", "1"]

SERIAL = [p.name for p in PRESETS.values() if p.serial]


@pytest.mark.parametrize("name", SERIAL[:1])
def test_serial_preset_on_two_ranks_is_a_clear_error(tmp_path, name):
    proc = run(SCENE + ["-solver", name, "-output", "out.h5"], nranks=2, cwd=tmp_path, check=False)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if "petscdeform: error:" in ln]
    assert len(lines) == 1, proc.stderr
    assert f"-solver: '{name}'" in lines[0] and "1 rank only" in lines[0] and "mumps" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out.h5").exists()


def test_explicit_constraint_method_wins_and_is_checked(tmp_path):
    """A symmetric preset with an explicit -constraint_method row is refused (CG on
    the non-symmetric pin rows would silently be wrong): one line, exit 2."""
    proc = run(SCENE + ["-solver", "cg_gamg", "-constraint_method", "row", "-output", "out.h5"],
               cwd=tmp_path, check=False)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if "petscdeform: error:" in ln]
    assert len(lines) == 1 and "-constraint_method" in lines[0] and "symmetric" in lines[0]
    assert "Traceback" not in proc.stderr
    assert not (tmp_path / "out.h5").exists()


def test_unknown_preset(tmp_path):
    proc = run(SCENE + ["-solver", "lu_magic", "-output", "out.h5"], cwd=tmp_path, check=False)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if "petscdeform: error:" in ln]
    assert len(lines) == 1 and "-solver" in lines[0] and "'lu_magic'" in lines[0]
    assert all(name in lines[0] for name in PRESETS)       # lists what is accepted
    assert "Traceback" not in proc.stderr


def test_preset_table_documents_every_preset():
    table = preset_table()
    for p in PRESETS.values():
        row = [ln for ln in table.splitlines() if ln.startswith(f"| `{p.name}` ")]
        assert len(row) == 1
        for k, v in p.options.items():
            assert f"-{k} {v}" in row[0]
        assert ("constraint_method symmetric" in row[0]) == p.symmetric
        assert ("1 rank only" in row[0]) == p.serial
