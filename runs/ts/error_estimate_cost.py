"""What -ts_error_estimate costs and how close it is, on the hanging sheet of the
solver study (runs/solver_study/hanging_sheet.opts: the Figure 1 sheet, 21 x 21,
W = 200, T = 3 s), side by side in one process, alternating, REPEATS times each.

    .venv/bin/python runs/ts/error_estimate_cost.py [--types alpha2 cn] [--tols 1e-3 1e-4]

For each method and tolerance (-ts_rtol tol, -ts_atol tol x W) it runs without the
estimate, with a tighter companion (-ts_error_estimate_ratio 0.1) and with a looser one
(10), and prints the main run's steps, the companion's, the median loop time
(RunStats.wall_loop) and its ratio to the run without the estimate, the estimate and
the true global error against the DOP853 reference of petscdeform/reference.py (rtol
1e-12), both as the largest node distance over the rest shape's diagonal L.
"""
import argparse
import os
import statistics
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
os.chdir(ROOT)
from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])
from petscdeform.app import run_case  # noqa: E402
from petscdeform.io.results import load  # noqa: E402
from petscdeform.reference import solve  # noqa: E402

SCENE = ["-options_file", "runs/solver_study/hanging_sheet.opts"]
W, T = 200.0, 3.0
TYPES = {"alpha2": ["-ts_type", "alpha2"], "cn": ["-ts_type", "cn"], "bdf2": ["-ts_type", "bdf"]}
REPEATS = 2


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--types", nargs="*", default=["alpha2", "cn"])
    ap.add_argument("--tols", nargs="*", default=["1e-3", "1e-4"])
    a = ap.parse_args()
    ref = solve(PETSc, SCENE, [T], cache=os.path.join(tempfile.gettempdir(), "petscdeform_ref_cache"))
    L = ref.L
    out = tempfile.mkdtemp(prefix="estimate_cost_")
    print(f"reference: DOP853, {ref.nfev} right-hand sides; L = {L:.4g}")
    print(f"{'method':7s} {'tol':>6s} {'companion':>10s} {'steps':>6s} {'comp.':>6s} {'loop s':>7s} {'x off':>6s} "
          f"{'estimate':>9s} {'true':>9s} {'est/true':>8s}")
    for name in a.types:
        for tol in a.tols:
            cases = {"off": [], "0.1": ["-ts_error_estimate", "-ts_error_estimate_ratio", "0.1"],
                     "10": ["-ts_error_estimate", "-ts_error_estimate_ratio", "10"]}
            walls = {k: [] for k in cases}
            res = {}
            for _ in range(REPEATS):
                for k, extra in cases.items():
                    h5 = os.path.join(out, f"{name}_{tol}_{k}.h5")
                    toks = SCENE + ["-integrator", "ts", "-ts_rtol", tol, "-ts_atol", repr(float(tol) * W),
                                    "-ts_global_tol", "1", "-output_every", "10", "-quiet"] + TYPES[name] + extra
                    if not extra:
                        toks.remove("-ts_global_tol"), toks.remove("1")
                    st = run_case(PETSc, toks, output=h5)
                    assert st.status == "ok", st.status
                    walls[k].append(st.wall_loop)
                    r = load(h5)
                    true = float(np.linalg.norm(r.position[-1] - ref.position[-1], axis=-1).max()) / L
                    comp = r.attrs.get("error_estimate_companion_steps", "")
                    res[k] = (st.steps, comp, st.error_estimate, true)
            base = statistics.median(walls["off"])
            for k in cases:
                steps, comp, est, true = res[k]
                w = statistics.median(walls[k])
                e = f"{est:9.3g}" if est is not None else f"{'':9s}"
                q = f"{est / true:8.2f}" if est is not None else f"{'':8s}"
                print(f"{name:7s} {tol:>6s} {k:>10s} {steps:6d} {str(comp):>6s} {w:7.2f} {w / base:6.2f} {e} "
                      f"{true:9.3g} {q}", flush=True)


if __name__ == "__main__":
    main()
