"""The implicit step against the semi-implicit one at a million nodes, and a projection
to a cluster (issue 14, items 2 and 4).

    python runs/benchmarks/bench_implicit.py [-grid 1025] [-steps 8] [-skip_trust] [-skip_scaling] [-snes_only]
    python runs/benchmarks/bench_implicit.py -compare TREE [-only SNES,trust,barrier,TS] [-grid 1025] [-steps 6]

runs bench_1m.py's worker (the real program path, read through its own timers and
PETSc's log: see bench_1m.py) on options/bench_1m.opts, one run after the other:

  semi-implicit          the scene as it is (Richardson + Jacobi), 2 ranks and 1 rank
  implicit, SNES         -integrator implicit -implicit_globalization snes (Newton +
                         the scene's Richardson + Jacobi; the Jacobian reused across
                         steps, the Krylov solve stopped at 0.1 of Newton's atol, the
                         full Newton step while it decreases ||F||): 2 ranks and 1 rank
  implicit, SNES, bt     the same with -snes_linesearch_type bt (PETSc's default line
                         search, this path's default before), 2 ranks
  implicit, default      -integrator implicit (the default -implicit_globalization
                         trust: Newton on the step's potential, here with the scene's
                         Richardson + Jacobi on the Hessian's positive part), 2 ranks
  TS alpha2, TS bdf2     -integrator ts -ts_type alpha2 | bdf (order 2), both at the
                         scene's fixed dt (-ts_adapt_type none), 2 ranks
  barrier contact        -integrator implicit with a floor plane 3 below the sheet
                         (-obstacle plane: inside the barrier's reach h/2 = 5 at every
                         node, so every node carries a barrier term), 2 ranks

(-compare TREE: only the semi-implicit step and the implicit paths but SNES with bt, 2
ranks, each with TREE's code, e.g. a checkout of main, then with this one's, side by side)
and a small grid (65^2, 1 rank, semi-implicit and implicit SNES) for the fixed
per-step cost of the projection.  It prints each run's figures (bench_1m.report_run),
then the implicit/semi-implicit ratios of step time and peak memory, each run's step
in units of its own reference MatMult, and the projection to 64 and 1024 ranks.
"""
import json
import math
import os
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = os.path.join(ROOT, ".venv", "bin", "python")
WORKER = os.path.join(HERE, "bench_1m.py")
OPTS = os.path.join(ROOT, "options", "bench_1m.opts")

# the projection's network (stated, not measured here): an InfiniBand-class cluster
LATENCY = 2e-6              # s per point-to-point message
BANDWIDTH = 5e9             # B/s per rank (injection bandwidth shared by a node's ranks)
ALLREDUCE_HOP = 2e-6        # s per level of a log2(P) allreduce tree
PY_REDUCTIONS = 2           # per step, mpi4py allreduces PETSc's log does not count
NEIGHBOURS = 8              # a DMDA box stencil's neighbours of an interior subdomain


def run(n, args, env, tmp, tag, tree=None):
    """One worker run on n ranks; tree: another checkout's root (its bench_1m.py worker,
    so its code: -compare), else this one's."""
    out = os.path.join(tmp, tag + ".json")
    py, worker = PY, WORKER
    if tree is not None:
        py = os.path.join(tree, ".venv", "bin", "python")
        worker = os.path.join(tree, "runs", "benchmarks", "bench_1m.py")
    cmd = ["mpiexec", "-n", str(n), py, worker, "-worker", "-json", out] + args
    subprocess.run(cmd, check=True, env=env)
    sys.stdout.flush()
    with open(out) as f:
        return json.load(f)


def per_node(r):
    return r["step_s"] / r["nodes"]


def project(name, one, two, small, P, side):
    """Projected step time on P ranks of a (side x side) grid: per-node compute from the
    1-rank run plus the fixed per-step cost (the small grid's step less its nodes'
    share), and the 2-rank run's per-step ghost exchanges and reductions at the
    network above, with each exchange's bytes scaled by the subdomain's perimeter."""
    nodes = side * side
    n = nodes / P
    t_node = (one["step_s"] - fixed(small, one)) / one["nodes"]
    t0 = fixed(small, one)
    c = two["counts"]
    exch = c["scatters"]
    # bytes per exchange per edge node, from 2 ranks (one shared edge of grid[0] nodes)
    b_edge = c["message_bytes"] / max(exch, 1e-30) / two["grid"][0]
    sub = math.sqrt(n)
    t_comm = exch * (NEIGHBOURS * LATENCY + 4 * sub * b_edge / BANDWIDTH)
    t_red = (c["reductions"] + PY_REDUCTIONS) * ALLREDUCE_HOP * 2 * math.log2(P)
    t = t0 + t_node * n + t_comm + t_red
    return dict(P=P, n=n, compute=t0 + t_node * n, comm=t_comm, red=t_red, step=t,
                eff=(t0 + t_node * nodes) / (P * t))


def fixed(small, one):
    """The fixed per-step cost (Python and PETSc call overheads, independent of the
    nodes): the intercept at 0 nodes of the line through the small grid's and the
    large grid's 1-rank steps, or, when that is not positive (a loaded machine slows
    the large run more), the small grid's whole step, an upper bound."""
    rate = (one["step_s"] - small["step_s"]) / (one["nodes"] - small["nodes"])
    t0 = small["step_s"] - rate * small["nodes"]
    return t0 if t0 > 0.0 else small["step_s"]


def compare_paths(tree, cases, base, env, steps, only=None):
    """-compare TREE: the semi-implicit step and the implicit paths (SNES with the full
    step, trust, TS alpha2 and bdf2 at fixed dt, the barrier), 2 ranks, each run with TREE's code and
    then with this tree's, one after the other (the same load as near as a shared machine
    gives), and a summary of both side by side: step, its ratio to the same code's
    semi-implicit step, the same in reference MatMults (the load-robust figure), peak
    memory and its ratio, iterations, Jacobian assemblies, the tight-solve difference."""
    keep = ("semi-implicit", "implicit SNES", "implicit default (trust)", "TS alpha2, fixed dt",
            "TS bdf2, fixed dt", "barrier contact (trust, floor)")
    if only:
        keep = [k for k in keep if k == "semi-implicit" or any(o in k for o in only)]
    cases = [c for c in cases if c[0] in keep and c[1] == 2]
    trees = (("before", tree), ("after", None))
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, n, extra) in enumerate(cases):
            for label, t in trees:
                print(f"\n=== {name}, {n} rank(s), {label} ({t or ROOT}): {' '.join(extra)}")
                sys.stdout.flush()
                res[(name, label)] = run(n, base + extra, env, tmp, f"c{k}{label}", tree=t)
                subprocess.run(["uptime"], check=False)
                sys.stdout.flush()
    print("\n=== summary (2 ranks; before: " + tree + ", after: " + ROOT + "); load average after: "
          + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    print(f"{'run':32s} {'code':6s} {'step ms':>8s} {'/semi':>6s} {'MatMults':>8s} {'/semi':>6s} {'CPU /semi':>9s} "
          f"{'peak MiB':>8s} {'/semi':>6s} {'Newton':>6s} {'Krylov':>6s} {'J built':>7s} {'J kept':>6s} {'vs tight':>9s}")
    for name, _, _ in cases:
        for label, _ in trees:
            r, semi = res[(name, label)], res[("semi-implicit", label)]
            newton = r["newton_its"] / r["steps"] if r.get("implicit") else 0.0
            built, kept = r["jacobian"] if r.get("implicit") else (0, 0)
            cpu = float("nan")
            if r.get("step_cpu_s") and semi.get("step_cpu_s"):
                cpu = (r["step_cpu_s"] / r["matmult_ref_cpu_s"]) / (semi["step_cpu_s"] / semi["matmult_ref_cpu_s"])
            print(f"{name:32s} {label:6s} {r['step_s'] * 1e3:8.1f} {r['step_s'] / semi['step_s']:6.2f} "
                  f"{r['ratio']:8.1f} {r['ratio'] / semi['ratio']:6.2f} {cpu:9.2f} {r['maxrss_kb_sum'] / 1024:8.0f} "
                  f"{r['maxrss_kb_sum'] / semi['maxrss_kb_sum']:6.2f} {newton:6.2f} {r['linear_its'] / r['steps']:6.2f} "
                  f"{built:7d} {kept:6d} {r['tight_diff'] / r['box']:9.2g}")
    print(f"(step: median of steps 2..{steps}; /semi: over the same code's semi-implicit step of this run; "
          "MatMults: the step over the same run's reference 9-point MatMult; CPU /semi: the same ratio in "
          "process_time (slowest rank); peak: ru_maxrss summed over the ranks, set-up included; J built / kept: "
          "Jacobian assemblies and first iterations that kept the last one, in the run's steps; vs tight: one "
          "more step at the run's tolerances against a tight solve (fresh Jacobian), over the sheet's size; "
          "nan: not measured, the TS step runs inside TSSolve)")


def main(argv):
    grid, steps, skip_trust = 1025, 8, False
    if "-grid" in argv:
        k = argv.index("-grid")
        grid = int(argv[k + 1])
        del argv[k:k + 2]
    if "-steps" in argv:
        k = argv.index("-steps")
        steps = int(argv[k + 1])
        del argv[k:k + 2]
    if "-skip_trust" in argv:
        argv.remove("-skip_trust")
        skip_trust = True
    skip_scaling = "-skip_scaling" in argv          # no 1-rank runs at grid/4, grid/2
    if skip_scaling:
        argv.remove("-skip_scaling")
    snes_only = "-snes_only" in argv                # only the semi-implicit and SNES pairs
    if snes_only:
        argv.remove("-snes_only")
    compare = None                                  # -compare TREE: the paths side by side with TREE's code
    if "-compare" in argv:
        k = argv.index("-compare")
        compare = os.path.abspath(argv[k + 1])
        del argv[k:k + 2]
    only = None                                     # -only trust,barrier,ts: a subset of -compare's paths
    if "-only" in argv:
        k = argv.index("-only")
        only = argv[k + 1].split(",")
        del argv[k:k + 2]
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1")
    h = 10.0
    base = ["-options_file", OPTS, "-steps", str(steps)]
    if grid != 1025:
        base += ["-da_grid_x", str(grid), "-da_grid_y", str(grid), "-sheet_size", f"{h * (grid - 1):g},{h * (grid - 1):g}"]
    base += argv
    snes = ["-integrator", "implicit", "-implicit_globalization", "snes"]
    fixed_dt = ["-ts_adapt_type", "none"]
    floor = ["-integrator", "implicit", "-obstacle", "plane", "-obstacle_point", "0,-3,0",
             "-obstacle_normal", "0,1,0"]
    cases = [("semi-implicit", 2, []), ("semi-implicit", 1, []),
             ("implicit SNES", 2, snes), ("implicit SNES", 1, snes),
             ("implicit SNES, bt line search", 2, snes + ["-snes_linesearch_type", "bt"])]
    if snes_only:
        cases = cases[:4]
    if not skip_trust and not snes_only:
        cases.append(("implicit default (trust)", 2, ["-integrator", "implicit"]))
    cases += [] if snes_only else [("TS alpha2, fixed dt", 2, ["-integrator", "ts", "-ts_type", "alpha2"] + fixed_dt),
              ("TS bdf2, fixed dt", 2, ["-integrator", "ts", "-ts_type", "bdf", "-ts_bdf_order", "2"] + fixed_dt),
              ("barrier contact (trust, floor)", 2, floor)]
    print(f"bench_implicit: {grid} x {grid} = {grid * grid} nodes, {steps} steps; load average before: "
          + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    print("uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    sys.stdout.flush()
    if compare is not None:
        return compare_paths(compare, cases, base, env, steps, only)
    sys.stdout.flush()
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, n, extra) in enumerate(cases):
            print(f"\n=== {name}, {n} rank(s): {' '.join(extra)}")
            sys.stdout.flush()
            res[(name, n)] = run(n, base + extra, env, tmp, f"c{k}")
        small_args = ["-options_file", OPTS, "-steps", "12", "-da_grid_x", "65", "-da_grid_y", "65",
                      "-sheet_size", "640,640", "-bench_quick"] + argv
        print("\n=== the fixed per-step cost: 65 x 65, 1 rank")
        small = {"semi-implicit": run(1, small_args, env, tmp, "s0"),
                 "implicit SNES": run(1, small_args + snes, env, tmp, "s1")}
        # the scaling exponents: 1 rank at grid/4 and grid/2 (h = 10, the same S) with this grid
        sizes = [] if skip_scaling else [(grid - 1) // 4 + 1, (grid - 1) // 2 + 1]
        scal = {"semi-implicit": {}, "implicit SNES": {}}
        for g in sizes:
            args = ["-options_file", OPTS, "-steps", str(steps), "-da_grid_x", str(g), "-da_grid_y", str(g),
                    "-sheet_size", f"{h * (g - 1):g},{h * (g - 1):g}", "-bench_quick"] + argv
            print(f"\n=== scaling: {g} x {g}, 1 rank")
            scal["semi-implicit"][g] = run(1, args, env, tmp, f"g{g}s")
            scal["implicit SNES"][g] = run(1, args + snes, env, tmp, f"g{g}i")
    print("\n=== summary; load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg())
          + "; uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    semi2, semi1 = res[("semi-implicit", 2)], res[("semi-implicit", 1)]
    print(f"{'run':40s} {'ranks':>5s} {'step ms':>8s} {'/semi':>6s} {'MatMults':>8s} {'peak MiB':>8s} "
          f"{'/semi':>6s} {'Newton':>6s} {'Krylov':>6s} {'J built':>7s} {'vs tight':>9s}")
    for (name, n), r in res.items():
        semi = semi2 if n == 2 else semi1
        newton = r["newton_its"] / r["steps"] if r.get("implicit") else 0.0
        kry = r["linear_its"] / r["steps"]
        built = r["jacobian"][0] if r.get("implicit") else 0
        print(f"{name:40s} {n:5d} {r['step_s'] * 1e3:8.1f} {r['step_s'] / semi['step_s']:6.2f} "
              f"{r['ratio']:8.1f} {r['maxrss_kb_sum'] / 1024:8.0f} {r['maxrss_kb_sum'] / semi['maxrss_kb_sum']:6.2f} "
              f"{newton:6.2f} {kry:6.2f} {built:7d} {r['tight_diff'] / r['box']:9.2g}")
    print("(step: median of steps 2..; MatMults: the step over the same run's reference 9-point MatMult; "
          "peak: ru_maxrss summed over the ranks, set-up included; J built: Jacobian assemblies in the run; "
          "vs tight: one more step at the run's tolerances against a tight solve, relative to the sheet's size; "
          "nan: not measured, the TS step runs inside TSSolve)")
    for key in ("semi-implicit", "implicit SNES"):
        one, two = res[(key, 1)], res[(key, 2)]
        print(f"{key}: 1 -> 2 ranks speedup {one['step_s'] / two['step_s']:.2f}; peak memory per node "
              f"{one['bytes_per_node']:.0f} B (1 rank), {two['bytes_per_node']:.0f} B (2 ranks)")
    import numpy as np
    for key in () if skip_scaling else ("semi-implicit", "implicit SNES"):
        pts = sorted([(r["nodes"], r["step_s"], r["ratio"]) for r in scal[key].values()]
                     + [(res[(key, 1)]["nodes"], res[(key, 1)]["step_s"], res[(key, 1)]["ratio"])])
        p_fit = np.polyfit(np.log([x[0] for x in pts]), np.log([x[1] for x in pts]), 1)[0]
        print(f"{key}, 1 rank: step " + ", ".join(f"{n}: {t * 1e3:.1f} ms ({m:.1f} MatMults)" for n, t, m in pts)
              + f"; fitted exponent p (step ~ nodes^p) = {p_fit:.2f}")
    print("\nprojection to a cluster (strong scaling of this grid, and weak scaling at this grid per rank);"
          f" network: {LATENCY * 1e6:g} us per message, {BANDWIDTH / 1e9:g} GB/s per rank, "
          f"allreduce {2 * ALLREDUCE_HOP * 1e6:g} us x log2 P, {NEIGHBOURS} neighbours per exchange, "
          f"{PY_REDUCTIONS} uncounted mpi4py reductions per step")
    for key in ("semi-implicit", "implicit SNES"):
        one, two, sm = res[(key, 1)], res[(key, 2)], small[key]
        c = two["counts"]
        print(f"  {key}: measured per step (2 ranks) {c['matmult']:.1f} MatMults, {c['scatters']:.1f} ghost "
              f"exchanges ({c['message_bytes'] / max(c['scatters'], 1e-30) / 1024:.1f} KiB each per rank), "
              f"{c['reductions']:.1f} reductions; per-node compute {(one['step_s'] - fixed(sm, one)) / one['nodes'] * 1e9:.0f} ns "
              f"(1 rank), fixed per-step cost {fixed(sm, one) * 1e3:.2f} ms (65^2 at {sm['step_s'] * 1e3:.2f} ms)")
        for P in (64, 1024):
            p = project(key, one, two, sm, P, grid)
            w = project(key, one, two, sm, P, int(round(grid * math.sqrt(P))))
            print(f"    P = {P:4d}: strong {p['n']:8.0f} nodes/rank: step {p['step'] * 1e3:8.2f} ms "
                  f"[compute {p['compute'] * 1e3:.2f}, exchanges {p['comm'] * 1e3:.3f}, reductions {p['red'] * 1e3:.3f}], "
                  f"speedup over 1 rank {one['step_s'] / p['step']:.0f}, efficiency {p['eff']:.2f};  "
                  f"weak ({grid}^2 per rank): step {w['step'] * 1e3:.1f} ms, efficiency "
                  f"{(fixed(sm, one) + (one['step_s'] - fixed(sm, one))) / w['step']:.2f}")


if __name__ == "__main__":
    main(sys.argv[1:])
