"""Self-collision scenes: run, check, tabulate, draw.

    .venv/bin/python runs/contact/make_selfcontact.py [-no-run] [-only sphere,drape,folds]
        [-self-only | -none-only] [-scene KEY=FILE.opts ...] [-table PATH]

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
steps), the most nodes inside the obstacle in one frame (/nodes_inside) and the largest
rise of the energy from one written frame to the next, relative to its largest
magnitude (kinetic, gravitational, elastic and the obstacle's barrier: 1/2 mu |V|^2
- mu g.R + the /energy_density + b(/clearance), summed over the nodes; the
self-contact barrier's energy is left out: it cannot be evaluated from the file).
It writes the table to runs/contact/selfcontact_table.txt (-table) and draws the last
frame of each -self_collision run (petscdeform.render) to runs/contact/self_KEY.png.

The scenes: -only KEY,KEY (the keys of SCENES, default the three small scenes the
README's first table shows) and -scene KEY=FILE.opts (any options file in options/,
repeatable).  The issue's sizes: sphere32, drape31; a scene of its own: torus.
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
SCENES = {"sphere": "self_sphere_floor.opts", "drape": "self_drape.opts", "folds": "self_folds_floor.opts",
          "sphere32": "self_sphere_floor_32x17.opts", "drape31": "self_drape_31.opts",
          "torus": "self_torus_floor.opts"}
DEFAULT = ("sphere", "drape", "folds")
STAGES = ("self_contact", "self_exchange", "collision", "step", "solve", "assembly")
VIEWS = {"sphere": (25, -60), "drape": (30, -60), "folds": (35, -50), "sphere32": (25, -60),
         "drape31": (30, -60), "torus": (35, -60)}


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
    inside = a.fields.get("nodes_inside")
    energy = mechanical_energy(a)
    scale = float(np.abs(energy).max()) if energy.size else 0.0
    rise = float(np.diff(energy).max()) / scale if energy.size > 1 and scale > 0 else float("nan")
    return dict(frames=P.shape[0], crossings=max(crossings), frames_crossing=sum(c > 0 for c in crossings),
                msd=float(np.min(msd)) if msd is not None else float("nan"),
                clearance=float(np.min(a.fields["min_clearance"])),
                newton=(np.mean(newton) if newton else float("nan"), max(newton) if newton else 0),
                ms=1e3 * sec / max(steps, 1), steps=steps, status=a.status,
                d=float(a.attrs.get("self_collision_distance", float("nan"))),
                inside=int(np.max(inside)) if inside is not None else 0, rise=rise)


def mechanical_energy(a):
    """(T,) per written frame: sum over the nodes of 1/2 mu |V|^2 - mu g.R + the elastic
    energy density + the obstacle barrier of the node's clearance (the weights of
    tests/selfcontact_scenes.energy_recorder, without the self-contact barrier)."""
    mu = float(a.attrs["option:-mass"]) if "option:-mass" in a.attrs else 1.0
    g = np.array([float(v) for v in str(a.attrs["option:-gravity"]).split(",")])
    P, V = a.position, a.velocity
    E = 0.5 * mu * (V * V).reshape(P.shape[0], -1).sum(axis=1) - mu * (P @ g).reshape(P.shape[0], -1).sum(axis=1)
    if "energy_density" in a.fields:
        E = E + a.fields["energy_density"].reshape(P.shape[0], -1).sum(axis=1)
    if "clearance" in a.fields and "contact_stiffness" in a.attrs:      # the floor's or sphere's barrier
        from petscdeform.model.contact import barrier_terms
        h = a.fields["clearance"].reshape(P.shape[0], -1)
        E = E + barrier_terms(h, float(a.attrs["contact_distance"]), float(a.attrs["contact_stiffness"]))[0].sum(axis=1)
    return E


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("-no-run", action="store_true")
    ap.add_argument("-only", default=",".join(DEFAULT))
    ap.add_argument("-scene", action="append", default=[], metavar="KEY=FILE.opts",
                    help="add a scene (an options file in options/); repeatable")
    ap.add_argument("-self-only", action="store_true", help="skip the runs without -self_collision")
    ap.add_argument("-none-only", action="store_true", help="skip the runs with -self_collision")
    ap.add_argument("-table", default=os.path.join(HERE, "selfcontact_table.txt"))
    a = ap.parse_args()
    os.makedirs(OUT, exist_ok=True)
    keys = [k for k in a.only.split(",") if k]
    for item in a.scene:
        k, _, opts = item.partition("=")
        if not opts or not os.path.isfile(os.path.join(ROOT, "options", opts)):
            ap.error(f"-scene: '{item}': accepted KEY=FILE.opts with FILE.opts in options/")
        SCENES[k] = opts
        keys.append(k)
    unknown = [k for k in keys if k not in SCENES]
    if unknown:
        ap.error(f"-only: unknown scene(s) {', '.join(unknown)}; accepted: {', '.join(SCENES)} or -scene KEY=FILE")
    if not a.no_run:
        for k in keys:
            if not a.none_only:
                run(k + "_self", SCENES[k], [])
            if not a.self_only:
                run(k + "_none", SCENES[k], ["-self_collision", "false"])
    lines = [f"{'run':<13} {'status':<10} {'steps':>5} {'max crossings':>13} {'frames with':>11} "
             f"{'min self-dist':>13} {'d':>7} {'min clearance':>13} {'inside':>6} {'Newton/step':>12} "
             f"{'ms/step':>8} {'E rise':>9}"]
    for k in keys:
        for v in ("self", "none"):
            key = f"{k}_{v}"
            if not os.path.exists(os.path.join(OUT, key + ".h5")):
                continue
            m = measure(key)
            lines.append(f"{key:<13} {m['status'][:10]:<10} {m['steps']:>5} {m['crossings']:>13} "
                         f"{m['frames_crossing']:>11} {m['msd']:>13.4g} {m['d']:>7.4g} {m['clearance']:>13.4g} "
                         f"{m['inside']:>6} {m['newton'][0]:>7.2f} ({m['newton'][1]:>2}) {m['ms']:>8.0f} "
                         f"{m['rise']:>9.2g}")
        if os.path.exists(os.path.join(OUT, k + "_self.h5")):
            from petscdeform.render import render
            elev, azim = VIEWS.get(k, (30, -60))
            render(os.path.join(OUT, k + "_self.h5"), os.path.join(HERE, f"self_{k}.png"),
                   title=f"{SCENES[k]} (-self_collision), last frame", elev=elev, azim=azim)
    text = "\n".join(lines)
    print(text)
    with open(a.table, "w") as f:
        f.write(text + "\n")


if __name__ == "__main__":
    main()
