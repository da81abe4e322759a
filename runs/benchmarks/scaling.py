"""Per-step time against grid size for three solvers on 1 and 2 ranks.

    python runs/benchmarks/scaling.py [-sizes 65,129,257,513,1025] [-solvers a,b,c] [-ranks 1,2]

The scene is options/bench_1m.opts' hanging sheet (h = 10 at every size: the
sheet is (size-1) h wide, so S = 148 everywhere) with its solver options
replaced by each solver below.  Each (solver, ranks, size) is a real run
through runs/benchmarks/bench_1m.py's worker: the per-step time is the median
over the steps after the first (setup, output excluded); each point is run
twice and the faster run kept (once for MUMPS at 513^2 and 1025^2), since
other jobs on the shared machine can only add time.  Writes
runs/benchmarks/scaling.csv and scaling.png (log-log) and prints the fitted
exponent p of time ~ nodes^p, over all sizes and over the three largest.
"""
import csv
import json
import os
import subprocess
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = os.path.join(ROOT, ".venv", "bin", "python")
ENV = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
           OMPI_MCA_rmaps_base_oversubscribe="1")
H = 10.0

SOLVERS = {
    "richardson_jacobi": ["-ksp_type", "richardson", "-pc_type", "jacobi",
                          "-ksp_norm_type", "unpreconditioned"],
    "gmres_ilu": ["-solver", "gmres_ilu"],
    "mumps": ["-solver", "mumps"],
    "cg_gamg": ["-solver", "cg_gamg"],
    "cg_hypre": ["-solver", "cg_hypre"],
}


def scene(size, steps):
    L = (size - 1) * H
    return ["-options_file", os.path.join(HERE, "scaling_scene.opts"), "-da_grid_x", str(size),
            "-da_grid_y", str(size), "-sheet_size", f"{L:g},{L:g}", "-steps", str(steps)]


def steps_for(size):
    return 10 if size <= 257 else (6 if size <= 513 else 4)


def repeats_for(solver, size):
    """Runs per point (the fastest is kept: other jobs on the machine only add time);
    one for the slow direct factorisations at the two largest sizes."""
    return 1 if solver == "mumps" and size >= 513 else 2


def run_best(solver, ranks, size, tmp):
    best, err = None, None
    for k in range(repeats_for(solver, size)):
        r, e = run(solver, ranks, size, tmp, k)
        if r is None:
            err = e
        elif best is None or r["step_s"] < best["step_s"]:
            best = r
    return best, err


def run(solver, ranks, size, tmp, k=0):
    out = os.path.join(tmp, f"{solver}_{ranks}_{size}_{k}.json")
    cmd = ["mpiexec", "-n", str(ranks), PY, os.path.join(HERE, "bench_1m.py"), "-worker", "-bench_quick",
           "-json", out] + scene(size, steps_for(size)) + SOLVERS[solver]
    p = subprocess.run(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    if p.returncode != 0:
        return None, p.stderr.strip().splitlines()[-1] if p.stderr.strip() else f"exit {p.returncode}"
    with open(out) as f:
        return json.load(f), None


def fit(nodes, times):
    x, y = np.log(np.asarray(nodes, float)), np.log(np.asarray(times, float))
    return float(np.polyfit(x, y, 1)[0]) if len(x) >= 2 else float("nan")


def main(argv):
    sizes = [65, 129, 257, 513, 1025]
    solvers = ["richardson_jacobi", "gmres_ilu", "mumps"]
    ranks = [1, 2]
    for name, var in (("-sizes", "sizes"), ("-solvers", "solvers"), ("-ranks", "ranks")):
        if name in argv:
            val = argv[argv.index(name) + 1].split(",")
            if var == "solvers":
                solvers = val
            elif var == "sizes":
                sizes = [int(v) for v in val]
            else:
                ranks = [int(v) for v in val]
    print(f"scaling: sizes {sizes}, solvers {solvers}, ranks {ranks}; machine {os.cpu_count()} cores, "
          f"load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            for solver in solvers:
                for n in ranks:
                    r, err = run_best(solver, n, size, tmp)
                    if r is None:
                        print(f"  {solver:18s} {n} rank(s) {size:5d}^2: FAILED ({err})")
                        rows.append(dict(solver=solver, ranks=n, size=size, nodes=size * size, steps=0,
                                         step_s="", assembly_s="", solve_s="", linear_its="",
                                         matmult_ref_s="", step_over_matmult="", bytes_per_node="",
                                         status=f"failed: {err}"))
                        continue
                    its = float(np.mean([sum(i) for i in r["its"][1:]])) if len(r["its"]) > 1 else float("nan")
                    rows.append(dict(solver=solver, ranks=n, size=size, nodes=r["nodes"], steps=r["steps"],
                                     step_s=r["step_s"], assembly_s=r["assembly_s"], solve_s=r["solve_s"],
                                     linear_its=its, matmult_ref_s=r["matmult_ref_s"],
                                     step_over_matmult=r["ratio"], bytes_per_node=r["bytes_per_node"],
                                     status=r["status"]))
                    print(f"  {solver:18s} {n} rank(s) {size:5d}^2: step {r['step_s'] * 1e3:9.2f} ms "
                          f"(assembly {r['assembly_s'] * 1e3:7.2f}, solve {r['solve_s'] * 1e3:8.2f}; "
                          f"{its:.1f} its/step; step/MatMult {r['ratio']:.0f}; "
                          f"{r['bytes_per_node']:.0f} B/node)")
                    sys.stdout.flush()
    path = os.path.join(HERE, "scaling.csv")
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        for row in rows:
            w.writerow({k: (f"{v:.6g}" if isinstance(v, float) else v) for k, v in row.items()})
    print(f"wrote {path}")
    print("fitted exponent p of step time ~ nodes^p (all sizes; the three largest):")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 5))
    colors = dict(zip(solvers, plt.rcParams["axes.prop_cycle"].by_key()["color"]))
    for solver in solvers:
        for n in ranks:
            ok = [r for r in rows if r["solver"] == solver and r["ranks"] == n and r["steps"]]
            if not ok:
                continue
            nodes = [r["nodes"] for r in ok]
            t = [r["step_s"] for r in ok]
            p_all = fit(nodes, t)
            p_big = fit(nodes[-3:], t[-3:])
            print(f"  {solver:18s} {n} rank(s): p = {p_all:.2f} (all), {p_big:.2f} (largest 3)")
            ax.loglog(nodes, t, "o-" if n == 2 else "s--", color=colors[solver],
                      label=f"{solver}, {n} rank{'s' if n > 1 else ''} (p={p_big:.2f})")
    nodes = np.array([s * s for s in sizes], float)
    ref = [r["step_s"] for r in rows if r["steps"] and r["size"] == sizes[-1]]
    if ref:
        t1 = min(ref)
        ax.loglog(nodes, t1 * nodes / nodes[-1], ":", color="gray", label="slope 1 (linear)")
    ax.set_xlabel("nodes (size^2)")
    ax.set_ylabel("wall time per step [s]")
    ax.set_title("petscdeform semi-implicit step, hanging sheet (h = 10, S = 148)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    png = os.path.join(HERE, "scaling.png")
    fig.savefig(png, dpi=120)
    print(f"wrote {png}")
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))


if __name__ == "__main__":
    main(sys.argv[1:])
