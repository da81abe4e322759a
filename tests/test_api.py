"""The Python API: petscdeform.run and petscdeform.load, in-process."""
import os

import numpy as np
import pytest

import petscdeform
from conftest import OPTIONS_DIR, run
from petscdeform.errors import InputError

FIG1 = os.path.join(OPTIONS_DIR, "fig1_two_pins.opts")


def test_run_and_load_equal_the_program(tmp_path):
    """petscdeform.run with keyword options gives the same file as the command line."""
    stats = petscdeform.run(options_file=FIG1, output=str(tmp_path / "api.h5"), steps=12, output_every=4,
                            quiet=True, gravity=(0.0, -9.8, 0.0), solver="mumps")
    assert stats.status == "ok" and stats.steps == 12 and stats.output == str(tmp_path / "api.h5")
    run(["-options_file", FIG1, "-steps", "12", "-output_every", "4", "-solver", "mumps", "-output", "cli.h5"],
        cwd=tmp_path)
    a, b = petscdeform.load(stats.output), petscdeform.load(str(tmp_path / "cli.h5"))
    assert a.frames == b.frames == 4 and np.allclose(a.time, [0, 0.12, 0.24, 0.36])
    assert np.abs(a.position - b.position).max() <= 1e-12 * np.ptp(b.position)
    assert a.attrs["option:-steps"] == "12" and a.status == "completed"
    sub = petscdeform.load(stats.output, frames=slice(1, None, 2))
    assert sub.frames == 2 and np.array_equal(sub.position, a.position[1::2])


def test_run_reports_bad_input_and_failures(tmp_path):
    with pytest.raises(InputError, match=r"^-dt: '-1' is out of range"):
        petscdeform.run(options_file=FIG1, output=str(tmp_path / "x.h5"), dt=-1, quiet=True)
    assert not (tmp_path / "x.h5").exists()
    with pytest.raises(InputError, match="-scene"):
        petscdeform.run(scene="blob", quiet=True)
    # the h = 1/20 sheet blows up at fixed dt: a failed run returns its stats
    stats = petscdeform.run(options_file=FIG1, output=str(tmp_path / "f.h5"), sheet_size=(1, 1), steps=20,
                            quiet=True)
    assert stats.failure is not None and stats.status.startswith("failed:")
    assert petscdeform.load(stats.output).status.startswith("failed:")
