"""One MatMult of the implicit step's Jacobian layout, AIJ (PETSc's default, what
petscdeform writes in place) against BAIJ with block size 3, side by side in one run.

    mpiexec -n 2 .venv/bin/python runs/benchmarks/baij_matmult.py [-n 1025] [-repeats 30]

A dof-3 DMDA with the box stencil of width 1 (the membrane Jacobian's 3x3 blocks to its
8 neighbours and itself: 81 entries per node as preallocated), every preallocated entry
given a value (MatSetValuesBlocked of ones is slow; the matrix is made from the DMDA,
then MatShift, so the nonzero count is the preallocation's, reported), then the best of
`repeats` MatMults of each, alternating.  (Their values take 12 bytes per nonzero in AIJ,
8 plus 4/9 in BAIJ: PETSc 3.18's MatGetInfo reports no memory here.)
"""
import sys
import time

from petscdeform import _petsc

PETSc = _petsc.init(sys.argv)
opts = PETSc.Options()
n = opts.getInt("n", 1025)
repeats = opts.getInt("repeats", 30)
comm = PETSc.COMM_WORLD
da = PETSc.DMDA().create([n, n], dof=3, stencil_width=1, stencil_type=PETSc.DMDA.StencilType.BOX,
                         setup=False, comm=comm)
da.setFromOptions()
da.setUp()
x = da.createGlobalVec()
y = x.duplicate()
x.setRandom()
mats = {}
for kind in ("aij", "baij"):
    da.setMatType(kind)
    A = da.createMatrix()
    A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, False)
    A.shift(1.0)
    A.assemble()
    mats[kind] = A
best = {k: float("inf") for k in mats}
for _ in range(repeats):
    for kind, A in mats.items():
        comm.barrier()
        t0 = time.perf_counter()
        A.mult(x, y)
        comm.barrier()
        best[kind] = min(best[kind], time.perf_counter() - t0)
for kind, A in mats.items():
    info = A.getInfo(PETSc.Mat.InfoType.GLOBAL_SUM)
    PETSc.Sys.Print(f"{kind:5s} {n}^2 on {comm.getSize()} rank(s): nonzeros {int(info['nz_allocated'])}, "
                    f"MatMult best of {repeats}: {1e3 * best[kind]:.2f} ms")
PETSc.Sys.Print(f"AIJ / BAIJ MatMult time: {best['aij'] / best['baij']:.2f}")
