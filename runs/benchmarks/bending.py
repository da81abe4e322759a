"""Bending solves at scale (issue 14, item 1): the semi-implicit step of Figure 6's
plate (beta = 12000, one pin, options/fig6_plate.opts) refined to 129^2 ... 1025^2,
the bending default (GMRES + geometric multigrid, `-solver mg`) against the old
default (MUMPS LU, a fresh factorisation every step, `-solver mumps`), side by side.

    python runs/benchmarks/bending.py [-sizes 129,257,513] [-ranks 1,2] [-steps 8]
                                      [-solvers default,mumps]

For every (size, ranks, solver) one run of this file in worker mode (mpiexec)
takes `-steps` steps of the plate through the real program path
(petscdeform.app.build + Simulation.run; options from the scene file and the
command line) and reads the run's own timers afterwards (Simulation.timers: one
'step' interval per time-loop iteration, 'solve' its x, y, z solves; the
slowest rank's time), median over steps 2.. (step 1 holds the one-off set-ups:
MUMPS' symbolic analysis, the multigrid hierarchy), also the mean over those
steps (it includes any preconditioner rebuild).  In the same process, after the
run, one MatMult of the run's own A_t (the 13-point bending stencil) is timed:
"MatMults/step" = step time / that MatMult, the unit the issue uses; memory is
ru_maxrss summed over the ranks, per node.  The final positions of each run are
gathered and the driver compares the multigrid run with the MUMPS run of the
same size and ranks: the largest nodal difference after the same steps, in units
of the plate's bounding-box diagonal (the issue's target: 1e-4).  The exponent p
of cost ~ nodes^p is fitted over the sizes for the step time and for the
MatMults per step (n log n would give p ~ 1.1 over these sizes).
"""
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = os.path.join(ROOT, ".venv", "bin", "python")
SCENE = os.path.join(ROOT, "options", "fig6_plate.opts")
SOLVERS = {"default": [], "mumps": ["-solver", "mumps"], "mumps_reuse": ["-solver", "mumps_reuse"]}


# --------------------------------------------------------------------------
# worker (collective)
# --------------------------------------------------------------------------
def _allmax(comm, a):
    import numpy as np
    from mpi4py import MPI
    a = np.ascontiguousarray(a, dtype=float)
    out = np.empty_like(a)
    comm.Allreduce(a, out, op=MPI.MAX)
    return out


def _matmult(PETSc, A, repeats=20):
    """Median time of one MatMult of A (slowest rank)."""
    import numpy as np
    comm = A.getComm().tompi4py()
    x = A.createVecRight()
    x.set(1.0)
    y = A.createVecLeft()
    A.mult(x, y)
    times = []
    for _ in range(repeats):
        comm.Barrier()
        t = time.perf_counter()
        A.mult(x, y)
        times.append(time.perf_counter() - t)
    return float(np.median(_allmax(comm, times)))


def worker(argv):
    import numpy as np
    k = argv.index("-json")
    json_path = argv[k + 1]
    final_path = argv[k + 2]
    del argv[k:k + 3]
    argv = [a for a in argv if a != "-worker"]
    sys.path.insert(0, ROOT)
    from petscdeform import _petsc, app
    PETSc = _petsc.init([sys.argv[0]])
    from mpi4py import MPI
    comm = PETSc.COMM_WORLD.tompi4py()
    opts = PETSc.Options()
    for key, v in app.option_pairs(argv):
        opts.setValue(key, v)
    tmp = comm.bcast(tempfile.mkdtemp(prefix="bending_") if comm.rank == 0 else None, root=0)
    opts.setValue("output", os.path.join(tmp, "bench.h5"))
    opts.setValue("quiet", "")
    sim = app.build(PETSc, "bench.h5")
    integ = sim.integrator
    stats = sim.run()
    hist = {key: _allmax(comm, np.array(sim.timers[key].history)) for key in ("step", "assembly", "solve")}
    import resource
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_sum = comm.allreduce(rss, op=MPI.SUM)
    final = sim.grid.gather_natural(sim.R)          # collective
    t_mm = _matmult(PETSc, integ.assembler.A)
    M, N = sim.grid.M, sim.grid.N
    res = dict(ranks=comm.size, size=M, nodes=M * N, steps=len(hist["step"]), status=stats.status,
               solver=integ.describe(), linear_its=stats.linear_its,
               rebuilds=getattr(integ.solver, "rebuilds", 0),
               steps_s=[float(x) for x in hist["step"]], assembly_s=[float(x) for x in hist["assembly"]],
               solve_s=[float(x) for x in hist["solve"]], matmult_s=t_mm, bytes_per_node=rss_sum * 1024.0 / (M * N))
    sim.destroy()
    if comm.rank == 0:
        np.save(final_path, final)
        with open(json_path, "w") as f:
            json.dump(res, f)
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------
def _arg(argv, name, default):
    if name in argv:
        return argv[argv.index(name) + 1]
    return default


def summarise(r):
    import numpy as np
    st = np.array(r["steps_s"][1:] or r["steps_s"])
    so = np.array(r["solve_s"][1:] or r["solve_s"])
    med, mean = float(np.median(st)), float(np.mean(st))
    return dict(step=med, step_mean=mean, solve=float(np.median(so)), mm=med / r["matmult_s"],
                mm_mean=mean / r["matmult_s"], its=r["linear_its"] / (3.0 * r["steps"]))


def fit(nodes, values):
    import numpy as np
    if len(nodes) < 2:
        return float("nan")
    return float(np.polyfit(np.log(np.asarray(nodes, float)), np.log(np.asarray(values, float)), 1)[0])


def driver(argv):
    import numpy as np
    sizes = [int(v) for v in _arg(argv, "-sizes", "129,257,513").split(",")]
    ranks = [int(v) for v in _arg(argv, "-ranks", "1,2").split(",")]
    solvers = _arg(argv, "-solvers", "default,mumps").split(",")
    steps = int(_arg(argv, "-steps", "8"))
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1")
    print(f"bending: Figure 6's plate (options/fig6_plate.opts) refined to {sizes}, {steps} steps, "
          f"ranks {ranks}, solvers {solvers}")
    print(f"machine: {os.cpu_count()} cores, load average before: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    sys.stdout.flush()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            for n in ranks:
                for s in solvers:
                    js = os.path.join(tmp, f"{s}_{n}_{size}.json")
                    fin = os.path.join(tmp, f"{s}_{n}_{size}.npy")
                    cmd = (["mpiexec", "-n", str(n), PY, os.path.abspath(__file__), "-worker", "-json", js, fin,
                            "-options_file", SCENE, "-da_grid_x", str(size), "-da_grid_y", str(size),
                            "-steps", str(steps), "-output_every", "1000000"] + SOLVERS[s])
                    t0 = time.perf_counter()
                    p = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                    if p.returncode != 0:
                        last = (p.stderr.strip().splitlines() or [f"exit {p.returncode}"])[-1]
                        print(f"  {size}^2 {n} rank(s) {s}: FAILED ({last})")
                        continue
                    with open(js) as f:
                        r = json.load(f)
                    r["final"] = np.load(fin)
                    r["wall"] = time.perf_counter() - t0
                    rows[(size, n, s)] = r
                    q = summarise(r)
                    print(f"  {size:5d}^2 {n} rank(s) {s:12s} step {q['step'] * 1e3:9.1f} ms (mean {q['step_mean'] * 1e3:9.1f}; "
                          f"solve {q['solve'] * 1e3:9.1f})  A_t MatMult {r['matmult_s'] * 1e3:6.2f} ms  "
                          f"MatMults/step {q['mm']:7.1f} (mean {q['mm_mean']:7.1f})  its/solve {q['its']:5.2f}  "
                          f"rebuilds {r['rebuilds']}  {r['bytes_per_node']:6.0f} B/node  [{r['solver']}]")
                    sys.stdout.flush()
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    print("\n=== side by side (step: median over steps 2..; MatMults/step: step / A_t MatMult of the same run) ===")
    print(f"{'size':>6s} {'ranks':>5s} | " + " | ".join(f"{s + ': ms, MatMults, its, B/node':>38s}" for s in solvers)
          + " | speed-up | diff vs mumps (of the size)")
    for size in sizes:
        for n in ranks:
            cells, q = [], {}
            for s in solvers:
                r = rows.get((size, n, s))
                if r is None:
                    cells.append(f"{'failed':>38s}")
                    continue
                q[s] = summarise(r)
                cells.append(f"{q[s]['step'] * 1e3:9.1f} {q[s]['mm']:8.1f} {q[s]['its']:6.2f} {r['bytes_per_node']:8.0f}")
            extra = ""
            if "default" in q and "mumps" in q:
                a, b = rows[(size, n, "default")]["final"], rows[(size, n, "mumps")]["final"]
                P = b.reshape(-1, 3)
                box = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
                d = float(np.abs(a - b).max())
                extra = f" | {q['mumps']['step'] / q['default']['step']:8.1f} | {d:.3g} ({d / box:.2g}; box {box:.4g})"
            print(f"{size:6d} {n:5d} | " + " | ".join(cells) + extra)
    print("\nfitted exponent p of cost ~ nodes^p over the sizes (step time; MatMults/step x nodes):")
    for s in solvers:
        for n in ranks:
            ok = [(size, summarise(rows[(size, n, s)])) for size in sizes if (size, n, s) in rows]
            if len(ok) < 2:
                continue
            nodes = [size * size for size, _ in ok]
            p_t = fit(nodes, [q["step"] for _, q in ok])
            p_m = fit(nodes, [q["mm"] * nd for (_, q), nd in zip(ok, nodes)])
            print(f"  {s:12s} {n} rank(s): p = {p_t:.2f} (step time), {p_m:.2f} (MatMults/step x nodes)")


if __name__ == "__main__":
    args = sys.argv[1:]
    if "-worker" in args:
        worker(args)
    else:
        driver(args)
