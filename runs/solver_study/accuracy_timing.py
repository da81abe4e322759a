"""The cost per step of every method, measured side by side (issue 13's work-precision
answer; accuracy.md explains why).

    .venv/bin/python runs/solver_study/accuracy_timing.py [--repeats 5] [--steps 100]

The accuracy studies (accuracy.py) ran for an hour on a machine shared with other
jobs whose load changed by 3x, so their wall times are not comparable between
methods run minutes apart.  This script measures what the ranking needs, in one
process and interleaved: for each scene of accuracy.py and each method (the
semi-implicit and implicit integrators, the TS types at fixed dt), `--steps` steps
at dt = 0.03 / 8, `--repeats` rounds over all methods; the median of
RunStats.wall_loop / steps is the time per step.  It writes accuracy_timing.csv;
accuracy.py --summary multiplies these by the number of steps each method needs
for an error of 1e-4 and 1e-6 (interpolated in its own fixed-dt runs).
"""
import argparse
import csv
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
os.chdir(ROOT)

from accuracy import FIRST, SCENES, SOLVER, TS  # noqa: E402
from petscdeform.study import integrator_tokens, TS_INTEGRATORS  # noqa: E402

CSV = os.path.join(HERE, "accuracy_timing.csv")
DT = 0.03 / 8


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--steps", type=int, default=100)
    a = ap.parse_args()
    from petscdeform import _petsc
    PETSc = _petsc.init([sys.argv[0]])
    from petscdeform.app import run_case
    out = os.path.join(HERE, "accuracy", "timing.h5")
    os.makedirs(os.path.dirname(out), exist_ok=True)
    times = {}
    for rep in range(a.repeats):
        for scene, _ in SCENES:
            for m in FIRST + TS:
                toks = (["-options_file", os.path.join(HERE, f"{scene}.opts"), "-solver", SOLVER]
                        + integrator_tokens(m) + (["-ts_adapt_type", "none"] if m in TS_INTEGRATORS else [])
                        + ["-dt", repr(DT), "-steps", str(a.steps), "-output_every", str(a.steps), "-quiet"])
                st = run_case(PETSc, toks, output=out)
                if st.status != "ok":
                    print(f"{scene} {m}: {st.status}", flush=True)
                    continue
                times.setdefault((scene, m), []).append((st.wall_loop / st.steps,
                                                         st.newton_its / st.steps if st.newton_its else 1.0))
                print(f"round {rep}: {scene:14s} {m:14s} {1e3 * st.wall_loop / st.steps:8.3f} ms/step", flush=True)
    with open(CSV, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["scene", "integrator", "dt", "steps", "repeats", "ms_per_step_median", "ms_per_step_min",
                    "ms_per_step_max", "newton_its_per_step"])
        for (scene, m), v in times.items():
            ms = [1e3 * x for x, _ in v]
            w.writerow([scene, m, repr(DT), a.steps, len(v), f"{np.median(ms):.4g}", f"{min(ms):.4g}",
                        f"{max(ms):.4g}", f"{np.median([y for _, y in v]):.3g}"])
    print("wrote", CSV)


if __name__ == "__main__":
    main()
