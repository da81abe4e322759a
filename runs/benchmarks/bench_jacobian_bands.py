"""The implicit Jacobian's evaluation at a million nodes: band by band (this tree)
against the whole-patch computation (a base tree: main before the band work), side
by side (issue 14 item 2, memory; runs/benchmarks/README.md section 5.2).

    python runs/benchmarks/bench_jacobian_bands.py [-base DIR] [-ranks 1,2] [-repeats 5] [-rounds 2]

For each rank count it runs, alternately (-rounds times), a worker on the base tree
(DIR: e.g. `git archive 9822a74 | tar -x -C DIR`) and on this tree.  Each worker
builds the program's objects for options/bench_1m.opts with `-integrator implicit
-implicit_globalization snes` (petscdeform.app.build, as bench_1m.py's worker), then
calls the integrator's own assemble_jacobian (the SNES path's Jacobian: values and
their write into the matrix) at the initial state -repeats times after one warm-up,
and prints per call the wall and CPU time (process_time; median over the calls of the
slowest rank), the same in units of a reference MatMult measured in the same process
(bench_1m.reference_matmult: a 1M-node 9-point AIJ matrix), the peak memory
(ru_maxrss summed over the ranks) after the set-up and after the calls, and a digest
(SHA-1 of this rank's value arrays, in rank order) of J: equal digests mean bitwise
equal matrices.  On this tree it also times the whole-patch path kept for the trust
path's full values (jacobian_values + BlockStructure.write), in the same process,
after the memory figures are taken (it allocates the full-size buffer).
"""
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = os.path.join(ROOT, ".venv", "bin", "python")
OPTS = os.path.join(ROOT, "options", "bench_1m.opts")


def worker(argv):
    root = argv[argv.index("-root") + 1]
    out = argv[argv.index("-json") + 1]
    repeats = int(argv[argv.index("-repeats") + 1])
    sys.path.insert(0, root)
    sys.path.insert(1, HERE)
    import numpy as np
    from petscdeform import _petsc, app
    import petscdeform
    PETSc = _petsc.init([sys.argv[0]])
    from bench_1m import allmax, peak_memory_kb, reference_matmult
    from mpi4py import MPI
    comm = PETSc.COMM_WORLD.tompi4py()
    opts = PETSc.Options()
    args = ["-options_file", OPTS, "-integrator", "implicit", "-implicit_globalization", "snes"]
    for k, v in app.option_pairs(args):
        opts.setValue(k, v)
    tmp = tempfile.mkdtemp(prefix="benchjb_") if comm.rank == 0 else None
    tmp = comm.bcast(tmp, root=0)
    opts.setValue("output", os.path.join(tmp, "bench.h5"))
    opts.setValue("quiet", "")
    sim = app.build(PETSc, "bench.h5")
    integ = sim.integrator
    rss_setup = comm.allreduce(peak_memory_kb()[0], op=MPI.SUM)
    Rg = sim.grid.ghosted(sim.R)

    def timed(call):
        wall, cpu = [], []
        call()                                          # warm-up (first-call allocations)
        for _ in range(repeats):
            comm.Barrier()
            t, c = time.perf_counter(), time.process_time()
            call()
            wall.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        return float(np.median(allmax(comm, wall))), float(np.median(allmax(comm, cpu)))

    t_band = timed(lambda: integ.assemble_jacobian(Rg))
    rss_after = comm.allreduce(peak_memory_kb()[0], op=MPI.SUM)
    st = integ.system.structure
    digest = hashlib.sha1(np.ascontiguousarray(st.dv).tobytes() + np.ascontiguousarray(st.ov).tobytes()).hexdigest()
    digests = comm.allgather(digest)
    t_whole = None
    if hasattr(integ.system, "_bands"):                # this tree: the whole-patch path, same process
        S = integ.system

        def whole():
            S._last = None
            st.write(S.jacobian_values(Rg, integ.c))
        t_whole = timed(whole)
        d2 = hashlib.sha1(np.ascontiguousarray(st.dv).tobytes() + np.ascontiguousarray(st.ov).tobytes()).hexdigest()
        if comm.allgather(d2) != digests:
            raise SystemExit("bench_jacobian_bands: the whole-patch and band-wise J differ")
    nnz = int(st.A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"])
    M, N = sim.grid.M, sim.grid.N
    del integ, st
    sim.destroy()
    ref_cpu = []
    t_ref, _ = reference_matmult(PETSc, M, N, cpu=ref_cpu)
    res = dict(root=root, package=os.path.dirname(petscdeform.__file__), ranks=comm.size,
               band=t_band, whole=t_whole, ref=(t_ref, ref_cpu[0]), rss_setup_kb=rss_setup,
               rss_after_kb=rss_after, digests=digests, nnz=nnz)
    if comm.rank == 0:
        import shutil
        shutil.rmtree(tmp, ignore_errors=True)
        with open(out, "w") as f:
            json.dump(res, f)


def report(tag, r):
    (w, c), (rw, rc) = r["band"], r["ref"]
    line = (f"  {tag:5s} {r['ranks']} rank(s): assemble_jacobian wall {w * 1e3:7.1f} ms ({w / rw:5.1f} MatMults), "
            f"CPU {c * 1e3:7.1f} ms ({c / rc:5.1f} MatMults CPU); peak after set-up "
            f"{r['rss_setup_kb'] / 1024:6.0f} MiB, after the calls {r['rss_after_kb'] / 1024:6.0f} MiB; "
            f"ref MatMult {rw * 1e3:.2f} ms (CPU {rc * 1e3:.2f})")
    if r["whole"] is not None:
        ww, wc = r["whole"]
        line += (f"\n        whole-patch path in the same process (jacobian_values + write): wall "
                 f"{ww * 1e3:7.1f} ms ({ww / rw:5.1f} MatMults), CPU {wc * 1e3:7.1f} ms; band / whole: "
                 f"wall {w / ww:.2f}, CPU {c / wc:.2f}")
    print(line)
    print(f"        J: {r['nnz']} entries, digest {' '.join(d[:12] for d in r['digests'])}  ({r['package']})")
    sys.stdout.flush()


def main(argv):
    if "-worker" in argv:
        return worker(argv)
    base = argv[argv.index("-base") + 1] if "-base" in argv else None
    ranks = [int(x) for x in (argv[argv.index("-ranks") + 1] if "-ranks" in argv else "1,2").split(",")]
    repeats = argv[argv.index("-repeats") + 1] if "-repeats" in argv else "5"
    rounds = int(argv[argv.index("-rounds") + 1]) if "-rounds" in argv else 2
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1", PYTHONDONTWRITEBYTECODE="1")
    print("bench_jacobian_bands: uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    trees = ([("base", base)] if base else []) + [("bands", ROOT)]
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in ranks:
            print(f"\n=== {n} rank(s)")
            for k in range(rounds):
                for tag, root in trees:
                    out = os.path.join(tmp, f"{tag}{n}{k}.json")
                    subprocess.run(["mpiexec", "-n", str(n), PY, os.path.abspath(__file__), "-worker", "-root", root,
                                    "-json", out, "-repeats", repeats], check=True, env=env)
                    with open(out) as f:
                        r = json.load(f)
                    res.setdefault((tag, n), []).append(r)
                    report(tag, r)
    print("\n=== summary; uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    print("  (CPU: process_time of one assemble_jacobian, median over the calls of the slowest rank, then the\n"
          "  median over the rounds; wall and MatMult units swing with the other sessions' load, CPU least)")
    import numpy as np
    for n in ranks:
        rs = {tag: res[(tag, n)] for tag, _ in trees}
        cpu = {tag: float(np.median([r["band"][1] for r in v])) for tag, v in rs.items()}
        mm = {tag: float(np.median([r["band"][1] / r["ref"][1] for r in v])) for tag, v in rs.items()}
        line = f"  {n} rank(s): assemble_jacobian CPU " + ", ".join(
            f"{tag} {cpu[tag] * 1e3:.0f} ms ({mm[tag]:.0f} CPU MatMults)" for tag in cpu)
        whole = [r["whole"][1] for r in rs["bands"] if r["whole"] is not None]
        if whole:
            line += f", whole-patch path (same processes as bands) {np.median(whole) * 1e3:.0f} ms"
        if base:
            line += f"; bands / base: CPU {cpu['bands'] / cpu['base']:.2f}, in MatMults {mm['bands'] / mm['base']:.2f}"
            same = all(a["digests"] == b["digests"] for a in rs["base"] for b in rs["bands"])
            line += f"; J bitwise equal to the base's: {same}"
        line += ("; peak after the calls " + ", ".join(
            f"{tag} {max(r['rss_after_kb'] for r in v) / 1024:.0f} MiB" for tag, v in rs.items()))
        print(line)

if __name__ == "__main__":
    main(sys.argv[1:])
