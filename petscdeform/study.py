"""Solver-comparison study: error against run time (issue 6).

    mpiexec -n 2 python -m petscdeform.study -options_file F \\
        -study_dt a,b,c -study_solvers s1,s2 [-study_integrators semi-implicit,implicit] \\
        [-study_repeats k] [-study_reference_dt d] -study_output DIR

Every (solver, integrator, dt) combination runs in this process through
petscdeform.app.run_case, on all ranks.  For each integrator a reference is the
same scene at dt_ref (default: the smallest dt / 8) with a direct solver (MUMPS)
and tight tolerances.  Every run writes its frames at the same common times (the
multiples of the least common multiple of all the dt values, thinned to at most
MAX_FRAMES), so that a case and its reference are compared node by node at every
common output time t > 0 and at the final time.

Errors, relative to L = the bounding-box diagonal of the rest shape (the
reference run's frame 0, /mesh/points):
  error_max        max over common times t > 0 of max_nodes |r - r_ref| / L
  error_rms        sqrt(mean over common times t > 0 and nodes of |r - r_ref|^2) / L
  error_*_final    the same at the final time only
Time: wall_s is the median over -study_repeats of RunStats.wall_loop (the time
loop without setup, output and diagnostics).

The end time T comes from the scene: -t_final T, or -steps K times the scene's
-dt (whichever of the two is given last wins, so a study options file can
shorten a scene with -t_final).  Every dt must divide T, so that all runs end at
the same time.

TS integrators (-integrator ts, issue 13) are named ts-alpha2, ts-bdf2, ts-bdf3,
ts-theta (implicit midpoint: theta 0.5), ts-cn (Crank-Nicolson: theta 0.5 with
the endpoint form) and ts-beuler.  At each -study_dt they run at that fixed step
(-ts_adapt_type none).  With -study_tolerances tol1,tol2,... each TS integrator
also runs with error control (-ts_adapt_type basic, -ts_rtol tol, -ts_atol tol x
L, L the size below), starting from the scene's -dt; those rows have the
tolerance in the `tolerance` column, and since their frames fall at the accepted
steps' times, their errors are at the final time only.  -study_tolerances without
a TS integrator is bad input.

-study_reference ode replaces the per-integrator reference runs by ONE reference
for every integrator that uses none of them: petscdeform/reference.py (scipy's
DOP853 at rtol = atol = 1e-12 on the program's own K(r) r, serial on rank 0,
cached in DIR/runs/).  The default, -study_reference run, is the small-dt run.

Outputs: DIR/results.csv, DIR/errors_by_time.csv, DIR/work_precision.png,
DIR/report.md, and the HDF5 files of every run in DIR/runs/ (git-ignored).
A failed run (RunStats.status != 'ok', an InputError such as a serial solver on
2 ranks, or a PETSc error) is a row with its status.  Bad study input: exit 2
with one line on stderr.  Exit 3 when a reference run failed (then no errors).
"""
import csv
import math
import os
import sys
from fractions import Fraction

import numpy as np

from .errors import InputError

EXIT_INPUT = 2
EXIT_FAILED = 3

# TS integrators (-integrator ts): the -ts_* options that make each of them
TS_INTEGRATORS = {
    "ts-alpha2": ["-ts_type", "alpha2"],
    "ts-bdf2": ["-ts_type", "bdf", "-ts_bdf_order", "2"],
    "ts-bdf3": ["-ts_type", "bdf", "-ts_bdf_order", "3"],
    "ts-theta": ["-ts_type", "theta", "-ts_theta_theta", "0.5"],
    "ts-cn": ["-ts_type", "theta", "-ts_theta_theta", "0.5", "-ts_theta_endpoint"],
    "ts-beuler": ["-ts_type", "beuler"],
    # PETSc's per-step error control for bdf and beuler (their default is -ts_error_per unit_step)
    "ts-bdf2-step": ["-ts_type", "bdf", "-ts_bdf_order", "2", "-ts_error_per", "step"],
    "ts-beuler-step": ["-ts_type", "beuler", "-ts_error_per", "step"],
}
INTEGRATORS = ("semi-implicit", "implicit") + tuple(TS_INTEGRATORS)
REFERENCES = ("run", "ode")
ODE_TOLERANCE = 1e-12     # rtol = atol / L of the -study_reference ode solution
REFERENCE_SOLVER = "mumps"
# tight tolerances for the reference: the direct solve is exact to roundoff; the
# implicit reference also tightens Newton (its absolute tolerance is left to the
# integrator, which scales it with c per step: an RMS correction of 1e-8 grid spacings)
REFERENCE_OPTIONS = {
    "semi-implicit": ["-ksp_rtol", "1e-12"],
    "implicit": ["-ksp_rtol", "1e-12", "-snes_rtol", "1e-12", "-snes_stol", "1e-14"],
}
for _name in TS_INTEGRATORS:
    REFERENCE_OPTIONS[_name] = REFERENCE_OPTIONS["implicit"]
MAX_FRAMES = 40           # common output times compared (plus t = 0)
STUDY_OPTIONS = ("study_dt", "study_solvers", "study_integrators", "study_repeats",
                 "study_reference_dt", "study_output", "study_tolerances", "study_reference")
# the scene may not choose the linear solver: it would override every preset
SOLVER_OPTIONS = ("solver", "ksp_type", "pc_type", "pc_factor_mat_solver_type", "sub_pc_type",
                  "sub_ksp_type", "pc_hypre_type", "integrator",
                  "ts_type", "ts_adapt_type", "ts_rtol", "ts_atol", "ts_bdf_order", "ts_theta_theta",
                  "ts_theta_endpoint")
# options that the study sets per run (dropped from the scene's tokens)
PER_RUN = ("dt", "steps", "t_final", "output", "output_every", "quiet", "monitor")
# options PETSc reads itself at initialisation or finalisation: stay global
GLOBAL_PREFIXES = ("log_", "malloc", "memory_view", "options_", "objects_dump", "on_error",
                   "checkstack", "viewer_", "nox", "no_signal_handler", "fp_trap", "mpi_",
                   "info", "help", "version")

CSV_COLUMNS = ["solver", "integrator", "dt", "steps", "wall_s", "error_max", "error_rms",
               "linear_its", "status"]
CSV_EXTRA = ["newton_its", "error_max_final", "error_rms_final", "reductions", "repeats",
             "wall_s_min", "wall_s_max", "t_final", "tolerance", "rejected"]

USAGE = """petscdeform.study: error against run time for named solver presets

  mpiexec -n 2 python -m petscdeform.study -options_file F -study_dt a,b,c
      -study_solvers s1,s2 [-study_integrators semi-implicit,implicit]
      [-study_repeats k] [-study_reference_dt d] -study_output DIR
      [-study_tolerances a,b,c] [-study_reference run|ode]

  -study_dt            comma-separated time steps > 0; each must divide the end time
  -study_solvers       comma-separated presets of petscdeform/presets.py
  -study_integrators   semi-implicit (default), implicit, and the TS integrators
                       ts-alpha2, ts-bdf2, ts-bdf3, ts-theta, ts-cn, ts-beuler
  -study_tolerances    comma-separated tolerances in (0, 1): each TS integrator also runs
                       with error control at -ts_rtol tol -ts_atol tol x L (L the size)
  -study_reference     run (default: each integrator at dt_ref) or ode (one converged
                       solution of the semi-discrete model, petscdeform/reference.py)
  -study_repeats       runs per combination; wall_s is the median (default 1)
  -study_reference_dt  the reference's dt (default: the smallest dt / 8)
  -study_output        directory for results.csv, work_precision.png, report.md, runs/
The scene comes from -options_file and any other option (not -solver/-ksp_type/-pc_type)."""


class StudyInputError(Exception):
    """Bad study input: one line naming the option, the value and what is accepted."""


# ---------------------------------------------------------------------------
# options
# ---------------------------------------------------------------------------
def parse_tokens(tokens):
    """[(name without '-', value or None), ...] in order (io.argv's tokenizer)."""
    from .io.argv import option_pairs
    try:
        return option_pairs(tokens, expand=False, flag=None)
    except InputError as exc:
        raise StudyInputError(str(exc)) from None


def flatten(pairs):
    toks = []
    for k, v in pairs:
        toks.append("-" + k)
        if v is not None:
            toks.append(v)
    return toks


def last_value(pairs, name):
    val = None
    for k, v in pairs:
        if k == name:
            val = v
    return val


def parse_dt_list(name, value):
    """Non-empty list of positive numbers, as exact decimals (Fractions) and strings."""
    if value is None or not value.replace(",", "").strip():
        raise StudyInputError(f"-{name}: empty list; accepted: comma-separated time steps > 0, "
                              "e.g. 0.03,0.015,0.0075")
    out = []
    for part in value.split(","):
        p = part.strip()
        try:
            x = float(p)
            frac = Fraction(p)
        except (ValueError, ZeroDivisionError):
            raise StudyInputError(f"-{name}: '{p}' is not a number; accepted: comma-separated "
                                  "time steps > 0") from None
        if not math.isfinite(x) or x <= 0:
            raise StudyInputError(f"-{name}: '{p}' is not a positive time step; accepted: "
                                  "comma-separated finite numbers > 0")
        out.append((frac, p))
    seen = set()
    uniq = []
    for frac, p in out:
        if frac not in seen:
            seen.add(frac)
            uniq.append((frac, p))
    return sorted(uniq, reverse=True)


def parse_names(name, value, accepted):
    if value is None or not value.replace(",", "").strip():
        raise StudyInputError(f"-{name}: empty list; accepted: comma-separated names from "
                              f"{', '.join(accepted)}")
    names = []
    for part in value.split(","):
        p = part.strip()
        if not p:
            continue
        if p not in accepted:
            raise StudyInputError(f"-{name}: unknown name '{p}'; accepted: {', '.join(accepted)}")
        if p not in names:
            names.append(p)
    return names


def frac_str(x):
    """A Fraction as a short decimal string for options and file names."""
    return repr(float(x))


def lcm_fractions(fracs):
    num = 0
    den = 0
    for f in fracs:
        num = f.numerator if num == 0 else num * f.numerator // math.gcd(num, f.numerator)
        den = f.denominator if den == 0 else math.gcd(den, f.denominator)
    return Fraction(num, den)


class Plan:
    """Everything decided before the first run."""

    def __init__(self, scene_pairs, study, nranks):
        from .solvers.presets import PRESETS
        self.nranks = nranks
        if study.get("study_output") in (None, ""):
            raise StudyInputError("-study_output: missing; accepted: a directory for results.csv, "
                                  "work_precision.png, report.md and runs/")
        self.output = study["study_output"]
        if os.path.exists(self.output) and not os.path.isdir(self.output):
            raise StudyInputError(f"-study_output: '{self.output}' exists and is not a directory; "
                                  "accepted: a directory (created if missing)")
        self.tolerances = (parse_tolerances("study_tolerances", study["study_tolerances"])
                           if "study_tolerances" in study else [])
        if "study_dt" not in study and not self.tolerances:
            raise StudyInputError("-study_dt: missing; accepted: comma-separated time steps > 0")
        self.dts = parse_dt_list("study_dt", study["study_dt"]) if "study_dt" in study else []
        if "study_solvers" not in study:
            raise StudyInputError(f"-study_solvers: missing; accepted: comma-separated presets from "
                                  f"{', '.join(PRESETS)}")
        self.solvers = parse_names("study_solvers", study["study_solvers"], list(PRESETS))
        self.integrators = (parse_names("study_integrators", study["study_integrators"], INTEGRATORS)
                            if "study_integrators" in study else ["semi-implicit"])
        ts = [i for i in self.integrators if i in TS_INTEGRATORS]
        if self.tolerances and not ts:
            raise StudyInputError(f"-study_tolerances: given with the integrators {','.join(self.integrators)}, "
                                  "which take no tolerance; accepted: -study_tolerances with a TS integrator "
                                  f"in -study_integrators ({', '.join(TS_INTEGRATORS)})")
        if not self.dts:
            fixed = [i for i in self.integrators if i not in TS_INTEGRATORS]
            if fixed:
                raise StudyInputError(f"-study_dt: missing, and {', '.join(fixed)} run only at fixed time "
                                      "steps; accepted: comma-separated time steps > 0")
        ref = study.get("study_reference", "run") if "study_reference" in study else "run"
        if ref is None:
            raise StudyInputError("-study_reference: a value is required; accepted: run (each integrator "
                                  "at dt_ref), ode (petscdeform/reference.py)")
        if ref not in REFERENCES:
            raise StudyInputError(f"-study_reference: '{ref}' is not a reference; accepted: "
                                  "run (each integrator at dt_ref), ode (petscdeform/reference.py)")
        self.reference = ref
        rep = study.get("study_repeats")
        if rep is None and "study_repeats" in study:
            raise StudyInputError("-study_repeats: a value is required; accepted: an integer >= 1")
        try:
            self.repeats = 1 if rep is None else int(rep)
        except ValueError:
            raise StudyInputError(f"-study_repeats: '{rep}' is not an integer; accepted: an integer >= 1") from None
        if self.repeats < 1:
            raise StudyInputError(f"-study_repeats: '{rep}' is out of range; accepted: an integer >= 1")
        if "study_reference_dt" in study:
            (self.dt_ref, self.dt_ref_str), = parse_dt_list("study_reference_dt", study["study_reference_dt"])
            self.dt_ref_str = frac_str(self.dt_ref)
            if self.dts and self.dt_ref >= self.dts[-1][0]:
                raise StudyInputError(f"-study_reference_dt: '{study['study_reference_dt']}' is not smaller "
                                      f"than the smallest -study_dt {self.dts[-1][1]}; accepted: a "
                                      "time step below every studied dt")
        elif self.dts:
            self.dt_ref = self.dts[-1][0] / 8
            self.dt_ref_str = frac_str(self.dt_ref)
        else:
            self.dt_ref = None      # set from the scene's dt below

        for k, v in scene_pairs:
            if k in SOLVER_OPTIONS:
                raise StudyInputError(f"-{k}: '{v}' is set in the scene options, which would override "
                                      "every studied solver/integrator; accepted: choose them with "
                                      "-study_solvers / -study_integrators")
        # end time: the last of -t_final / -steps given in the scene
        self.end_source = None
        dt_scene = last_value(scene_pairs, "dt") or "0.03"
        end = None
        for k, v in scene_pairs:
            if k == "t_final":
                end = ("t_final", v)
            elif k == "steps":
                end = ("steps", v)
        try:
            if end is None:
                self.T = 100 * Fraction(dt_scene)
                self.end_source = f"-steps 100 (default) x -dt {dt_scene}"
            elif end[0] == "t_final":
                self.T = Fraction(end[1])
                self.end_source = f"-t_final {end[1]}"
            else:
                self.T = int(end[1]) * Fraction(dt_scene)
                self.end_source = f"-steps {end[1]} x -dt {dt_scene}"
        except (ValueError, TypeError, ZeroDivisionError):
            raise StudyInputError(f"-{end[0] if end else 'dt'}: '{end[1] if end else dt_scene}' in the "
                                  "scene is not a number; accepted: -t_final T > 0 or -steps K >= 1") from None
        if self.T <= 0:
            raise StudyInputError(f"-{end[0] if end else 'steps'}: the scene's end time is {float(self.T):g} "
                                  f"({self.end_source}); accepted: an end time > 0")
        self.dt_scene = dt_scene            # the first step of the runs with error control
        try:
            if float(dt_scene) <= 0:
                raise ValueError
        except ValueError:
            raise StudyInputError(f"-dt: '{dt_scene}' in the scene is not a positive time step; accepted: "
                                  "a number > 0") from None
        if self.dt_ref is None:
            self.dt_ref = Fraction(dt_scene) / 8
            self.dt_ref_str = frac_str(self.dt_ref)
        checked = self.dts + ([(self.dt_ref, self.dt_ref_str)] if self.reference == "run" else [])
        for frac, s in checked:
            q = self.T / frac
            if q.denominator != 1:
                which = "-study_reference_dt" if frac == self.dt_ref and s == self.dt_ref_str else "-study_dt"
                raise StudyInputError(f"{which}: {s} does not divide the end time {float(self.T):g} "
                                      f"({self.end_source}); accepted: time steps with T/dt an integer, "
                                      "so that every run ends at the same time")
        # common output times: multiples of the lcm of the studied dt values (with
        # tolerances only: the end time, the one time every run has a frame at)
        delta = lcm_fractions([f for f, _ in self.dts]) if self.dts else self.T
        if self.reference == "run" and (delta / self.dt_ref).denominator != 1:
            raise StudyInputError(f"-study_reference_dt: {self.dt_ref_str} does not divide the common output "
                                  f"interval {float(delta):g} of the studied dt values; accepted: a dt_ref "
                                  "that divides every studied dt (e.g. the smallest / 8)")
        nframes = int(self.T // delta)
        if nframes > MAX_FRAMES:
            delta *= math.ceil(nframes / MAX_FRAMES)
        self.delta = delta
        self.scene_pairs = [(k, v) for k, v in scene_pairs if k not in PER_RUN]
        self.scene_tokens = flatten(self.scene_pairs)

    def steps(self, dt):
        return int(self.T / dt)

    def output_every(self, dt):
        k = self.delta / dt
        return int(k) if k.denominator == 1 else 1

    def tokens(self, solver, integrator, dt, dt_str, path, extra=()):
        """A fixed-dt run (TS integrators with -ts_adapt_type none)."""
        return (self.scene_tokens + ["-solver", solver] + integrator_tokens(integrator) +
                (["-ts_adapt_type", "none"] if integrator in TS_INTEGRATORS else []) +
                ["-dt", dt_str, "-steps", str(self.steps(dt)), "-output_every", str(self.output_every(dt)),
                 "-output", path, "-quiet"] + list(extra))

    def tolerance_tokens(self, solver, integrator, tol, L, path):
        """A TS run with error control at tolerance tol (relative; absolute tol x L), from the
        scene's dt to T; only its last frame is compared (and only it and t = 0 are written)."""
        return (self.scene_tokens + ["-solver", solver] + integrator_tokens(integrator) +
                ["-ts_adapt_type", "basic", "-ts_rtol", tol, "-ts_atol", repr(float(tol) * L),
                 "-dt", self.dt_scene, "-t_final", frac_str(self.T), "-output_every", "1000000000",
                 "-output", path, "-quiet"])


def integrator_tokens(name):
    if name in TS_INTEGRATORS:
        return ["-integrator", "ts"] + TS_INTEGRATORS[name]
    return ["-integrator", name]


def parse_tolerances(name, value):
    """Non-empty list of tolerances in (0, 1) as strings, largest first."""
    if value is None or not value.replace(",", "").strip():
        raise StudyInputError(f"-{name}: empty list; accepted: comma-separated tolerances in (0, 1), "
                              "e.g. 1e-3,1e-4,1e-5")
    out = {}
    for part in value.split(","):
        p = part.strip()
        try:
            x = float(p)
        except ValueError:
            raise StudyInputError(f"-{name}: '{p}' is not a number; accepted: comma-separated tolerances "
                                  "in (0, 1)") from None
        if not (math.isfinite(x) and 0 < x < 1):
            raise StudyInputError(f"-{name}: '{p}' is out of range; accepted: comma-separated tolerances "
                                  "in (0, 1)")
        out.setdefault(x, p)
    return [out[x] for x in sorted(out, reverse=True)]


# ---------------------------------------------------------------------------
# errors
# ---------------------------------------------------------------------------
def read_frames(path):
    """(time, position, rest geometry) of a run's complete frames."""
    from .io.results import load
    r = load(path)
    return r.time, r.position, r.rest


def bbox_diagonal(points):
    p = np.asarray(points).reshape(-1, 3)
    return float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))


def match_times(t_case, t_ref, tol):
    """Pairs (i_case, i_ref) of frames at the same time t > 0 (to tol)."""
    pairs = []
    for i, t in enumerate(t_case):
        if t <= tol:
            continue
        j = int(np.argmin(np.abs(t_ref - t)))
        if abs(t_ref[j] - t) <= tol:
            pairs.append((i, j))
    return pairs


def frame_errors(P, P_ref, L):
    """(max nodal distance / L, RMS nodal distance / L) between two (N, M, 3) frames."""
    d = np.linalg.norm(np.asarray(P) - np.asarray(P_ref), axis=-1)
    return float(d.max()) / L, float(np.sqrt(np.mean(d * d))) / L


def compare(case, ref, T, dt_min):
    """Errors of a case against its reference: (summary dict, [(t, emax, erms)]).
    case, ref: (times, positions, rest points).  Raises ValueError when a frame is
    missing at the final time or no common time exists."""
    t_c, P_c, _ = case
    t_r, P_r, rest = ref
    if P_c.shape[1:] != P_r.shape[1:]:
        raise ValueError(f"grid {P_c.shape[1:3]} differs from the reference's {P_r.shape[1:3]}")
    L = bbox_diagonal(rest)
    tol = 1e-6 * dt_min
    pairs = match_times(t_c, t_r, tol)
    if not pairs:
        raise ValueError("no common output time with the reference")
    per_time = []
    sq = 0.0
    count = 0
    emax = 0.0
    for i, j in pairs:
        em, er = frame_errors(P_c[i], P_r[j], L)
        per_time.append((float(t_c[i]), em, er))
        emax = max(emax, em)
        sq += (er * L) ** 2 * P_c[i][..., 0].size
        count += P_c[i][..., 0].size
    final = [p for p in per_time if abs(p[0] - T) <= tol]
    if not final:
        raise ValueError(f"no frame at the final time {T:g}")
    summary = dict(error_max=emax, error_rms=math.sqrt(sq / count) / L,
                   error_max_final=final[0][1], error_rms_final=final[0][2], L=L)
    return summary, per_time


def observed_order(dts, errors):
    """Least-squares slope p of log(error) = p log(dt) + c over the finite positive
    errors; (p, number of points) or (nan, n) with fewer than 2 points."""
    x = [math.log(d) for d, e in zip(dts, errors) if e is not None and math.isfinite(e) and e > 0]
    y = [math.log(e) for d, e in zip(dts, errors) if e is not None and math.isfinite(e) and e > 0]
    if len(set(x)) < 2:
        return float("nan"), len(x)
    p, _ = np.polyfit(np.array(x), np.array(y), 1)
    return float(p), len(x)


# ---------------------------------------------------------------------------
# running
# ---------------------------------------------------------------------------
def run_one(PETSc, run_case, tokens, repeats):
    """Run a case `repeats` times; (status, stats-or-None, [wall_loop...])."""

    walls = []
    stats = None
    for _ in range(repeats):
        try:
            stats = run_case(PETSc, tokens)
        except InputError as exc:
            return f"error: {exc}", None, walls
        except PETSc.Error as exc:
            return f"failed: PETSc error {getattr(exc, 'ierr', '')}".rstrip(), None, walls
        if stats.status != "ok":
            return stats.status, stats, walls
        walls.append(stats.wall_loop)
    return "ok", stats, walls


def say(rank, text, err=False):
    if rank == 0:
        s = sys.stderr if err else sys.stdout
        s.write(text + "\n")
        s.flush()


def one_line(text):
    return " ".join(str(text).split())


def _row(solver, integ, dt_str, dt_value, stats, walls, status, plan, tolerance=""):
    get = (lambda k: getattr(stats, k, "") if stats is not None else "")
    return dict(solver=solver, integrator=integ, dt=dt_str, dt_value=dt_value,
                steps=get("steps"),
                wall_s=float(np.median(walls)) if walls else float("nan"),
                wall_s_min=min(walls) if walls else float("nan"),
                wall_s_max=max(walls) if walls else float("nan"),
                linear_its=get("linear_its"), newton_its=get("newton_its"), reductions=get("reductions"),
                rejected=get("rejected_steps"), tolerance=tolerance,
                repeats=len(walls), t_final=float(plan.T),
                error_max=float("nan"), error_rms=float("nan"),
                error_max_final=float("nan"), error_rms_final=float("nan"),
                status=one_line(status), describe=get("solver") or "")


def _reference_run(PETSc, plan, run_case, integ, runs_dir, comm):
    """The small-dt run of one integrator (-study_reference run): its refs entry."""
    rank = comm.Get_rank()
    path = os.path.join(runs_dir, f"reference_{integ}_dt{plan.dt_ref_str}.h5")
    toks = plan.tokens(REFERENCE_SOLVER, integ, plan.dt_ref, plan.dt_ref_str, path,
                       REFERENCE_OPTIONS[integ])
    say(rank, f"[study] reference {integ}: {REFERENCE_SOLVER}, dt = {plan.dt_ref_str}, "
              f"{plan.steps(plan.dt_ref)} steps")
    try:
        stats = run_case(PETSc, toks)
        status = stats.status
    except InputError as exc:
        # the scene itself (or the integrator) is bad input: every case would fail alike
        raise StudyInputError(one_line(exc)) from None
    ref = None
    if status == "ok" and abs(stats.t - float(plan.T)) > 1e-9 * max(1.0, float(plan.T)):
        status = f"failed: ended at t = {stats.t:g}, not {float(plan.T):g}"
    if status == "ok" and rank == 0:
        try:
            ref = read_frames(path)
        except (OSError, KeyError, ValueError) as exc:
            status = f"failed: cannot read {path}: {exc}"
    status = comm.bcast(status, root=0)
    if status != "ok":
        say(rank, f"[study] reference {integ} failed: {status}", err=True)
    return dict(status=status, data=ref, path=path, wall=getattr(stats, "wall_loop", None),
                steps=getattr(stats, "steps", None), solver=getattr(stats, "solver", ""))


def _reference_ode(PETSc, plan, runs_dir, comm):
    """The one converged reference of -study_reference ode at the common output times."""
    from .reference import solve
    rank = comm.Get_rank()
    k = int(plan.T / plan.delta)
    times = [float(plan.delta * i) for i in range(1, k + 1)]
    if abs(times[-1] - float(plan.T)) > 1e-12 * float(plan.T):
        times.append(float(plan.T))
    say(rank, f"[study] reference ode: DOP853 at rtol = atol/L = {ODE_TOLERANCE:g}, {len(times)} times")
    try:
        ref = solve(PETSc, plan.scene_tokens, times, rtol=ODE_TOLERANCE, atol=ODE_TOLERANCE, cache=runs_dir)
    except InputError as exc:
        raise StudyInputError("-study_reference: ode: " + one_line(exc)) from None
    except RuntimeError as exc:
        status = one_line(f"failed: {exc}")
        say(rank, f"[study] reference ode failed: {status}", err=True)
        return dict(status=status, data=None, path="", wall=None, steps=None, solver="", L=float("nan"))
    data = (np.concatenate([[0.0], ref.times]), np.concatenate([ref.rest[None], ref.position]), ref.rest)
    return dict(status="ok", data=data, path="", wall=ref.wall_s, steps=ref.nfev,
                solver=f"scipy {ref.method}, rtol {ref.rtol:g}, atol {ref.atol:.3g}", L=ref.L)


def _compare_row(row, path, ref, plan, per_time, label):
    if ref["data"] is None:
        return
    try:
        summary, pts = compare(read_frames(path), ref["data"], float(plan.T), float(plan.dt_ref))
        row.update({k: summary[k] for k in ("error_max", "error_rms", "error_max_final", "error_rms_final")})
        per_time += [label + (t, em, er) for t, em, er in pts]
    except (OSError, KeyError, ValueError) as exc:
        row["status"] = one_line(f"failed: comparison with the reference: {exc}")


def execute(PETSc, plan, run_case):
    """Run the references and every combination; returns (rows, per_time, refs).
    Collective.  Only rank 0 computes errors (from the HDF5 files)."""

    comm = PETSc.COMM_WORLD.tompi4py()
    rank = comm.Get_rank()
    runs_dir = os.path.join(plan.output, "runs")
    rows, per_time, refs = [], [], {}
    if plan.reference == "ode":
        refs["ode"] = _reference_ode(PETSc, plan, runs_dir, comm)
    for integ in plan.integrators:
        if plan.reference == "ode":
            ref = refs["ode"]
        else:
            ref = refs[integ] = _reference_run(PETSc, plan, run_case, integ, runs_dir, comm)
        for solver in plan.solvers:
            for dt, dt_str in plan.dts:
                path = os.path.join(runs_dir, f"{integ}_{solver}_dt{dt_str}.h5")
                toks = plan.tokens(solver, integ, dt, dt_str, path)
                status, stats, walls = run_one(PETSc, run_case, toks, plan.repeats)
                if status == "ok" and abs(stats.t - float(plan.T)) > 1e-9 * max(1.0, float(plan.T)):
                    status = f"failed: ended at t = {stats.t:g}, not {float(plan.T):g}"
                row = _row(solver, integ, dt_str, float(dt), stats, walls, status, plan)
                if rank == 0 and status == "ok":
                    _compare_row(row, path, ref, plan, per_time, (solver, integ, dt_str))
                say(rank, f"[study] {integ:13s} {solver:14s} dt={dt_str:<10s} "
                          f"wall={row['wall_s']:.4g}s err_max={row['error_max']:.3e} {row['status']}")
                rows.append(row)
            if integ not in TS_INTEGRATORS:
                continue
            # error control: L (the size) makes the absolute tolerance; the same L as the errors'
            L = comm.bcast(bbox_diagonal(ref["data"][2]) if rank == 0 and ref["data"] is not None
                           else None, root=0)
            if L is None:
                L = comm.bcast(_scene_size(PETSc, plan) if rank == 0 else None, root=0)
            for tol in plan.tolerances:
                path = os.path.join(runs_dir, f"{integ}_{solver}_tol{tol}.h5")
                toks = plan.tolerance_tokens(solver, integ, tol, L, path)
                status, stats, walls = run_one(PETSc, run_case, toks, plan.repeats)
                if status == "ok" and abs(stats.t - float(plan.T)) > 1e-12 * max(1.0, float(plan.T)):
                    status = f"failed: ended at t = {stats.t!r}, not {float(plan.T)!r}"
                row = _row(solver, integ, plan.dt_scene, float(plan.dt_scene), stats, walls, status, plan,
                           tolerance=tol)
                if rank == 0 and status == "ok":
                    _compare_row(row, path, ref, plan, per_time, (solver, integ, "tol" + tol))
                say(rank, f"[study] {integ:13s} {solver:14s} tol={tol:<9s} "
                          f"wall={row['wall_s']:.4g}s steps={row['steps']} rejected={row['rejected']} "
                          f"err_final={row['error_max_final']:.3e} {row['status']}")
                rows.append(row)
    return rows, per_time, refs


def _scene_size(PETSc, plan):
    """L of the scene's rest shape when no reference is readable (rank 0 only, serial)."""
    from .reference import _config, ODE
    try:
        ode = ODE(PETSc, _config(PETSc, plan.scene_tokens))
        L = ode.L
        ode.destroy()
        return L
    except Exception:           # the runs will report what is wrong with the scene
        return 1.0


# ---------------------------------------------------------------------------
# outputs (rank 0)
# ---------------------------------------------------------------------------
def fmt(v):
    if isinstance(v, float):
        if not math.isfinite(v):
            return "nan"
        return f"{v:.6e}" if v != 0 and (abs(v) < 1e-3 or abs(v) >= 1e6) else f"{v:.6g}"
    return str(v)


def write_csv(path, rows):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(CSV_COLUMNS + CSV_EXTRA)
        for r in rows:
            w.writerow([fmt(r[c]) for c in CSV_COLUMNS + CSV_EXTRA])


def write_errors_by_time(path, per_time):
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["solver", "integrator", "dt", "t", "error_max", "error_rms"])
        for s, i, dt, t, em, er in per_time:
            w.writerow([s, i, dt, f"{t:.10g}", f"{em:.6e}", f"{er:.6e}"])


def kind(r):
    """'tol' for a run with error control at a tolerance, 'dt' for a fixed-dt run."""
    return "tol" if r.get("tolerance") else "dt"


def configurations(rows):
    """(solver, integrator, kind) in the order of the rows."""
    seen = []
    for r in rows:
        key = (r["solver"], r["integrator"], kind(r))
        if key not in seen:
            seen.append(key)
    return seen


def error_key(rows):
    """The error a work-precision diagram shows: error_max (over the common times) when
    every run is at fixed dt, else the final-time one (runs with error control have a
    frame at T only)."""
    return "error_max_final" if any(kind(r) == "tol" for r in rows) else "error_max"


def good(r):
    return r["status"] == "ok" and math.isfinite(r["error_max"]) and r["error_max"] > 0 \
        and math.isfinite(r["wall_s"]) and r["wall_s"] > 0


def write_plot(path, rows, title):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(10.5, 6))
    styles = {"semi-implicit": "-", "implicit": "--"}
    markers = "osD^v<>pPXh*"
    ekey = error_key(rows)
    confs = configurations(rows)
    solvers = []
    integs = []
    for s, integ, _ in confs:
        if s not in solvers:
            solvers.append(s)
        if integ not in integs:
            integs.append(integ)
    # one solver: colour by integrator (the TS comparison); several: by solver (the solver study)
    by_integ = len(solvers) == 1
    ncol = len(integs) if by_integ else len(solvers)
    cmap = plt.get_cmap("tab10" if ncol <= 10 else "tab20")
    plotted = 0
    for s, integ, kd in confs:
        pts = sorted([(r["wall_s"], r[ekey], r["tolerance"] if kd == "tol" else r["dt"]) for r in rows
                      if r["solver"] == s and r["integrator"] == integ and kind(r) == kd and good(r)
                      and math.isfinite(r[ekey]) and r[ekey] > 0],
                     key=lambda p: -float(p[2]))
        if not pts:
            continue
        k = integs.index(integ) if by_integ else solvers.index(s)
        style = ":" if kd == "tol" else styles.get(integ, "-." if by_integ else ":")
        label = (f"{integ}" if by_integ else f"{s} ({integ})") + (", error control" if kd == "tol" else "")
        ax.loglog([p[0] for p in pts], [p[1] for p in pts], style,
                  marker=markers[(integs.index(integ) if not by_integ else k) % len(markers)]
                  if kd == "dt" else "x", color=cmap(k), label=label)
        plotted += 1
    # label the dt of each point once, on the slowest configuration (the right-most line)
    labelled = set()
    for r in sorted(rows, key=lambda r: -r["wall_s"] if good(r) else 0.0):
        if good(r) and kind(r) == "dt" and r["dt"] not in labelled and math.isfinite(r[ekey]):
            ax.annotate(f"dt={r['dt']}", (r["wall_s"], r[ekey]), textcoords="offset points",
                        xytext=(4, 4), fontsize=7, color="0.35")
            labelled.add(r["dt"])
    ax.set_xlabel("wall time of the time loop [s] (median)")
    ax.set_ylabel("max nodal error / bounding-box diagonal" + (" at T" if ekey == "error_max_final" else ""))
    ax.set_title(title, fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    if plotted:       # outside the axes: with a dozen lines a legend inside hides the data
        ax.legend(fontsize=7, ncol=1 if plotted <= 12 else 2, loc="upper left", bbox_to_anchor=(1.01, 1.0),
                  borderaxespad=0.0)
    else:
        ax.text(0.5, 0.5, "no successful runs with a reference", transform=ax.transAxes, ha="center")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def read_results(path):
    """The rows of a results.csv, typed as execute() makes them."""
    rows = []
    with open(path, newline="") as f:
        for r in csv.DictReader(f):
            row = dict(r)
            for k in ("wall_s", "error_max", "error_rms", "error_max_final", "error_rms_final",
                      "wall_s_min", "wall_s_max", "t_final"):
                row[k] = float(row[k]) if row.get(k) not in (None, "") else float("nan")
            row["dt_value"] = float(row["dt"])
            row.setdefault("tolerance", "")
            row.setdefault("rejected", "")
            rows.append(row)
    return rows


def replot(directory, title=None):
    """Redraw DIR/work_precision.png from DIR/results.csv (no runs):
    python -c "from petscdeform.study import replot; replot('DIR')"."""
    rows = read_results(os.path.join(directory, "results.csv"))
    write_plot(os.path.join(directory, "work_precision.png"), rows,
               title or f"{os.path.basename(os.path.normpath(directory))}: error vs wall time")


def md_table(header, body):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    out += ["| " + " | ".join(str(c) for c in row) + " |" for row in body]
    return "\n".join(out)


def order_rows(rows):
    """Per fixed-dt configuration: {error key: (order p, points)}."""
    out = []
    for s, integ, kd in configurations(rows):
        if kd != "dt":
            continue
        sel = [r for r in rows if r["solver"] == s and r["integrator"] == integ and kind(r) == "dt"]
        dts = [r["dt_value"] for r in sel if r["status"] == "ok"]
        res = {}
        for key in ("error_max", "error_rms", "error_max_final"):
            res[key] = observed_order(dts, [r[key] for r in sel if r["status"] == "ok"])
        out.append((s, integ, res))
    return out


def tolerance_rows(rows):
    """Per configuration with error control: (solver, integrator, slope of log(error at T)
    against log(tolerance), points, [rows])."""
    out = []
    for s, integ, kd in configurations(rows):
        if kd != "tol":
            continue
        sel = [r for r in rows if r["solver"] == s and r["integrator"] == integ and kind(r) == "tol"]
        ok = [r for r in sel if r["status"] == "ok"]
        p, n = observed_order([float(r["tolerance"]) for r in ok], [r["error_max_final"] for r in ok])
        out.append((s, integ, p, n, sel))
    return out


def write_report(path, plan, rows, refs, meta):
    lines = [f"# Solver study: {meta['scene']}", ""]
    lines.append(f"Generated by `{meta['command']}` on {plan.nranks} MPI rank(s), PETSc {meta['petsc']}.")
    lines.append("")
    lines.append(f"- End time T = {float(plan.T):g} ({plan.end_source}); every run ends there.")
    lines.append(f"- Studied dt: {', '.join(s for _, s in plan.dts)}; solvers: {', '.join(plan.solvers)}; "
                 f"integrators: {', '.join(plan.integrators)}; repeats: {plan.repeats} (wall_s is the median).")
    if plan.reference == "ode":
        lines.append("- Reference (`-study_reference ode`), one for every integrator: the semi-discrete "
                     "model mu r'' + gamma r' + K(r) r = F integrated by scipy's DOP853 "
                     f"(petscdeform/reference.py) at rtol = atol/L = {ODE_TOLERANCE:g}.")
    else:
        lines.append(f"- Reference per integrator: the same scene at dt_ref = {plan.dt_ref_str} "
                     f"({plan.steps(plan.dt_ref)} steps) with `{REFERENCE_SOLVER}` "
                     "and tight tolerances.")
    if plan.tolerances:
        lines.append(f"- Tolerances (TS integrators with error control, `-ts_adapt_type basic -ts_rtol tol "
                     f"-ts_atol tol x L`, first step -dt {plan.dt_scene}): {', '.join(plan.tolerances)}. "
                     "Their errors are at T only.")
    for integ, ref in refs.items():
        wall = f", {ref['wall']:.3g} s" if ref["wall"] is not None else ""
        lines.append(f"  - {integ}: {ref['status']}{wall} ({ref['solver']})")
    lines.append(f"- Errors are compared at the {int(plan.T / plan.delta)} common output times "
                 f"t = k x {float(plan.delta):g} (k >= 1) and at T, relative to the rest shape's "
                 f"bounding-box diagonal L = {meta.get('L', float('nan')):.6g}. `error_max`: the largest "
                 "nodal distance over all those times; `error_rms`: the RMS over all nodes and times; "
                 "`*_final`: at T only (in results.csv).")
    lines.append("- wall_s: the time loop without setup, output and diagnostics (RunStats.wall_loop).")
    lines.append("")
    lines.append("![work-precision](work_precision.png)")
    lines.append("")
    lines.append("## Results")
    lines.append("")
    body = []
    for r in rows:
        body.append([r["solver"], r["integrator"], r["dt"], r["tolerance"] or "-", r["steps"], fmt(r["wall_s"]),
                     fmt(r["error_max"]), fmt(r["error_rms"]), r["linear_its"], r["newton_its"],
                     r["status"]])
    lines.append(md_table(["solver", "integrator", "dt", "tolerance", "steps", "wall_s", "error_max", "error_rms",
                           "linear_its", "newton_its", "status"], body))
    lines.append("")
    lines.append("## Observed order of convergence in dt")
    lines.append("")
    lines.append("Least-squares slope p of log(error) against log(dt) over the successful runs "
                 "(error ~ dt^p).")
    lines.append("")
    body = []
    for s, integ, res in order_rows(rows):
        body.append([s, integ] + [("n/a" if not math.isfinite(res[k][0]) else f"{res[k][0]:.2f}")
                                  for k in ("error_max", "error_rms", "error_max_final")]
                    + [res["error_max"][1]])
    lines.append(md_table(["solver", "integrator", "p (error_max)", "p (error_rms)", "p (final max)",
                           "points"], body))
    lines.append("")
    trows = tolerance_rows(rows)
    if trows:
        lines.append("## Error against the requested tolerance")
        lines.append("")
        lines.append("Runs with error control: accepted and rejected steps, the error at T, its ratio to "
                     "the tolerance, and the slope q of log(error) against log(tolerance) (1 means "
                     "proportional).")
        lines.append("")
        body = []
        for s, integ, q, n, sel in trows:
            for r in sel:
                e = r["error_max_final"]
                ratio = e / float(r["tolerance"]) if math.isfinite(e) else float("nan")
                body.append([s, integ, r["tolerance"], r["steps"], r["rejected"], fmt(r["wall_s"]), fmt(e),
                             fmt(ratio), "n/a" if not math.isfinite(q) else f"{q:.2f}", r["status"]])
        lines.append(md_table(["solver", "integrator", "tolerance", "steps", "rejected", "wall_s",
                               "error at T", "error / tolerance", "q", "status"], body))
        lines.append("")
    lines.append("## Fastest successful solver per dt")
    lines.append("")
    body = []
    for integ in plan.integrators:
        for dt, dt_str in plan.dts:
            sel = [r for r in rows if r["integrator"] == integ and r["dt"] == dt_str and r["status"] == "ok"
                   and kind(r) == "dt" and math.isfinite(r["wall_s"])]
            if not sel:
                body.append([integ, dt_str, "none", "", ""])
                continue
            sel.sort(key=lambda r: r["wall_s"])
            best = sel[0]
            others = ", ".join(f"{r['solver']} {r['wall_s'] / best['wall_s']:.2f}x" for r in sel[1:])
            body.append([integ, dt_str, best["solver"], fmt(best["wall_s"]), others])
    lines.append(md_table(["integrator", "dt", "fastest", "wall_s", "others (time / fastest)"], body))
    failed = [r for r in rows if r["status"] != "ok"]
    if failed:
        lines.append("")
        lines.append("## Failed runs")
        lines.append("")
        for r in failed:
            at = f"tolerance {r['tolerance']}" if kind(r) == "tol" else f"dt = {r['dt']}"
            lines.append(f"- {r['solver']} ({r['integrator']}, {at}): {r['status']}")
    lines.append("")
    with open(path, "w") as f:
        f.write("\n".join(lines))


GITIGNORE = "# the study's HDF5/XDMF run outputs: regenerated by petscdeform.study, not committed\n*\n!.gitignore\n"


# ---------------------------------------------------------------------------
# entry
# ---------------------------------------------------------------------------
def _fail(code, msg, rank=0):
    if rank == 0:
        sys.stderr.write(f"petscdeform.study: error: {one_line(msg)}\n")
        sys.stderr.flush()
    return code


def split_argv(argv):
    """(scene pairs, study dict, global-only pairs) from the expanded argv[1:]."""
    pairs = parse_tokens(argv[1:])
    study, scene, glob_ = {}, [], []
    for k, v in pairs:
        if k in STUDY_OPTIONS:
            study[k] = v
        elif k.startswith("study_"):
            raise StudyInputError(f"-{k}: unknown study option; accepted: "
                                  + ", ".join("-" + s for s in STUDY_OPTIONS))
        elif k.startswith(GLOBAL_PREFIXES):
            glob_.append((k, v))
        else:
            scene.append((k, v))
    return scene, study, glob_


def main(argv=None):
    from . import _petsc
    from .errors import OptionsFileError
    from .io.argv import expand_options_files
    argv = list(sys.argv if argv is None else argv)
    if any(a in ("-help", "--help", "-h") for a in argv[1:]):
        print(USAGE)
        return 0
    try:
        expanded = expand_options_files(argv)
    except (OptionsFileError, OSError, UnicodeDecodeError) as exc:
        return _fail(EXIT_INPUT, exc)
    try:
        PETSc = _petsc.init(expanded)
    except Exception as exc:
        return _fail(EXIT_INPUT, f"PETSc could not start with these options: {exc}")
    comm = PETSc.COMM_WORLD
    rank, nranks = comm.getRank(), comm.getSize()
    opts = PETSc.Options()
    try:
        scene, study_argv, _ = split_argv(expanded)
        # the study options, read from the options database and removed from it, so
        # that no case sees them (nor reports them as unused)
        study = {}
        for k in STUDY_OPTIONS:
            if opts.hasName(k):
                v = opts.getString(k, "")
                study[k] = None if v is None or str(v).strip() == "" else str(v).strip()
                opts.delValue(k)
        for k, v in study_argv.items():
            study.setdefault(k, v)
        # the scene's options go to each run through run_case's tokens
        for k, _ in scene:
            if opts.hasName(k):
                opts.delValue(k)
        plan = Plan(scene, study, nranks)
        if plan.reference == "ode":
            from .reference import check
            try:
                check(PETSc, plan.scene_tokens)
            except InputError as exc:
                raise StudyInputError("-study_reference: ode: " + one_line(exc)) from None
    except StudyInputError as exc:
        return _fail(EXIT_INPUT, exc, rank)
    try:
        from .app import run_case
    except ImportError:
        return _fail(1, "this petscdeform has no petscdeform.app.run_case (in-process runs)", rank)

    error = None
    if rank == 0:
        try:
            os.makedirs(os.path.join(plan.output, "runs"), exist_ok=True)
            gi = os.path.join(plan.output, "runs", ".gitignore")
            if not os.path.exists(gi):
                with open(gi, "w") as f:
                    f.write(GITIGNORE)
        except OSError as exc:
            error = f"-study_output: cannot create '{plan.output}/runs': {exc}; accepted: a writable directory"
    error = comm.tompi4py().bcast(error, root=0)
    if error:
        return _fail(EXIT_INPUT, error, rank)

    try:
        rows, per_time, refs = execute(PETSc, plan, run_case)
    except StudyInputError as exc:
        return _fail(EXIT_INPUT, exc, rank)

    code = 0
    if rank == 0:
        scene_files = [argv[i + 1] for i, a in enumerate(argv[:-1]) if a == "-options_file"]
        L = next((bbox_diagonal(r["data"][2]) for r in refs.values() if r["data"] is not None), float("nan"))
        meta = dict(scene=", ".join(scene_files) or "command-line scene",
                    command="mpiexec -n %d python -m petscdeform.study %s" % (nranks, " ".join(argv[1:])),
                    petsc=".".join(str(v) for v in PETSc.Sys.getVersion()), L=L)
        write_csv(os.path.join(plan.output, "results.csv"), rows)
        write_errors_by_time(os.path.join(plan.output, "errors_by_time.csv"), per_time)
        write_plot(os.path.join(plan.output, "work_precision.png"), rows,
                   f"{meta['scene']}: error vs wall time ({nranks} rank(s), T = {float(plan.T):g})")
        write_report(os.path.join(plan.output, "report.md"), plan, rows, refs, meta)
        bad = [f"{i}: {r['status']}" for i, r in refs.items() if r["status"] != "ok"]
        ok = sum(r["status"] == "ok" for r in rows)
        say(rank, f"[study] {ok}/{len(rows)} runs ok; wrote {plan.output}/results.csv, "
                  "work_precision.png, report.md")
        if bad:
            code = _fail(EXIT_FAILED, "reference run failed, so no errors were computed: " + "; ".join(bad))
    return comm.tompi4py().bcast(code, root=0)


if __name__ == "__main__":
    sys.exit(main())
