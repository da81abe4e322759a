"""One-million-node benchmark of the semi-implicit step (issue 6, Performance).

    python runs/benchmarks/bench_1m.py [-repeats 3] [-steps 8] [extra petscdeform options]
    python runs/benchmarks/bench_1m.py -compare_solvers     (the solver choice, 2 ranks)

runs, back to back, `mpiexec -n 2` and `mpiexec -n 1` of this file in worker
mode on options/bench_1m.opts (1025 x 1025 hanging sheet) and prints:
  - one step's wall time on 2 ranks (median over the steps after the first;
    setup, output and diagnostics excluded), split into assembly / solve / rest;
  - in the same run, one MatMult of a 1025^2 scalar DMDA matrix with the 3x3
    box (9-point) stencil, AIJ, and the ratio step / MatMult (target <= 40);
  - the 1-rank step time and the 1 -> 2 rank speedup (target >= 1.7);
  - the peak memory (ru_maxrss, summed over ranks) per node (target <= 1.5 KB);
  - the linear iterations, and what the solver tolerance means: one more step
    from the final state taken at the run's rtol and again at rtol 1e-14, and
    the largest nodal difference.

Worker mode (collective; what the driver runs):
    mpiexec -n 2 python runs/benchmarks/bench_1m.py -worker [-json F] [-bench_quick] [options]
The worker runs the real program path (petscdeform.app.build + Simulation.run)
untouched and reads the run's own timers afterwards (petscdeform/timing.py,
Simulation.timers: the duration of every interval of a phase): one step is one
'step' interval (a time-loop iteration without output), assembly and solve one
'assembly' / 'solve' interval each per step.  The Krylov iterations of every solve
are counted by a KSP monitor on the solver's KSP (sim.integrator.solver.ksp).
-bench_quick (scaling.py, scipy_baseline.py) skips the tolerance check.
"""
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
OPTS = os.path.join(ROOT, "options", "bench_1m.opts")
PY = os.path.join(ROOT, ".venv", "bin", "python")


# --------------------------------------------------------------------------
# worker
# --------------------------------------------------------------------------
def allmax(comm, a, op=None):
    """Elementwise MPI reduction (MAX by default) of a float array, on every rank."""
    import numpy as np
    from mpi4py import MPI
    a = np.ascontiguousarray(a, dtype=float)
    out = np.empty_like(a)
    comm.Allreduce(a, out, op=op or MPI.MAX)
    return out


def peak_memory_kb():
    """(ru_maxrss, VmHWM) of this process in KiB."""
    import resource
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    hwm = rss
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    hwm = int(line.split()[1])
    except OSError:
        pass
    return rss, hwm


def reference_matmult(PETSc, M, N, repeats=30, cpu=None):
    """Median time of one MatMult of the M x N scalar DMDA AIJ matrix with the
    3x3 box stencil (9 nonzeros per interior row), values of a 9-point operator."""
    import numpy as np
    da = PETSc.DMDA().create(dim=2, dof=1, sizes=(M, N), stencil_type=PETSc.DMDA.StencilType.BOX,
                             stencil_width=1, comm=PETSc.COMM_WORLD)
    A = da.createMatrix()               # DMDA preallocation: the full 9-point box
    (xs, xe), (ys, ye) = da.getRanges()
    (gxs, gxe), (gys, gye) = da.getGhostRanges()
    gidx = np.asarray(da.getLGMap().getIndices()).reshape(gye - gys, gxe - gxs)
    jj, ii = np.meshgrid(np.arange(ys, ye), np.arange(xs, xe), indexing="ij")
    cols, vals = [], []
    for dn in (-1, 0, 1):
        for dm in (-1, 0, 1):
            ok = (jj + dn >= 0) & (jj + dn < N) & (ii + dm >= 0) & (ii + dm < M)
            c = gidx[np.clip(jj + dn - gys, 0, gye - gys - 1), np.clip(ii + dm - gxs, 0, gxe - gxs - 1)]
            cols.append(np.where(ok, c, -1).reshape(-1))
            vals.append(np.full(ok.size, 8.5 if dn == dm == 0 else -1.0))
    cols = np.stack(cols, 1)
    vals = np.stack(vals, 1)
    order = np.argsort(cols, axis=1)
    cols = np.take_along_axis(cols, order, 1)
    vals = np.take_along_axis(vals, order, 1)
    keep = cols >= 0
    indptr = np.concatenate([[0], np.cumsum(keep.sum(1))]).astype(PETSc.IntType)
    A.setValuesCSR(indptr, cols[keep].astype(PETSc.IntType), vals[keep])
    A.assemble()
    del cols, vals, order, keep
    x = A.createVecRight()
    x.set(1.0)
    y = A.createVecLeft()
    comm = PETSc.COMM_WORLD.tompi4py()
    for _ in range(3):
        A.mult(x, y)
    times, cpus = [], []
    for _ in range(repeats):
        comm.Barrier()
        t, c = time.perf_counter(), time.process_time()
        A.mult(x, y)
        times.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    times = allmax(comm, times)
    if cpu is not None:         # the CPU time of one MatMult (median over repeats of the slowest rank)
        cpu.append(float(np.median(allmax(comm, cpus))))
    nnz = A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"]
    A.destroy()
    da.destroy()
    return float(np.median(times)), int(nnz)


def own_matmult(PETSc, A, repeats=30):
    import numpy as np
    comm = PETSc.COMM_WORLD.tompi4py()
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
    return float(np.median(allmax(comm, times)))


def worker(argv):
    import numpy as np
    json_path = None
    if "-json" in argv:
        k = argv.index("-json")
        json_path = argv[k + 1]
        del argv[k:k + 2]
    quick = "-bench_quick" in argv        # scaling runs: no tolerance check
    argv = [a for a in argv if a not in ("-worker", "-bench_quick")]
    sys.path.insert(0, ROOT)
    from petscdeform import _petsc, app
    PETSc = _petsc.init([sys.argv[0]])
    PETSc.Log.begin()       # PETSc's event counts (MatMults, messages, reductions), as -log_view's
    from mpi4py import MPI
    comm = PETSc.COMM_WORLD.tompi4py()
    rank, size = comm.rank, comm.size
    opts = PETSc.Options()
    for k, v in app.option_pairs(argv):        # -options_file expanded, as the program reads it
        opts.setValue(k, v)
    tmp = tempfile.mkdtemp(prefix="bench1m_") if rank == 0 else None
    tmp = comm.bcast(tmp, root=0)
    opts.setValue("output", os.path.join(tmp, "bench.h5"))
    opts.setValue("quiet", "")
    t0 = time.perf_counter()
    sim = app.build(PETSc, "bench.h5")
    comm.Barrier()
    t_setup = time.perf_counter() - t0
    integ = sim.integrator
    implicit = sim.cfg.integrator in ("implicit", "ts")      # ts: Newton inside a PETSc TS
    ts = sim.cfg.integrator == "ts"
    if ts:
        ksp = integ.ksp
    elif implicit:
        ksp = integ.ksp if integ.globalization == "snes" else integ.min_ksp
    else:
        ksp = integ.solver.ksp
    solve_its = []          # Krylov iterations of every linear solve, in order (x, y, z per step)

    def count_iterations(ksp_, it, rnorm):
        if it == 0:         # a solve starts (a direct solve reports 0 and 1)
            solve_its.append(0)
        else:
            solve_its[-1] = it
    ksp.setMonitor(count_iterations)
    stats = sim.run()
    ksp.cancelMonitor()
    sec = sim.timers.seconds()          # the run's (the tolerance check below adds steps)
    jac = (getattr(integ, "jacobian_builds", 0), getattr(integ, "jacobian_reuses", 0))
    # the run's own timers: one interval per step of each phase (no step is rejected
    # here); the implicit step's 'assembly' intervals (residuals, Jacobians) lie
    # inside its 'solve' interval, several per step: their per-step mean is reported
    hist = {k: np.array(sim.timers[k].history) for k in ("step", "assembly", "solve")}
    nsteps = len(hist["step"])
    if implicit:
        if sum(solve_its) != stats.linear_its:
            raise SystemExit(f"bench_1m: {sum(solve_its)} Krylov iterations counted, "
                             f"{stats.linear_its} in RunStats")
        its = []
    else:
        if len(solve_its) != 3 * nsteps or sum(solve_its) != stats.linear_its:
            raise SystemExit(f"bench_1m: {len(solve_its)} solves ({sum(solve_its)} iterations) counted for "
                             f"{nsteps} steps ({stats.linear_its} iterations in RunStats)")
        its = [solve_its[3 * i:3 * i + 3] for i in range(nsteps)]
    per = {"loop": allmax(comm, hist["step"])}
    cpu_steps = getattr(sim.timers["step"], "cpu_history", None)    # None: an older tree
    cpu_steps = None if cpu_steps is None else allmax(comm, np.array(cpu_steps))
    if not implicit:
        per["assembly"] = allmax(comm, hist["assembly"])
        per["solve"] = allmax(comm, hist["solve"])
    skip = 1 if nsteps > 2 else 0          # step 1 holds the one-off symbolic set-ups
    # PETSc's own counts over the step's phases (its log stages; -log_view's columns):
    # MatMults, ghost exchanges (VecScatterBegin, inside MatMult and DMGlobalToLocal),
    # the messages and bytes they sent and the reductions, per step
    counts = stage_counts(PETSc, sim.timers, ("step", "assembly", "solve"))
    # the three-coordinate Richardson-Jacobi solve reduces its norms itself (mpi4py), not in a Vec event
    counts["solver_reductions"] = float(getattr(getattr(integ, "solver", None), "reductions", 0)) \
        if not implicit and size > 1 else 0.0
    counts["reductions"] += counts["solver_reductions"]
    counts = {k: float(comm.allreduce(v, op=MPI.SUM)) / size / max(nsteps, 1) for k, v in counts.items()}
    events = event_times(PETSc, comm, sim.timers, ("step", "assembly", "solve"), nsteps)
    rss, hwm = peak_memory_kb()
    rss_sum = comm.allreduce(rss, op=MPI.SUM)
    hwm_sum = comm.allreduce(hwm, op=MPI.SUM)
    rss_max = comm.allreduce(rss, op=MPI.MAX)
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    lo = allmax(comm, R.min(axis=0), MPI.MIN)
    hi = allmax(comm, R.max(axis=0))
    box = float(np.linalg.norm(hi - lo))
    # what the tolerance means: one more step from the final state through the
    # integrator's interface (step(Rg, R, V, F, dt)), at the run's rtol and at 1e-14
    # (implicit: Newton to 1e-11 of its first residual, a fresh Jacobian, Krylov 1e-12)
    rtol, atol, dtol, maxit = ksp.getTolerances()
    err, tight_its = float("nan"), []
    if not quick and not ts:             # (the TS step runs inside TSSolve: not measured)
        Rg = sim.grid.ghosted(sim.R)
        V = sim.V.getArray(readonly=True).reshape(-1, 3).copy()
        F = sim.forces(Rg, R)
        loose = integ.step(Rg, R, V, F, sim.cfg.dt)
        if implicit:
            tight = tight_implicit_step(integ, Rg, R, V, F, sim.cfg.dt)
            tight_its = [int(tight.newton_its), int(tight.linear_its)]
        else:
            ksp.setTolerances(rtol=1e-14, atol=1e-300, max_it=10000)
            tight = integ.step(Rg, R, V, F, sim.cfg.dt)
            tight_its = list(integ.solver.iterations)
            ksp.setTolerances(rtol=rtol, atol=atol, max_it=maxit)
        err = comm.allreduce(float(np.abs(tight.R - loose.R).max()), op=MPI.MAX)
    A = integ.system.J if ts else integ.J if implicit else integ.assembler.A
    own_nnz = int(A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"])
    t_own = own_matmult(PETSc, A)
    M, N = sim.grid.M, sim.grid.N
    describe = integ.describe()
    ksp_type, pc_type = ksp.getType(), ksp.getPC().getType()
    local_nodes = comm.allgather(int(np.prod(sim.grid.patch.owned_shape)))
    del A, ksp, integ
    sim.destroy()
    ref_cpu = []
    t_ref, ref_nnz = reference_matmult(PETSc, M, N, cpu=ref_cpu)
    med = {k: float(np.median(v[skip:])) for k, v in per.items()}
    if implicit:           # the phases' mean per step (several intervals each)
        med["assembly"] = float(comm.allreduce(sec["assembly"], op=MPI.MAX)) / nsteps
        med["solve"] = float(comm.allreduce(sec["solve"], op=MPI.MAX)) / nsteps - med["assembly"]
    res = dict(ranks=size, grid=[M, N], nodes=M * N, steps=nsteps, solver=describe,
               ksp_type=ksp_type, pc_type=pc_type, rtol=rtol, setup_s=t_setup,
               status=stats.status, step_s=med["loop"],
               assembly_s=med["assembly"], solve_s=med["solve"],
               step_first_s=float(per["loop"][0]), steps_s=[float(x) for x in per["loop"]],
               its=its, matmult_ref_s=t_ref, matmult_ref_nnz=ref_nnz,
               matmult_own_s=t_own, own_nnz=own_nnz, ratio=med["loop"] / t_ref,
               maxrss_kb_sum=rss_sum, vmhwm_kb_sum=hwm_sum, maxrss_kb_max=rss_max,
               bytes_per_node=rss_sum * 1024.0 / (M * N),
               tight_diff=err, tight_its=tight_its, box=box, implicit=implicit,
               newton_its=stats.newton_its, linear_its=stats.linear_its, jacobian=jac, counts=counts,
               events=events,
               step_cpu_s=None if cpu_steps is None else float(np.median(cpu_steps[skip:])),
               matmult_ref_cpu_s=ref_cpu[0],
               local_nodes=local_nodes)
    if rank == 0:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
        if json_path:
            with open(json_path, "w") as f:
                json.dump(res, f)
        report_run(res)
    return res


def stage_counts(PETSc, timers, phases):
    """This rank's PETSc event counts summed over the phases' log stages: MatMult calls,
    ghost exchanges (VecScatterBegin: MatMult's and DMGlobalToLocal's), the messages
    and bytes they sent, and the reductions of the leaf vector events."""
    out = dict(matmult=0, products=0, scatters=0, messages=0, message_bytes=0, reductions=0)
    red_events = ("VecNorm", "VecDot", "VecMDot", "VecTDot", "VecNormalize", "VecReduceComm")
    for ph in phases:
        sid = timers[ph].stage.id
        for name, keys in (("MatMult", (("matmult", "count"),)), ("MatMatMultNum", (("products", "count"),)),
                           ("VecScatterBegin", (("scatters", "count"), ("messages", "numMessages"),
                                                ("message_bytes", "messageLength")))):
            info = PETSc.Log.Event(name).getPerfInfo(sid)
            for k, f in keys:
                out[k] += float(info[f])
        for name in red_events:
            out["reductions"] += float(PETSc.Log.Event(name).getPerfInfo(sid)["numReductions"])
    return out


# the step's parts: the program's own log events (petscdeform.timing.EVENTS) and PETSc's
PETSC_EVENTS = ("KSPSolve", "MatMult", "MatMatMultNum", "PCSetUp", "PCApply", "VecNorm", "VecCopy", "VecScatterBegin",
                "DMGlobalToLocal")


def event_times(PETSc, comm, timers, phases, nsteps):
    """{event: (calls per step, seconds per step)} summed over the phases' log stages;
    the time is the slowest rank's (mean over all the run's steps), the calls rank 0's."""
    from mpi4py import MPI
    try:
        from petscdeform.timing import EVENTS
    except ImportError:     # an older tree (membrane_step.py's "before"): PETSc's events only
        EVENTS = {}
    out = {}
    for name in tuple(EVENTS) + PETSC_EVENTS:
        ev = PETSc.Log.Event(name)
        calls = t = 0.0
        for ph in phases:
            info = ev.getPerfInfo(timers[ph].stage.id)
            calls += float(info["count"])
            t += float(info["time"])
        t = comm.allreduce(t, op=MPI.MAX)
        out[name] = (calls / max(nsteps, 1), t / max(nsteps, 1))
    return out


def tight_implicit_step(integ, Rg, R, V, F, dt):
    """The implicit step from (R, V) again, solved tightly: Newton to 1e-11 of its
    first residual with a fresh Jacobian at every iteration and Krylov at rtol 1e-12;
    the run's tolerances are restored afterwards."""
    if integ.globalization == "snes":
        snes, ksp = integ.snes, integ.ksp
        st, kt = snes.getTolerances(), ksp.getTolerances()
        saved = (integ.user_atol, integ.user_ksp_atol, integ.jacobian_policy)
        integ.user_atol = integ.user_ksp_atol = True
        integ.jacobian_policy = "fresh"
        snes.setTolerances(rtol=1e-11, atol=1e-300, stol=1e-16, max_it=50)
        ksp.setTolerances(rtol=1e-12, atol=1e-300, max_it=10000)
        try:
            return integ.step(Rg, R, V, F, dt)
        finally:
            integ.user_atol, integ.user_ksp_atol, integ.jacobian_policy = saved
            snes.setTolerances(rtol=st[0], atol=st[1], stol=st[2], max_it=st[3])
            ksp.setTolerances(rtol=kt[0], atol=kt[1], divtol=kt[2], max_it=kt[3])
    mz, ksp = integ.minimizer, integ.min_ksp
    saved = (mz.rtol, integ.cfg, ksp.getTolerances(), getattr(integ, "jacobian_policy", None),
             getattr(integ, "user_ksp_atol", None), getattr(mz, "ksp_atol", None))
    import dataclasses
    integ.cfg = dataclasses.replace(integ.cfg, snes_atol=0.0)   # potential.step reads atol from cfg
    mz.rtol = 1e-11
    integ.jacobian_policy, integ.user_ksp_atol, mz.ksp_atol = "fresh", True, None
    ksp.setTolerances(rtol=1e-12, atol=1e-300, max_it=10000)
    try:
        return integ.step(Rg, R, V, F, dt)
    finally:
        mz.rtol, integ.cfg, kt, integ.jacobian_policy, integ.user_ksp_atol, mz.ksp_atol = saved
        ksp.setTolerances(rtol=kt[0], atol=kt[1], divtol=kt[2], max_it=kt[3])


def report_run(r):
    print(f"--- {r['ranks']} rank(s), {r['grid'][0]} x {r['grid'][1]} = {r['nodes']} nodes, "
          f"{r['steps']} steps, {r['solver']} (rtol {r['rtol']:g}), status {r['status']}")
    print(f"  setup {r['setup_s']:.2f} s; first step {r['step_first_s']:.3f} s; per-step times "
          + " ".join(f"{x:.3f}" for x in r["steps_s"]))
    inner = "inside the solve, mean per step" if r.get("implicit") else "median"
    print(f"  step (median of steps 2..{r['steps']}): {r['step_s'] * 1e3:.1f} ms  "
          f"[assembly ({inner}) {r['assembly_s'] * 1e3:.1f}, solve {r['solve_s'] * 1e3:.1f}, "
          f"rest of the loop {(r['step_s'] - r['assembly_s'] - r['solve_s']) * 1e3:.1f}]")
    its = r["its"]
    if r.get("implicit"):
        b, u = r["jacobian"]
        print(f"  per step: {r['newton_its'] / r['steps']:.2f} Newton, {r['linear_its'] / r['steps']:.2f} "
              f"Krylov iterations; Jacobian assembled {b} times, reused {u} times in {r['steps']} steps")
    else:
        print("  linear iterations per step (x,y,z): " + " ".join("/".join(map(str, i)) for i in its))
    c = r.get("counts")
    if c:
        print(f"  per step (PETSc log, mean over ranks): {c['matmult']:.1f} MatMults, "
              f"{c.get('products', 0.0):.1f} MatMatMults (A_t times the (n, 3) coordinates), {c['scatters']:.1f} ghost "
              f"exchanges, {c['messages']:.1f} messages / {c['message_bytes'] / 1024:.1f} KiB sent per rank, "
              f"{c['reductions']:.1f} reductions (PETSc's"
              f"{', and the three-coordinate solve' + chr(39) + 's own' if c.get('solver_reductions') else ''})")
    ev = r.get("events")
    if ev:
        ref = r["matmult_ref_s"]
        print(f"  per step, by log event (calls, ms of the slowest rank, in reference MatMults; mean of all "
              f"{r['steps']} steps):")
        for name, (calls, t) in ev.items():
            if calls:
                print(f"    {name:16s} {calls:5.1f} calls {t * 1e3:8.2f} ms {t / ref:6.2f} MatMults")
    print(f"  MatMult, reference 9-point AIJ ({r['matmult_ref_nnz']} nonzeros): "
          f"{r['matmult_ref_s'] * 1e3:.2f} ms;  A_t ({r['own_nnz']} nonzeros): {r['matmult_own_s'] * 1e3:.2f} ms")
    print(f"  step / MatMult = {r['ratio']:.1f}  (target <= 40)")
    if r.get("step_cpu_s") is not None:
        print(f"  CPU time (process_time, slowest rank; an MPI wait spins, so it counts): step "
              f"{r['step_cpu_s'] * 1e3:.1f} ms, reference MatMult {r['matmult_ref_cpu_s'] * 1e3:.2f} ms, "
              f"step / MatMult {r['step_cpu_s'] / r['matmult_ref_cpu_s']:.1f}")
    print(f"  peak memory: ru_maxrss summed over ranks {r['maxrss_kb_sum'] / 1024:.0f} MiB "
          f"(VmHWM {r['vmhwm_kb_sum'] / 1024:.0f} MiB) = {r['bytes_per_node']:.0f} bytes per node  "
          f"(target <= 1536)")
    if not r["tight_its"]:
        return
    if r.get("implicit"):
        print(f"  tolerance: one more step from the final state solved tightly ({r['tight_its'][0]} Newton, "
              f"{r['tight_its'][1]} Krylov) differs from the same step at the run's tolerances by at most "
              f"{r['tight_diff']:.3g} (bounding box {r['box']:.4g}: {r['tight_diff'] / r['box']:.2g} relative)")
        return
    print(f"  tolerance: one more step from the final state at rtol 1e-14 ({'/'.join(map(str, r['tight_its']))} its) "
          f"differs from the same step at rtol {r['rtol']:g} by at most {r['tight_diff']:.3g} "
          f"(bounding box {r['box']:.4g}: {r['tight_diff'] / r['box']:.2g} relative)")


# --------------------------------------------------------------------------
# driver
# --------------------------------------------------------------------------
# -compare_solvers: the scene's solver against the alternatives, 2 ranks, back to back
# (later options override the file's; -solver presets only fill options not set,
# so the file's own -ksp_type/-pc_type are overridden explicitly)
ALTERNATIVES = [
    ("richardson+jacobi (bench_1m.opts)", []),
    ("gmres+jacobi", ["-ksp_type", "gmres", "-pc_type", "jacobi", "-ksp_norm_type", "preconditioned"]),
    ("gmres+bjacobi/ilu0 (membrane default)", ["-ksp_type", "gmres", "-pc_type", "bjacobi",
                                               "-ksp_norm_type", "preconditioned"]),
    ("cg+jacobi (symmetric pins)", ["-ksp_type", "cg", "-pc_type", "jacobi", "-constraint_method",
                                    "symmetric", "-ksp_norm_type", "preconditioned"]),
    ("cg+hypre (symmetric pins)", ["-ksp_type", "cg", "-pc_type", "hypre", "-constraint_method",
                                   "symmetric", "-ksp_norm_type", "preconditioned"]),
]


def compare_solvers(argv, env):
    print("solver comparison on options/bench_1m.opts, 2 ranks, one run each, back to back; load "
          + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for k, (name, extra) in enumerate(ALTERNATIVES):
            out = os.path.join(tmp, f"s{k}.json")
            cmd = ["mpiexec", "-n", "2", PY, os.path.abspath(__file__), "-worker", "-json", out] + argv + extra
            subprocess.run(cmd, check=True, env=env, stdout=subprocess.DEVNULL)
            with open(out) as f:
                rows.append((name, json.load(f)))
    print(f"{'solver':40s} {'step ms':>8s} {'solve ms':>9s} {'its/solve':>9s} {'step/MatMult':>12s} "
          f"{'B/node':>7s} {'vs rtol 1e-14':>13s}")
    for name, r in rows:
        its = [sum(i) / 3.0 for i in r["its"][1:]]
        print(f"{name:40s} {r['step_s'] * 1e3:8.1f} {r['solve_s'] * 1e3:9.1f} {sum(its) / len(its):9.2f} "
              f"{r['ratio']:12.1f} {r['bytes_per_node']:7.0f} {r['tight_diff'] / r['box']:13.2g}")
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))


def driver(argv):
    repeats = 3
    if "-repeats" in argv:
        k = argv.index("-repeats")
        repeats = int(argv[k + 1])
        del argv[k:k + 2]
    if "-options_file" not in argv:
        argv = ["-options_file", OPTS] + argv
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1")
    if "-compare_solvers" in argv:
        argv.remove("-compare_solvers")
        return compare_solvers(argv, env)
    results = {1: [], 2: []}
    print(f"bench_1m: {' '.join(argv)}; {repeats} x (2 ranks, then 1 rank), back to back")
    print(f"machine: {os.cpu_count()} cores, load average before: "
          + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    sys.stdout.flush()
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(repeats):
            for n in (2, 1):
                out = os.path.join(tmp, f"r{rep}_{n}.json")
                cmd = ["mpiexec", "-n", str(n), PY, os.path.abspath(__file__), "-worker", "-json", out] + argv
                subprocess.run(cmd, check=True, env=env)
                with open(out) as f:
                    results[n].append(json.load(f))
                sys.stdout.flush()
    import statistics
    print("\n=== summary ===")
    print("load average after: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    two, one = results[2], results[1]
    for rep in range(repeats):
        a, b = two[rep], one[rep]
        print(f"pair {rep + 1}: step 2 ranks {a['step_s'] * 1e3:.1f} ms, 1 rank {b['step_s'] * 1e3:.1f} ms, "
              f"speedup {b['step_s'] / a['step_s']:.2f}; 2-rank step/MatMult {a['ratio']:.1f}; "
              f"memory {a['bytes_per_node']:.0f} B/node (2 ranks), {b['bytes_per_node']:.0f} B/node (1 rank)")
    s2 = statistics.median(r["step_s"] for r in two)
    s1 = statistics.median(r["step_s"] for r in one)
    ratio = statistics.median(r["ratio"] for r in two)
    ratio_max = max(r["ratio"] for r in two)
    mem = max(r["bytes_per_node"] for r in two)
    speedups = [b["step_s"] / a["step_s"] for a, b in zip(two, one)]
    print(f"2 ranks: step {s2 * 1e3:.1f} ms (median of {repeats} runs), step / MatMult {ratio:.1f} "
          f"(median; worst run {ratio_max:.1f}; target <= 40: {'met' if ratio <= 40 else 'NOT met'})")
    print(f"1 -> 2 ranks speedup: median of the runs {s1 / s2:.2f}, per pair "
          + ", ".join(f"{x:.2f}" for x in speedups) + f", best pair {max(speedups):.2f} "
          f"(target >= 1.7: {'met' if s1 / s2 >= 1.7 else 'NOT met'} by the median, "
          f"{'met' if max(speedups) >= 1.7 else 'NOT met'} by the best pair)")
    print(f"peak memory {mem:.0f} bytes per node on 2 ranks, worst run (target <= 1536: "
          f"{'met' if mem <= 1536 else 'NOT met'})")


if __name__ == "__main__":
    args = sys.argv[1:]
    if "-worker" in args:
        worker(args)
    else:
        driver(args)
