"""Regression against stored reference output of the paper's Figure 1 (two
pins, a hanging cloth), Figure 6 (one pin, a stiff plate, beta = 12000) and
Figures 2-4 (open cylinder, open sphere unrolling, welded cylinder).

The references were made serially by tests/make_references.py; here the same
command runs on 2 ranks.  A failure means the physics, the numerics or the
scene changed (or the decomposition changes the answer): if the change is
intended, regenerate with `.venv/bin/python tests/make_references.py`.
"""
import os

import numpy as np
import pytest

import make_references as ref
from conftest import size_of


@pytest.mark.parametrize("scene", ref.SCENES)
def test_paper_scene_matches_reference(tmp_path, scene):
    """The first 20 steps of the scene, run on 2 ranks, reproduce the stored
    serial frames (positions to 1e-9 of the bounding-box size, times exactly)."""
    opts = ref.options_file(scene)
    assert os.path.isfile(opts), f"scene file {opts} is missing"
    npz = ref.reference_file(scene)
    assert os.path.isfile(npz), f"reference {npz} is missing: run .venv/bin/python tests/make_references.py"
    stored = np.load(npz)
    assert list(stored["args"]) == ref.REFERENCE_OVERRIDE, \
        "tests/data was made with another override: rerun tests/make_references.py"
    proc, out = ref.run_scene(scene, 2, str(tmp_path))
    assert proc.returncode == 0, f"{scene} on 2 ranks exited with {proc.returncode}:\n{proc.stderr}"
    position, time, status = ref.read_frames(out)
    assert status == "completed"
    changed = "" if str(stored["options_sha256"]) == ref.options_digest(scene) else \
        f" (note: {opts} or its base changed since the reference was made; if intended, rerun make_references.py)"
    P0 = stored["position"]
    assert position.shape == P0.shape, f"frames {position.shape} != reference {P0.shape}{changed}"
    assert np.allclose(time, stored["time"], rtol=1e-14, atol=0), f"times differ{changed}"
    L = size_of(P0)
    diff = np.abs(position - P0).max()
    assert np.all(np.isfinite(position))
    assert diff <= 1e-9 * L, f"{scene}: positions differ from the reference by {diff:.3g} " \
                             f"(size {L:.3g}, tolerance {1e-9 * L:.3g}){changed}"
