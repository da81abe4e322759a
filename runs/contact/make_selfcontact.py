"""Self-collision scenes: run, check, tabulate, draw.

    .venv/bin/python runs/contact/make_selfcontact.py [-no-run] [-only sphere,drape,folds]

For each scene (options/self_*.opts) it runs the program itself (python -m petscdeform,
-monitor -output_every 1 -log_view :out/KEY.logview, into runs/contact/out/,
git-ignored) with -self_collision (KEY_self) and without it (KEY_none: the same scene
with -self_collision false), then counts in every written frame the crossings of the
independent check (petscdeform.model.proximity.surface_crossings: every grid edge and
quad diagonal against every triangle that shares no node with it, the rest shape's
coincident nodes, a sphere's poles, taken as one), and prints per run: the frames, the
most crossings in one frame, the smallest /min_self_distance (with -self_collision), the
smallest /min_clearance to the floor or sphere, the mean and largest Newton iterations
per step (-monitor) and the cost per step (the -log_view stages of the time loop:
self_contact + self_exchange + collision + step + solve + assembly, divided by the
steps).  It writes the table to runs/contact/selfcontact_table.txt and draws the last
frame of each -self_collision run (petscdeform.render) to runs/contact/self_KEY.png.
"""
import argparse
import os
import re
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
OUT = os.path.join(HERE, "out")
SCENES = {"sphere": "self_sphere_floor.opts", "drape": "self_drape.opts", "folds": "self_folds_floor.opts"}
STAGES = ("self_contact", "self_exchange", "collision", "step", "solve", "assembly")
VIEWS = {"sphere": (25, -60), "drape": (30, -60), "folds": (35, -50)}


def run(key, opts, extra):
    h5 = os.path.join(OUT, key + ".h5")
    cmd = [sys.executable, "-m", "petscdeform", "-options_file", os.path.join("options", opts), "-monitor",
           "-output_every", "1", "-log_view", f":{os.path.join(OUT, key + '.logview')}", "-output", h5] + extra
    with open(os.path.join(OUT, key + ".log"), "w") as f:
        subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, check=False)


def stage_seconds(path):
    total = 0.0
    text = open(path).read() if os.path.exists(path) else ""
    for name in STAGES:
        m = re.search(rf"^\s*\d+:\s+{name}:\s+([0-9.eE+-]+)", text, re.M)
        if m:
            total += float(m.group(1))
    return total


def measure(key):
    import petscdeform
    from petscdeform.model import proximity as px
    a = petscdeform.load(os.path.join(OUT, key + ".h5"))
    P = a.position
    ids = px.coincident_ids(P[0].reshape(-1, 3) + 0.0)
    crossings = [px.surface_crossings(P[k].reshape(-1, 3), a.mesh_quads, node_ids=ids).count
                 for k in range(P.shape[0])]
    log = open(os.path.join(OUT, key + ".log")).read()
    newton = [int(v) for v in re.findall(r"newton_its=(\d+)", log)]
    steps = len(newton)
    sec = stage_seconds(os.path.join(OUT, key + ".logview"))
    msd = a.fields.get("min_self_distance")
    return dict(frames=P.shape[0], crossings=max(crossings), frames_crossing=sum(c > 0 for c in crossings),
                msd=float(np.min(msd)) if msd is not None else float("nan"),
                clearance=float(np.min(a.fields["min_clearance"])),
                newton=(np.mean(newton) if newton else float("nan"), max(newton) if newton else 0),
                ms=1e3 * sec / max(steps, 1), steps=steps, status=a.status,
                d=float(a.attrs.get("self_collision_distance", float("nan"))))


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("-no-run", action="store_true")
    ap.add_argument("-only", default=",".join(SCENES))
    ap.add_argument("-self-only", action="store_true", help="skip the runs without -self_collision")
    a = ap.parse_args()
    os.makedirs(OUT, exist_ok=True)
    keys = [k for k in a.only.split(",") if k]
    if not a.no_run:
        for k in keys:
            run(k + "_self", SCENES[k], [])
            if not a.self_only:
                run(k + "_none", SCENES[k], ["-self_collision", "false"])
    lines = [f"{'run':<13} {'status':<10} {'steps':>5} {'max crossings':>13} {'frames with':>11} "
             f"{'min self-dist':>13} {'d':>7} {'min clearance':>13} {'Newton/step':>12} {'ms/step':>8}"]
    for k in keys:
        for v in ("self", "none"):
            key = f"{k}_{v}"
            if not os.path.exists(os.path.join(OUT, key + ".h5")):
                continue
            m = measure(key)
            lines.append(f"{key:<13} {m['status'][:10]:<10} {m['steps']:>5} {m['crossings']:>13} "
                         f"{m['frames_crossing']:>11} {m['msd']:>13.4g} {m['d']:>7.4g} {m['clearance']:>13.4g} "
                         f"{m['newton'][0]:>7.2f} ({m['newton'][1]:>2}) {m['ms']:>8.0f}")
        if os.path.exists(os.path.join(OUT, k + "_self.h5")):
            from petscdeform.render import render
            elev, azim = VIEWS[k]
            render(os.path.join(OUT, k + "_self.h5"), os.path.join(HERE, f"self_{k}.png"),
                   title=f"{SCENES[k]} (-self_collision), last frame", elev=elev, azim=azim)
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(HERE, "selfcontact_table.txt"), "w") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
