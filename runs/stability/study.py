"""The stiff and extreme cases study (issue 5, item 5).

One command, from the repository root (serial is the documented way: on a 2-core
machine shared with other jobs the small 21 x 21 cases run 10-20x slower on 2 ranks
than on 1, and every run here is small):

    .venv/bin/python runs/stability/study.py

(`mpiexec -n 2 .venv/bin/python runs/stability/study.py` works too: every run is
collective and rank 0 writes the files.)  It runs

* every case of CASES with both integrators (semi-implicit, implicit), each with and
  without -adapt (4 runs per case), through petscdeform.app.run_case in this process;
* the stability map of runs/stability/stability_map.py;

and writes runs/stability/results.csv, map_results.csv, stability_map.png, histories.png
(stretch and energy against time of a few cases) and the generated sections of report.md (between the AUTO markers; the rest of report.md is
prose and is kept).  HDF5 files go to runs/stability/out/ (git-ignored).

Partial runs merge into the CSV files (rows with the same key are replaced), so adding
the implicit rows once -integrator implicit has landed is

    .venv/bin/python runs/stability/study.py --integrators implicit

Options: --cases a,b,...  --integrators semi-implicit,implicit  --adapt off,on
--no-map  --no-cases  --report-only (redraw the plot and report from the CSV files).

Bounded cost: every case has a fixed end time (-steps), -adapt runs get -dt_min =
dt/16 (dt/8 at 257^2) so a run takes at most 16x (8x) its nominal steps, and the grid
sizes are chosen so that the whole study runs in about 10-15 minutes on 2 cores.

Per run it records: the outcome (completed; adapted with k dt reductions; stopped with
its reason; unavailable when the integrator is not in this petscdeform), the max edge
stretch (RunStats.max_stretch, over the accepted steps), the energies of the last frame
written (t_frame: its time; kinetic + elastic, computed with numpy from MODEL.md by energy.py from the
HDF5 file), ke_tail (the largest kinetic energy over the last 20% of the simulated time
divided by the largest over the run: small = the motion has settled), the wall time of
the time loop (RunStats.wall_loop: no setup, output or diagnostics) and the Newton and
linear iterations.
"""
import argparse
import csv
import math
import os
import sys
import time
from dataclasses import dataclass, field

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
for _p in (ROOT, HERE):
    if _p not in sys.path:
        sys.path.insert(0, _p)

from energy import file_energies  # noqa: E402

SCENE_FILE = os.path.join(ROOT, "options", "fig1_two_pins.opts")
OUT_DIR = os.path.join(HERE, "out")
RESULTS_CSV = os.path.join(HERE, "results.csv")
REPORT = os.path.join(HERE, "report.md")
INTEGRATORS = ("semi-implicit", "implicit")
MAX_STRETCH = 100.0     # petscdeform's default -max_stretch, used by every run but one
# a completed run whose max stretch reached 90% of its -max_stretch was held at the blow-up
# bound by dt halving (-adapt): blown, not bounded (report.category).  (A physical stretch
# can be large: gravity 1e4 hangs the sheet at ~11x by its own weight, mu g W = eta (l^2 - 1) l.)
BLOWN_FRACTION = 0.9
BLOWN = BLOWN_FRACTION * MAX_STRETCH
SETTLED = 1e-2          # ke_tail below this: settled


# --------------------------------------------------------------------------------------
# the cases
@dataclass
class Case:
    """One scene: the two-pin hanging sheet of options/fig1_two_pins.opts (xz plane,
    pins 0,-1,-1,-1, eta 0.3, dt 0.03, g 9.8) with some parameters changed."""
    name: str
    what: str
    grid: int = 21
    size: float = 200.0          # sheet W = H
    mass: float = 2e-4
    damping: float = 1e-4
    eta: float = 0.3
    dt: float = 0.03
    g: float = 9.8
    steps: int = 300
    beta: float = None
    xi: float = None
    extra: list = field(default_factory=list)
    dt_min_div: int = 16
    max_stretch: float = None    # -max_stretch (default petscdeform's 100)

    @property
    def h(self):
        return self.size / (self.grid - 1)

    @property
    def S(self):
        """mu h^2 / (eta dt^2) (MODEL.md section 9)."""
        return self.mass * self.h ** 2 / (self.eta * self.dt ** 2)

    @property
    def load(self):
        """mu g W / eta: the gravity load against the membrane stiffness (a strain scale)."""
        return self.mass * self.g * self.size / self.eta

    @property
    def t_final(self):
        return self.steps * self.dt

    @property
    def dt_min(self):
        return self.dt / self.dt_min_div

    def tokens(self):
        t = ["-options_file", SCENE_FILE,
             "-da_grid_x", str(self.grid), "-da_grid_y", str(self.grid),
             "-sheet_size", f"{self.size:g},{self.size:g}",
             "-mass", f"{self.mass:g}", "-damping", f"{self.damping:g}", "-eta", f"{self.eta:g}",
             "-dt", f"{self.dt:g}", "-gravity", f"0,{-self.g:g},0", "-steps", str(self.steps)]
        if self.beta is not None:
            t += ["-beta", f"{self.beta:g}"]
        if self.xi is not None:
            t += ["-xi", f"{self.xi:g}"]
        if self.max_stretch is not None:
            t += ["-max_stretch", f"{self.max_stretch:g}"]
        return t + list(self.extra)


# the Figure 1 scene of options/fig1_two_pins.opts: h = 10 (200 x 200, 21^2), mu 2e-4,
# gamma 1e-4: S = 74, load 1.3.  300 steps = 9 s: the sheet falls and swings through
# the bottom (free-fall time over its length sqrt(2 W/g) = 6.4 s).
FIG1 = dict()
# the paper's Figure 1 at h = 1/20 (MODEL.md 9; the test scene): 1 x 1, mu 0.01,
# gamma/mu = 0.5 /s as in options/fig1_two_pins.opts: S = 0.093, load 0.33.  300 steps = 9 s
# (20 free-fall times sqrt(2 W/g) = 0.45 s).
H20 = dict(size=1.0, mass=0.01, damping=0.005, steps=300)
# h = 1 (20 x 20): MODEL.md 9's "bounded for mu >= 0.01 (S ~ 37), blew up for mu = 0.001"
H1 = dict(size=20.0, mass=0.01, damping=0.005, steps=200)
FLOOR = ["-obstacle", "plane", "-obstacle_point", "0,-100,0", "-obstacle_normal", "0,1,0"]

CASES = [
    Case("fig1_paper", "options/fig1_two_pins.opts as committed (h = 10)", **FIG1),
    Case("eta_3", "eta 3", eta=3.0, **FIG1),
    Case("eta_30", "eta 30", eta=30.0, **FIG1),
    Case("eta_300", "eta 300", eta=300.0, **FIG1),
    Case("eta_3000", "eta 3000", eta=3000.0, **FIG1),
    Case("beta_1.2e4", "constant beta 12000 (the paper's plate)", beta=1.2e4, **FIG1),
    Case("beta_1e6", "constant beta 1e6", beta=1e6, **FIG1),
    Case("xi_1e3", "eq. 17 bending, xi 1000, 100 steps (failing Newton steps are expensive)",
         xi=1e3, **dict(FIG1, steps=100), dt_min_div=8),
    Case("dt_0.3", "dt 0.3 (30 steps, same 9 s)", dt=0.3, steps=30, **FIG1),
    Case("mass_1e-6", "mass 1e-6", mass=1e-6, damping=5e-7, **FIG1),
    Case("scale_0.5", "compressed start, -initial_scale 0.5", extra=["-initial_scale", "0.5"], **FIG1),
    Case("scale_3", "stretched start, -initial_scale 3", extra=["-initial_scale", "3"], **FIG1),
    Case("gravity_1e4", "gravity 1e4", g=1e4, **FIG1),
    Case("obstacle_eps1e-4", "floor y = -100, -obstacle_epsilon 1e-4", extra=FLOOR + ["-obstacle_epsilon", "1e-4"], **FIG1),
    Case("obstacle_eps1e-4_contact", "the same floor with -adapt_contact",
         extra=FLOOR + ["-obstacle_epsilon", "1e-4", "-adapt_contact"], **FIG1),
    Case("obstacle_eps0.5", "the same floor, eps 0.5 (control)", extra=FLOOR + ["-obstacle_epsilon", "0.5"], **FIG1),
    Case("grid_41", "41^2, same 200 x 200 sheet (h = 5)", grid=41, **FIG1),
    Case("grid_81", "81^2 (h = 2.5), 200 steps", grid=81, **dict(FIG1, steps=200)),
    Case("grid_257", "257^2 at the paper's dt (h = 0.78), 20 steps", grid=257, steps=20, dt_min_div=8),
    Case("fig1_h20", "the paper's Figure 1 at h = 1/20 (MODEL.md 9)", **H20),
    Case("fig1_h20_stretch_3", "h = 1/20 with a tight -max_stretch 3 (physical: 1.83), -dt_min dt/1024",
         max_stretch=3.0, dt_min_div=1024, **H20),
    Case("fig1_h20_mass_1", "h = 1/20, mass 1", **dict(H20, mass=1.0, damping=0.5)),
    Case("fig1_h20_dt_0.003", "h = 1/20, dt 0.003 (500 steps = 1.5 s)", **dict(H20, dt=0.003, steps=500)),
    Case("fig1_h1", "h = 1, mass 0.01 (MODEL.md 9: bounded)", **H1),
    Case("fig1_h1_mass_1e-3", "h = 1, mass 0.001 (MODEL.md 9: blew up)", **dict(H1, mass=1e-3, damping=5e-4)),
]


# --------------------------------------------------------------------------------------
# running
def say(text):
    if _RANK == 0:
        print(text, flush=True)


_RANK = 0


def run_one(PETSc, tokens, output, integrator, adapt, dt_min):
    """Run once (collective); (RunStats or None, status) with status 'ok', 'failed: ...'
    or 'unavailable: ...' / 'error: ...'."""
    from petscdeform.app import run_case
    from petscdeform.config import InputError
    toks = list(tokens) + ["-integrator", integrator, "-quiet"]
    if adapt:
        toks += ["-adapt"]
    toks += ["-dt_min", f"{dt_min:.10g}"]
    try:
        stats = run_case(PETSc, toks, output=output)
    except ImportError as exc:     # -integrator implicit before petscdeform/newton.py lands
        return None, f"unavailable: {exc}"
    except InputError as exc:
        msg = str(exc)
        if integrator == "implicit" and "implicit" in msg:
            return None, f"unavailable: {msg}"
        return None, f"error: {msg}"
    except PETSc.Error as exc:
        return None, f"failed: PETSc error {getattr(exc, 'ierr', '')}"
    return stats, stats.status


def classify(stats, status):
    if status.startswith("unavailable"):
        return "unavailable"
    if stats is None or not status.startswith("ok"):
        return "stopped" if status.startswith("failed") else "error"
    return "completed" if stats.reductions == 0 else f"adapted ({stats.reductions} reductions)"


def short_reason(status):
    """A compact form of a RunFailed message for tables."""
    import re
    if status.startswith("ok"):
        return ""
    if status.startswith("unavailable"):
        return "integrator not available"
    s = status.split(": ", 1)[-1]
    m = re.match(r"step (\d+) \(t = ([^,]+), dt = ([^)]+)\): (.*)", s)
    where = ""
    if m:
        where = f"step {m.group(1)}, t={float(m.group(2)):.3g}"
        s = m.group(4)
    if "stretched to" in s:
        v = re.search(r"stretched to ([^ ]+) times", s).group(1)
        what = f"stretch {v} > max"
    elif "did not converge" in s:
        r = re.search(r"(DIVERGED_\w+)", s)
        what = ("Newton " if "newton" in s.lower() or "snes" in s.lower() else "KSP ") + (r.group(1) if r else "diverged")
    elif "not finite" in s or "non-finite" in s:
        what = "non-finite"
    else:
        what = s[:60]
    if "even at -dt_min" in s:
        what += " at dt_min"
    return f"{what} ({where})" if where else what


def record(case, integrator, adapt, stats, status, output, wall):
    row = dict(case=case.name, what=case.what, integrator=integrator, adapt=int(adapt),
               S=case.S, load=case.load, grid=case.grid, h=case.h, dt=case.dt, dt_min=case.dt_min,
               t_final=case.t_final, max_stretch_bound=case.max_stretch or MAX_STRETCH,
               outcome=classify(stats, status), reason=short_reason(status),
               status=status)
    keys = ("reductions", "steps", "t", "max_stretch", "wall_loop", "wall_total", "newton_its", "linear_its")
    for k in keys:
        row[k] = getattr(stats, k) if stats is not None else ""
    row["solver"] = stats.solver if stats is not None else ""
    row["wall_case"] = wall
    E = dict(t_frame="", E_kin="", E_el="", E_total="", ke_tail="", frames_finite="")
    if stats is not None and os.path.exists(output):
        try:
            e = file_energies(output)
            E["t_frame"] = float(e["time"][-1])
            E["E_kin"], E["E_el"] = float(e["E_kin"][-1]), float(e["E_el"][-1])
            E["E_total"] = E["E_kin"] + E["E_el"]
            E["ke_tail"] = ke_tail(e["time"], e["E_kin"], case.t_final)
            E["frames_finite"] = int(e["finite"])
        except (OSError, KeyError, ValueError) as exc:
            E["frames_finite"] = f"unreadable: {exc}"
    row.update(E)
    st = row["steps"]
    row["linear_per_step"] = row["linear_its"] / st if st else ""
    row["newton_per_step"] = row["newton_its"] / st if st else ""
    row["wall_per_step"] = row["wall_loop"] / st if st else ""
    row["options"] = " ".join(case.tokens()).replace(ROOT + os.sep, "")
    return row


def ke_tail(t, ke, t_final):
    """max E_kin over the last 20% of t_final / max E_kin over the run (nan if the run
    did not reach the last 20%)."""
    t, ke = np.asarray(t), np.asarray(ke)
    peak = float(ke.max()) if ke.size else 0.0
    tail = t >= 0.8 * t_final - 1e-12
    if not tail.any() or peak <= 0:
        return float("nan")
    return float(ke[tail].max()) / peak


def run_cases(PETSc, cases, integrators, adapts):
    rows = []
    if _RANK == 0:
        os.makedirs(OUT_DIR, exist_ok=True)
    PETSc.COMM_WORLD.tompi4py().Barrier()
    for case in cases:
        for integ in integrators:
            for adapt in adapts:
                out = os.path.join(OUT_DIR, f"{case.name}__{integ}__{'adapt' if adapt else 'fixed'}.h5")
                toks = case.tokens() + ["-output_every", str(max(1, case.steps // 40))]
                t0 = time.monotonic()
                stats, status = run_one(PETSc, toks, out, integ, adapt, case.dt_min)
                wall = time.monotonic() - t0
                row = record(case, integ, adapt, stats, status, out, wall) if _RANK == 0 else None
                if _RANK == 0:
                    say(f"[stability] {case.name:26s} {integ:13s} adapt={int(adapt)} "
                        f"{row['outcome']:24s} {row['reason'][:60]:60s} stretch={_f(row['max_stretch'])} "
                        f"E={_f(row['E_total'])} wall={wall:.2f}s lin={row['linear_its']} newton={row['newton_its']}")
                    rows.append(row)
    return rows


def _f(v, fmt="{:.4g}"):
    if v == "" or v is None:
        return "-"
    if isinstance(v, float) and math.isnan(v):
        return "-"
    return fmt.format(v) if isinstance(v, (int, float)) else str(v)


# --------------------------------------------------------------------------------------
# CSV merge
def read_csv(path):
    if not os.path.exists(path):
        return []
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def merge_rows(path, new_rows, key):
    old = read_csv(path)
    new_keys = {key(r) for r in new_rows}
    rows = [r for r in old if key(r) not in new_keys] + [{k: _csv(v) for k, v in r.items()} for r in new_rows]
    return rows


def _csv(v):
    if isinstance(v, float):
        return "" if math.isnan(v) else f"{v:.6g}"
    return str(v)


def write_csv(path, rows):
    cols = []
    for r in rows:
        for k in r:
            if k not in cols:
                cols.append(k)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        for r in rows:
            w.writerow(r)


def case_key(r):
    return (r["case"], r["integrator"], str(r["adapt"]))


def sort_case_rows(rows):
    order = {c.name: i for i, c in enumerate(CASES)}
    return sorted(rows, key=lambda r: (order.get(r["case"], 999), INTEGRATORS.index(r["integrator"])
                                        if r["integrator"] in INTEGRATORS else 9, str(r["adapt"])))


HISTORY_CASES = ("fig1_paper", "fig1_h20", "fig1_h20_stretch_3", "grid_81", "gravity_1e4")
HISTORY_PNG = os.path.join(HERE, "histories.png")


def plot_histories(names=HISTORY_CASES):
    """Max stretch and E_kin + E_el against time of a few cases, every run, from the HDF5
    files in out/ (skipped when they are missing)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    by = {c.name: c for c in CASES}
    names = [n for n in names if os.path.exists(os.path.join(OUT_DIR, f"{n}__semi-implicit__fixed.h5"))]
    if not names:
        return None
    fig, axes = plt.subplots(2, len(names), figsize=(3.4 * len(names), 6.2), squeeze=False)
    styles = {("semi-implicit", "fixed"): ("#d73027", "-"), ("semi-implicit", "adapt"): ("#fc8d59", "--"),
              ("implicit", "fixed"): ("#1a9850", "-"), ("implicit", "adapt"): ("#91cf60", ":")}
    for k, name in enumerate(names):
        for (integ, mode), (col, ls) in styles.items():
            path = os.path.join(OUT_DIR, f"{name}__{integ}__{mode}.h5")
            if not os.path.exists(path):
                continue
            try:
                e = file_energies(path)
            except (OSError, KeyError, ValueError):
                continue
            label = f"{integ}{' -adapt' if mode == 'adapt' else ''}"
            axes[0, k].plot(e["time"], e["stretch"], ls, color=col, label=label, lw=1.3)
            later = e["time"] > 0                       # E = 0 at rest (t = 0)
            axes[1, k].plot(e["time"][later], (e["E_kin"] + e["E_el"])[later], ls, color=col, lw=1.3)
        c = by[name]
        axes[0, k].set_title(f"{name}\nS = {c.S:.3g}, load = {c.load:.3g}", fontsize=9)
        axes[0, k].set_yscale("log")
        axes[1, k].set_yscale("log")
        axes[1, k].set_xlabel("t")
    axes[0, 0].set_ylabel("max edge stretch (frames written)")
    axes[1, 0].set_ylabel("E_kin + E_el (t > 0)")
    axes[0, 0].legend(fontsize=7.5)
    fig.tight_layout()
    fig.savefig(HISTORY_PNG, dpi=100)
    plt.close(fig)
    return HISTORY_PNG


def code_version():
    """'<HEAD> (+ local changes in petscdeform/...)' of the tree the study ran on."""
    import subprocess
    try:
        head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "--", "petscdeform"],
                               capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    dirty = [ln[3:] for ln in dirty if ln.strip()]
    return head + (f" + uncommitted changes in {', '.join(dirty)}" if dirty else "")


# --------------------------------------------------------------------------------------
def main(argv=None):
    global _RANK
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cases", default="", help="comma-separated case names (default: all)")
    p.add_argument("--integrators", default=",".join(INTEGRATORS))
    p.add_argument("--adapt", default="off,on", help="off,on or one of them")
    p.add_argument("--no-map", action="store_true")
    p.add_argument("--no-cases", action="store_true")
    p.add_argument("--report-only", action="store_true", help="redraw the plot and report from the CSVs")
    args = p.parse_args(sys.argv[1:] if argv is None else argv)
    integrators = [s for s in args.integrators.split(",") if s]
    for s in integrators:
        if s not in INTEGRATORS:
            p.error(f"--integrators: '{s}'; accepted: {', '.join(INTEGRATORS)}")
    adapts = [{"off": False, "on": True}[s] for s in args.adapt.split(",") if s]
    names = [s for s in args.cases.split(",") if s]
    known = {c.name for c in CASES}
    for n in names:
        if n not in known:
            p.error(f"--cases: unknown case '{n}'; accepted: {', '.join(sorted(known))}")
    cases = [c for c in CASES if not names or c.name in names]

    import stability_map
    import report as report_mod
    if args.report_only:
        report_mod.write_report(REPORT, sort_case_rows(read_csv(RESULTS_CSV)),
                                stability_map.read_map(), CASES, command=None)
        stability_map.plot_map(stability_map.read_map(), CASES)
        plot_histories()
        return 0

    from petscdeform import _petsc
    PETSc = _petsc.init([sys.argv[0]])
    _RANK = PETSc.COMM_WORLD.getRank()
    stability_map._RANK = _RANK
    nranks = PETSc.COMM_WORLD.getSize()
    t0 = time.monotonic()
    if not args.no_cases:
        rows = run_cases(PETSc, cases, integrators, adapts)
        if _RANK == 0:
            write_csv(RESULTS_CSV, sort_case_rows(merge_rows(RESULTS_CSV, rows, case_key)))
    t_cases = time.monotonic() - t0
    if not args.no_map:
        stability_map.run_map(PETSc, integrators, adapts)
    elapsed = time.monotonic() - t0
    if _RANK == 0:
        cmd = ("mpiexec -n %d " % nranks if nranks > 1 else "") + ".venv/bin/python runs/stability/study.py " + \
            " ".join(sys.argv[1:] if argv is None else argv)
        report_mod.write_report(REPORT, sort_case_rows(read_csv(RESULTS_CSV)), stability_map.read_map(),
                                CASES, command=cmd.strip(), timing=(t_cases, elapsed - t_cases, nranks),
                                version=code_version())
        stability_map.plot_map(stability_map.read_map(), CASES)
        plot_histories()
        say(f"[stability] done in {elapsed:.0f} s (cases {t_cases:.0f} s, map {elapsed - t_cases:.0f} s) "
            f"on {nranks} rank(s): {RESULTS_CSV}, {stability_map.MAP_CSV}, {stability_map.MAP_PNG}, {REPORT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
