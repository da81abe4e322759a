"""The cost of -self_collision: one implicit step of a sheet a tenth of which is in
self-contact, with and without -self_collision, side by side in one process.

    .venv/bin/python runs/contact/measure_selfcontact.py [-grids 33,65,129,257] [-steps 3] [-follow 0]

The scene: a unit sheet of M x M nodes in the xz plane (mass 1, eta 10, gravity down,
damping 0.5, dt 0.005, -integrator implicit, the default trust region), started
folded: the strip x > 0.95 is turned over the fold line x = 0.95 along a half circle of
diameter 0.6 d (d = h/2, the default -self_collision_distance), so that it lies 0.6 d
above the strip 0.90 < x < 0.95, in contact with it: a tenth of the surface (both
layers) within d of the other layer.  The upper layer falls onto the lower one under
gravity; without -self_collision it falls through it.  The same state is stepped
`-steps` times by each run (the integrator's own step, as the time loop calls it,
each from the same state with the trust region's radius reset, so that the
repetitions are the same step); the runs with and without alternate, in one process.
The first repetition with -self_collision finds the candidates over the whole surface
(a run does that at its first step); the later ones start from the candidates the last
repetition left (refreshed for the nodes that moved, as a run's later steps are), so
each repetition is printed, and the median ratio of repetitions 2.. too.
Per grid it prints: the median step times (CPU time of this process: the machine's
other load does not count; wall time in brackets) and their ratio, the Newton iterations,
the stage times of the last repetition (wall time; self_contact: the pairs' arithmetic and the
matrices; self_exchange: the exchange and the VecScatter; solve, assembly), the
candidate searches per step, the candidates (point-triangle / edge-edge) and the
pairs within d at the start, the pairs the one-shot bounds left to the iterative
CCD (summed over the step's max_step calls), and the nodes in a pair within d.
With `-follow k`, each run then takes k more steps, each from where the last ended (the
candidates and the Hessian's pattern carried over from step to step, as in a run: the
first step's whole search is a run's one-off), and their median CPU time is printed
too, with and without, and their ratio.
At the end: the growth exponents of the step times with the number of nodes n
(time ~ n^p between consecutive grids).
"""
import math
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


def contact_share(sc, x, M):
    """The share of the M x M nodes in a barrier pair within d at x (a whole search there)."""
    from petscdeform.model.selfcontact import _dist2
    sc.build(x)
    sc.evaluate(x)
    X = sc._positions(x)
    nodes = set()
    for kind, rec in (("pt", sc.pt), ("ee", sc.ee)):
        idx = rec["idx"][rec["bar"]]
        d2 = _dist2(kind, X[idx])
        nodes.update(sc.nat[idx[d2 < sc.dhat2]].ravel().tolist())
    return len(nodes) / (M * M)


def measure(M, self_collision, steps, follow=0):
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
    sc = sim.self_contact
    out = {"times": [], "its": []}
    for _ in range(steps):
        sim.R.setArray(R0.reshape(-1))
        Rg = sim.grid.ghosted(sim.R)
        F = sim.forces(Rg, R0)
        sim.timers.reset()
        mz = integ.minimizer
        mz.delta, mz.lam = None, 0.0                     # the same step each time
        if sc is not None:
            b0, c0, l0 = sc.builds, sc.ccd_pairs, sc.local_builds
        t0, c0_ = time.perf_counter(), time.process_time()
        res = integ.step(Rg, R0, V0, F, sim.cfg.dt, sim.cfg.dt)
        out["times"].append(time.process_time() - c0_)
        out.setdefault("wall", []).append(time.perf_counter() - t0)
        out["its"].append(res.newton_its)
        out["stages"] = {k: v for k, v in sim.timers.seconds().items() if v > 0}
        if sc is not None:
            out["builds"], out["ccd"], out["local"] = sc.builds - b0, sc.ccd_pairs - c0, sc.local_builds - l0
    # then the steps a run takes after its first: `follow` more steps from where the
    # first one ended, each from the last (the candidates and the Hessian's pattern
    # carried over, as in a run)
    out["follow"], out["follow_its"] = [], []
    R, V = res.R, res.V
    if sc is not None:
        b0, l0 = sc.builds, sc.local_builds
    for _ in range(follow):
        sim.R.setArray(R.reshape(-1))
        Rg = sim.grid.ghosted(sim.R)
        F = sim.forces(Rg, R)
        c0_ = time.process_time()
        res = integ.step(Rg, R, V, F, sim.cfg.dt, sim.cfg.dt)
        out["follow"].append(time.process_time() - c0_)
        out["follow_its"].append(res.newton_its)
        R, V = res.R, res.V
    if sc is not None:
        out["follow_builds"], out["follow_local"] = sc.builds - b0, sc.local_builds - l0
    if follow:
        # the end state: its crossings by the independent segment-triangle test, and (with
        # -self_collision) the share of the nodes in a pair within d
        from petscdeform.io.writer import quad_connectivity
        from petscdeform.model import proximity as px
        out["end_crossings"] = px.surface_crossings(R, quad_connectivity(M, M)).count
        if sc is not None:
            sim.R.setArray(R.reshape(-1))
            out["end_contact"] = contact_share(sc, sim.R, M)
    if sc is not None:
        sim.R.setArray(R0.reshape(-1))
        out["contact"] = contact_share(sc, sim.R, M)
        out["candidates"], out["active"] = sc.candidates_last, sc.pairs_last
    sim.destroy()
    out["time"] = statistics.median(out["times"])
    out["wall_time"] = statistics.median(out["wall"])
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("-grids", default="33,65,129,257")
    ap.add_argument("-steps", type=int, default=3)
    ap.add_argument("-follow", type=int, default=0)
    a = ap.parse_args()
    print(f"one implicit step of the folded sheet, median of {a.steps}, with and without -self_collision "
          f"side by side in one process", flush=True)
    print(f"{'grid':>7} {'nodes':>6} {'without [s]':>12} {'with [s]':>10} {'ratio':>6}  Newton (without, with)"
          f"  wall [s] (without, with)")
    rows = []
    for M in [int(v) for v in a.grids.split(",")]:
        r0 = measure(M, False, a.steps, a.follow)
        r1 = measure(M, True, a.steps, a.follow)
        rows.append((M * M, r0["time"], r1["time"]))
        print(f"{M:>4}^2 {M * M:>6} {r0['time']:12.3f} {r1['time']:10.3f} {r1['time'] / r0['time']:6.2f}  "
              f"{r0['its'][0]:>6}, {r1['its'][0]:<6}  {r0['wall_time']:.3f}, {r1['wall_time']:.3f}")
        if a.steps > 1:
            rest0, rest1 = statistics.median(r0["times"][1:]), statistics.median(r1["times"][1:])
            print(f"        each repetition [s]: without {', '.join(f'{x:.3f}' for x in r0['times'])}; with "
                  f"{', '.join(f'{x:.3f}' for x in r1['times'])} (the first with the whole search; the "
                  f"others from the candidates the last one left, as a run's later steps); repetitions 2.. "
                  f"median ratio {rest1 / rest0:.2f}")
        print("        stages without: " + ", ".join(f"{k} {v:.3f}" for k, v in r0["stages"].items()))
        print("        stages with:    " + ", ".join(f"{k} {v:.3f}" for k, v in r1["stages"].items()))
        print(f"        candidate searches {r1['builds']} whole and {r1['local']} local, candidates pt/ee {r1['candidates'][0]}/"
              f"{r1['candidates'][1]}, within d at the start pt/ee {r1['active'][0]}/{r1['active'][1]}, "
              f"pairs to the iterative CCD {r1['ccd']}, nodes in contact {r1['contact']:.1%}", flush=True)
        if a.follow:
            f0, f1 = statistics.median(r0["follow"]), statistics.median(r1["follow"])
            print(f"        the {a.follow} steps after it, median: without {f0:.3f} s, with {f1:.3f} s, "
                  f"ratio {f1 / f0:.2f}; Newton per step without {r0['follow_its']}, with {r1['follow_its']}; "
                  f"candidate searches {r1['follow_builds']} whole and {r1['follow_local']} local", flush=True)
            print(f"        at the end: crossings (independent test) without {r0['end_crossings']}, with "
                  f"{r1['end_crossings']}; nodes in a pair within d, with: {r1['end_contact']:.1%}", flush=True)
    for (n0, a0, b0), (n1, a1, b1) in zip(rows, rows[1:]):
        e = math.log(n1 / n0)
        print(f"growth {n0} -> {n1} nodes: without n^{math.log(a1 / a0) / e:.2f}, with n^{math.log(b1 / b0) / e:.2f}, "
              f"ratio n^{math.log((b1 / a1) / (b0 / a0)) / e:.2f}")


if __name__ == "__main__":
    main()
