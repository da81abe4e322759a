"""The cost of -self_collision: one implicit step of a sheet a tenth of which is in
self-contact, with and without -self_collision, side by side in one process.

    .venv/bin/python runs/contact/measure_selfcontact.py [-grids 65,129,257] [-steps 3]

The scene: a unit sheet of M x M nodes in the xz plane (mass 1, eta 10, gravity down,
damping 0.5, dt 0.005, -integrator implicit, the default trust region), started
folded: the strip x > 0.95 is turned over the fold line x = 0.95 along a half circle of
diameter 0.6 d (d = h/2, the default -self_collision_distance), so that it lies 0.6 d
above the strip 0.90 < x < 0.95, in contact with it: a tenth of the surface (both
layers) within d of the other layer.  The upper layer falls onto the lower one under
gravity; without -self_collision it falls through it.  The same state is stepped
`-steps` times by each run (the integrator's own step, as the time loop calls it);
the figures are the median step times, the stage times (self_contact: the pairs'
arithmetic and the matrices; self_exchange: the candidate search's exchange and the
VecScatter), the candidates and the pairs within d, and the nodes in such a pair.
"""
import argparse
import os
import statistics
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, ROOT)
from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])
from petscdeform.app import build  # noqa: E402
from petscdeform.io.argv import option_pairs  # noqa: E402


def scene(M, self_collision):
    t = ["-da_grid_x", M, "-da_grid_y", M, "-sheet_plane", "xz", "-mass", "1", "-eta", "10", "-damping", "0.5",
         "-dt", "0.005", "-integrator", "implicit", "-implicit_globalization", "trust", "-quiet",
         "-output", "/tmp/measure_selfcontact.h5"]
    return [str(x) for x in t] + (["-self_collision"] if self_collision else [])


def folded(R, h, gap):
    """R (n, 3) flat in xz: x > 0.95 turned over x = 0.95 on a half circle of diameter gap."""
    X = R.copy()
    x0 = 0.95
    s = R[:, 0] - x0                                 # arc length beyond the fold line
    r = 0.5 * gap
    arc = np.pi * r
    on = (s > 0) & (s <= arc)
    th = s[on] / r
    X[on, 0] = x0 + r * np.sin(th)
    X[on, 1] = r * (1 - np.cos(th))
    back = s > arc
    X[back, 0] = x0 - (s[back] - arc)
    X[back, 1] = gap
    return X


def measure(M, self_collision, steps):
    opts = PETSc.Options()
    pairs = option_pairs(scene(M, self_collision))
    for k, v in pairs:
        opts.setValue(k, v)
    try:
        sim = build(PETSc, "measure.h5")
    finally:
        for k, _ in pairs:
            opts.delValue(k)
    integ = sim.integrator
    h = sim.shape.h1
    d = 0.5 * h
    R0 = folded(sim.R.getArray(readonly=True).reshape(-1, 3), h, 0.6 * d)
    V0 = np.zeros_like(R0)
    times, its = [], []
    info = {}
    for _ in range(steps):
        sim.R.setArray(R0.reshape(-1))
        Rg = sim.grid.ghosted(sim.R)
        F = sim.forces(Rg, R0)
        sim.timers.reset()
        t0 = time.perf_counter()
        res = integ.step(Rg, R0, V0, F, sim.cfg.dt, sim.cfg.dt)
        times.append(time.perf_counter() - t0)
        its.append(res.newton_its)
        info = {k: v for k, v in sim.timers.seconds().items() if v > 0}
    sc = sim.self_contact
    extra = ""
    if sc is not None:
        sc.build(sim.R)
        sc.evaluate(sim.R)
        nodes = set()
        for kind, rec in (("pt", sc.pt), ("ee", sc.ee)):
            idx = rec["idx"][rec["bar"]]
            from petscdeform.model.selfcontact import _dist2
            d2 = _dist2(kind, sc.X0[idx])
            nodes.update(sc.nat[idx[d2 < sc.dhat2]].ravel().tolist())
        extra = (f" candidates pt/ee {sc.candidates_last[0]}/{sc.candidates_last[1]}, within d at the start "
                 f"pt/ee {sc.pairs_last[0]}/{sc.pairs_last[1]}, nodes in contact {len(nodes) / (M * M):.1%}")
    sim.destroy()
    return statistics.median(times), its, info, extra


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("-grids", default="65,129,257")
    ap.add_argument("-steps", type=int, default=3)
    a = ap.parse_args()
    print(f"{'grid':>7} {'without [s]':>12} {'with [s]':>10} {'ratio':>6}  Newton (without, with)")
    for M in [int(v) for v in a.grids.split(",")]:
        t0, i0, s0, _ = measure(M, False, a.steps)
        t1, i1, s1, extra = measure(M, True, a.steps)
        print(f"{M:>4}^2 {t0:12.3f} {t1:10.3f} {t1 / t0:6.2f}  {i0[0]}, {i1[0]}")
        print(f"        stages without: " + ", ".join(f"{k} {v:.3f}" for k, v in s0.items()))
        print(f"        stages with:    " + ", ".join(f"{k} {v:.3f}" for k, v in s1.items()))
        print(f"       {extra}", flush=True)


if __name__ == "__main__":
    main()
