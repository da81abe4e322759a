"""One V-cycle of the bending multigrid in A_t MatMults by CPU time, the V(1,0)
default beside the V(1,1) cycle before it, in one process per rank (issue 14 item 1).

    mpiexec -n 2 python runs/benchmarks/bending_vcycle_cpu.py [-size 513] [-repeats 40]

Figure 6's plate at size^2 (options/fig6_plate.opts) is built twice through the
program (app.build): once with the default and once with -mg_levels_pc_type sor
(any -mg_levels_* option keeps PCMG's V(1,1) cycle: SOR forward before, backward
after); each takes 2 steps (Simulation.run), so the hierarchy is built and kept.
Then, interleaved, REPEATS times: one PCApply (one V-cycle) of each solver's PCMG
on the same residual, and one MatMult of each A_t, each timed by process_time
(CPU time: less distorted by other processes than wall time on a loaded machine,
though cache sharing still counts) and by perf_counter; medians, the slowest rank.
Also the semi-implicit assembly (StiffnessAssembler.assemble) the same way.
"""
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)


def main(argv):
    import numpy as np
    from petscdeform import _petsc, app
    PETSc = _petsc.init([sys.argv[0]])
    from mpi4py import MPI
    comm = PETSc.COMM_WORLD.tompi4py()
    size = int(argv[argv.index("-size") + 1]) if "-size" in argv else 513
    reps = int(argv[argv.index("-repeats") + 1]) if "-repeats" in argv else 40
    opts = PETSc.Options()
    tmp = comm.bcast(__import__("tempfile").mkdtemp(prefix="vcyc_") if comm.rank == 0 else None, root=0)
    base = ["-options_file", os.path.join(ROOT, "options", "fig6_plate.opts"), "-da_grid_x", str(size),
            "-da_grid_y", str(size), "-steps", "2", "-quiet", "-output_every", "1000000"]
    sims = {}
    for name, extra in (("V(1,0) default", []), ("V(1,1) before", ["-mg_levels_pc_type", "sor"])):
        pairs = app.option_pairs(base + ["-output", os.path.join(tmp, name[:6] + ".h5")] + extra)
        for k, v in pairs:
            opts.setValue(k, v)
        sim = app.build(PETSc, "bench.h5")
        sim.run()
        for k, v in pairs:
            opts.delValue(k)
        sims[name] = sim
    if comm.rank == 0:
        print(f"bending V-cycle CPU time: Figure 6's plate {size}^2 on {comm.size} rank(s), {reps} repeats, "
              f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
        print("uptime: " + os.popen("uptime").read().strip())
    work = {}
    for name, sim in sims.items():
        integ = sim.integrator
        A = integ.assembler.A
        x, r, z = A.createVecRight(), A.createVecLeft(), A.createVecRight()
        x.setRandom()
        A.mult(x, r)
        Rg = sim.grid.ghosted(sim.R)
        work[name] = (integ, A, x, r, z, Rg, integ.solver.mg.smoothing)
    res = {n: {"vcycle": [], "matmult": [], "assembly": []} for n in sims}
    wall = {n: {"vcycle": [], "matmult": [], "assembly": []} for n in sims}

    def timed(name, key, f):
        comm.Barrier()
        c0, t0 = time.process_time(), time.perf_counter()
        f()
        res[name][key].append(time.process_time() - c0)
        wall[name][key].append(time.perf_counter() - t0)

    for _ in range(reps):
        for name, (integ, A, x, r, z, Rg, _s) in work.items():
            pc = integ.solver.ksp.getPC()
            timed(name, "matmult", lambda: A.mult(x, r))
            timed(name, "vcycle", lambda: pc.apply(r, z))
            timed(name, "assembly", lambda: integ.assembler.assemble(Rg, None))

    def med(d):
        a = np.array([np.median(v) for v in d.values()])
        out = np.empty_like(a)
        comm.Allreduce(a, out, op=MPI.MAX)
        return dict(zip(d.keys(), out))

    for name in sims:
        c, w = med(res[name]), med(wall[name])
        if comm.rank == 0:
            print(f"  {name:15s} [{work[name][6]}]: MatMult {c['matmult'] * 1e3:.2f} ms CPU "
                  f"({w['matmult'] * 1e3:.2f} ms wall); one V-cycle {c['vcycle'] / c['matmult']:.2f} MatMults "
                  f"by CPU time ({w['vcycle'] / w['matmult']:.2f} by wall time); assembly "
                  f"{c['assembly'] / c['matmult']:.2f} ({w['assembly'] / w['matmult']:.2f})")
    for sim in sims.values():
        sim.destroy()
    if comm.rank == 0:
        print("uptime: " + os.popen("uptime").read().strip())
        __import__("shutil").rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main(sys.argv[1:])
