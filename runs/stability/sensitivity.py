"""How sensitive is a case's motion to a tiny change of its initial state?
(issue 13, item 5: is gravity 1e4 one an error-controlled integrator can get right?)

    .venv/bin/python runs/stability/sensitivity.py [--case gravity_1e4] [--eps 1e-10 1e-7]

Integrates the case's semi-discrete model (petscdeform/reference.py's ODE, scipy
DOP853 at rtol = atol/W = RTOL) from the scene's initial state, and from it with
every free node moved by eps x W in a random direction (seed 0), for each eps.  Prints
and writes (sensitivity_<case>.txt) their largest nodal distance / W at the times
1, 2, ... T, and the amplification (distance / initial distance; the same for two eps
where the growth is linear).  A large amplification means no local
error control of a practical tolerance bounds the error at T.
"""
import argparse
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

RTOL = 1e-12


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="gravity_1e4")
    ap.add_argument("--eps", type=float, nargs="+", default=[1e-10, 1e-7])
    a = ap.parse_args()
    from scipy.integrate import solve_ivp
    from petscdeform import _petsc
    from petscdeform.reference import ODE, _config
    PETSc = _petsc.init([sys.argv[0]])
    case = {c.name: c for c in CASES}[a.case]
    T = case.t_final
    times = np.unique(np.concatenate([np.arange(1.0, T, 1.0), [T]]))
    ode = ODE(PETSc, _config(PETSc, case.tokens()))
    W = case.size
    rng = np.random.default_rng(0)
    d0 = rng.standard_normal((ode.n // 3, 3))
    d0 /= np.linalg.norm(d0, axis=1, keepdims=True)
    d0[ode.pinned] = 0.0
    starts = [ode.y0]
    for eps in a.eps:
        y1 = ode.y0.copy()
        y1[:ode.n] += eps * W * d0.reshape(-1)
        starts.append(y1)
    sols = []
    for y0 in starts:
        t0 = time.monotonic()
        ode.nfev = 0
        s = solve_ivp(ode.rhs, (0.0, T), y0, method="DOP853", t_eval=times, rtol=RTOL, atol=RTOL * ode.L)
        assert s.success, s.message
        print(f"DOP853 rtol {RTOL:g}: {ode.nfev} right-hand sides, {time.monotonic() - t0:.1f} s", flush=True)
        sols.append(s.y[:ode.n].T.reshape(len(times), -1, 3))
    lines = [f"# {case.name}: DOP853 rtol = atol/W = {RTOL:g}, initial positions of the free nodes "
             f"moved by eps W (random directions, seed 0)",
             "# t " + "".join(f"  node_distance/W (eps {e:g})  amplification" for e in a.eps)]
    for k, t in enumerate(times):
        row = f"{t:6.3g}"
        for j, eps in enumerate(a.eps):
            d = float(np.linalg.norm(sols[0][k] - sols[j + 1][k], axis=1).max()) / W
            row += f"  {d:.3e}  {d / eps:.3e}"
        lines.append(row)
    print("\n".join(lines), flush=True)
    with open(os.path.join(HERE, f"sensitivity_{case.name}.txt"), "w") as f:
        f.write("\n".join(lines) + "\n")
    ode.destroy()


if __name__ == "__main__":
    main()
