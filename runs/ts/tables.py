"""The tables of runs/ts/README.md (issue 13 items 2 and 3) from the committed studies.

    .venv/bin/python runs/ts/tables.py          # print them (no runs)

The studies (commands in runs/ts/README.md) are `python -m petscdeform.study
-study_reference ode` runs: the errors are at T against DOP853 at 1e-12, relative
to the rest shape's diagonal L; error control runs at -ts_rtol tol -ts_atol tol x L.
"""
import math
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(os.path.dirname(HERE)))
from petscdeform.study import observed_order, read_results  # noqa: E402

ORDER = ("ts-alpha2", "ts-theta", "ts-cn", "ts-bdf2")
TOLERANCE = ("ts-alpha2", "ts-cn", "ts-bdf2", "ts-bdf2-step", "ts-beuler", "ts-beuler-step")
STUDIES = {"hanging sheet, small (sheet_small.opts)": ["sheet_tolerance/low", "sheet_tolerance/high"],
           "welded cylinder, closed (runs/solver_study/cylinder.opts)": ["cylinder_tolerance", "cylinder_tolerance_2nd"],
           "beta plate (plate_beta1200.opts)": ["plate_beta1200/tolerance"]}


def rows(parts):
    out = []
    for p in parts:
        f = os.path.join(HERE, p, "results.csv")
        if os.path.exists(f):
            out += [r for r in read_results(f) if r["status"] == "ok"]
    return out


def slope(x, y):
    """least-squares slope of log y on log x"""
    return observed_order(x, y)[0]


def order_table():
    rs = rows(["plate_beta1200/fixed"])
    dts = sorted({r["dt_value"] for r in rs}, reverse=True)
    print("| method | " + " | ".join(f"dt {d:g}" for d in dts) + " | local orders | p (3 smallest dt) |")
    print("|---" * (len(dts) + 3) + "|")
    for m in ORDER:
        sel = sorted([r for r in rs if r["integrator"] == m and not r["tolerance"]], key=lambda r: -r["dt_value"])
        e = [r["error_max_final"] for r in sel]
        loc = [math.log2(a / b) for a, b in zip(e, e[1:])]
        p3 = slope([r["dt_value"] for r in sel[-3:]], e[-3:])
        print(f"| {m[3:]} | " + " | ".join(f"{x:.3g}" for x in e) + " | " + ", ".join(f"{x:.2f}" for x in loc)
              + f" | {p3:.2f} |")


def tolerance_tables():
    for scene, parts in STUDIES.items():
        rs = rows(parts)
        print(f"\n**{scene}**\n")
        print("| method | q | s (1/p) | tol: steps, error, error/tol |")
        print("|---|---|---|---|")
        for m in TOLERANCE:
            sel = sorted([r for r in rs if r["integrator"] == m and r["tolerance"]], key=lambda r: -float(r["tolerance"]))
            if not sel:
                continue
            tol = [float(r["tolerance"]) for r in sel]
            err = [r["error_max_final"] for r in sel]
            steps = [int(r["steps"]) for r in sel]
            p = 1 if "beuler" in m else 2
            q, s = slope(tol, err), -slope(tol, steps)
            cells = "; ".join(f"{t:g}: {n}, {e:.2g}, **{e / t:.2g}**" for t, n, e in zip(tol, steps, err))
            print(f"| {m[3:]} | {q:.2f} | {s:.2f} ({1 / p:.2g}) | {cells} |")


if __name__ == "__main__":
    print("Observed orders on the beta plate (fixed dt, error at T = 0.3 / L)\n")
    order_table()
    print("\nError against the tolerance (q: slope of log error on log tol; s: of log steps on log 1/tol)")
    tolerance_tables()
