"""Stability map of the semi-implicit scheme on the two-pin hanging sheet, with the
implicit integrator on the same grid (run by study.py; `--report-only` redraws).

The scene is options/fig1_two_pins.opts at h = 1/20 (21 x 21 nodes, 1 x 1, eta 0.3,
dt 0.03, pins 0,-1,-1,-1).  Two dimensionless numbers are varied independently:

    S    = mu h^2 / (eta dt^2)     (docs/model.md 9; 1/S is the squared CFL number of the
                                    membrane wave speed sqrt(eta/mu))   -> the mass mu
    load = mu g W / eta            (the gravity load against the membrane stiffness:
                                    the strain scale of the hanging sheet)  -> g

so mu = S eta dt^2 / h^2 and g = load eta / (mu W).  The natural time is the free-fall
time over the sheet's length, t_f = sqrt(2 W / g); each run lasts 6 t_f (clipped to
60..1500 steps of dt 0.03; the clip shortens the 6 points with S/load >= 300 to 1500
steps, 2.8-5.6 t_f), with damping gamma = 2 mu / t_f so that the swing decays on the same
time scale everywhere: a physically resolved run (both integrators agree at S >= 10) has
ke_tail ~ 1e-3 after 6 t_f, so "settled" (ke_tail < 1e-2) is reachable.  In units of t_f a step is dt/t_f = 1/(20 sqrt(2 S / load)),
so a point of the map is the same experiment whatever W is.

Every point runs with each integrator without and with -adapt (-dt_min dt/16).  Every
-adapt run is a run of its own: -adapt also rejects a step whose edge stretch changes
by more than -adapt_max_change (0.1) in one step, which a fixed-dt run accepts, so
-adapt can change a run that completes without it.  Each row records d_imp_{node,rms,cen}_final,
the largest, rms node and centroid distances to the implicit fixed-dt run's final state over the sheet
size W (both runs at the same end time).
"""
import math
import os
import time

import report
import study

HERE = os.path.dirname(os.path.abspath(__file__))
MAP_CSV = os.path.join(HERE, "map_results.csv")
MAP_PNG = os.path.join(HERE, "stability_map.png")
S_VALUES = (0.03, 0.1, 0.3, 1.0, 3.0, 10.0, 30.0, 100.0)
LOAD_VALUES = (0.1, 0.3, 1.0, 3.0, 10.0, 30.0)
GRID, W, ETA, DT = 21, 1.0, 0.3, 0.03
T_FALLS, MIN_STEPS, MAX_STEPS = 6.0, 60, 1500
_RANK = 0

CATEGORIES = [   # (name, colour, legend)
    ("settled", "#1a9850", "completed, settled (ke_tail < 1e-2)"),
    ("bounded", "#91cf60", "completed, bounded, still moving"),
    ("adapted", "#fee08b", "completed with dt reductions (-adapt)"),
    ("diverging", "#c2a5cf", f"semi-implicit completed, but max stretch > {report.DIVERGING:g}x the implicit's (growing)"),
    ("blown", "#fc8d59", f"completed but max stretch >= {study.BLOWN:g} (blown up, held below -max_stretch)"),
    ("stopped", "#d73027", "stopped (blow-up, stretch change > 0.1 at dt_min, solver failure, non-finite)"),
    ("unavailable", "#dddddd", "integrator not available"),
]
COLOURS = {n: c for n, c, _ in CATEGORIES}


def point_case(S, load):
    h = W / (GRID - 1)
    mass = S * ETA * DT ** 2 / h ** 2
    g = load * ETA / (mass * W)
    tf = math.sqrt(2 * W / g)
    steps = int(min(max(round(T_FALLS * tf / DT), MIN_STEPS), MAX_STEPS))
    c = study.Case(f"map_S{S:g}_L{load:g}", f"map point S={S:g}, load={load:g}", grid=GRID, size=W,
                   mass=mass, damping=2 * mass / tf, eta=ETA, dt=DT, g=g, steps=steps)
    return c, tf


def map_key(r):
    return (f"{float(r['S']):g}", f"{float(r['load']):g}", r["integrator"], str(r["adapt"]))


def run_map(PETSc, integrators, adapts):
    rows = []
    if _RANK == 0:
        os.makedirs(study.OUT_DIR, exist_ok=True)
    t0 = time.monotonic()
    for S in S_VALUES:
        for load in LOAD_VALUES:
            case, tf = point_case(S, load)
            toks = case.tokens() + ["-output_every", str(max(1, case.steps // 40))]
            point = []
            for integ in integrators:
                for adapt in sorted(adapts):            # fixed first
                    out = study.out_path(case.name, integ, "adapt" if adapt else "fixed")
                    w0 = time.monotonic()
                    stats, status = study.run_one(PETSc, toks, out, integ, adapt, case.dt_min)
                    wall = time.monotonic() - w0
                    if _RANK == 0:
                        row = study.record(case, integ, adapt, stats, status, out, wall)
                        row["t_fall"] = tf
                        point.append((row, out))
                        study.say(f"[map] S={S:<6g} load={load:<5g} steps={case.steps:<5d} {integ:13s} "
                                  f"adapt={int(adapt)} {report.category(row):9s} {row['reason'][:50]:50s} "
                                  f"stretch={study._f(row['max_stretch'])} ke_tail={study._f(row['ke_tail'])} "
                                  f"red={row['reductions']} wall={wall:.2f}s")
            for row, out in point:      # the distance to the implicit fixed-dt run at the end
                study.add_distances(row, case, out, with_ref=False)
                rows.append(row)
    if _RANK == 0:
        merged = study.merge_rows(MAP_CSV, rows, map_key)
        merged.sort(key=lambda r: (float(r["S"]), float(r["load"]), r["integrator"], str(r["adapt"])))
        study.write_csv(MAP_CSV, merged)
        study.say(f"[map] {len(rows)} rows in {time.monotonic() - t0:.0f} s -> {MAP_CSV}")
    return rows


def read_map():
    return study.read_csv(MAP_CSV)


def _cell_text(r):
    cat = r["category"]
    if cat == "unavailable":
        return "n/a"
    if cat == "stopped":
        reason = r["reason"]
        tag = "KSP" if "KSP" in reason else "Newton" if "Newton" in reason else \
            "NaN" if "non-finite" in reason else "change>0.1" if "stretch change" in reason else "blow-up"
        return f"{tag}\nstep {int(float(r['steps'])) + 1}"
    st = float(r["max_stretch"])
    txt = f"{st:.3g}" if st >= 10 else f"{st:.2g}"
    if r["integrator"] == "implicit" and r["newton_per_step"] not in ("", None):
        txt += f"\n{float(r['newton_per_step']):.1f} N/st"
    if int(float(r["reductions"] or 0)):
        txt += f"\n{int(float(r['reductions']))} red"
        d = float(r.get("d_imp_rms_final") or "nan")
        if r["integrator"] == "semi-implicit" and d == d:
            txt += f"\nd {100 * d:.2g}%"
    return txt


def plot_map(rows, cases=()):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Rectangle
    panels = [("semi-implicit", "0", "semi-implicit (the paper's scheme), fixed dt"),
              ("semi-implicit", "1", "semi-implicit with -adapt (dt_min = dt/16)"),
              ("implicit", "0", "implicit (Newton), fixed dt"),
              ("implicit", "1", "implicit with -adapt (dt_min = dt/16)")]
    report.categorize(rows, report.map_key)
    by = {(f"{float(r['S']):g}", f"{float(r['load']):g}", r["integrator"], str(r["adapt"])): r for r in rows}
    fig, axes = plt.subplots(2, 2, figsize=(13, 9.5), sharex=True, sharey=True)
    nS, nL = len(S_VALUES), len(LOAD_VALUES)
    for ax, (integ, adapt, title) in zip(axes.flat, panels):
        for i, S in enumerate(S_VALUES):
            for j, L in enumerate(LOAD_VALUES):
                r = by.get((f"{S:g}", f"{L:g}", integ, adapt))
                if r is None:
                    ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, facecolor="white", edgecolor="#999999", hatch="//"))
                    continue
                cat = r["category"]
                ax.add_patch(Rectangle((i - 0.5, j - 0.5), 1, 1, facecolor=COLOURS[cat], edgecolor="white", lw=2))
                ax.text(i, j, _cell_text(dict(r, category=cat)), ha="center", va="center", fontsize=7.5)
        ax.set_xlim(-0.5, nS - 0.5)
        ax.set_ylim(-0.5, nL - 0.5)
        ax.set_xticks(range(nS))
        ax.set_xticklabels([f"{s:g}" for s in S_VALUES])
        ax.set_yticks(range(nL))
        ax.set_yticklabels([f"{v:g}" for v in LOAD_VALUES])
        ax.set_title(title, fontsize=10)
    for ax in axes[1]:
        ax.set_xlabel(r"$S = \mu h^2 / (\eta\, dt^2)$")
    for ax in axes[:, 0]:
        ax.set_ylabel(r"load $= \mu g W / \eta$")
    handles = [Patch(facecolor=c, label=l) for n, c, l in CATEGORIES]
    handles.append(Patch(facecolor="white", edgecolor="#999999", hatch="//", label="not run"))
    fig.legend(handles=handles, loc="lower center", ncol=3, fontsize=8.5, frameon=False)
    fig.suptitle("Two-pin hanging sheet, 21 x 21, h = 1/20, eta 0.3, dt 0.03, 6 free-fall times.\n"
                 "Cell text: max edge stretch; failures: cause and the failing step; "
                 "N/st: Newton iterations per step; red: dt reductions;\n"
                 "d: final-state distance to the implicit fixed-dt run (rms over nodes) / W", fontsize=10)
    fig.tight_layout(rect=(0, 0.07, 1, 0.94))
    fig.savefig(MAP_PNG, dpi=110)
    plt.close(fig)
    return MAP_PNG
