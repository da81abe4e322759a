"""Bending solves at scale (issue 14, item 1): the semi-implicit step of Figure 6's
plate (beta = 12000, one pin, options/fig6_plate.opts) refined to 129^2 ... 1025^2
(or another scene: -scene FILE, -extra "OPTIONS", grids MxN), the bending default
(geometric multigrid in the program's Richardson iteration, `-solver mg`) against
MUMPS LU every step (`-solver mumps`) and variants (SOLVERS), side by side.

    python runs/benchmarks/bending.py [-sizes 129,257,513] [-ranks 1,2] [-steps 6]
                                      [-solvers default,mumps] [-scene F] [-extra "..."]
                                      [-before DIR]

-before DIR adds the solver `before`: the default of another checkout DIR (e.g.
`git archive COMMIT | tar -x -C DIR`, its commit in DIR/COMMIT), run by DIR's own
bending.py worker beside this one's solvers in the same run (and `before_mumps`
etc.: that checkout with a named variant, if given in -solvers).

For every (grid, ranks, solver) one run of this file in worker mode (mpiexec)
takes `-steps` steps through the real program path (petscdeform.app.build +
Simulation.run; options from the scene file and the command line), with PETSc's
event log on (PETSc.Log.begin(), -pc_mg_log; neither changes a result).  Between
the steps, in the time loop's diagnostics phase (Simulation.run(on_step=...),
outside the step's timers), StepProbe times 5 MatMults of the run's own A_t and
reads PETSc's event counters of the 'solve' and 'MG Apply' stages.  Per step
(median over steps 2..; step 1 holds the one-off set-ups; "mean" includes the
rebuilds) it prints the step in A_t MatMults three ways: the solve's flops by
kind (V-cycles, the iterations' MatMults, GMRES orthogonalisation, PtAP) and one
V-cycle's by level, over one A_t MatMult's flops (load-independent); the wall
time (the run's own timers: step, assembly, solve; PETSc's event times inside
the solve) over the A_t MatMults of the same step's solve; the CPU time of the
step over that of the MatMults timed after it.  ("burst": the step over those
MatMults' wall time, the old unit, which a loaded machine distorts.)  Memory is
ru_maxrss summed over the ranks, per node.  The final positions of each run are
gathered and compared with the MUMPS run of the same grid and ranks: the
largest nodal difference, in units of the bounding-box diagonal (target 1e-4).
The exponent p of cost ~ nodes^p is fitted over the grids (n log n: p ~ 1.09).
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
SOLVERS = {"default": [],
           # the default before V(1,0): any -mg_levels_* option keeps the backward SOR sweep
           # after the coarse correction (this one changes nothing else: SOR is the type)
           "v11": ["-mg_levels_pc_type", "sor"], "mumps": ["-solver", "mumps"], "mumps_reuse": ["-solver", "mumps_reuse"],
           # the multigrid as it was before the Richardson iteration: GMRES, 2-norm error stop
           "mg_gmres": ["-ksp_type", "gmres"],
           # variants of the V-cycle (PETSc options on the default's hierarchy)
           "ssor": ["-mg_levels_pc_sor_local_symmetric"],       # SSOR before and after
           "cheby": ["-mg_levels_ksp_type", "chebyshev", "-mg_levels_pc_type", "jacobi",
                     "-mg_levels_ksp_max_it", "2"]}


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


# events read per step (PETSc's own counters: count, flops, time; -log_view's figures);
# with -pc_mg_log PCMG also logs each level's smoothing, residual and transfers
EVENTS = ("KSPSolve", "PCApply", "MatMult", "KSPGMRESOrthog", "MatPtAPNumeric", "MatPtAPSymbolic",
          "MatSOR", "MatResidual", "MatMultAdd", "MatMultTranspose", "MatSolve", "PCSetUp")
LEVEL_EVENTS = ("MGSmooth Level {}", "MGResid Level {}", "MGInterp Level {}")


class StepProbe:
    """The run's own per-step figures, taken between steps (TimeLoop's diagnostics
    phase, outside the step's timers): REPEATS MatMults of the run's A_t timed right
    after every step, so that the step and its unit see the same load; and PETSc's
    event counters of the 'solve' and 'MG Apply' stages (differences per step)."""

    REPEATS = 5

    def __init__(self, PETSc, sim, levels):
        self.PETSc, self.sim = PETSc, sim
        self.A = sim.integrator.assembler.A
        self.comm = self.A.getComm().tompi4py()
        self.x = self.A.createVecRight()
        self.x.set(1.0)
        self.y = self.A.createVecLeft()
        Log = PETSc.Log
        self.stages = {"solve": sim.timers["solve"].stage.id, "mg": Log.Stage("MG Apply").id,
                       "diag": sim.timers["diagnostics"].stage.id}
        names = list(EVENTS) + [f.format(l) for l in range(levels) for f in LEVEL_EVENTS]
        self.events = {n: Log.Event(n) for n in names}
        self.last = self._counters()
        self.mm_s, self.mm_flops, self.per_step = [], [], []
        self.mm_cpu, self.step_cpu = [], []
        self.cpu_mark = time.process_time()

    def _counters(self):
        out = {}
        for n, ev in self.events.items():
            for st, sid in self.stages.items():
                if st == "diag" and n != "MatMult":
                    continue
                i = ev.getPerfInfo(sid)
                out[(st, n)] = (i["count"], i["flops"], i["time"])
        return out

    def __call__(self, k, t, dt, result):
        import numpy as np
        A, x, y, comm = self.A, self.x, self.y, self.comm
        cpu_step = time.process_time() - self.cpu_mark      # CPU time since the last probe: the step
        times, cpu = [], []
        for _ in range(self.REPEATS):
            comm.Barrier()
            t0, c0 = time.perf_counter(), time.process_time()
            A.mult(x, y)
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
        now = self._counters()
        d = {key: tuple(a - b for a, b in zip(now[key], self.last[key])) for key in now}
        self.last = self._counters()            # after the MatMults above
        if result is None:
            self.cpu_mark = time.process_time()
            return                              # before the first step
        self.mm_s.append(float(np.median(_allmax(comm, times))))
        self.mm_cpu.append(float(np.median(_allmax(comm, cpu))))
        self.step_cpu.append(float(_allmax(comm, [cpu_step])[0]))
        cnt, fl, _ = d[("diag", "MatMult")]
        self.mm_flops.append(comm.allreduce(fl) / max(cnt, 1))
        # per step: (count, flops summed over the ranks, time of the slowest rank)
        keys = sorted(k for k in d if k[0] != "diag")
        vals = np.array([d[k] for k in keys], float)
        fl = np.empty(len(keys))
        comm.Allreduce(np.ascontiguousarray(vals[:, 1]), fl)
        tm = _allmax(comm, vals[:, 2])
        self.per_step.append({f"{st}:{n}": (float(c), float(f), float(tt))
                              for (st, n), c, f, tt in zip(keys, vals[:, 0], fl, tm)})
        self.cpu_mark = time.process_time()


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
    PETSc.Log.begin()                   # PETSc's event counters (what -log_view prints)
    from mpi4py import MPI
    comm = PETSc.COMM_WORLD.tompi4py()
    opts = PETSc.Options()
    for key, v in app.option_pairs(argv):
        opts.setValue(key, v)
    opts.setValue("pc_mg_log", "")      # per-level events; changes no result
    tmp = comm.bcast(tempfile.mkdtemp(prefix="bending_") if comm.rank == 0 else None, root=0)
    opts.setValue("output", os.path.join(tmp, "bench.h5"))
    opts.setValue("quiet", "")
    sim = app.build(PETSc, "bench.h5")
    integ = sim.integrator
    mg = getattr(integ.solver, "mg", None)
    probe = StepProbe(PETSc, sim, mg.nlevels if mg is not None else 0)
    stats = sim.run(on_step=probe)
    hist = {key: _allmax(comm, np.array(sim.timers[key].history)) for key in ("step", "assembly", "solve")}
    import resource
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    rss_sum = comm.allreduce(rss, op=MPI.SUM)
    final = sim.grid.gather_natural(sim.R)          # collective
    M, N = sim.grid.M, sim.grid.N
    res = dict(ranks=comm.size, size=M, nodes=M * N, steps=len(hist["step"]), status=stats.status,
               solver=integ.describe(), linear_its=stats.linear_its,
               rebuilds=getattr(integ.solver, "rebuilds", 0),
               levels=mg.nlevels if mg is not None else 0,
               steps_s=[float(x) for x in hist["step"]], assembly_s=[float(x) for x in hist["assembly"]],
               solve_s=[float(x) for x in hist["solve"]], mm_s=probe.mm_s, mm_flops=probe.mm_flops,
               mm_cpu=probe.mm_cpu, step_cpu=probe.step_cpu,
               events=probe.per_step, bytes_per_node=rss_sum * 1024.0 / (M * N))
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
    """Medians over steps 2.. (step 1 holds the one-off set-ups) of the step's figures
    in units of the A_t MatMult timed right after the same step (time) and of its
    flops (work); `mean` includes the steps with a preconditioner rebuild."""
    import numpy as np
    sl = slice(1, None) if r["steps"] > 1 else slice(None)
    mm = np.array(r["mm_s"])[sl]
    F1 = float(np.median(r["mm_flops"]))
    ev = r["events"][sl]

    def t(name):            # an event's time per step in MatMults
        return np.array([e.get(name, (0, 0, 0))[2] for e in ev]) / mm

    def f(name):            # an event's flops per step in MatMults
        return np.array([e.get(name, (0, 0, 0))[1] for e in ev]) / F1

    def c(name):
        return np.array([e.get(name, (0, 0, 0))[0] for e in ev])

    st, asm, so = (np.array(r[k])[sl] for k in ("steps_s", "assembly_s", "solve_s"))
    # the unit of the wall-clock ratios: the A_t MatMults inside the same step's solve
    # (PETSc's MatMult event of the 'solve' stage: the iterations' residuals), which see
    # the step's share of the cores; the MatMults timed right after the step (mm) run
    # in one short burst that the scheduler rarely interrupts, so under load they are
    # faster than the step's own (MUMPS has no MatMult in its solve: then they are used)
    n_in = c("solve:MatMult")
    t_in = np.array([e.get("solve:MatMult", (0, 0, 0))[2] for e in ev])
    unit = np.where(n_in > 0, t_in / np.maximum(n_in, 1), mm)
    cpu = np.array(r["step_cpu"])[sl] / np.array(r["mm_cpu"])[sl]
    q = dict(step=float(np.median(st)), step_mean=float(np.mean(st)), solve=float(np.median(so)),
             mm_s=float(np.median(unit)), mm=float(np.median(st / unit)), mm_mean=float(np.mean(st / unit)),
             mm_cpu=float(np.median(cpu)), mm_burst=float(np.median(st / mm)),
             its=r["linear_its"] / (3.0 * r["steps"]))
    mm = unit
    ptap = t("solve:MatPtAPNumeric") + t("solve:MatPtAPSymbolic")
    parts = dict(assembly=asm / mm, vcycles=t("solve:PCApply"), outer_matmult=t("solve:MatMult"),
                 orthog=t("solve:KSPGMRESOrthog"), ptap=ptap)
    parts["solve_other"] = so / mm - parts["vcycles"] - parts["outer_matmult"] - parts["orthog"] - ptap
    parts["step_other"] = (st - asm - so) / mm
    q["time"] = {k: (float(np.median(v)), float(np.mean(v))) for k, v in parts.items()}
    ncyc = c("solve:PCApply")
    q["cycles"] = float(np.median(ncyc))
    fcyc = f("solve:PCApply")
    q["flops"] = {k: (float(np.median(v)), float(np.mean(v))) for k, v in dict(
        solve=np.maximum(f("solve:KSPSolve"), fcyc + f("solve:MatMult")) + f("solve:MatPtAPNumeric"), vcycles=fcyc,
        outer_matmult=f("solve:MatMult"), orthog=f("solve:KSPGMRESOrthog"), ptap=f("solve:MatPtAPNumeric")).items()}
    q["per_cycle"] = float(np.sum(fcyc) / max(np.sum(ncyc), 1))
    # one V-cycle's flops by level, finest first (smoothing, residual, transfers)
    L = r.get("levels", 0)
    q["levels"], q["level_time"] = [], []
    for l in range(L - 1, -1, -1):
        w = sum(np.sum(f("mg:" + e.format(l))) for e in LEVEL_EVENTS)
        q["levels"].append(float(w / max(np.sum(ncyc), 1)))
        w = sum(np.sum(t("mg:" + e.format(l))) for e in LEVEL_EVENTS)
        q["level_time"].append(float(w / max(np.sum(ncyc), 1)))
    return q


def breakdown(q):
    tm, fl = q["time"], q["flops"]
    a = ("    time in MatMults (median; mean with rebuilds): " + ", ".join(
        f"{k} {v[0]:.1f} ({v[1]:.1f})" for k, v in tm.items()))
    b = (f"    flops in MatMults: solve {fl['solve'][0]:.1f} ({fl['solve'][1]:.1f}) = {q['cycles']:.0f} "
         f"V-cycles x {q['per_cycle']:.1f} + outer MatMults {fl['outer_matmult'][0]:.1f} + orthog "
         f"{fl['orthog'][0]:.1f} + PtAP {fl['ptap'][0]:.1f} ({fl['ptap'][1]:.1f})")
    if q["levels"]:
        b += "; V-cycle by level, finest first: " + " ".join(f"{x:.2f}" for x in q["levels"])
        b += ("\n    one V-cycle's wall time by level in MatMults, finest first: "
              + " ".join(f"{x:.2f}" for x in q["level_time"]) + f" (sum {sum(q['level_time']):.2f}, "
              f"whole V-cycle {tm['vcycles'][0] / max(q['cycles'], 1):.2f})")
    return a + "\n" + b


def fit(nodes, values):
    import numpy as np
    if len(nodes) < 2:
        return float("nan")
    return float(np.polyfit(np.log(np.asarray(nodes, float)), np.log(np.asarray(values, float)), 1)[0])


def driver(argv):
    import numpy as np
    # "129" (a square grid) or "256x129"
    sizes = [tuple(int(x) for x in v.split("x")) if "x" in v else (int(v), int(v))
             for v in _arg(argv, "-sizes", "129,257,513").split(",")]
    scene = _arg(argv, "-scene", SCENE)
    extra = _arg(argv, "-extra", "").split()
    ranks = [int(v) for v in _arg(argv, "-ranks", "1,2").split(",")]
    solvers = _arg(argv, "-solvers", "default,mumps").split(",")
    steps = int(_arg(argv, "-steps", "8"))
    before = _arg(argv, "-before", None)
    if before is not None:
        before = os.path.abspath(before)
        SOLVERS["before"] = []
        for k in list(SOLVERS):
            if k not in ("default", "before"):
                SOLVERS["before_" + k] = SOLVERS[k]
        if "before" not in solvers:
            solvers.insert(0, "before")
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1")
    name = lambda sz: f"{sz[0]}^2" if sz[0] == sz[1] else f"{sz[0]}x{sz[1]}"
    print(f"bending: {os.path.relpath(scene, ROOT)} {' '.join(extra)} on the grids "
          f"{', '.join(name(z) for z in sizes)}, {steps} steps, ranks {ranks}, solvers {solvers}")
    print(f"machine: {os.cpu_count()} cores, load average before: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    print("uptime: " + subprocess.run(["uptime"], stdout=subprocess.PIPE, text=True).stdout.strip())
    if before is not None:
        desc = "?"
        if os.path.isfile(os.path.join(before, "COMMIT")):
            desc = open(os.path.join(before, "COMMIT")).read().strip()
        print(f"'before': the default of the checkout {before} (commit {desc}), its own bending.py worker")
    sys.stdout.flush()
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for size in sizes:
            for n in ranks:
                for s in solvers:
                    js = os.path.join(tmp, f"{s}_{n}_{size[0]}x{size[1]}.json")
                    fin = os.path.join(tmp, f"{s}_{n}_{size[0]}x{size[1]}.npy")
                    script = os.path.abspath(__file__)
                    if s.startswith("before"):   # another checkout's (-before DIR) default, or
                        script = os.path.join(before, "runs", "benchmarks", "bending.py")   # before_mumps...
                    cmd = (["mpiexec", "-n", str(n), PY, script, "-worker", "-json", js, fin,
                            "-options_file", scene] + extra + ["-da_grid_x", str(size[0]), "-da_grid_y", str(size[1]),
                            "-steps", str(steps), "-output_every", "1000000"] + SOLVERS[s])
                    t0 = time.perf_counter()
                    p = subprocess.run(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
                    if p.returncode != 0:
                        lines = p.stderr.strip().splitlines() or [f"exit {p.returncode}"]
                        errs = [ln for ln in lines if "error" in ln.lower() and not ln.startswith("-")]
                        last = (errs or lines)[-1]
                        print(f"  {name(size)} {n} rank(s) {s}: FAILED ({last})")
                        continue
                    with open(js) as f:
                        r = json.load(f)
                    r["final"] = np.load(fin)
                    r["wall"] = time.perf_counter() - t0
                    rows[(size, n, s)] = r
                    q = summarise(r)
                    print(f"  {name(size):>9s} {n} rank(s) {s:10s} step {q['step'] * 1e3:9.1f} ms (mean {q['step_mean'] * 1e3:9.1f}; "
                          f"solve {q['solve'] * 1e3:9.1f})  A_t MatMult {q['mm_s'] * 1e3:6.2f} ms  "
                          f"MatMults/step {q['mm']:7.1f} (mean {q['mm_mean']:7.1f}; CPU time {q['mm_cpu']:6.1f}; "
                          f"burst {q['mm_burst']:7.1f})  its/solve {q['its']:5.2f}  "
                          f"rebuilds {r['rebuilds']}  {r['bytes_per_node']:6.0f} B/node  [{r['solver']}]")
                    print(breakdown(q))
                    sys.stdout.flush()
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    print("uptime: " + subprocess.run(["uptime"], stdout=subprocess.PIPE, text=True).stdout.strip())
    print("\n=== side by side (median over steps 2..): step ms; MatMults/step by wall time (unit: the A_t MatMults "
          "inside the step's solve) and by CPU time; the solve's flops in A_t MatMults (load-independent); "
          "its/solve; B/node ===")
    print(f"{'grid':>9s} {'ranks':>5s} | " + " | ".join(f"{s + ': ms, wall, CPU, flops, its, B/node':>50s}" for s in solvers)
          + " | each against mumps: speed-up, max difference (of the size)")
    for size in sizes:
        for n in ranks:
            cells, q = [], {}
            for s in solvers:
                r = rows.get((size, n, s))
                if r is None:
                    cells.append(f"{'failed':>50s}")
                    continue
                q[s] = summarise(r)
                cells.append(f"{q[s]['step'] * 1e3:9.1f} {q[s]['mm']:7.1f} {q[s]['mm_cpu']:7.1f} "
                             f"{q[s]['flops']['solve'][0]:8.1f} {q[s]['its']:5.2f} {r['bytes_per_node']:7.0f}")
            tail = ""
            if "mumps" in q:
                for s in q:
                    if s == "mumps":
                        continue
                    a, b = rows[(size, n, s)]["final"], rows[(size, n, "mumps")]["final"]
                    P = b.reshape(-1, 3)
                    box = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
                    d = float(np.abs(a - b).max())
                    tail += f" | {s}: {q['mumps']['step'] / q[s]['step']:5.1f}x, {d:.3g} ({d / box:.2g}; box {box:.4g})"
            print(f"{name(size):>9s} {n:5d} | " + " | ".join(cells) + tail)
            others = [s for s in solvers if s != "mumps" and (size, n, s) in rows]
            for a_, b_ in [(a_, b_) for i_, a_ in enumerate(others) for b_ in others[i_ + 1:]]:
                a, b = rows[(size, n, a_)]["final"], rows[(size, n, b_)]["final"]
                P = b.reshape(-1, 3)
                box = float(np.linalg.norm(P.max(axis=0) - P.min(axis=0)))
                d = float(np.abs(a - b).max())
                print(f"{'':>9s} {'':>5s}   max difference {a_} - {b_}: {d:.3g} ({d / box:.2g} of the size)")
    print("\nfitted exponent p of cost ~ nodes^p over the grids (n log n: p = 1 + 1/ln(n), about 1.09 here):")
    for s in solvers:
        for n in ranks:
            ok = [(size, summarise(rows[(size, n, s)])) for size in sizes if (size, n, s) in rows]
            if len(ok) < 2:
                continue
            nodes = [size[0] * size[1] for size, _ in ok]
            p_t = fit(nodes, [q["step"] for _, q in ok])
            p_c = fit(nodes, [q["mm_cpu"] * nd for (_, q), nd in zip(ok, nodes)])
            p_f = fit(nodes, [q["flops"]["solve"][0] * nd for (_, q), nd in zip(ok, nodes)])
            print(f"  {s:12s} {n} rank(s): p = {p_t:.2f} (step wall time), {p_c:.2f} (step CPU time / MatMult "
                  f"x nodes), {p_f:.2f} (solve flops)")


if __name__ == "__main__":
    args = sys.argv[1:]
    if "-worker" in args:
        worker(args)
    else:
        driver(args)
