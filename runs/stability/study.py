"""The stiff and extreme cases study (issue 5, item 5).

One command, from the repository root (serial is the documented way: on a 2-core
machine shared with other jobs the small 21 x 21 cases run 10-20x slower on 2 ranks
than on 1, and every run here is small):

    .venv/bin/python runs/stability/study.py

(`mpiexec -n 2 .venv/bin/python runs/stability/study.py` works too: every run is
collective and rank 0 writes the files.)  It runs

* every case of CASES with both integrators (semi-implicit, implicit), each with and
  without -adapt (4 runs per case), through petscdeform.app.run_case in this process,
  with petscdeform's default -adapt_max_change (0.1);
* a reference run (the semi-implicit scheme at fixed dt / Case.ref_div, 32 by default)
  for every case whose semi-implicit fixed-dt run fails or where an -adapt run reduced
  dt (and the control fig1_paper), and for REF_CHECK a second one at half that dt, which
  measures the reference's own error; then every run's distance to the reference (node,
  rms and centroid distance / sheet size, at the end and the largest over the run) and
  to the implicit fixed-dt run's final state;
* the -dt_min probe: every semi-implicit -adapt run that stopped at the study's -dt_min
  or accepted steps there beyond -adapt_max_change (and every such implicit one whose
  fixed-dt run completes) again with petscdeform's default -dt_min dt/1024;
* the stability map of runs/stability/stability_map.py (each point with and without
  -adapt);

and writes runs/stability/results.csv, reference_results.csv, dtmin_probe.csv,
map_results.csv, stability_map.png, histories.png (stretch and energy against time of a
few cases) and the generated sections of report.md (between the AUTO markers; the rest
of report.md is prose and is kept).  HDF5 files go to runs/stability/out/ (git-ignored).

Partial runs merge into the CSV files (rows with the same key are replaced), so adding
the implicit rows once -integrator implicit has landed is

    .venv/bin/python runs/stability/study.py --integrators implicit

Options: --cases a,b,...  --integrators semi-implicit,implicit  --adapt off,on
--no-map  --no-cases  --no-reference (no reference runs, distances or probe)
--report-only (redraw the plots and report from the CSV files).

Bounded cost: every case has a fixed end time (-steps), -adapt runs get -dt_min =
dt/16 (dt/8 at 257^2 and for xi) so a run takes at most 16x (8x) its nominal steps (the
probe lifts that to 1024x for the few runs that stop there), and the grid sizes are
chosen so that the whole study runs in about 20 minutes on this machine.

Per run it records: the outcome (completed; adapted with k dt reductions; stopped with
its reason; unavailable when the integrator is not in this petscdeform), the max edge
stretch (RunStats.max_stretch, over the accepted steps), the energies of the last frame
written (t_frame: its time; kinetic + elastic, computed with numpy from docs/model.md by energy.py from the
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
    ref_div: int = 32            # the reference run: semi-implicit at fixed dt / ref_div

    @property
    def h(self):
        return self.size / (self.grid - 1)

    @property
    def S(self):
        """mu h^2 / (eta dt^2) (docs/model.md section 9)."""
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
# the paper's Figure 1 at h = 1/20 (docs/model.md 9; the test scene): 1 x 1, mu 0.01,
# gamma/mu = 0.5 /s as in options/fig1_two_pins.opts: S = 0.093, load 0.33.  300 steps = 9 s
# (20 free-fall times sqrt(2 W/g) = 0.45 s).
H20 = dict(size=1.0, mass=0.01, damping=0.005, steps=300)
# h = 1 (20 x 20): docs/model.md 9's "bounded for mu >= 0.01 (S ~ 37), blew up for mu = 0.001"
H1 = dict(size=20.0, mass=0.01, damping=0.005, steps=200)
FLOOR = ["-obstacle", "plane", "-obstacle_point", "0,-100,0", "-obstacle_normal", "0,1,0"]

CASES = [
    Case("fig1_paper", "options/fig1_two_pins.opts as committed (h = 10)", **FIG1),
    Case("eta_3", "eta 3", eta=3.0, **FIG1),
    Case("eta_30", "eta 30", eta=30.0, **FIG1),
    Case("eta_300", "eta 300", eta=300.0, **FIG1),
    Case("eta_3000", "eta 3000", eta=3000.0, ref_div=64, **FIG1),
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
    Case("grid_257", "257^2 at the paper's dt (h = 0.78), 20 steps", grid=257, steps=20, dt_min_div=8,
         ref_div=16),
    Case("fig1_h20", "the paper's Figure 1 at h = 1/20 (docs/model.md 9)", **H20),
    Case("fig1_h20_stretch_3", "h = 1/20 with a tight -max_stretch 3 (physical: 1.83), -dt_min dt/1024",
         max_stretch=3.0, dt_min_div=1024, **H20),
    Case("fig1_h20_mass_1", "h = 1/20, mass 1", **dict(H20, mass=1.0, damping=0.5)),
    Case("fig1_h20_dt_0.003", "h = 1/20, dt 0.003 (500 steps = 1.5 s)", **dict(H20, dt=0.003, steps=500)),
    Case("fig1_h1", "h = 1, mass 0.01 (docs/model.md 9: bounded)", **H1),
    Case("fig1_h1_mass_1e-3", "h = 1, mass 0.001 (docs/model.md 9: blew up)", **dict(H1, mass=1e-3, damping=5e-4)),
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
    from petscdeform.errors import InputError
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


def _word_after(text, marker):
    """The whitespace-delimited word right after `marker` in text ('' if absent)."""
    rest = text.split(marker, 1)[1] if marker in text else ""
    return rest.split()[0] if rest.split() else ""


def short_reason(status, failure=None):
    """A compact form of why a run did not complete, for tables.

    `failure` is the run's RunStats.failure (petscdeform.timestep.loop.Failure): the
    step and the time come from its fields (step, t), the kind of rejection from
    failure.kind ('failure', 'change', 'contact'), and only the detail is read from
    failure.message: the stretch value after 'stretched to ' / 'stretch changed by ',
    the PETSc reason name after 'did not converge: ' (plain string splits, no
    regular expressions).  A status without a Failure (error: ... for bad input,
    failed: PETSc error ..., unavailable: ...) is shortened as it is."""
    if status.startswith("ok"):
        return ""
    if status.startswith("unavailable"):
        return "integrator not available"
    where = ""
    if failure is not None:
        where = f"step {failure.step}, t={failure.t:.3g}"
        s = failure.message
    else:
        s = status.split(": ", 1)[-1]
    if failure is not None and failure.kind == "change":
        what = f"stretch change {_word_after(s, 'stretch changed by ')} in one step > -adapt_max_change"
    elif "stretched to" in s:
        what = f"stretch {_word_after(s, 'stretched to ')} > max"
    elif "did not converge" in s:
        name = _word_after(s, "did not converge: ")
        what = ("Newton " if "newton" in s.lower() or "snes" in s.lower() else "KSP ") + \
            (name if name.startswith("DIVERGED_") else "diverged")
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
               outcome=classify(stats, status),
               reason=short_reason(status, stats.failure if stats is not None else None),
               status=status)
    keys = ("reductions", "steps", "t", "max_stretch", "wall_loop", "wall_total", "newton_its", "linear_its")
    for k in keys:
        row[k] = getattr(stats, k) if stats is not None else ""
    # steps accepted at -dt_min although an edge's stretch changed by more than
    # -adapt_max_change (petscdeform b660ec1: the rule is an accuracy limit there)
    row["floor_steps"] = getattr(stats, "floor_steps", 0) if stats is not None else ""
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
                out = out_path(case.name, integ, "adapt" if adapt else "fixed")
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


# --------------------------------------------------------------------------------------
# reference runs (semi-implicit at a small fixed dt) and each run's distance to them
REF_CSV = os.path.join(HERE, "reference_results.csv")
PROBE_CSV = os.path.join(HERE, "dtmin_probe.csv")
REF_ALWAYS = ("fig1_paper",)     # a control: both integrators where nothing fails
# the reference's own error: these cases are also run at dt / (2 ref_div), and the two
# references compared, measure by how much a dt/32 run itself is off
REF_CHECK = ("fig1_paper", "eta_300", "dt_0.3", "fig1_h20", "fig1_h1_mass_1e-3")
PROBE_DIV = 1024                 # petscdeform's default -dt_min = dt/1024
ADAPT_MAX_CHANGE = 0.1           # petscdeform's default -adapt_max_change (the study keeps it)
METRICS = ("node", "rms", "cen")
# node: the largest node distance |R - R_ref|; rms: the root mean square node distance;
# cen: the distance of the centroids.  Each over the sheet size W.


def out_path(name, integrator, mode):
    """mode: fixed | adapt | reference | reference2 | adapt_dtmin<div>"""
    return os.path.join(OUT_DIR, f"{name}__{integrator}__{mode}.h5")


def read_frames(path):
    """(time, position, velocity) of the complete frames of a results file."""
    import h5py
    with h5py.File(path, "r") as f:
        n = f["time"].shape[0]
        if "frames" in f.attrs:
            n = min(n, int(f.attrs["frames"]))
        return f["time"][:n], f["position"][:n], f["velocity"][:n]


def at_time(t_ref, P_ref, V_ref, t):
    """The reference position at time t: a reference frame, or cubic Hermite
    interpolation between the two frames around t (one nominal dt apart) from their
    positions and velocities.  None outside the reference's time range."""
    tol = 1e-9 * max(1.0, abs(t))
    if t < t_ref[0] - tol or t > t_ref[-1] + tol:
        return None
    i = int(np.searchsorted(t_ref, t - tol))
    if i < len(t_ref) and abs(t_ref[i] - t) <= tol:
        return P_ref[i]
    t0, t1 = t_ref[i - 1], t_ref[i]
    H = t1 - t0
    x = (t - t0) / H
    h00, h10 = 2 * x ** 3 - 3 * x ** 2 + 1, x ** 3 - 2 * x ** 2 + x
    h01, h11 = -2 * x ** 3 + 3 * x ** 2, x ** 3 - x ** 2
    return h00 * P_ref[i - 1] + h10 * H * V_ref[i - 1] + h01 * P_ref[i] + h11 * H * V_ref[i]


def _metrics(P, Q, size):
    d = np.linalg.norm(P - Q, axis=-1)
    cen = np.linalg.norm(P.reshape(-1, 3).mean(0) - Q.reshape(-1, 3).mean(0))
    return dict(node=float(d.max()) / size, rms=float(np.sqrt(np.mean(d * d))) / size, cen=float(cen) / size)


def distances(path, ref_path, size):
    """{metric_final, metric_max} for metric in METRICS: at the run's last frame and the
    largest over its frames, against the reference interpolated to each frame's time
    (nan when a file is missing or the reference does not reach the run's last frame)."""
    nan = float("nan")
    out = {f"{m}_{w}": nan for m in METRICS for w in ("final", "max")}
    if not (os.path.exists(path) and os.path.exists(ref_path)):
        return out
    t, P, _ = read_frames(path)
    tr, Pr, Vr = read_frames(ref_path)
    per = []
    for k in range(len(t)):
        Q = at_time(tr, Pr, Vr, float(t[k]))
        per.append(None if Q is None else _metrics(P[k], Q, size))
    if not per:
        return out
    for m in METRICS:
        vals = [x[m] for x in per if x is not None]
        if vals:
            out[f"{m}_max"] = max(vals)
        if per[-1] is not None:
            out[f"{m}_final"] = per[-1][m]
    return out


def final_distances(path, other, size):
    """METRICS between the last frames of two runs that reached the same time (else nan)."""
    nan = {m: float("nan") for m in METRICS}
    if not (os.path.exists(path) and os.path.exists(other)):
        return nan
    t, P, _ = read_frames(path)
    to, Po, _ = read_frames(other)
    if not len(t) or not len(to) or abs(t[-1] - to[-1]) > 1e-9 * max(1.0, abs(t[-1])):
        return nan
    return _metrics(P[-1], Po[-1], size)


def add_distances(row, case, path, with_ref=True):
    """d_ref_<metric>_final / _max (to the case's reference run, if with_ref),
    d_imp_<metric>_final (to the implicit fixed-dt run at the final time) and
    steps_ratio of one run."""
    done = row["outcome"] == "completed" or row["outcome"].startswith("adapted")
    ref = out_path(case.name, "semi-implicit", "reference")
    imp = out_path(case.name, "implicit", "fixed")
    nan = float("nan")
    d = distances(path, ref, case.size) if done and with_ref else {}
    for m in METRICS:
        for w in ("final", "max"):
            row[f"d_ref_{m}_{w}"] = d.get(f"{m}_{w}", nan)
    di = final_distances(path, imp, case.size) if done and path != imp else {}
    for m in METRICS:
        row[f"d_imp_{m}_final"] = di.get(m, nan)
    row["steps_ratio"] = row["steps"] / case.steps if row["steps"] not in ("", None) else ""
    return row


def stretch_rate(path):
    """(largest |d(edge stretch)/dt| between consecutive frames, its time) of a results
    file: the rate at which the motion itself stretches an edge.  -adapt rejects a step
    of dt when dt times this exceeds -adapt_max_change."""
    import h5py
    from energy import SheetEnergy
    t, P, _ = read_frames(path)
    with h5py.File(path, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    en = SheetEnergy.from_attrs(attrs)
    best, when = 0.0, float("nan")
    prev = None
    for k in range(len(t)):
        s = (np.linalg.norm(en._d1(P[k]), axis=-1), np.linalg.norm(en._d2(P[k]), axis=-1))
        if prev is not None:
            dt = float(t[k] - t[k - 1])
            r = max(float(np.abs(s[0] - prev[0]).max()), float(np.abs(s[1] - prev[1]).max())) / dt
            if r > best:
                best, when = r, float(t[k])
        prev = s
    return best, when


def needs_reference(case, rows):
    """A reference run for the control cases, a case whose semi-implicit fixed-dt run
    fails, blows up or diverges, and a case where some -adapt run reduced dt."""
    import report
    mine = {(r["integrator"], str(r["adapt"])): r for r in rows if r["case"] == case.name}
    if case.name in REF_ALWAYS:
        return True
    semi, imp = mine.get(("semi-implicit", "0")), mine.get(("implicit", "0"))
    if semi is not None and report.category(semi, imp) not in ("settled", "bounded"):
        return True
    return any(str(r["adapt"]) == "1" and int(float(r["reductions"] or 0)) > 0 for r in mine.values())


def _reference_run(PETSc, case, div, mode):
    import dataclasses
    ref = dataclasses.replace(case, dt=case.dt / div, steps=case.steps * div, dt_min_div=1)
    out = out_path(case.name, "semi-implicit", mode)
    t0 = time.monotonic()
    stats, status = run_one(PETSc, ref.tokens() + ["-output_every", str(div)], out, "semi-implicit", False, ref.dt)
    wall = time.monotonic() - t0
    row = record(ref, "semi-implicit", False, stats, status, out, wall) if _RANK == 0 else None
    return row, out, wall


def run_references(PETSc, cases, rows):
    """Reference runs (semi-implicit at fixed dt / case.ref_div, one frame per nominal dt)
    for the cases that need one, a second one at half that dt for REF_CHECK; then the
    distances of every run to them."""
    comm = PETSc.COMM_WORLD.tompi4py()
    names = [c.name for c in cases if needs_reference(c, rows)] if _RANK == 0 else None
    names = comm.bcast(names, root=0)
    ref_rows = []
    for case in cases:
        if case.name not in names:
            continue
        row, out, wall = _reference_run(PETSc, case, case.ref_div, "reference")
        check = None
        if case.name in REF_CHECK:
            check = _reference_run(PETSc, case, 2 * case.ref_div, "reference2")
        if _RANK == 0:
            row["ref_div"] = case.ref_div
            imp = final_distances(out, out_path(case.name, "implicit", "fixed"), case.size)
            for m in METRICS:
                row[f"d_imp_{m}_final"] = imp[m]
            done = row["outcome"] == "completed"
            row["stretch_rate"], row["t_stretch_rate"] = stretch_rate(out) if done else ("", "")
            if check is not None:
                c_row, c_out, _ = check
                row["check_div"] = 2 * case.ref_div
                row["check_outcome"] = c_row["outcome"]
                d = distances(c_out, out, case.size) if c_row["outcome"] == "completed" and done else {}
                for k, v in d.items():
                    row[f"check_{k}"] = v
            ref_rows.append(row)
            say(f"[reference] {case.name:26s} dt/{case.ref_div:<4d} {row['outcome']:24s} {row['reason'][:50]:50s} "
                f"stretch={_f(row['max_stretch'])} wall={wall:.2f}s"
                + (f"  check dt/{2 * case.ref_div}: {row['check_outcome']}, rms {_f(row.get('check_rms_max'))} "
                   f"cen {_f(row.get('check_cen_max'))} (max over t)" if check is not None else ""))
    if _RANK == 0:
        by = {c.name: c for c in cases}
        for r in rows:
            mode = "adapt" if str(r["adapt"]) == "1" else "fixed"
            add_distances(r, by[r["case"]], out_path(r["case"], r["integrator"], mode), r["case"] in names)
    return ref_rows


def run_probe(PETSc, cases, rows):
    """Every semi-implicit -adapt run that stopped at the study's -dt_min or accepted
    steps there beyond -adapt_max_change, and every implicit one that did so although
    the implicit fixed-dt run completes, is run again with petscdeform's default
    -dt_min dt/1024: is the study's cost bound the limit, and what do the steps accepted
    at the floor cost in accuracy?"""
    comm = PETSc.COMM_WORLD.tompi4py()
    todo = None
    if _RANK == 0:
        fixed_ok = {(r["case"], r["integrator"]) for r in rows if str(r["adapt"]) == "0" and r["outcome"] == "completed"}
        todo = [(r["case"], r["integrator"]) for r in rows
                if str(r["adapt"]) == "1"
                and ((r["outcome"] == "stopped" and "at dt_min" in r["reason"])
                     or int(float(r.get("floor_steps") or 0)) > 0)
                and (r["integrator"] == "semi-implicit" or (r["case"], r["integrator"]) in fixed_ok)]
    todo = comm.bcast(todo, root=0)
    by = {c.name: c for c in cases}
    out_rows = []
    for name, integ in todo:
        case = by[name]
        if case.dt_min_div >= PROBE_DIV:
            continue
        import dataclasses
        probe = dataclasses.replace(case, dt_min_div=PROBE_DIV)
        out = out_path(name, integ, f"adapt_dtmin{PROBE_DIV}")
        t0 = time.monotonic()
        # these runs take up to a few hundred times their nominal steps, and a frame costs
        # ~10 ms (the HDF5 file is opened and flushed per frame): a frame every 8x as many steps
        stats, status = run_one(PETSc, probe.tokens() + ["-output_every", str(8 * max(1, case.steps // 40))], out,
                                integ, True, probe.dt_min)
        wall = time.monotonic() - t0
        if _RANK == 0:
            row = add_distances(record(probe, integ, True, stats, status, out, wall), case, out,
                                needs_reference(case, rows))
            out_rows.append(row)
            say(f"[dt_min probe] {name:26s} {integ:13s} dt/{PROBE_DIV} {row['outcome']:24s} "
                f"{row['reason'][:60]:60s} stretch={_f(row['max_stretch'])} wall={wall:.2f}s")
    return out_rows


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


HISTORY_CASES = ("fig1_paper", "fig1_h20", "eta_300", "grid_81", "fig1_h20_mass_1", "gravity_1e4")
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
              ("implicit", "fixed"): ("#1a9850", "-"), ("implicit", "adapt"): ("#91cf60", ":"),
              ("semi-implicit", "reference"): ("#000000", ":"),
              ("semi-implicit", f"adapt_dtmin{PROBE_DIV}"): ("#7b3294", "-."),
              ("implicit", f"adapt_dtmin{PROBE_DIV}"): ("#5e3c99", (0, (1, 2)))}
    probed = {(r["case"], r["integrator"]) for r in read_csv(PROBE_CSV)}
    for k, name in enumerate(names):
        for (integ, mode), (col, ls) in styles.items():
            path = os.path.join(OUT_DIR, f"{name}__{integ}__{mode}.h5")
            if not os.path.exists(path) or (mode.startswith("adapt_dtmin") and (name, integ) not in probed):
                continue
            try:
                e = file_energies(path)
            except (OSError, KeyError, ValueError):
                continue
            label = f"{integ}{' -adapt' if mode == 'adapt' else ''}" if mode != "reference" else \
                f"semi-implicit, dt/{by[name].ref_div} (reference)"
            if mode.startswith("adapt_dtmin"):
                label = f"{integ} -adapt -dt_min dt/{PROBE_DIV}"
            axes[0, k].plot(e["time"], e["stretch"], linestyle=ls, color=col, label=label, lw=1.3)
            later = e["time"] > 0                       # E = 0 at rest (t = 0)
            axes[1, k].plot(e["time"][later], (e["E_kin"] + e["E_el"])[later], linestyle=ls, color=col, lw=1.3)
        c = by[name]
        axes[0, k].set_title(f"{name}\nS = {c.S:.3g}, load = {c.load:.3g}", fontsize=9)
        axes[0, k].set_yscale("log")
        axes[1, k].set_yscale("log")
        axes[1, k].set_xlabel("t")
    axes[0, 0].set_ylabel("max edge stretch (frames written)")
    axes[1, 0].set_ylabel("E_kin + E_el (t > 0)")
    seen = {}
    for ax in axes[0]:
        for h, lab in zip(*ax.get_legend_handles_labels()):
            seen.setdefault(lab, h)
    fig.legend(list(seen.values()), list(seen.keys()), loc="lower center", ncol=len(seen), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.05, 1, 1))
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
    p.add_argument("--no-reference", action="store_true",
                   help="skip the small-dt reference runs, the distances and the -dt_min probe")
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
                                stability_map.read_map(), CASES, command=None,
                                ref_rows=read_csv(REF_CSV), probe_rows=read_csv(PROBE_CSV))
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
        if not args.no_reference:
            ref_rows = run_references(PETSc, cases, rows)
            probe_rows = run_probe(PETSc, cases, rows)
        if _RANK == 0:
            write_csv(RESULTS_CSV, sort_case_rows(merge_rows(RESULTS_CSV, rows, case_key)))
            if not args.no_reference:
                write_csv(REF_CSV, sort_case_rows(merge_rows(REF_CSV, ref_rows, lambda r: r["case"])))
                write_csv(PROBE_CSV, sort_case_rows(merge_rows(PROBE_CSV, probe_rows, case_key)))
    t_cases = time.monotonic() - t0
    if not args.no_map:
        stability_map.run_map(PETSc, integrators, adapts)
    elapsed = time.monotonic() - t0
    if _RANK == 0:
        cmd = ("mpiexec -n %d " % nranks if nranks > 1 else "") + ".venv/bin/python runs/stability/study.py " + \
            " ".join(sys.argv[1:] if argv is None else argv)
        report_mod.write_report(REPORT, sort_case_rows(read_csv(RESULTS_CSV)), stability_map.read_map(),
                                CASES, command=cmd.strip(), timing=(t_cases, elapsed - t_cases, nranks),
                                version=code_version(), ref_rows=read_csv(REF_CSV), probe_rows=read_csv(PROBE_CSV))
        stability_map.plot_map(stability_map.read_map(), CASES)
        plot_histories()
        say(f"[stability] done in {elapsed:.0f} s (cases {t_cases:.0f} s, map {elapsed - t_cases:.0f} s) "
            f"on {nranks} rank(s): {RESULTS_CSV}, {stability_map.MAP_CSV}, {stability_map.MAP_PNG}, {REPORT}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
