"""Accuracy you can ask for (issue 13): orders, error against tolerance, and
work-precision of the first-order schemes and the PETSc TS integrators, all
against ONE converged reference per scene that uses none of them
(petscdeform/reference.py: scipy DOP853 at rtol 1e-12 on the program's K(r) r).

    .venv/bin/python runs/solver_study/accuracy.py            # run the studies, then summarise
    .venv/bin/python runs/solver_study/accuracy.py --summary  # summarise the committed CSVs only
    .venv/bin/python runs/solver_study/accuracy.py --scenes hanging_sheet

Per scene two runs of `python -m petscdeform.study` (serial, -study_reference ode):
  <scene>/first: semi-implicit and implicit at dt = 0.03 / 2^k, k = 0..7 (first order
                 needs small steps to reach 1e-6);
  <scene>/ts:    the first-order schemes and the TS integrators at dt = 0.03 / 2^k,
                 k = 0..4 (TS: fixed steps, -ts_adapt_type none), and the TS ones with
                 error control at the tolerances TOLS (side by side in one process).
Then it writes accuracy.md (the tables between the AUTO markers) and
accuracy_work_precision.png (one panel per scene, every method side by side).

Errors are the largest nodal distance at the final time T divided by the rest
shape's bounding-box diagonal L (error_max_final of results.csv), for every row:
runs with error control have a frame at T only.  Times are RunStats.wall_loop,
the time loop without set-up and output, one run each (the machine is shared:
ratios below about 1.5 are not significant, runs/solver_study/report.md).
"""
import argparse
import math
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)

from petscdeform.study import observed_order, read_results  # noqa: E402

OUT = os.path.join(HERE, "accuracy")
REPORT = os.path.join(HERE, "accuracy.md")
PNG = os.path.join(HERE, "accuracy_work_precision.png")
SCENES = [("hanging_sheet", "hanging sheet (Fig. 1, 21 x 21, T = 3 s)"),
          ("cylinder", "welded cylinder, closed (Fig. 4, 32 x 11, T = 3 s)"),
          ("plate_small", "plate, beta = 12000 (Fig. 6, 11 x 11, T = 0.6 s)")]
FIRST = ["semi-implicit", "implicit"]
TS = ["ts-alpha2", "ts-bdf2", "ts-theta", "ts-cn", "ts-beuler"]
SECOND = ["ts-alpha2", "ts-bdf2", "ts-theta", "ts-cn"]
DT0 = 0.03
FIRST_K = 8          # dt = 0.03 / 2^k, k < FIRST_K
TS_K = 5
# the plate's bending modes (up to about 5e3 rad/s) are resolved only below dt ~ 2e-4:
# there the second-order methods at dt = 0.03 / 2^k, k = TS_K..FINE_K-1
FINE = ("plate_small",)
FINE_K = 9
TOLS = ["1e-3", "1e-4", "1e-5", "1e-6", "1e-7"]
SOLVER = "petsc_lu"  # a direct solve: the error is the integrator's
TARGETS = (1e-4, 1e-6)
# runs that completed wrong for a reason of their own, left out of the fits and the
# work-precision interpolation (and listed in the report with the reason)
EXCLUDE = {
    ("cylinder", "implicit", "0.000234375"):
        "the Newton integrator accepted its prediction R_t + dt V_t without an iteration in 8417 of "
        "the 12800 steps (4383 Newton iterations): its absolute test (an RMS correction below 1e-8 "
        "grid spacings) lets a force imbalance of up to mu x 1e-8 h/dt^2 through, so at small dt "
        "the forces are ignored; error 2.8e-2 instead of about 7e-6",
}


def dts(k):
    return ",".join(repr(DT0 / 2 ** i) for i in range(k))


def run_studies(scenes, parts=("first", "ts")):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    for s in scenes:
        opts = os.path.join(HERE, f"{s}.opts")
        for part, integ, extra in (("first", FIRST, ["-study_dt", dts(FIRST_K)]),
                                   ("fine", SECOND, ["-study_dt", ",".join(repr(DT0 / 2 ** i)
                                                                           for i in range(TS_K, FINE_K))])
                                   if s in FINE else (None, None, None),
                                   ("ts", FIRST + TS, ["-study_dt", dts(TS_K),
                                                       "-study_tolerances", ",".join(TOLS)])):
            if part is None or part not in parts:
                continue
            cmd = [sys.executable, "-m", "petscdeform.study", "-options_file", opts,
                   "-study_solvers", SOLVER, "-study_integrators", ",".join(integ), "-study_reference", "ode",
                   "-study_output", os.path.join(OUT, s, part)] + extra
            print("==", " ".join(os.path.relpath(c, ROOT) if c.startswith(ROOT) else c for c in cmd), flush=True)
            subprocess.run(cmd, cwd=ROOT, env=env, check=False)


# ------------------------------------------------------------------------------------------
# summary (no runs)
def load(scene):
    rows = _load(scene)
    for r in rows:
        r["excluded"] = EXCLUDE.get((scene, r["integrator"], r["dt"])) if not r["tolerance"] else None
    return rows


def _load(scene):
    """The rows of both parts; where both ran a method at the same dt (the first-order
    schemes at dt >= 0.03/16), the ts part's row, timed side by side with the TS runs."""
    rows = {}
    for part in ("first", "ts", "fine"):
        p = os.path.join(OUT, scene, part, "results.csv")
        if os.path.exists(p):
            for r in read_results(p):
                rows[(r["integrator"], r["dt"], r["tolerance"])] = r
    return list(rows.values())


def ok(r):
    e = r["error_max_final"]
    return r["status"] == "ok" and not r.get("excluded") and math.isfinite(e) and e > 0 and math.isfinite(r["wall_s"]) and r["wall_s"] > 0


def fixed(rows, integ):
    return sorted([r for r in rows if r["integrator"] == integ and not r["tolerance"]],
                  key=lambda r: -r["dt_value"])


def tolerance(rows, integ):
    return sorted([r for r in rows if r["integrator"] == integ and r["tolerance"]],
                  key=lambda r: -float(r["tolerance"]))


def order(sel):
    good = [r for r in sel if ok(r)]
    return observed_order([r["dt_value"] for r in good], [r["error_max_final"] for r in good])


def local_orders(sel):
    out = []
    for a, b in zip(sel, sel[1:]):
        if ok(a) and ok(b):
            out.append(math.log(a["error_max_final"] / b["error_max_final"]) / math.log(a["dt_value"] / b["dt_value"]))
        else:
            out.append(float("nan"))
    return out


def work(r):
    """Machine-independent cost: Newton iterations (one 3N factorisation and solve each) for
    the implicit integrators, steps (one N x N factorisation, 3 solves) for the semi-implicit."""
    n = int(r["newton_its"]) if str(r["newton_its"]).isdigit() else 0
    return float(n if n > 0 else int(r["steps"]))


def cost_at(sel, target, key=lambda r: r["wall_s"]):
    """(cost at error `target`, how): log-log interpolation between the two runs that
    bracket it; outside the measured range the nearest two runs' line ('extrapolated'),
    or None.  sel: one method's rows; key: the cost of a run (default its wall time)."""
    pts = sorted([(r["error_max_final"], key(r)) for r in sel if ok(r)], reverse=True)
    if len(pts) < 2:
        return None, ""
    for (e0, w0), (e1, w1) in zip(pts, pts[1:]):
        if e1 <= target <= e0 and e0 > e1:
            x = math.log(target / e0) / math.log(e1 / e0)
            return math.exp(math.log(w0) + x * math.log(w1 / w0)), "interpolated"
    # extrapolate at most one decade beyond the measured errors, and only along a line on
    # which the cost grows as the error falls (else the data say nothing about it)
    if target < pts[-1][0]:
        (e0, w0), (e1, w1) = pts[-2], pts[-1]
        if target < pts[-1][0] / 10:
            return None, ""
    else:
        # every run is already below the target: the cheapest one bounds the cost
        return min(w for _, w in pts), "bound"
    if not (e0 > e1 and w1 > w0):
        return None, ""
    x = math.log(target / e0) / math.log(e1 / e0)
    return math.exp(math.log(w0) + x * math.log(w1 / w0)), "extrapolated"


def f3(x):
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.3g}"


def f2(x):
    return "n/a" if x is None or not math.isfinite(x) else f"{x:.2f}"


def table(header, body):
    out = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return out + ["| " + " | ".join(str(c) for c in row) + " |" for row in body]


def methods(rows):
    """(label, rows) of every method: fixed-dt lines and error-control lines."""
    out = []
    for integ in FIRST + TS:
        f = fixed(rows, integ)
        if f:
            out.append((f"{integ} (fixed dt)", f))
        t = tolerance(rows, integ)
        if t:
            out.append((f"{integ} (error control)", t))
    return out


def per_solve_ms():
    """{(scene, integrator): ms per solve} from accuracy_timing.csv (side by side)."""
    p = os.path.join(HERE, "accuracy_timing.csv")
    out = {}
    if os.path.exists(p):
        import csv
        with open(p, newline="") as f:
            for r in csv.DictReader(f):
                out[(r["scene"], r["integrator"])] = float(r["ms_per_step_median"]) / float(r["newton_its_per_step"])
    return out


def summary(scenes):
    lines = []
    ms = per_solve_ms()
    all_rows = {s: load(s) for s, _ in scenes}
    # -- orders
    lines.append("### Observed order in dt (error at T against the reference)")
    lines.append("")
    lines.append("p: least-squares slope of log(error) on log(dt) over all the fixed-dt runs; "
                 "local: between consecutive dt (0.03, 0.015, ...).")
    lines.append("")
    body = []
    for s, title in scenes:
        rows = all_rows[s]
        for integ in FIRST + TS:
            sel = fixed(rows, integ)
            if not sel:
                continue
            p, n = order(sel)
            p3, _ = order([r for r in sel if ok(r)][-3:])
            errs = ", ".join(f3(r["error_max_final"]) + ("*" if r.get("excluded") else "")
                             if r["status"] == "ok" else "fail" for r in sel)
            body.append([s, integ, f2(p), f2(p3), n, ", ".join(f2(x) for x in local_orders(sel)), errs])
    lines += table(["scene", "integrator", "p", "p (3 smallest dt)", "runs", "local orders",
                    "errors at T (dt = 0.03 / 2^k)"], body)
    lines.append("")
    for (s, integ, dt), why in EXCLUDE.items():
        lines.append(f"\\* left out of the fits: {s}, {integ} at dt = {dt}: {why}.")
        lines.append("")
    # -- tolerances
    lines.append("### Error against the requested tolerance (error control, -ts_adapt_type basic)")
    lines.append("")
    lines.append("-ts_rtol tol, -ts_atol tol x L, first step 0.03. q: slope of log(error) on log(tol); "
                 "s: slope of log(steps) on log(1/tol) (1/order for an ideal controller).")
    lines.append("")
    body = []
    for s, _ in scenes:
        rows = all_rows[s]
        for integ in TS:
            sel = tolerance(rows, integ)
            if not sel:
                continue
            good = [r for r in sel if ok(r)]
            q, _ = observed_order([float(r["tolerance"]) for r in good], [r["error_max_final"] for r in good])
            st = [(float(r["tolerance"]), float(r["steps"])) for r in good if str(r["steps"]).isdigit()]
            sl, _ = observed_order([1 / t for t, _ in st], [n for _, n in st])
            ratios = ", ".join((f3(r["error_max_final"] / float(r["tolerance"])) if ok(r) else "fail")
                               for r in sel)
            steps = ", ".join(f"{r['steps']}/{r['rejected']}" for r in sel)
            body.append([s, integ, f2(q), f2(sl), ratios, steps])
    lines += table(["scene", "integrator", "q", "s", f"error / tol (tol = {', '.join(TOLS)})",
                    "accepted/rejected steps"], body)
    lines.append("")
    # -- cost at target errors
    lines.append("### Cost at a given error (wall time of the time loop, s)")
    lines.append("")
    lines.append("Log-log interpolation between the two runs that bracket the error; `(x)`: extrapolated "
                 "from the two nearest runs (at most one decade, only where the cost grows as the error "
                 "falls; else n/a); `<=`: every run of the method is below that error, the cheapest bounds the cost. The ratio is to the fastest method at that error (among "
                 "the interpolated ones). `solves`: the machine-independent cost, Newton iterations (one "
                 "factorisation and solve of the 3N Jacobian each) for implicit, TS; steps (one N x N "
                 "factorisation, 3 solves) for semi-implicit.")
    lines.append("")
    for s, title in scenes:
        rows = all_rows[s]
        body = []
        res = {}
        for label, sel in methods(rows):
            res[label] = [cost_at(sel, e) for e in TARGETS]
        wres = {label: [cost_at(sel, e, work) for e in TARGETS] for label, sel in methods(rows)}
        best = []
        for i in range(len(TARGETS)):
            vals = [(v[i][0], k) for k, v in res.items() if v[i][0] is not None
                    and v[i][1] in ("interpolated", "bound")]
            best.append(min(vals) if vals else (None, ""))
        for label, v in res.items():
            cells = []
            for i, (w, how) in enumerate(v):
                if w is None:
                    cells.append("n/a")
                    continue
                ratio = f" ({w / best[i][0]:.1f}x)" if best[i][0] else ""
                cells.append(("<= " if how == "bound" else "") + f"{w:.3g}{ratio}"
                             + (" (x)" if how == "extrapolated" else ""))
            body.append([label] + cells)
        for label in res:
            cells = []
            for w, how in wres[label]:
                cells.append("n/a" if w is None else ("<= " if how == "bound" else "") + f"{w:.3g}"
                             + (" (x)" if how == "extrapolated" else ""))
            body[[b[0] for b in body].index(label)] += cells
        # the time from the side-by-side cost of one solve (accuracy_timing.py)
        est = {}
        for label in res:
            integ = label.split(" ")[0]
            est[label] = [(w * ms[(s, integ)] / 1e3 if w is not None and (s, integ) in ms else None, how)
                          for w, how in wres[label]]
        ebest = []
        for i in range(len(TARGETS)):
            vals = [(v[i][0], k) for k, v in est.items() if v[i][0] is not None
                    and v[i][1] in ("interpolated", "bound")]
            ebest.append(min(vals) if vals else (None, ""))
        for label in res:
            cells = []
            for i, (t, how) in enumerate(est[label]):
                if t is None:
                    cells.append("n/a")
                    continue
                ratio = f" ({t / ebest[i][0]:.1f}x)" if ebest[i][0] else ""
                cells.append(("<= " if how == "bound" else "") + f"{t:.3g}{ratio}"
                             + (" (x)" if how == "extrapolated" else ""))
            body[[b[0] for b in body].index(label)] += cells
        lines.append(f"**{title}**: fastest at 1e-4: {ebest[0][1] or 'n/a'}; at 1e-6: {ebest[1][1] or 'n/a'} "
                     "(from the side-by-side cost per solve; in the studies' own wall times: "
                     f"{best[0][1] or 'n/a'}, {best[1][1] or 'n/a'}).")
        lines.append("")
        lines += table(["method"] + [f"study wall s at {e:g}" for e in TARGETS]
                       + [f"solves at {e:g}" for e in TARGETS]
                       + [f"time at {e:g} = solves x ms/solve" for e in TARGETS], body)
        lines.append("")
    if ms:
        lines.append("ms per solve (accuracy_timing.csv, medians of interleaved rounds): "
                     + "; ".join(f"{s} {i} {v:.3g}" for (s, i), v in ms.items()) + ".")
        lines.append("")
    plot(scenes, all_rows, ms)
    return lines


def plot(scenes, all_rows, ms):
    """Error at T against time; the time of a run is its solves x the side-by-side cost of
    one solve (accuracy_timing.csv) where known, else its own wall time."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(1, len(scenes), figsize=(6 * len(scenes), 5.5), squeeze=False)
    colours = {m: plt.get_cmap("tab10")(i) for i, m in enumerate(FIRST + TS)}
    for ax, (s, title) in zip(axes[0], scenes):
        for label, sel in methods(all_rows[s]):
            integ = label.split(" ")[0]
            per = ms.get((s, integ))
            pts = [(work(r) * per / 1e3 if per else r["wall_s"], r["error_max_final"]) for r in sel if ok(r)]
            if not pts:
                continue
            ctl = "error control" in label
            ax.loglog([p[0] for p in pts], [p[1] for p in pts], ":" if ctl else "-",
                      marker="x" if ctl else "o", ms=4, color=colours[integ], label=label)
        for e in TARGETS:
            ax.axhline(e, color="0.6", lw=0.8)
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("time [s] = solves x ms per solve (side by side)" if ms else
                      "wall time of the time loop [s]")
        ax.set_ylabel("max nodal error at T / L")
        ax.grid(True, which="both", alpha=0.3)
    axes[0][-1].legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    fig.savefig(PNG, dpi=100)
    plt.close(fig)


def write_report(lines):
    begin, end = "<!-- AUTO:tables BEGIN -->", "<!-- AUTO:tables END -->"
    block = "\n".join([begin, "_Generated by `runs/solver_study/accuracy.py --summary`._", ""] + lines + [end])
    if os.path.exists(REPORT):
        text = open(REPORT).read()
        if begin in text and end in text:
            text = text[:text.index(begin)] + block + text[text.index(end) + len(end):]
        else:
            text += "\n" + block + "\n"
    else:
        text = "# Accuracy: orders, tolerances and work-precision (issue 13)\n\n" + block + "\n"
    with open(REPORT, "w") as f:
        f.write(text)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--summary", action="store_true", help="only summarise the committed CSVs")
    ap.add_argument("--scenes", nargs="*", default=[s for s, _ in SCENES])
    ap.add_argument("--parts", nargs="*", default=["first", "ts", "fine"],
                    help="first (semi-implicit, implicit), ts, fine (the plate's small dt)")
    a = ap.parse_args()
    if not a.summary:
        run_studies(a.scenes, a.parts)
    lines = summary(SCENES)
    write_report(lines)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
