"""Cost of the contact barrier (petscdeform/model/contact.py) on a point-cloud floor.

    .venv/bin/python runs/contact/measure_barrier.py [-grid 257] [-floor 405] [-repeat 3]

A 257 x 257 grid of nodes (a 2 x 2 sheet, spacing 0.0078) lies flat GAP = 0.005
above the envelope of a floor of 405 x 405 = 164025 points (a planar grid of
spacing 0.005 = delta/2 over 2.02 x 2.02, built in memory: nothing is written),
delta = 0.01, barrier distance d = 0.02: every node is in contact (h in
[0.005, 0.0057]: the envelope dips between points) and sees every point within
d + delta = 0.03.  Times (best of -repeat, one core) per call:

  energy(X)                 the line search's call (no derivatives)
  evaluate(X)               energy + gradient + Hessian, one neighbour search
  hessian_psd(X)            evaluate (cached) + the eigh projection
  max_step(X, P)            for a Newton-sized correction, a push into the floor,
                            a slide along it and a long update (the Lipschitz branch)

against plain numpy passes over the same nodes: the same barrier on an analytic
plane (same formulas, no search), |X - c| over the nodes, and the explicit
exponential force of obstacles.py on the same cloud with eps = d/30 (so that its
reach, 30 eps + delta, equals the barrier's: the same near pairs).
Timings are noisy on a shared machine: compare the ratios within one run.

Measured (2 cores shared with other jobs, load average 6-7; two runs, s per call,
5.58M near pairs = 84.4 per node):

    energy                                   0.59 - 0.70   (106-125 ns per pair)
    evaluate (energy + gradient + Hessian)   1.19 - 1.62   (213-290 ns per pair)
    hessian_psd's eigh projection            0.11 - 0.14
    max_step, Newton correction |P| = 1e-4   0.016 - 0.017 (t = 1)
    max_step, push into the floor            0.32 - 0.44   (t = 0.4 = 0.8 x 0.5, exact)
    max_step, slide |P| = 0.02               0.24 - 0.36   (t = 1)
    max_step, long update |P| = 0.2          1.19 - 1.49   (t = 0.24: 0.8 x ccd_length/|P|)
    plane barrier evaluate (no search)       0.005 - 0.011
    |X - c| over the nodes                   0.0012 - 0.0014
    explicit exponential force, same pairs   0.84 - 1.18

The cloud's cost is the neighbour search (~0.33 s) and the per-pair numpy work
(gathers, b, b', b'', 10 bincounts): about the explicit force's cost for the same
pairs, ~500-1000x a numpy pass over the nodes, ~100-300x the analytic plane.
"""
import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)

from petscdeform.model.contact import Barrier, auto_stiffness  # noqa: E402
from petscdeform.model.obstacles import PlaneObstacle, PointCloudObstacle  # noqa: E402

DELTA, D, GAP, SHEET = 0.01, 0.02, 0.005, 2.0


def best(f, repeat, reset=None):
    t = np.inf
    out = None
    for _ in range(repeat):
        if reset is not None:
            reset()
        t0 = time.perf_counter()
        out = f()
        t = min(t, time.perf_counter() - t0)
    return t, out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("-grid", type=int, default=257)
    ap.add_argument("-floor", type=int, default=405)
    ap.add_argument("-repeat", type=int, default=3)
    a = ap.parse_args()

    x = np.linspace(-1.01, 1.01, a.floor)
    gx, gz = np.meshgrid(x, x)
    floor = np.column_stack([gx.ravel(), np.zeros(gx.size), gz.ravel()])
    t0 = time.perf_counter()
    cloud = PointCloudObstacle(floor, DELTA, D / 30.0, 1.0, source="floor")
    t_tree = time.perf_counter() - t0
    s = np.linspace(-SHEET / 2, SHEET / 2, a.grid)
    sx, sz = np.meshgrid(s, s)
    X = np.column_stack([sx.ravel(), np.full(sx.size, DELTA + GAP), sz.ravel()])
    n = X.shape[0]
    mu, g, dt = 1.0, 9.8, 0.01
    kappa = auto_stiffness(D, mu, g, mu / dt ** 2)
    B = Barrier(cloud, D, kappa, auto=True)
    reset = lambda: setattr(B, "_cache", None)          # noqa: E731  (time the uncached pass)
    print(f"floor: {floor.shape[0]} points, spacing {x[1] - x[0]:.4g}, delta {DELTA:g} (tree {t_tree:.2f} s); "
          f"sheet {a.grid} x {a.grid} = {n} nodes, spacing {s[1] - s[0]:.4g}, {GAP:g} above the envelope; "
          f"{B.describe()}", flush=True)

    rows = []
    t_e, E = best(lambda: B.energy(X), a.repeat, reset)
    pairs = B.pairs_last
    rows.append(("energy", t_e))
    t_ev, (E2, G, H) = best(lambda: B.evaluate(X), a.repeat, reset)
    rows.append(("evaluate: energy+gradient+hessian", t_ev))
    t_psd, Hp = best(lambda: B.hessian_psd(X), a.repeat)
    rows.append(("hessian_psd (evaluate cached: the eigh projection)", t_psd))
    h = B.clearance(X)
    print(f"near pairs {pairs} ({pairs / n:.1f} per node); h in [{h.min():.4g}, {h.max():.4g}]; "
          f"E {E:.6g} (evaluate {E2:.6g}); max |G| {np.abs(G).max():.3g}", flush=True)

    rng = np.random.default_rng(0)
    cases = {
        "Newton correction |P| = 1e-4": 1e-4 * rng.normal(size=(n, 3)) / np.sqrt(3),
        "push into the floor P = (0,-0.01,0)": np.tile([0.0, -0.01, 0.0], (n, 1)),
        "slide along it |P| = 0.02": np.tile([0.016, 0.0, 0.012], (n, 1)),
        "long update |P| = 0.2 (Lipschitz branch)": 0.2 * np.tile([0.6, -0.0, 0.8], (n, 1)),
    }
    steps = {}
    for name, P in cases.items():
        t_m, t = best(lambda: B.max_step(X, P), a.repeat)
        rows.append((f"max_step, {name}", t_m))
        steps[name] = (float(t.min()), float(t.max()))

    # plain numpy passes over the same nodes
    plane = Barrier(PlaneObstacle((0, 0, 0), (0, 1, 0), D / 30.0, 1.0), D, kappa)
    Xp = X - np.array([0.0, DELTA, 0.0])                    # the same h as above the cloud's top
    t_pl, _ = best(lambda: plane.evaluate(Xp), a.repeat, lambda: setattr(plane, "_cache", None))
    t_pm, _ = best(lambda: plane.max_step(Xp, cases["push into the floor P = (0,-0.01,0)"]), a.repeat)
    t_norm, _ = best(lambda: np.linalg.norm(X - np.array([0.1, 0.2, 0.3]), axis=1), a.repeat)
    normal = np.tile([0.0, 1.0, 0.0], (n, 1))
    t_exp, _ = best(lambda: cloud.force_and_clearance(X, normal), a.repeat)
    base = [("plane barrier evaluate (same formulas, analytic h)", t_pl),
            ("plane barrier max_step", t_pm),
            ("|X - c| over the nodes", t_norm),
            (f"explicit exponential force on the cloud, eps = d/30 ({cloud.pairs_last / n:.1f} pairs/node)", t_exp)]

    print(f"\n{'call':66s} {'s/call':>9s} {'us/node':>8s} {'x |X-c|':>9s}")
    for name, t in rows + [("-- baselines --", None)] + base:
        if t is None:
            print(name)
            continue
        print(f"{name:66s} {t:9.4f} {1e6 * t / n:8.2f} {t / t_norm:9.0f}")
    total = t_ev + sum(t for name, t in rows if name.startswith("max_step, Newton"))
    print(f"\nper Newton iteration (evaluate + max_step for a Newton correction): {total:.3f} s; "
          f"+ energy per line-search trial {t_e:.3f} s; per near pair: evaluate "
          f"{1e9 * t_ev / pairs:.0f} ns, energy {1e9 * t_e / pairs:.0f} ns")
    for name, (lo, hi) in steps.items():
        print(f"max_step {name}: t in [{lo:.4g}, {hi:.4g}]")


if __name__ == "__main__":
    main()
