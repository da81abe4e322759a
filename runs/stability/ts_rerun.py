"""The stiff cases of this study rerun with the PETSc TS integrators and error
control (issue 13, item 5).

    .venv/bin/python runs/stability/ts_rerun.py            # serial; writes ts_rerun.csv, ts_rerun.md
    .venv/bin/python runs/stability/ts_rerun.py --cases eta_300
    .venv/bin/python runs/stability/radau_reference.py --case xi_1e3 --tols 1e-8 1e-10
    .venv/bin/python runs/stability/ts_rerun.py --cases xi_1e3 --ref-method Radau-sparse --ref-tols 1e-10 1e-8

Each invocation merges its rows into ts_rerun.csv (a row per case, type and tolerance:
a rerun replaces it, the other rows stay) and regenerates ts_rerun.md from the csv.

The cases are those of study.py (CASES) that completed wrong with -adapt
(report.md): eta 300, xi 1000, gravity 1e4, and eta 3000 (wrong at -dt_min
dt/1024).  Each is run with -integrator ts, -ts_adapt_type basic, -ts_rtol tol,
-ts_atol tol x W (W the sheet's size), for every TS type of TYPES and every
tolerance of TOLS, from the case's dt, with -ts_adapt_dt_min dt/DT_MIN_DIV.

Each case is compared with a converged reference of the same semi-discrete model
that no integrator of petscdeform computes (petscdeform/reference.py: scipy's
DOP853 at rtol = atol/W = 1e-12; --ref-method Radau for a stiff case that DOP853
cannot afford), at the final time; the reference is checked against the same at
1e-10 (--ref-tols; ref_check: their distance).  Distances, relative to W:
  node: the largest nodal distance; rms: the root mean square over the nodes.
A run is
  right      if it completed and its node distance at T is at most RIGHT x tol
             (the tolerance is a local one: RIGHT = 10 allows for its accumulation),
  stopped    if it stopped with a message (exit 3 from the command line),
  WRONG      if it completed farther away than that.

With --estimate (the default) every run has -ts_error_estimate (the global error
estimated by a companion run at -ts_rtol x --estimate-ratio, synchronised every
--output-every accepted steps) and -ts_global_tol RIGHT x tol x W / L (L = W sqrt 2
the sheet's diagonal, the estimate's scale): the same criterion as the verdict, so
a run must end right or stop.  `estimate` is the last estimate / W, `est_over_node`
its ratio to the true node distance (a completed run with a reference).
--t-final T shortens a case (its reference too).
"""
import argparse
import csv
import math
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)
os.chdir(ROOT)

from study import CASES  # noqa: E402

NAMES = ("eta_300", "xi_1e3", "gravity_1e4", "eta_3000")
TYPES = {
    "alpha2": ["-ts_type", "alpha2"],
    "bdf2": ["-ts_type", "bdf", "-ts_bdf_order", "2"],
    "cn": ["-ts_type", "theta", "-ts_theta_theta", "0.5", "-ts_theta_endpoint"],
    "beuler": ["-ts_type", "beuler"],
}
TOLS = ("1e-3", "1e-4")
DT_MIN_DIV = 1e6
RIGHT = 10.0
OUT = os.path.join(HERE, "out")
CSV = os.path.join(HERE, "ts_rerun.csv")
MD = os.path.join(HERE, "ts_rerun.md")
COLUMNS = ["case", "ts_type", "tol", "outcome", "reason", "steps", "rejected", "t", "wall_s",
           "node", "rms", "node_over_tol", "verdict", "ref_nfev", "ref_wall_s", "ref_check",
           "ref_method", "estimate", "est_over_node", "companion_steps", "estimate_ratio", "t_final"]
ESTIMATE = dict(on=True, ratio=None, every=100)


MAX_NFEV = 400_000        # a few minutes of right-hand sides on 21 x 21


def reference(PETSc, case, method="DOP853", tols=(1e-12, 1e-10)):
    """(Reference at T at tols[0], its distance to the one at tols[1] / W), or (None, why)."""
    from petscdeform.reference import solve
    T = case.t_final
    toks = case.tokens()
    if method == "Radau-sparse":              # computed by radau_reference.py, read back here
        from types import SimpleNamespace
        from radau_reference import path
        if not all(os.path.exists(path(case, t)) for t in tols):
            return None, f"no Radau-sparse reference: run radau_reference.py --case {case.name} --tols ..."
        a, b = (np.load(path(case, t)) for t in tols)
        ref = SimpleNamespace(position=a["position"][None], nfev=int(a["nfev"]), wall_s=float(a["wall_s"]))
        return ref, float(np.linalg.norm(a["position"] - b["position"], axis=-1).max()) / case.size
    try:
        a = solve(PETSc, toks, [T], rtol=tols[0], atol=tols[0], method=method, cache=OUT, max_nfev=MAX_NFEV)
        b = solve(PETSc, toks, [T], rtol=tols[1], atol=tols[1], method=method, cache=OUT, max_nfev=MAX_NFEV)
    except RuntimeError as exc:
        return None, str(exc)
    check = float(np.linalg.norm(a.position[-1] - b.position[-1], axis=-1).max()) / case.size
    return a, check


def run(PETSc, case, ts_type, tol):
    from petscdeform.app import run_case
    from petscdeform.errors import InputError
    from petscdeform.io.results import load
    out = os.path.join(OUT, f"{case.name}__ts_{ts_type}__tol{tol}.h5")
    toks = case.tokens() + ["-integrator", "ts"] + TYPES[ts_type] + [
        "-ts_adapt_type", "basic", "-ts_rtol", tol, "-ts_atol", repr(float(tol) * case.size),
        "-ts_adapt_dt_min", repr(case.dt / DT_MIN_DIV), "-output_every", "1000000000", "-quiet"]
    if ESTIMATE["on"]:
        toks += ["-ts_error_estimate", "-ts_global_tol", repr(RIGHT * float(tol) / math.sqrt(2.0)),
                 "-output_every", str(ESTIMATE["every"])]
        if ESTIMATE["ratio"] is not None:
            toks += ["-ts_error_estimate_ratio", repr(ESTIMATE["ratio"])]
    t0 = time.monotonic()
    try:
        stats = run_case(PETSc, toks, output=out)
    except InputError as exc:
        return dict(outcome="error", reason=str(exc), wall_s=time.monotonic() - t0), None
    wall = time.monotonic() - t0
    row = dict(outcome="completed" if stats.status == "ok" else "stopped",
               reason="" if stats.status == "ok" else stats.status.replace("failed: ", ""),
               steps=stats.steps, rejected=getattr(stats, "rejected_steps", ""), t=stats.t,
               wall_s=stats.wall_loop if stats.status == "ok" else wall, t_final=case.t_final)
    if stats.error_estimate is not None:
        import h5py
        with h5py.File(out, "r") as f:
            row.update(estimate=stats.error_estimate * math.sqrt(2.0),          # / W
                       companion_steps=int(f.attrs.get("error_estimate_companion_steps", -1)),
                       estimate_ratio=float(f.attrs.get("error_estimate_ratio", float("nan"))))
    final = None
    if stats.status == "ok":
        r = load(out)
        if abs(r.time[-1] - case.t_final) <= 1e-9 * case.t_final:
            final = r.position[-1]
        else:
            row["outcome"] = "completed?"
            row["reason"] = f"last frame at t = {r.time[-1]:.10g}, not {case.t_final:g}"
    return row, final


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--cases", nargs="*", default=list(NAMES))
    ap.add_argument("--types", nargs="*", default=list(TYPES))
    ap.add_argument("--tols", nargs="*", default=list(TOLS))
    ap.add_argument("--ref-method", default="DOP853",
                    help="the reference's solve_ivp method (DOP853, Radau, RK45), or Radau-sparse: "
                         "read radau_reference.py's results")
    ap.add_argument("--ref-tols", nargs=2, type=float, default=[1e-12, 1e-10], metavar=("TIGHT", "CHECK"),
                    help="the reference's rtol = atol/W, and that of the one it is checked against")
    ap.add_argument("--no-estimate", action="store_true", help="without -ts_error_estimate (as before)")
    ap.add_argument("--estimate-ratio", type=float, default=None,
                    help="-ts_error_estimate_ratio (default: the program's)")
    ap.add_argument("--output-every", type=int, default=100, help="with the estimate: its synchronisation")
    ap.add_argument("--t-final", type=float, default=None, help="shorten the cases to this final time")
    a = ap.parse_args()
    ESTIMATE.update(on=not a.no_estimate, ratio=a.estimate_ratio, every=a.output_every)
    from petscdeform import _petsc
    PETSc = _petsc.init([sys.argv[0]])
    os.makedirs(OUT, exist_ok=True)
    by = {c.name: c for c in CASES}
    rows = []
    for name in a.cases:
        finals = {}
        case = by[name]
        if a.t_final is not None:
            import dataclasses
            case = dataclasses.replace(case, steps=int(round(a.t_final / case.dt)))
        t0 = time.monotonic()
        ref, check = reference(PETSc, case, a.ref_method, a.ref_tols)
        if ref is None:
            print(f"[reference] {name}: none: {check}", flush=True)
        else:
            print(f"[reference] {name}: T = {case.t_final:g}, {ref.nfev} evaluations, "
                  f"{time.monotonic() - t0:.1f} s, 1e-12 vs 1e-10: {check:.2e} W", flush=True)
        for ts_type in a.types:
            for tol in a.tols:
                row, final = run(PETSc, case, ts_type, tol)
                row.update(case=name, ts_type=ts_type, tol=tol, ref_nfev=ref.nfev if ref else "",
                           ref_wall_s=ref.wall_s if ref else "", ref_check=check,
                           ref_method=f"{a.ref_method} {a.ref_tols[0]:g} vs {a.ref_tols[1]:g}")
                if final is not None and ref is None:
                    row["verdict"] = "no reference"
                    finals[(ts_type, tol)] = final
                elif final is not None:
                    d = np.linalg.norm(final - ref.position[-1], axis=-1)
                    row["node"] = float(d.max()) / case.size
                    row["rms"] = float(np.sqrt(np.mean(d * d))) / case.size
                    row["node_over_tol"] = row["node"] / float(tol)
                    row["verdict"] = "right" if row["node"] <= RIGHT * float(tol) else "WRONG"
                    if row.get("estimate") not in (None, ""):
                        row["est_over_node"] = row["estimate"] / row["node"] if row["node"] > 0 else float("nan")
                else:
                    row["verdict"] = "stopped" if row["outcome"] == "stopped" else row["outcome"]
                rows.append(row)
                if row["verdict"] != "no reference":
                    write([row])          # as we go: a long case does not hold back the others
                if row["verdict"] == "no reference":
                    row["reason"] = ("no converged reference; distances to the run of the same type at the "
                                     "smallest tolerance")
                print(f"  {name:12s} {ts_type:7s} tol={tol:5s} {row['verdict']:8s} steps={row.get('steps', '')} "
                      f"rejected={row.get('rejected', '')} wall={row.get('wall_s', float('nan')):.2f}s "
                      f"node={row.get('node', float('nan')):.2e} {row.get('reason', '')[:120]}", flush=True)
        # without a reference: each run against the same type at the smallest tolerance
        for r in rows:
            if r["case"] == name and r["verdict"] == "no reference":
                tight = finals.get((r["ts_type"], min(a.tols, key=float)))
                mine = finals[(r["ts_type"], r["tol"])]
                if tight is not None and mine is not tight:
                    d = np.linalg.norm(mine - tight, axis=-1)
                    r["node"] = float(d.max()) / case.size
                    r["rms"] = float(np.sqrt(np.mean(d * d))) / case.size
    write(rows)


def fmt(v):
    if isinstance(v, float):
        return "" if not math.isfinite(v) else f"{v:.4g}"
    return "" if v is None else str(v)


def write(rows):
    import fcntl
    with open(CSV + ".lock", "w") as lock:       # several invocations may run at once
        fcntl.flock(lock, fcntl.LOCK_EX)
        _write(rows)


def _write(rows):
    old = []
    if os.path.exists(CSV):
        with open(CSV, newline="") as f:
            old = list(csv.DictReader(f))
    keys = {(r["case"], r["ts_type"], r["tol"]) for r in rows}
    merged = [r for r in old if (r["case"], r["ts_type"], r["tol"]) not in keys] + \
             [{k: fmt(r.get(k)) for k in COLUMNS} for r in rows]
    order = {n: i for i, n in enumerate(NAMES)}
    merged.sort(key=lambda r: (order.get(r["case"], 99), list(TYPES).index(r["ts_type"])
                               if r["ts_type"] in TYPES else 99, -float(r["tol"])))
    with open(CSV, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        w.writerows(merged)
    lines = ["# The stiff cases with -integrator ts and error control", "",
             "_Generated by `runs/stability/ts_rerun.py` (see its docstring); the prose is in report.md._", "",
             "`estimate`: -ts_error_estimate's last estimate / W (empty: a run without it); `companion`: "
             "the companion's steps at -ts_rtol x `ratio`; T: the case's final time.", "",
             "| case | T | ts_type | tol | verdict | steps | rejected | wall s | node / W at T | node / tol | "
             "rms / W | estimate | estimate / node | companion (ratio) | reason |", "|" + "---|" * 15]
    for r in merged:
        comp = f"{r.get('companion_steps') or ''} ({r.get('estimate_ratio') or ''})" if r.get("estimate") else ""
        lines.append(f"| `{r['case']}` | {r.get('t_final') or ''} | {r['ts_type']} | {r['tol']} | {r['verdict']} | "
                     f"{r['steps']} | {r['rejected']} | {r['wall_s']} | {r['node']} | {r['node_over_tol']} | "
                     f"{r['rms']} | {r.get('estimate') or ''} | {r.get('est_over_node') or ''} | {comp} | "
                     f"{r['reason'][:220]} |")
    refs = {}
    for r in merged:
        refs.setdefault(r["case"], (r["ref_nfev"], r["ref_wall_s"], r["ref_check"],
                                    r.get("ref_method") or "DOP853 1e-12 vs 1e-10"))
    lines += ["", "References (method, rtol = atol/W, and that of the one it is checked against; `check`: their "
              "distance at T, / W):", ""]
    for k, (n, w, c, m) in refs.items():
        lines.append(f"- `{k}`: {m}: {n} right-hand sides, {w} s, check {c}")
    with open(MD, "w") as f:
        f.write("\n".join(lines) + "\n")


if __name__ == "__main__":
    main()
