"""Contact scenes: the barrier (-contact barrier) against the paper's force, measured.

    .venv/bin/python runs/contact/make_contact.py [-no-run | -missing] [-only floor,drape,...]

Runs, for each scene, the program itself (python -m petscdeform, one process per run,
into runs/contact/out/, git-ignored) with -monitor -output_every 1
-log_view :out/KEY.logview:

  barrier       the scene as its options file gives it (-integrator implicit, so
                -contact barrier by default; Figure 5 with -integrator implicit added)
  barrier_np2   the same on 2 ranks (mpiexec -n 2)
  none          the same with -obstacle none (the cost without contact)
  paper_semi    -contact paper -integrator semi-implicit (the paper's explicit force)
  paper_impl    -contact paper -integrator implicit
and for the drape the three runs again with -adapt false (the options file has
-adapt: see runs/contact/README.md, the barrier's initial guess), for Figure 5 the
barrier with -contact_distance 2 (the rest gap is d's choice).

Then it draws the pictures here (the sheet and the obstacle in one depth-sorted
collection, as runs/paper_figures/fig5.py does), prints the table of
runs/contact/README.md and writes it to runs/contact/table.txt.

What is measured, from the program's public output only (the -monitor lines, the
closing or error line, the -log_view stage summary, the HDF5 file):
  min clearance  the smallest -monitor min_clearance over all accepted steps
  inside         the most nodes inside after one step (monitor nodes_inside)
  E_kin end      the kinetic energy of the last step
  E_kin rise     after landing (the first step at which E_kin falls), the largest
                 rise of E_kin in one step, relative to E_kin at landing
  E_tot rise     the same for E_kin + E_el + the weight's potential + the contact's
                 stored energy (contact_energy: the barrier's area * sum b(h) with the
                 file's d and kappa, or the paper's force's area * s sum exp(-h/eps)):
                 with damping a step should only lose energy, so a rise is the
                 integrator or the contact adding energy
  Newton/step    mean (max) of -monitor newton_its over the accepted steps
  ms/step        (collision + step + solve + assembly stage times of -log_view,
                 which exclude output and the monitor's diagnostics) / steps;
                 the ratio to the same scene with -obstacle none
"""
import argparse
import os
import re
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, os.path.join(ROOT, "runs", "paper_figures"))
from fig5 import refine  # noqa: E402  (the sheet's bilinear refinement, shared with Figure 5's pictures)
OUT = os.path.join(HERE, "out")
PY = sys.executable
MEASURE = ["-monitor", "-output_every", "1"]
LOOP_STAGES = ("collision", "step", "solve", "assembly")

PAPER_SEMI = ["-contact", "paper", "-integrator", "semi-implicit"]
PAPER_IMPL = ["-contact", "paper", "-integrator", "implicit"]

# name: options file, extra tokens making it the barrier run, sheet size, the
# mid-fall picture's time, the title, more variants
SCENES = {
    "floor": dict(opts="options/contact_floor.opts", barrier=[], size=1.0, fall=0.15,
                  title="sheet dropped on a floor (plane)", none=[]),
    "drape": dict(opts="options/contact_drape.opts", barrier=[], size=1.0, fall=0.3,
                  title="sheet draped over a sphere", none=[],
                  more=[("barrier_noadapt", 1, ["-adapt", "false"]),
                        ("paper_semi_noadapt", 1, PAPER_SEMI + ["-adapt", "false"]),
                        ("paper_impl_noadapt", 1, PAPER_IMPL + ["-adapt", "false"])]),
    "cloud_floor": dict(opts="options/contact_cloud_floor.opts", barrier=[], size=1.0, fall=0.15,
                        title="sheet dropped on a point-cloud floor", none=[]),
    "fig5": dict(opts="options/fig5_sphere_drape.opts", barrier=["-integrator", "implicit"], size=200.0,
                 fall=6.0, title="Figure 5, -integrator implicit (barrier)",
                 none=["-adapt_contact", "false"],            # -adapt_contact needs an obstacle
                 more=[("barrier_d2", 1, ["-integrator", "implicit", "-contact_distance", "2"])]),
}


def variants(name):
    s = SCENES[name]
    v = [("barrier", 1, s["barrier"]), ("barrier_np2", 2, s["barrier"]),
         ("none", 1, s["barrier"] + ["-obstacle", "none"] + s["none"]),
         ("none_trust", 1, s["barrier"] + ["-obstacle", "none", "-implicit_globalization", "trust"] + s["none"]),
         ("none_semi", 1, ["-integrator", "semi-implicit", "-obstacle", "none"] + s["none"]),
         ("paper_semi", 1, PAPER_SEMI), ("paper_impl", 1, PAPER_IMPL)]
    return v + s.get("more", [])


def command(name, tag, nranks, extra):
    key = f"{name}_{tag}"
    cmd = ([] if nranks == 1 else ["mpiexec", "-n", str(nranks)]) + \
        [PY, "-m", "petscdeform", "-options_file", SCENES[name]["opts"]] + list(extra) + MEASURE + \
        ["-log_view", f":runs/contact/out/{key}.logview", "-output", f"runs/contact/out/{key}.h5"]
    return key, cmd


def run(name, tag, nranks, extra):
    key, cmd = command(name, tag, nranks, extra)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1",
               PYTHONPATH=os.pathsep.join([ROOT] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    shown = " ".join(c if c != PY else "python" for c in cmd)
    print(shown, flush=True)
    with open(os.path.join(OUT, key + ".log"), "w") as log:
        rc = subprocess.run(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT).returncode
    with open(os.path.join(OUT, key + ".rc"), "w") as f:
        f.write(f"{rc}\n{shown}\n")
    return key


# ---------------------------------------------------------------------------
# reading a run back
def parse_log(key):
    steps, status = [], ""
    with open(os.path.join(OUT, key + ".log")) as f:
        for line in f:
            line = line.rstrip("\n")
            if line.startswith("step "):
                kv = dict(tok.split("=", 1) for tok in line.split()[2:] if "=" in tok)
                kv["k"] = int(line.split()[1])
                steps.append(kv)
            elif line.startswith("[petscdeform] done:") or line.startswith("petscdeform: error:") \
                    or line.startswith("petscdeform: warning: completed"):
                status = (status + " / " if status else "") + line
    with open(os.path.join(OUT, key + ".rc")) as f:
        rc, cmd = f.read().split("\n", 1)

    def col(name, kind=float):
        return np.array([kind(s[name]) if name in s else np.nan for s in steps], float)
    m = dict(k=col("k", int), t=col("t"), dt=col("dt"), ekin=col("E_kin"), eel=col("E_el"),
             newton=col("newton_its", int), clear=col("min_clearance"), inside=col("nodes_inside", int))
    return m, status, int(rc), cmd.strip()


def parse_logview(key):
    stages = {}
    path = os.path.join(OUT, key + ".logview")
    if not os.path.exists(path):
        return stages
    text = open(path).read()
    block = text.split("Summary of Stages:", 1)[-1].split("\n---", 1)[0]
    for m in re.finditer(r"^\s*\d+:\s+([\w ]+?):\s+([0-9.eE+-]+)", block, re.M):
        stages[m.group(1).strip()] = float(m.group(2))
    return stages


def load(key):
    import petscdeform
    return petscdeform.load(os.path.join(OUT, key + ".h5"))


def cloud_path(o):
    """The run's -obstacle_file: as given if it exists from the root, else beside the options files."""
    path = str(o["-obstacle_file"])
    for p in (path, os.path.join(ROOT, path), os.path.join(ROOT, "options", path)):
        if os.path.isfile(p):
            return p
    raise SystemExit(f"{path}: not found")


def contact_energy(r):
    """The contact's stored energy per frame, in the monitor's units (area x per unit
    area), with the obstacle rebuilt from the file's options:
      barrier        area * sum b(h)                    (model/contact.py, the file's d, kappa)
      paper's force  area * s sum exp(min(-h/eps, 50))  (summed over the points for a cloud;
                     the potential of the force when the normal is along grad h: a flat
                     sheet on the floor, and near enough for a comparison elsewhere)
    Pinned nodes are left out (they never move)."""
    from petscdeform.model.contact import Barrier
    from petscdeform.model.obstacles import PlaneObstacle, PointCloudObstacle, SphereObstacle, read_points
    o = {k[len("option:"):]: v for k, v in r.attrs.items() if k.startswith("option:")}
    vec = lambda s: [float(x) for x in str(s).split(",")]            # noqa: E731
    kind = o.get("-obstacle", "none")
    if kind == "none":
        return None
    eps, s = float(o["-obstacle_epsilon"]), float(o["-obstacle_strength"])
    if kind == "plane":
        obst = PlaneObstacle(vec(o["-obstacle_point"]), vec(o["-obstacle_normal"]), eps, s)
    elif kind == "sphere":
        obst = SphereObstacle(vec(o["-obstacle_center"]), float(o["-obstacle_radius"]), eps, s)
    else:
        obst = PointCloudObstacle(read_points(cloud_path(o)), float(o["-obstacle_delta"]), eps, s)
    area = float(np.prod(r.attrs["h"]))
    pins = np.asarray(r.attrs["pins"]).reshape(-1, 2)
    free = np.ones(r.position.shape[1:3], bool)
    free[pins[:, 1], pins[:, 0]] = False
    if str(r.attrs.get("contact", "")).startswith("barrier"):
        B = Barrier(obst, float(r.attrs["contact_distance"]), float(r.attrs["contact_stiffness"]))
        return np.array([area * B.energy(P[free]) for P in r.position])

    def paper(X):
        if kind == "points":
            from scipy.spatial import cKDTree
            pr = cKDTree(X).sparse_distance_matrix(obst.tree, 30 * eps + obst.delta, output_type="ndarray")
            h = pr["v"] - obst.delta
        else:
            h, _ = obst.distance(X)
        return s * float(np.exp(np.minimum(-h / eps, 50.0)).sum())
    return np.array([area * paper(P[free]) for P in r.position])


def measure(name, tag):
    key = f"{name}_{tag}"
    m, status, rc, cmd = parse_log(key)
    out = dict(key=key, scene=name, tag=tag, status=status, rc=rc, cmd=cmd, mon=m)
    lv = parse_logview(key)
    nsteps = int(m["k"][-1]) if len(m["k"]) else 0
    out["steps"] = nsteps
    out["t_end"] = float(m["t"][-1]) if len(m["t"]) else 0.0
    out["ms_step"] = 1e3 * sum(lv.get(s, 0.0) for s in LOOP_STAGES) / max(nsteps, 1)
    out["collision_share"] = lv.get("collision", 0.0) / max(sum(lv.get(s, 0.0) for s in LOOP_STAGES), 1e-300)
    nw = m["newton"][(m["k"] > 0) & np.isfinite(m["newton"])]
    out["newton_mean"] = float(nw.mean()) if nw.size else np.nan
    out["newton_max"] = float(nw.max()) if nw.size else np.nan
    out["clear_min"] = float(np.nanmin(m["clear"])) if np.isfinite(m["clear"]).any() else np.nan
    out["inside_max"] = int(np.nanmax(m["inside"])) if np.isfinite(m["inside"]).any() else 0
    ek = m["ekin"]
    out["ekin_end"] = float(ek[-1]) if len(ek) else np.nan
    drop = np.nonzero(np.diff(ek) < 0)[0]
    out["ekin_rise"], out["etot_rise"], out["ekin_land"] = np.nan, np.nan, np.nan
    if not os.path.exists(os.path.join(OUT, key + ".h5")):
        return out
    r = load(key)
    out["results"] = r
    out["contact"] = r.attrs.get("contact", "")
    out["d"] = r.attrs.get("contact_distance")
    out["kappa"] = r.attrs.get("contact_stiffness")
    if len(drop):
        land = drop[0]                              # E_kin[land + 1] < E_kin[land]: the first fall
        out["ekin_land"] = float(ek[land])
        out["ekin_rise"] = float(max(0.0, np.diff(ek[land:]).max())) / ek[land]
        # E_tot per accepted step: the frames are the steps (-output_every 1)
        o = r.attrs
        g = np.array([float(x) for x in str(o["option:-gravity"]).split(",")])
        area = float(np.prod(o["h"]))
        mass = float(o["option:-mass"])
        egrav = -mass * area * np.einsum("tnmc,c->t", r.position, g)
        step_of_frame = r.step.astype(int)
        idx = {int(k): i for i, k in enumerate(m["k"])}
        sel = [i for i, k in enumerate(step_of_frame) if k in idx]
        rows = [idx[int(step_of_frame[i])] for i in sel]
        etot = ek[rows] + m["eel"][rows] + egrav[sel]
        eb = contact_energy(r)
        if eb is not None:
            etot = etot + eb[sel]
        out["etot"] = (m["t"][rows], etot)
        after = np.array(rows) >= land
        et = etot[after]
        out["etot_rise"] = float(max(0.0, np.diff(et).max())) / ek[land] if et.size > 1 else np.nan
    return out


# ---------------------------------------------------------------------------
# pictures
SUB = 3              # sheet facets drawn per grid facet and direction


def obstacle_quads(r, size):
    """(quads (K, 4, 3), outward normals (K, 3), base colour, None for a floor) of the run's
    obstacle.  A point cloud is drawn as a small square at the top of each delta-sphere,
    facing up: right for a floor cloud only."""
    o = {k[len("option:"):]: v for k, v in r.attrs.items() if k.startswith("option:")}
    vec = lambda s: np.array([float(x) for x in str(s).split(",")])      # noqa: E731
    kind = o["-obstacle"]
    if kind == "sphere":
        c, R = vec(o["-obstacle_center"]), float(o["-obstacle_radius"])
        t = np.linspace(0, 2 * np.pi, 97)
        s = np.linspace(-np.pi / 2, np.pi / 2, 49)
        T, S = np.meshgrid(t, s)
        P = np.stack([np.cos(S) * np.cos(T), np.sin(S), np.cos(S) * np.sin(T)], -1)
        q = np.stack([P[:-1, :-1], P[:-1, 1:], P[1:, 1:], P[1:, :-1]], 2).reshape(-1, 4, 3)
        n = q.mean(axis=1)
        n /= np.linalg.norm(n, axis=1)[:, None]
        return c + R * q, n, np.array([0.55, 0.45, 0.40]), False
    if kind == "plane":                   # a square of the plane under the sheet (normal y assumed)
        p = vec(o["-obstacle_point"])
        half = 0.7 * size
        s = np.linspace(-half, half, 85)           # facets about the size of the refined sheet's
        X, Z = np.meshgrid(s, s)
        P = np.stack([X, np.full_like(X, p[1]), Z], -1)
        q = np.stack([P[:-1, :-1], P[:-1, 1:], P[1:, 1:], P[1:, :-1]], 2).reshape(-1, 4, 3)
        return q, np.tile([0.0, 1.0, 0.0], (len(q), 1)), np.array([0.50, 0.50, 0.52]), None
    from petscdeform.model.obstacles import read_points
    pts = read_points(cloud_path(o))
    delta = float(o["-obstacle_delta"])
    h = 0.3 * delta                       # a square of side 0.6 delta facing up at each point's top
    top = pts + [0.0, delta, 0.0]
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    q = np.stack([top + h * np.array([i, 0.0, j]) for i, j in corners], 1)
    return q, np.tile([0.0, 1.0, 0.0], (len(q), 1)), np.array([0.45, 0.25, 0.12]), None


def draw(ax, r, frame, size, title, elev=25, azim=-60):
    """Sheet of one frame and the obstacle on a 3-D axis, in plot axes (x, z, y)."""
    from matplotlib.colors import LightSource
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import cKDTree
    from petscdeform.render import closed_grid, facet_colors, periodic_directions, set_equal_aspect
    swap = [0, 2, 1]
    P = r.position[frame]
    # a welded seam or a torus: with its closing quads (petscdeform.render.closed_grid)
    periodic = periodic_directions(r.mesh_quads, P.shape[1], P.shape[0])
    Qf = refine(closed_grid(P[..., swap], periodic), SUB)
    rgba = refine(closed_grid(facet_colors(P, elev, azim, periodic=periodic), periodic), SUB)
    quads = np.stack([Qf[:-1, :-1], Qf[:-1, 1:], Qf[1:, 1:], Qf[1:, :-1]], 2).reshape(-1, 4, 3)
    rgba = 0.25 * (rgba[:-1, :-1] + rgba[:-1, 1:] + rgba[1:, 1:] + rgba[1:, :-1])
    polys, colors = [quads], [np.clip(rgba.reshape(-1, 4), 0, 1)]
    oq, on, base, flat = obstacle_quads(r, size)
    oq, on = oq[..., swap], on[:, swap]
    # obstacle facets right under the sheet are hidden by it; dropping them avoids
    # depth-sort ties between two surfaces a clearance apart
    h = float(np.min(r.attrs["h"]))
    # a floor (plane, planar cloud; flat is None): small facets, the sheet above sorts first
    cover = 0.0 if flat is None else 0.6 * h
    near, _ = cKDTree(Qf.reshape(-1, 3)).query(oq.mean(axis=1))
    keep = near > cover
    shade = LightSource(azdeg=315, altdeg=45).shade_normals(on[keep], fraction=1.0)
    col = np.column_stack([base[None, :] + 0.4 * shade[:, None], np.ones(keep.sum())])
    polys.append(oq[keep])
    colors.append(np.clip(col, 0, 1))
    ax.add_collection3d(Poly3DCollection(np.concatenate(polys), facecolors=np.concatenate(colors),
                                         linewidths=0))
    pins = np.asarray(r.attrs["pins"]).reshape(-1, 2)
    if len(pins):
        pp = P[..., swap][pins[:, 1], pins[:, 0]]
        ax.scatter(pp[:, 0], pp[:, 1], pp[:, 2], s=40, c="red", edgecolors="darkred", depthshade=False)
    allp = np.concatenate([quads.reshape(-1, 3), oq[keep].reshape(-1, 3)]) if keep.any() else quads.reshape(-1, 3)
    # the view: the sheet and whatever of the obstacle is within a sheet size of it
    lo, hi = Qf.reshape(-1, 3).min(axis=0) - 0.3 * size, Qf.reshape(-1, 3).max(axis=0) + 0.3 * size
    allp = allp[np.all((allp >= lo) & (allp <= hi), axis=1)]
    set_equal_aspect(ax, allp[:, 0], allp[:, 1], allp[:, 2])
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_zlabel("y (up)")
    ax.set_title(f"{title}\nt = {r.time[frame]:.4g} (frame {frame % r.frames} of 0..{r.frames - 1}); "
                 f"colour: height, range {np.ptp(P[..., 1]):.3g}", fontsize=9)


def picture(path, panels, size, figsize=(7, 6)):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig = plt.figure(figsize=(figsize[0] * len(panels), figsize[1]))
    for i, (r, frame, title, view) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), i + 1, projection="3d")
        draw(ax, r, frame, size, title, **view)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    print("wrote", os.path.relpath(path, ROOT), flush=True)


def frame_at(r, t):
    return int(np.argmin(np.abs(r.time - t)))


def clearance_plot(path, runs, d, title, ylim):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for label, m in runs:
        mon = m["mon"]
        a1.plot(mon["t"], mon["clear"], label=label)
        a2.plot(mon["t"], mon["inside"], label=label)
    a1.axhline(0.0, color="k", lw=0.8)
    for dd in d:
        a1.axhline(dd, color="grey", lw=0.6, ls=":")
    a1.set_ylabel("min clearance (min h over the nodes)")
    a1.set_ylim(*ylim)
    a1.legend(fontsize=8)
    a1.set_title(title + "; dotted: barrier reach d", fontsize=10)
    a2.set_ylabel("nodes inside (h < 0)")
    a2.set_xlabel("t")
    a2.legend(fontsize=8)
    fig.savefig(path, dpi=110, bbox_inches="tight")
    plt.close(fig)
    print("wrote", os.path.relpath(path, ROOT), flush=True)


# ---------------------------------------------------------------------------
def fmt(x, spec=".3g"):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "-"
    return format(x, spec)


def short_status(m):
    s = m["status"]
    red = re.search(r"(\d+) dt reduction", s)
    if m["rc"] == 0 and "nodes inside" not in s:
        return "ok" + (f", {red.group(1)} dt reduction(s)" if red and red.group(1) != "0" else "")
    if "nodes inside" in s:
        w = s.split("warning: ", 1)[1].split(" (per frame")[0]
        return w.replace("completed with nodes inside the obstacle: ", "completed, nodes inside: ")
    if "error:" in s:
        e = s.split("error: ", 1)[1]
        return "exit %d: %s" % (m["rc"], e.split(". ")[0] if ". " in e else e)
    return f"exit {m['rc']}"


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-no-run", dest="run", action="store_false")
    ap.add_argument("-missing", action="store_true", help="run only the runs not in out/ yet")
    ap.add_argument("-only", default=",".join(SCENES))
    args = ap.parse_args(argv)
    names = [n for n in args.only.split(",") if n]
    os.makedirs(OUT, exist_ok=True)
    sys.path.insert(0, ROOT)
    if args.run:
        for name in names:
            for tag, nranks, extra in variants(name):
                if not (args.missing and os.path.exists(os.path.join(OUT, f"{name}_{tag}.rc"))):
                    run(name, tag, nranks, extra)
    M = {(name, tag): measure(name, tag) for name in names for tag, _, _ in variants(name)}

    lines = []
    say = lines.append
    say("| scene | run | status | steps | min clearance | max nodes inside | E_kin end | E_kin rise | "
        "E_tot rise | Newton/step mean (max) | ms/step | x none | x none, same solver | d, kappa |")
    say("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for (name, tag), m in M.items():
        if tag.startswith("none"):
            continue
        # the run's own options with -obstacle none, and (barrier) the same Newton solver without contact
        base = M[(name, "none_semi" if tag.startswith("paper_semi") else "none")]
        same = M[(name, "none_trust")] if tag.startswith("barrier") else base

        def over(b):
            return m["ms_step"] / b["ms_step"] if b["ms_step"] > 0 and not tag.endswith("np2") else np.nan
        ratio, ratio_same = over(base), over(same)
        dk = f"{m['d']:.3g}, {m['kappa']:.3g}" if m.get("d") is not None else "-"
        newton = f"{fmt(m['newton_mean'], '.2f')} ({fmt(m['newton_max'], '.0f')})" \
            if np.isfinite(m["newton_mean"]) else "-"
        say(f"| {name} | {tag} | {short_status(m)} | {m['steps']} (t = {m['t_end']:.4g}) | "
            f"{fmt(m['clear_min'], '.4g')} | {m['inside_max']} | {fmt(m['ekin_end'], '.2e')} | "
            f"{fmt(m['ekin_rise'], '.2%')} | {fmt(m['etot_rise'], '.2%')} | {newton} | "
            f"{fmt(m['ms_step'], '.2f')} | {fmt(ratio, '.2f')} | {fmt(ratio_same, '.2f')} | {dk} |")
    say("")
    say("cost without the obstacle, the denominators of 'x none' (none: -obstacle none added to the barrier "
        "run's options, implicit, SNES; none_trust: the barrier's Newton solver, -implicit_globalization trust; "
        "none_semi: semi-implicit, for paper_semi):")
    for (name, tag), m in M.items():
        if tag.startswith("none"):
            say(f"  {name} {tag}: {short_status(m)}, {m['steps']} steps, {fmt(m['ms_step'], '.2f')} ms/step, "
                f"Newton/step {fmt(m['newton_mean'], '.2f')}; {m['cmd']}")
    say("")
    say("collision stage share of the loop (barrier runs): " + ", ".join(
        f"{name} {M[(name, 'barrier')]['collision_share']:.0%}" for name in names))
    say("")
    for name in names:                   # 2 ranks against 1
        a, b = M[(name, "barrier")], M[(name, "barrier_np2")]
        if "results" in a and "results" in b and a["results"].frames and b["results"].frames:
            dd = np.linalg.norm(a["results"].position[-1] - b["results"].position[-1], axis=-1)
            say(f"{name}: 2 ranks against 1, final state (t = {a['results'].time[-1]:.4g} and "
                f"{b['results'].time[-1]:.4g}): max nodal distance {dd.max():.3g} = "
                f"{dd.max() / SCENES[name]['size']:.2e} of the sheet size; {short_status(b)}, "
                f"min clearance {fmt(b['clear_min'], '.4g')}, nodes inside {b['inside_max']}")
    if "fig5" in names:
        say("")
        a, p = M[("fig5", "barrier")], M[("fig5", "paper_semi")]
        A, P = a["results"], p["results"]
        say("Figure 5, barrier (-integrator implicit) against the paper's force (the options file, semi-implicit):")
        for t in (3.0, 6.0, 9.0, 12.0, 18.0):
            i, j = frame_at(A, t), frame_at(P, t)
            dd = np.linalg.norm(A.position[i] - P.position[j], axis=-1)
            say(f"  t = {A.time[i]:5.3g}/{P.time[j]:5.3g}: max nodal distance {dd.max():7.3g} "
                f"({dd.max() / 200:.2%} of 200), rms {np.sqrt((dd ** 2).mean()):.3g}; min clearance "
                f"barrier {A.fields['min_clearance'][i]:.4g}, paper {P.fields['min_clearance'][j]:.4g}")
        for tag in ("barrier_d2", "paper_impl"):
            B = M[("fig5", tag)].get("results")
            if B is not None and B.frames:
                dd = np.linalg.norm(A.position[-1] - B.position[-1], axis=-1)
                dp = np.linalg.norm(P.position[-1] - B.position[-1], axis=-1)
                say(f"  {tag}: final max nodal distance to barrier {dd.max():.3g} ({dd.max() / 200:.2%}), "
                    f"to paper_semi {dp.max():.3g} ({dp.max() / 200:.2%}); final min clearance "
                    f"{B.fields['min_clearance'][-1]:.4g}")
    text = "\n".join(lines)
    print(text)
    with open(os.path.join(HERE, "table.txt"), "w") as f:
        f.write(text + "\n")

    # pictures
    for name in names:
        s = SCENES[name]
        r = M[(name, "barrier")].get("results")
        if r is None or not r.frames:
            continue
        stem = name if name == "fig5" else "contact_" + name
        if name == "fig5":
            view = dict(elev=15, azim=-135)
            picture(os.path.join(HERE, "fig5_barrier.png"), [(r, -1, s["title"], view)], s["size"])
            P = M[("fig5", "paper_semi")]["results"]
            picture(os.path.join(HERE, "fig5_side_by_side.png"),
                    [(P, -1, "Figure 5, the paper's force (semi-implicit, eps 0.3)", view),
                     (r, -1, "-integrator implicit, barrier d = 5 (default h/2)", view),
                     (M[("fig5", "barrier_d2")]["results"], -1, "-integrator implicit, barrier d = 2", view)],
                    s["size"], figsize=(6, 5.5))
            clearance_plot(os.path.join(HERE, "fig5_clearance.png"),
                           [("barrier, d = 5 (implicit)", M[("fig5", "barrier")]),
                            ("barrier, d = 2 (implicit)", M[("fig5", "barrier_d2")]),
                            ("paper's force, semi-implicit", M[("fig5", "paper_semi")]),
                            ("paper's force, implicit", M[("fig5", "paper_impl")])],
                           [M[("fig5", "barrier")]["d"], 2.0],
                           "Figure 5 scene: the barrier (implicit) against the paper's force", (-1, 25))
            continue
        if name == "drape":
            clearance_plot(os.path.join(HERE, "contact_drape_clearance.png"),
                           [("barrier (the options file: implicit, -adapt)", M[("drape", "barrier")]),
                            ("paper's force, semi-implicit, -adapt", M[("drape", "paper_semi")]),
                            ("paper's force, implicit, -adapt", M[("drape", "paper_impl")]),
                            ("paper's force, implicit, no -adapt (stops)", M[("drape", "paper_impl_noadapt")])],
                           [M[("drape", "barrier")]["d"]],
                           "contact_drape.opts: the barrier against the paper's force", (-0.045, 0.1))
        picture(os.path.join(HERE, stem + ".png"), [(r, -1, s["title"], {})], s["size"])
        picture(os.path.join(HERE, stem + "_fall.png"), [(r, frame_at(r, s["fall"]), s["title"], {})], s["size"])


if __name__ == "__main__":
    main()
