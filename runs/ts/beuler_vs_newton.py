"""Should the Newton integrator (-integrator implicit) become TSBEULER?  Both on the
paper's Figure 1 sheet at h = 1/20 (21 x 21, the scene of tests/test_implicit.py),
side by side in one process, alternating, REPEATS times each; prints the median
loop time (RunStats.wall_loop), Newton and linear iterations per step, and the
largest difference of the final positions (relative to the sheet's size).

    .venv/bin/python runs/ts/beuler_vs_newton.py [steps]

With damping 0 the two are the same method (backward Euler on (r, v)); with the
scene's damping they differ at O(dt): the Newton integrator takes gamma
(V_t + V_t+dt)/2, TSBEULER gamma V_t+dt.
"""
import os
import sys
import tempfile

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])
from petscdeform.app import run_case  # noqa: E402
from petscdeform.io.results import load  # noqa: E402

STEPS = int(sys.argv[1]) if len(sys.argv) > 1 else 100
REPEATS = 3
FIG1 = os.path.join(ROOT, "options", "fig1_two_pins.opts")
CASES = {
    "implicit (trust, default)": ["-integrator", "implicit"],
    "implicit (snes)": ["-integrator", "implicit", "-implicit_globalization", "snes"],
    "ts beuler": ["-integrator", "ts", "-ts_type", "beuler", "-ts_adapt_type", "none"],
}


def main():
    out = tempfile.mkdtemp(prefix="beuler_")
    for damping in ("0", "0.005"):
        scene = ["-options_file", FIG1, "-sheet_size", "1,1", "-mass", "0.01", "-damping", damping,
                 "-steps", str(STEPS), "-output_every", str(STEPS), "-quiet"]
        rows = {k: [] for k in CASES}
        finals = {}
        for _ in range(REPEATS):
            for name, extra in CASES.items():
                path = os.path.join(out, name.split()[0] + name.split()[-1].strip("(),") + ".h5")
                st = run_case(PETSc, scene + extra, output=path)
                assert st.status == "ok", (name, st.status)
                rows[name].append((st.wall_loop, st.newton_its / st.steps, st.linear_its / st.steps))
                finals[name] = load(path).position[-1]
        ref = finals["implicit (snes)"]
        size = float(np.linalg.norm(ref.reshape(-1, 3).max(0) - ref.reshape(-1, 3).min(0)))
        base = np.median([r[0] for r in rows["implicit (snes)"]])
        print(f"damping {damping}, {STEPS} steps of dt 0.03 (median of {REPEATS}):")
        print(f"  {'case':28s} {'loop s':>8s} {'vs snes':>8s} {'Newton/step':>12s} {'linear/step':>12s} "
              f"{'|R - R_snes|/size':>18s}")
        for name in CASES:
            t = np.median([r[0] for r in rows[name]])
            nw = rows[name][-1][1]
            li = rows[name][-1][2]
            d = float(np.abs(finals[name] - ref).max()) / size
            print(f"  {name:28s} {t:8.3f} {t / base:8.2f} {nw:12.2f} {li:12.1f} {d:18.2e}")


if __name__ == "__main__":
    main()
