"""Make the stored reference output for the regression test (tests/test_regression.py).

    .venv/bin/python tests/make_references.py [scene ...]

runs each of the paper's scenes (options/<scene>.opts, layered on
options/base.opts) serially with a short override (REFERENCE_OVERRIDE: 20
steps, a frame every 5, the direct solver MUMPS) and stores its position and
time frames, with the command and the options file's text, in
tests/data/<scene>.npz.  Rerun it after an intended change of a scene or of
the model; the regression test reruns the same command on 2 ranks.

Note: the override gives -steps, so a scene file must use -steps, not -t_final.
"""
import hashlib
import os
import sys
import tempfile

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from runner import DATA_DIR, DIRECT, OPTIONS_DIR, run_program  # noqa: E402

SCENES = ("fig1_two_pins", "fig6_plate",                                   # sheets
          "fig2_cylinder_open", "fig3_sphere_unrolling", "fig4_cylinder_welded")  # seams
REFERENCE_OVERRIDE = ["-steps", "20", "-output_every", "5"] + DIRECT


def options_file(scene):
    return os.path.join(OPTIONS_DIR, scene + ".opts")


def reference_file(scene):
    return os.path.join(DATA_DIR, scene + ".npz")


def options_text(scene):
    """The scene file and every file it includes (what the reference depends on)."""
    out = []
    with open(options_file(scene)) as f:
        text = f.read()
    out.append(text)
    for line in text.splitlines():
        parts = line.split("#", 1)[0].split()
        if len(parts) == 2 and parts[0] == "-options_file":
            inc = os.path.join(os.path.dirname(OPTIONS_DIR), parts[1])
            if os.path.isfile(inc):
                with open(inc) as g:
                    out.append(g.read())
    return "\n".join(out)


def options_digest(scene):
    return hashlib.sha256(options_text(scene).encode()).hexdigest()


def scene_args(scene, output):
    """The command line (after `python -m petscdeform`) of a reference run."""
    return ["-options_file", options_file(scene)] + REFERENCE_OVERRIDE + ["-output", output]


def run_scene(scene, nranks, workdir):
    """Run the reference command; returns (CompletedProcess, path of the .h5)."""
    out = os.path.join(workdir, scene + ".h5")
    return run_program(scene_args(scene, out), nranks=nranks, cwd=workdir), out


def read_frames(path):
    import h5py
    with h5py.File(path, "r") as f:
        return f["position"][()], f["time"][()], f.attrs["status"]


def make(scene):
    if not os.path.isfile(options_file(scene)):
        raise SystemExit(f"make_references: {options_file(scene)} does not exist")
    with tempfile.TemporaryDirectory() as d:
        proc, out = run_scene(scene, 1, d)
        if proc.returncode != 0:
            raise SystemExit(f"make_references: {scene} failed (exit {proc.returncode}):\n{proc.stderr}")
        position, time, status = read_frames(out)
    if status != "completed" or not np.all(np.isfinite(position)):
        raise SystemExit(f"make_references: {scene} did not complete cleanly ({status})")
    os.makedirs(DATA_DIR, exist_ok=True)
    np.savez_compressed(reference_file(scene), position=position, time=time,
                        args=np.array(REFERENCE_OVERRIDE), options_sha256=np.array(options_digest(scene)),
                        options_text=np.array(options_text(scene)))
    print(f"{reference_file(scene)}: {position.shape[0]} frames of {position.shape[1]} x "
          f"{position.shape[2]} nodes, t = {time[0]:g} .. {time[-1]:g} ({status})")


if __name__ == "__main__":
    for scene in sys.argv[1:] or SCENES:
        make(scene)
