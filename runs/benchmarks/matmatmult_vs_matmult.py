"""A_t times the three coordinates: one MatMatMult with the (n, 3) dense block of the
planes against three MatMults, side by side in one process (issue 14 item 3; why
solvers/linear.py _residual3 uses the product on one rank only).

    python runs/benchmarks/matmatmult_vs_matmult.py [-rounds 2]

runs, for 2 and then 1 rank(s), `mpiexec -n N python THIS -worker`: the program's
own set-up of options/bench_1m.opts (app.build, one step through Simulation.run),
then on its A_t and its solver's planes (LinearSolver._jacobi3_setup) 30 repetitions,
alternating, of: one MatMult, three MatMults (Vecs placed on the three planes), one
MatMatMult of A_t with the dense (n, 3) matrix on the planes (built here on any number
of ranks) and, on more than one rank, what the solver does instead: the on-rank
block's product with the planes and the off-rank terms added by the program
(LinearSolver._residual3).  Prints the medians, wall clock and CPU time (process_time) of rank 0, and
their ratio product / three MatMults.
"""
import os
import subprocess
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = os.path.join(ROOT, ".venv", "bin", "python")


def worker():
    sys.path.insert(0, ROOT)
    from petscdeform import _petsc, app
    PETSc = _petsc.init([sys.argv[0]])
    import numpy as np
    comm = PETSc.COMM_WORLD.tompi4py()
    opts = PETSc.Options()
    for k, v in app.option_pairs(["-options_file", os.path.join(ROOT, "options", "bench_1m.opts")]):
        opts.setValue(k, v)
    tmp = f"/tmp/mmvm_{os.getppid()}_{comm.size}.h5"
    opts.setValue("output", tmp)
    opts.setValue("quiet", "")
    opts.setValue("steps", "1")
    sim = app.build(PETSc, "x.h5")
    sim.run()
    integ = sim.integrator
    A = integ.assembler.A
    B, X = integ._planes(integ.assembler.nown)      # the solver's padded layout (LinearSolver.planes)
    n = X.shape[1]
    Xc = np.ascontiguousarray(X)                     # PETSc's parallel product: on a plain (3, n) copy
    Xd = PETSc.Mat().createDense(((n, PETSc.DECIDE), (PETSc.DECIDE, 3)), array=Xc.reshape(-1), comm=sim.grid.comm)
    Xd.assemble()
    AX = A.matMult(Xd)
    x, y = A.createVecRight(), A.createVecLeft()

    def mult(k):
        x.placeArray(X[k])
        A.mult(x, y)
        x.resetArray()

    cases = {"one MatMult": lambda: mult(1), "three MatMults": lambda: [mult(k) for k in range(3)],
             "MatMatMult (n,3)": lambda: A.matMult(Xd, AX)}
    j = integ.solver._jacobi3_setup(B, X)
    off = j["off"]
    if off is not None:         # more than one rank: what the solver does (LinearSolver._residual3)
        def split():
            off["Ad"].matMult(j["Xd"], j["AXd"])
            integ.solver._offrank_add(off, X, j["AX"])
        cases["split product"] = split
    wall = {k: [] for k in cases}
    cpu = {k: [] for k in cases}
    for _ in range(30):
        for name, f in cases.items():
            comm.Barrier()
            t0, c0 = time.perf_counter(), time.process_time()
            f()
            cpu[name].append(time.process_time() - c0)
            wall[name].append(time.perf_counter() - t0)
    # the product equals the three MatMults (bitwise on 1 rank; the rows with off-rank
    # columns differ by a rounding on more: the off-rank part is added as one sum)
    P = AX.getDenseArray(readonly=True).T
    diff = 0.0
    for k in range(3):
        mult(k)
        diff = max(diff, float(np.abs(P[k] - y.getArray(readonly=True)).max()))
    diff = comm.allreduce(diff, op=__import__("mpi4py").MPI.MAX)
    sdiff = 0.0
    if off is not None:
        cases["split product"]()
        S = j["AX"]
        for k in range(3):
            mult(k)
            sdiff = max(sdiff, float(np.abs(S[k] - y.getArray(readonly=True)).max()))
    sdiff = comm.allreduce(sdiff, op=__import__("mpi4py").MPI.MAX)
    if comm.rank == 0:
        w = {k: float(np.median(v)) * 1e3 for k, v in wall.items()}
        c = {k: float(np.median(v)) * 1e3 for k, v in cpu.items()}
        print(f"--- {comm.size} rank(s), A_t of options/bench_1m.opts after one step, {n} rows on rank 0; "
              f"load {' '.join(f'{v:.2f}' for v in os.getloadavg())}")
        for k in cases:
            print(f"  {k:18s} wall {w[k]:7.2f} ms   CPU {c[k]:7.2f} ms")
        print(f"  product / three MatMults: wall {w['MatMatMult (n,3)'] / w['three MatMults']:.2f}, "
              f"CPU {c['MatMatMult (n,3)'] / c['three MatMults']:.2f};  largest difference {diff:.3g}")
        if off is not None:
            print(f"  split product / three MatMults: wall {w['split product'] / w['three MatMults']:.2f}, "
                  f"CPU {c['split product'] / c['three MatMults']:.2f};  largest difference {sdiff:.3g}")
        sys.stdout.flush()
    sim.destroy()
    if comm.rank == 0 and os.path.exists(tmp):
        os.remove(tmp)


def main(argv):
    rounds = int(argv[argv.index("-rounds") + 1]) if "-rounds" in argv else 2
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1")
    print("uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    sys.stdout.flush()
    for r in range(rounds):
        for n in (2, 1):
            print(f"##### round {r + 1}")
            sys.stdout.flush()
            subprocess.run(["mpiexec", "-n", str(n), PY, os.path.abspath(__file__), "-worker"], check=True, env=env)
    print("uptime after: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())


if __name__ == "__main__":
    if "-worker" in sys.argv:
        worker()
    else:
        main(sys.argv[1:])
