"""Make the stored reference output of the closed-surface scenes, paper
Figures 2-4 (tests/test_closed.py):

    .venv/bin/python tests/make_closed_references.py [scene ...]

runs each scene (options/<scene>.opts, layered on options/base.opts) serially
with a short override (CLOSED_OVERRIDE: 20 steps, a frame every 5, the direct
solver MUMPS) and stores its position and time frames, with the override and
the options files' text and digest, in tests/data/<scene>.npz.  Rerun it after
an intended change of a scene or of the model; the test reruns the same
command on 2 ranks.  Same layout as tests/make_references.py (Figures 1 and 6),
whose helpers it uses.
"""
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import make_references as ref  # noqa: E402
from runner import DATA_DIR, DIRECT, run_program  # noqa: E402

CLOSED_SCENES = ("fig2_cylinder_open", "fig3_sphere_unrolling", "fig4_cylinder_welded")
CLOSED_OVERRIDE = ["-steps", "20", "-output_every", "5"] + DIRECT


def reference_file(scene):
    return os.path.join(DATA_DIR, scene + ".npz")


def scene_args(scene, output):
    """The command line (after `python -m petscdeform`) of a reference run."""
    return ["-options_file", ref.options_file(scene)] + CLOSED_OVERRIDE + ["-output", output]


def run_scene(scene, nranks, workdir):
    """Run the reference command; returns (CompletedProcess, path of the .h5)."""
    out = os.path.join(workdir, scene + ".h5")
    return run_program(scene_args(scene, out), nranks=nranks, cwd=workdir), out


def make(scene):
    if not os.path.isfile(ref.options_file(scene)):
        raise SystemExit(f"make_closed_references: {ref.options_file(scene)} does not exist")
    with tempfile.TemporaryDirectory() as d:
        proc, out = run_scene(scene, 1, d)
        if proc.returncode != 0:
            raise SystemExit(f"make_closed_references: {scene} failed (exit {proc.returncode}):\n{proc.stderr}")
        position, time, status = ref.read_frames(out)
    if status != "completed" or not np.all(np.isfinite(position)):
        raise SystemExit(f"make_closed_references: {scene} did not complete cleanly ({status})")
    os.makedirs(DATA_DIR, exist_ok=True)
    np.savez_compressed(reference_file(scene), position=position, time=time,
                        args=np.array(CLOSED_OVERRIDE), options_sha256=np.array(ref.options_digest(scene)),
                        options_text=np.array(ref.options_text(scene)))
    print(f"{reference_file(scene)}: {position.shape[0]} frames of {position.shape[1]} x "
          f"{position.shape[2]} nodes, t = {time[0]:g} .. {time[-1]:g} ({status})")


if __name__ == "__main__":
    for scene in sys.argv[1:] or CLOSED_SCENES:
        make(scene)
