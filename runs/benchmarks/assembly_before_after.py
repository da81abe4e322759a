"""The stiffness assembly before and after the optimisations, side by side in one run.

    mpiexec -n 2 .venv/bin/python runs/benchmarks/assembly_before_after.py [-size 1025] [-repeats 5]

"before" is petscdeform/assembly.py and elastic.py as of commit 67dfb2d (the
9-point box pattern, MatSetValuesCSR, bincount over every (row, slot) entry):
that commit's StiffnessAssembler, PinSet, Operators and ElasticModel, read from
git into a temporary package.  "after" is the same four in the working tree
(since the layout change: petscdeform/solvers/assembly.py, model/constraints.py,
mesh/stencil.py, model/elastic.py).  Both run on the working tree's Grid and
rest shape (mesh/grid.py, mesh/restshape.py), so only the assembly code and the
model's stencil differ.  Both assemble A_t = K(r) + c I of options/bench_1m.opts'
scene at the same perturbed state r (the two pins, resolved to grid nodes as the
program does, and the row method).  Until the layout change the pins were passed
unresolved ((0,-1), (-1,-1)), which PinSet matches to no node: the committed
assembly_before_after.txt was measured without pins (they touch 2 of the 1M rows).
Prints per assembly the
median wall time, the matrix's nonzeros, the MatMult time of each matrix, the
largest difference of A_t x between them (x random), and the memory each
assembler holds (its numpy arrays plus PETSc's count for the matrix; with the
in-place arrays both are the same memory, counted twice for "after").
"""
import os
import subprocess
import sys
import tempfile
import time
import types

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
BEFORE = "67dfb2d"


def load_before(tmp):
    """petscdeform.solvers.assembly / elastic at BEFORE as modules 'before.assembly', 'before.elastic'."""
    pkg = types.ModuleType("before")
    pkg.__path__ = [tmp]
    sys.modules["before"] = pkg
    mods = {}
    for name in ("elastic", "assembly"):
        src = subprocess.run(["git", "-C", ROOT, "show", f"{BEFORE}:petscdeform/{name}.py"],
                             check=True, capture_output=True, text=True).stdout
        src = src.replace("from .elastic", "from before.elastic")
        mod = types.ModuleType(f"before.{name}")
        mod.__package__ = "before"
        exec(compile(src, f"{BEFORE}:petscdeform/{name}.py", "exec"), mod.__dict__)
        sys.modules[f"before.{name}"] = mod
        mods[name] = mod
    return mods


def main(argv):
    size = int(argv[argv.index("-size") + 1]) if "-size" in argv else 1025
    repeats = int(argv[argv.index("-repeats") + 1]) if "-repeats" in argv else 5
    sys.path.insert(0, ROOT)
    from petscdeform import _petsc
    PETSc = _petsc.init([sys.argv[0]])
    from mpi4py import MPI
    from petscdeform.solvers.assembly import StiffnessAssembler
    from petscdeform.model.elastic import ElasticModel
    from petscdeform.mesh.stencil import Operators
    from petscdeform.model.constraints import PinSet
    # the working tree's classes under the names the BEFORE modules had them
    new_el = types.SimpleNamespace(Operators=Operators, ElasticModel=ElasticModel)
    new_asm = types.SimpleNamespace(StiffnessAssembler=StiffnessAssembler, PinSet=PinSet)
    from petscdeform.io.options import Config, resolve_pins
    from petscdeform.mesh.grid import Grid
    from petscdeform.mesh.restshape import make_rest_shape
    comm = PETSc.COMM_WORLD.tompi4py()
    with tempfile.TemporaryDirectory() as tmp:
        old = load_before(tmp)
    L = 10.0 * (size - 1)
    cfg = Config(grid=(size, size), sheet_size=(L, L), sheet_plane="xz", mass=4e-4, damping=2e-4,
                 pins=((0, -1), (-1, -1)), eta=(0.3, 0.3, 0.3))
    shape = make_rest_shape(cfg, size, size)
    grid = Grid(PETSc, size, size, 1, shape.periodic)
    p = grid.patch
    rest = shape.positions(p.global_m(), p.global_n())
    rng = np.random.default_rng(1 + comm.rank)
    Rg = rest + 0.02 * rng.standard_normal(rest.shape)      # every alpha_ij nonzero
    # make the ghosts agree with their owners
    R = grid.da.createGlobalVec()
    R.setArray(np.ascontiguousarray(Rg[p.owned]).reshape(-1))
    Rg = grid.ghosted(R)
    c = 4e-4 / 0.03 ** 2 + 2e-4 / 0.06
    pin_nodes = resolve_pins(cfg.pins, size, size)          # (0, size-1), (size-1, size-1)
    results = {}
    x = None
    sides = (("before", old["elastic"].Operators, old["elastic"].ElasticModel, old["assembly"].PinSet,
              old["assembly"].StiffnessAssembler),
             ("after", Operators, new_el.ElasticModel, PinSet, new_asm.StiffnessAssembler))
    for label, Ops, Model, Pins, Assembler in sides:
        comm.Barrier()
        ops = Ops(p, size, size, shape.periodic, shape.h1, shape.h2)
        model = Model(ops, rest, cfg.eta, cfg.xi, cfg.beta)
        pins = Pins(p, pin_nodes, size, size)
        npins = comm.allreduce(int(pins.owned_mask.sum()))
        assert npins == len(pin_nodes), (label, npins)
        t0 = time.perf_counter()
        a = Assembler(PETSc, grid, model, pins, "row", c)
        a.assemble(Rg)
        comm.Barrier()
        t_setup = time.perf_counter() - t0
        arrays = sum(v.nbytes for v in vars(a).values() if isinstance(v, np.ndarray))
        arrays += sum(v.nbytes for t in vars(a).values() if isinstance(t, tuple)
                      for v in t if isinstance(v, np.ndarray))
        held = arrays / 1024.0 + a.A.getInfo()["memory"] / 1024.0
        times = []
        for _ in range(repeats):
            comm.Barrier()
            t = time.perf_counter()
            a.assemble(Rg)
            comm.Barrier()
            times.append(time.perf_counter() - t)
        if x is None:
            x = a.A.createVecRight()
            x.setArray(np.random.default_rng(7 + comm.rank).standard_normal(x.getLocalSize()))
        y = a.A.createVecLeft()
        a.A.mult(x, y)
        mm = []
        for _ in range(20):
            comm.Barrier()
            t = time.perf_counter()
            a.A.mult(x, y)
            mm.append(time.perf_counter() - t)
        results[label] = dict(assemble=float(np.median(times)), setup=t_setup,
                              nnz=int(a.A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)["nz_used"]),
                              matmult=float(np.median(mm)), y=y.getArray().copy(),
                              held_mb=comm.allreduce(held, op=MPI.SUM) / 1024.0)
        del a, model, ops
    d = comm.allreduce(float(np.abs(results["before"]["y"] - results["after"]["y"]).max()), op=MPI.MAX)
    ymax = comm.allreduce(float(np.abs(results["after"]["y"]).max()), op=MPI.MAX)
    if comm.rank == 0:
        print(f"assembly of A_t, {size} x {size} = {size * size} nodes, {comm.size} rank(s), "
              f"{len(pin_nodes)} pins, median of {repeats}; load average "
              + " ".join(f"{v:.2f}" for v in os.getloadavg()))
        for label in ("before", "after"):
            r = results[label]
            print(f"  {label:6s} ({BEFORE if label == 'before' else 'working tree'}): assemble "
                  f"{r['assemble'] * 1e3:7.1f} ms, set-up {r['setup']:.2f} s, {r['nnz']} nonzeros, "
                  f"MatMult {r['matmult'] * 1e3:.2f} ms, memory held {r['held_mb']:.0f} MiB")
        b, a_ = results["before"], results["after"]
        print(f"  speed-up of the assembly {b['assemble'] / a_['assemble']:.1f}x, of MatMult "
              f"{b['matmult'] / a_['matmult']:.2f}x; max |A_before x - A_after x| = {d:.3g} "
              f"(max |A x| {ymax:.3g})")


if __name__ == "__main__":
    main(sys.argv[1:])
