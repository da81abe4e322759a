"""Why a solver wins where: the conditioning of the per-step matrix A_t = K(r_t) + c I
(eq. 23, c = mu/dt^2 + gamma/(2 dt)) on the solver-study scenes.

    .venv/bin/python runs/solver_study/conditioning.py
    .venv/bin/python runs/solver_study/conditioning.py -quick   # hanging sheet, dt 0.03; no CSV

For each study scene (runs/solver_study/<scene>.opts, its own end time) and each
study dt, the semi-implicit run is made with MUMPS and -constraint_method
symmetric (the symmetric presets' matrix: the free-free block is K + c I, with
the pinned rows and columns reduced to c), and the last step's assembled A_t is
taken apart on one rank (the scenes have at most 441 nodes, so dense linear
algebra is cheap):
  c                 the diagonal that the time step adds
  lambda(K)         the extreme eigenvalues of K = A_t - c I on the free nodes
  cond(A_t)         lambda_max(A_t) / lambda_min(A_t) (A_t symmetric positive definite
                    while the step is stable); CG needs ~ sqrt(cond) log(2/tol) iterations
  eta/h^2, beta/h^4 the stiffness scales of the membrane and the bending parts
Prints a Markdown table and writes runs/solver_study/conditioning.csv.
"""
import csv
import os
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)

from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])
from petscdeform.app import build, option_pairs  # noqa: E402
from petscdeform.timestep.base import step_coefficient  # noqa: E402

QUICK = "-quick" in sys.argv[1:]
SCENES = ["hanging_sheet"] if QUICK else ["hanging_sheet", "plate", "drape", "cylinder"]
DTS = ["0.03"] if QUICK else ["0.03", "0.015", "0.0075", "0.00375"]


def end_time(pairs):
    dt = 0.03
    steps = 100
    for k, v in pairs:
        if k == "dt":
            dt = float(v)
        elif k == "steps":
            steps = int(v)
    return steps * dt


def analyse(scene, dt):
    opts = PETSc.Options()
    base = option_pairs(["-options_file", os.path.join(HERE, scene + ".opts")])
    T = end_time(base)
    pairs = [(k, v) for k, v in base if k not in ("steps", "dt", "output_every", "adapt_contact")]
    pairs += [("dt", dt), ("steps", str(int(round(T / float(dt))))), ("output_every", "100000"),
              ("constraint_method", "symmetric"), ("solver", "mumps"), ("quiet", ""),
              ("output", os.path.join("/tmp", f"conditioning_{os.getpid()}.h5"))]
    for k, v in pairs:
        opts.setValue(k, v)
    try:
        sim = build(PETSc, "x.h5")
        stats = sim.run()
        cfg = sim.cfg
        ai, aj, av = sim.integrator.assembler.A.getValuesCSR()
        n = len(ai) - 1
        A = np.zeros((n, n))
        rows = np.repeat(np.arange(n), np.diff(ai))
        A[rows, aj] = av
        # the c of the last step's A_t: every step has this dt (T / dt steps, no -adapt)
        c = step_coefficient(cfg.mass, cfg.damping, float(dt))
        pinned = sim.pins.owned_mask.reshape(-1)
        free = ~pinned
        Af = A[np.ix_(free, free)]
        sym = float(np.abs(Af - Af.T).max() / np.abs(Af).max())
        ev = np.linalg.eigvalsh(0.5 * (Af + Af.T))
        Kev = ev - c
        h = min(sim.shape.h1, sim.shape.h2)
        out = dict(scene=scene, dt=dt, T=T, status=stats.status, c=c, K_min=float(Kev.min()),
                   K_max=float(Kev.max()), cond=float(ev.max() / ev.min()) if ev.min() > 0 else float("inf"),
                   lam_min=float(ev.min()), eta_h2=float(max(cfg.eta)) / h ** 2,
                   beta_h4=(cfg.beta or 0.0) / h ** 4, asym=sym, max_stretch=stats.max_stretch)
        sim.destroy()
        return out
    finally:
        for k, _ in pairs:
            if opts.hasName(k):
                opts.delValue(k)


def main():
    if PETSc.COMM_WORLD.getSize() != 1:
        raise SystemExit("conditioning.py gathers A_t on one rank: run it serially")
    rows = [analyse(s, dt) for s in SCENES for dt in DTS]
    cols = ["scene", "dt", "T", "status", "c", "K_min", "K_max", "cond", "lam_min", "eta_h2", "beta_h4",
            "asym", "max_stretch"]
    if not QUICK:
        with open(os.path.join(HERE, "conditioning.csv"), "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            for r in rows:
                w.writerow([r[k] if isinstance(r[k], str) else f"{r[k]:.6g}" for k in cols])
    print("| scene | dt | c = mu/dt^2 + gamma/(2dt) | eta/h^2 | beta/h^4 | lambda(K) on free nodes | "
          "lambda_max(K)/c | cond(A_t) | sqrt(cond) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['scene']} | {r['dt']} | {r['c']:.4g} | {r['eta_h2']:.3g} | {r['beta_h4']:.3g} | "
              f"[{r['K_min']:.3g}, {r['K_max']:.3g}] | {r['K_max'] / r['c']:.3g} | {r['cond']:.4g} | "
              f"{np.sqrt(r['cond']):.3g} |")


if __name__ == "__main__":
    main()
