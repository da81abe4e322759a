"""Geometric multigrid on the scalar DMDA for the semi-implicit A_t (the bending default).

A_t = K(R_t) + c I with bending is a fourth-order operator (entries ~ beta/h^4,
condition number ~ 1e9 at 513^2 for Figure 6's plate) whose near-null space is
the affine functions of (a1, a2).  The hierarchy is the scalar DMDA coarsened by
2 in each direction as long as the grid coarsens cleanly ((M - 1) even, or M
even when periodic), the coarse grid keeps MIN_COARSE nodes and every rank keeps
more than the stencil width; the interpolation is tensor-product cubic (the
DMDA's bilinear one is too low an order for a fourth-order operator: with it
the iterations grow on every finer grid, 8.5 -> 12 -> 17 per solve from 65^2 to
257^2, against 3.3 -> 3.3 -> 4 with cubic); the coarse operators are Galerkin
products P^T A P computed here (MatPtAP, the symbolic product once); one SOR
sweep smooths before the coarse correction (forward) and one after (backward),
or, in the program's Richardson iteration (linear.py), V(1,0) cycles: SOR
forward on the finest level and l1-Jacobi on the coarse ones before the coarse
correction, nothing after it (set_richardson_cycle); the coarsest level is
solved directly (PCMG's
default: LU, redundant on every rank in parallel).  With the paper's pin rows
(-constraint_method row) the coarse operators come from the symmetric
elimination of the same pins (the same solution; multigrid on the
non-symmetric rows breaks down).

Only the finest level sees A_t itself, whose values change in place every
step; the coarse operators and the smoothers' set-up are refreshed only when
LinearSolver rebuilds the preconditioner (reuse policy, linear.py).
"""
import atexit
import weakref

import numpy as np

# smallest coarse grid worth coarsening further (nodes in each direction; cubic
# interpolation needs 4 coarse nodes)
MIN_COARSE = 5


def _lagrange4(t):
    """Weights of the cubic Lagrange interpolation through the points 0, 1, 2, 3 at t (n,)."""
    t = np.asarray(t, float)[:, None]
    k = np.arange(4)[None, :]
    w = np.ones((t.shape[0], 4))
    for m in range(4):
        f = np.where(k == m, 1.0, (t - m) / np.where(k == m, 1.0, k - m))
        w *= f
    return w


def _weights_1d(i, Lc, periodic):
    """Coarse 1D nodes (n, 4) and weights (n, 4) of fine nodes i (n,): fine node i
    sits at coarse coordinate i/2; even nodes are injected, odd ones interpolated by
    the cubic through the 4 nearest coarse nodes (shifted inwards at a boundary)."""
    x = i / 2.0
    base = np.floor(x).astype(np.int64) - 1
    if not periodic:
        base = np.clip(base, 0, Lc - 4)
    cols = base[:, None] + np.arange(4)[None, :]
    w = _lagrange4(x - base)
    even = i % 2 == 0
    w[even] = (cols[even] == (i[even] // 2)[:, None]).astype(float)
    if periodic:
        cols %= Lc
    return cols, w


def cubic_interpolation(PETSc, fine, coarse, periodic):
    """The interpolation from the coarse to the fine scalar DMDA by tensor-product
    cubic Lagrange polynomials (16 coarse nodes per fine node; exact for cubics).
    Bilinear interpolation (the DMDA's own, Q1) is too low an order for the
    fourth-order bending operator (the rule m_P + m_R > 4): its multigrid needs
    more iterations on every finer grid."""
    (xs, xe), (ys, ye) = fine.getRanges()
    Mc, Nc = coarse.getSizes()
    (cxs, cxe), (cys, cye) = coarse.getRanges()
    cx, wx = _weights_1d(np.arange(xs, xe), Mc, periodic[0])
    cy, wy = _weights_1d(np.arange(ys, ye), Nc, periodic[1])
    nx, ny = xe - xs, ye - ys
    # (row = (j, i) of the owned fine nodes, 16 slots)
    cols = (cy[:, None, :, None] * Mc + cx[None, :, None, :]).reshape(ny * nx, 16)
    vals = (wy[:, None, :, None] * wx[None, :, None, :]).reshape(ny * nx, 16)
    keep = vals != 0.0
    counts = keep.sum(axis=1)
    nat = cols[keep]
    petsc = np.asarray(coarse.getAO().app2petsc(nat.astype(PETSc.IntType)), dtype=PETSc.IntType)
    IT = PETSc.IntType
    indptr = np.concatenate([[0], np.cumsum(counts)]).astype(IT)
    M, N = fine.getSizes()
    P = PETSc.Mat().createAIJ(size=((nx * ny, M * N), ((cxe - cxs) * (cye - cys), Mc * Nc)),
                              nnz=(16, 16), comm=fine.getComm())
    P.setValuesCSR(indptr, petsc, vals[keep])
    P.assemble()
    return P


def plan_levels(grid, max_levels=None):
    """The grid sizes [(M, N), ...] from the finest down that coarsen cleanly on
    this decomposition, and the reason coarsening stops (for the description).
    Collective (one reduction)."""
    from mpi4py import MPI
    comm = grid.comm.tompi4py()
    p = grid.patch
    # the fewest owned nodes of any rank in each direction
    wx = comm.allreduce(p.xe - p.xs, op=MPI.MIN)
    wy = comm.allreduce(p.ye - p.ys, op=MPI.MIN)
    M, N = grid.M, grid.N
    per = grid.periodic
    sizes = [(M, N)]
    why = "max levels"
    while max_levels is None or len(sizes) < max_levels:
        m, n = sizes[-1]
        ok = True
        nxt = []
        for L, periodic in ((m, per[0]), (n, per[1])):
            if periodic:
                ok &= L % 2 == 0
                nxt.append(L // 2)
            else:
                ok &= (L - 1) % 2 == 0
                nxt.append((L - 1) // 2 + 1)
        if not ok:
            why = f"{m} x {n} does not coarsen by 2 (needs M - 1 even, M even if periodic)"
            break
        if min(nxt) < MIN_COARSE:
            why = f"coarsest grid {m} x {n}"
            break
        # the coarse ranks own about half of the fine ones: keep the stencil width on each
        wx_c, wy_c = wx // 2, wy // 2
        if min(wx_c, wy_c) < grid.width + 1:
            why = f"a rank would own fewer than {grid.width + 1} nodes of the {nxt[0]} x {nxt[1]} grid"
            break
        wx, wy = wx_c, wy_c
        sizes.append(tuple(nxt))
    return sizes, why


class _NoSmoothing:
    """The context of a KSP (type python) that leaves x as it is: no post-smoothing on
    its level (a KSP of PETSc's would cost a residual even with max_it 0; preonly
    refuses PCMG's nonzero initial guess).  One module-level instance: petsc4py then
    never calls into a collected context at finalisation."""

    def solve(self, ksp, b, x):
        ksp.setConvergedReason(4)          # KSP_CONVERGED_ITS


_NO_SMOOTHING = _NoSmoothing()
# the hierarchies whose up smoothers hold it: at exit (Python's atexit runs before
# petsc4py's finalisation) those still alive, e.g. of a solver nobody destroyed, get a
# PETSc type back, since destroying a python KSP during the interpreter's shutdown
# crashes it
_WITH_PYTHON_KSPS = weakref.WeakSet()


@atexit.register
def _release_python_ksps():
    for mg in list(_WITH_PYTHON_KSPS):
        for ksp in mg.python_ksps:
            try:
                if ksp.handle and ksp.getType() == "python":
                    ksp.setType("richardson")
            except Exception:
                pass


# MatSORType values (petscmat.h)
SOR_LOCAL_FORWARD, SOR_LOCAL_SYMMETRIC, SOR_LOCAL_BACKWARD = 4, 12, 8
_PCSORSetSymmetric = []


def _sor_sweep(PETSc, pc, sweep):
    """PCSORSetSymmetric(pc, sweep): petsc4py 3.18 does not wrap it, so it is called in
    the loaded libpetsc (ctypes; found in /proc/self/maps).  False if that is not possible
    (then the caller keeps PETSc's default, the symmetric sweep)."""
    if not _PCSORSetSymmetric:
        fn = None
        try:
            import ctypes
            with open("/proc/self/maps") as f:
                libs = sorted({ln.split()[-1] for ln in f if "libpetsc" in ln and ".so" in ln})
            for lib in libs:
                cand = getattr(ctypes.CDLL(lib), "PCSORSetSymmetric", None)
                if cand is not None:
                    cand.argtypes = (ctypes.c_void_p, ctypes.c_int)
                    cand.restype = ctypes.c_int
                    fn = cand
                    break
        except (OSError, ImportError):
            fn = None
        _PCSORSetSymmetric.append(fn)
    fn = _PCSORSetSymmetric[0]
    return fn is not None and fn(pc.handle, sweep) == 0


# a coarsest grid larger than this many nodes is not worth a multigrid (its
# redundant LU would cost more than the factorisation of the whole grid saves)
MAX_COARSE_NODES = 129 * 129


def usable(sizes):
    """Whether the planned hierarchy is a multigrid worth using: at least two levels
    and a small coarsest grid."""
    return len(sizes) >= 2 and sizes[-1][0] * sizes[-1][1] <= MAX_COARSE_NODES


class DMDAMultigrid:
    """Sets up PCMG on `pc` for the scalar matrix A on grid.da1 and refreshes its
    Galerkin coarse operators on request."""

    def __init__(self, PETSc, grid, pc, A, pinned_rows=None, interpolation="cubic", plan=None):
        self.PETSc = PETSc
        self.sizes, self.stop_reason = plan or plan_levels(grid)
        self.nlevels = len(self.sizes)
        das = [grid.da1]
        for _ in range(self.nlevels - 1):
            das.append(das[-1].coarsen())
        self.das = das[::-1]                        # coarsest first, as PCMG numbers levels
        self.P = [None]
        for l in range(1, self.nlevels):
            if interpolation == "cubic":
                self.P.append(cubic_interpolation(PETSc, self.das[l], self.das[l - 1], grid.periodic))
            else:
                self.P.append(self.das[l - 1].createInterpolation(self.das[l])[0])
        self.A = A
        # the paper's pin rows (-constraint_method row) make A_t non-symmetric: the coarse
        # operators are taken from its symmetric twin (pinned columns also eliminated;
        # the same solution, docs/model.md section 6), which multigrid handles far better
        self.pinned_rows = None
        known, flag = A.isSymmetricKnown()
        if pinned_rows is not None and not (known and flag):
            self.pinned_rows = np.asarray(pinned_rows, dtype=PETSc.IntType)
        self.S = None
        self.ops = [None] * self.nlevels            # Galerkin operators, coarse levels
        self.ops[-1] = A
        self.galerkin()
        pc.setType("mg")
        pc.setMGLevels(self.nlevels)
        for l in range(1, self.nlevels):
            pc.setMGInterpolation(l, self.P[l])
        self.smoothing = "SSOR"
        for l in range(self.nlevels):
            if l == 0:
                ksp = pc.getMGCoarseSolve()
                ksp.setOperators(self.ops[l])
                continue
            down = pc.getMGSmootherDown(l)
            self.set_smoother(down)
            down.setOperators(self.ops[l])
            up = pc.getMGSmootherUp(l)             # a distinct KSP, the same options prefix
            self.set_smoother(up)
            up.setOperators(self.ops[l])
            if not (_sor_sweep(PETSc, down.getPC(), SOR_LOCAL_FORWARD)
                    and _sor_sweep(PETSc, up.getPC(), SOR_LOCAL_BACKWARD)):
                self.smoothing = "SSOR"
                _sor_sweep(PETSc, down.getPC(), SOR_LOCAL_SYMMETRIC)
            else:
                self.smoothing = "SOR forward/backward"
        self.pc = pc

    def set_richardson_cycle(self):
        """The V-cycle of the program's Richardson iteration (linear.py): V(1,0), i.e.
        smoothing only before the coarse correction: on the finest level one forward
        SOR sweep (from zero), on the coarse levels one l1-Jacobi step x = D_l1^-1 b
        (D_l1 the row sums of |a_ij|, recomputed with the coarse operators at a
        rebuild: no matrix is read for it, and it amplifies no mode of an SPD
        operator), and no smoothing after it (the up smoothers become a KSP that
        leaves x as it is).  The iteration's error bound measures what the cycle
        achieves: at 513^2 on 2 ranks 1.17 iterations per solve against 1.22 with SOR
        forward before / backward after on every level, at 5.2 instead of 9.6
        MatMults of flops per V-cycle (runs/benchmarks/bending.py, README section 8).
        (l1-Jacobi on the finest level too, 4.8, let the error bound fail in the
        stale-hierarchy test.)  Not symmetric: CG cannot use it; Richardson and GMRES
        do not need it."""
        PETSc = self.PETSc
        self.python_ksps = []
        self.l1 = [None] * self.nlevels
        for l in range(1, self.nlevels):
            up = self.pc.getMGSmootherUp(l)
            up.setType("python")
            up.setPythonContext(_NO_SMOOTHING)
            up.setNormType(PETSc.KSP.NormType.PRECONDITIONED)   # python KSPs refuse NONE
            self.python_ksps.append(up)
            if l < self.nlevels - 1:
                A = self.ops[l]
                D = PETSc.Mat().createAIJ(size=A.getSizes(), nnz=(1, 0), comm=A.getComm())
                D.setUp()
                self.l1[l] = D
                down = self.pc.getMGSmootherDown(l)
                down.getPC().setType("jacobi")       # of D: the l1 diagonal
                down.setOperators(A, D)
        _WITH_PYTHON_KSPS.add(self)
        self._l1_update()
        self.smoothing = ("SOR forward on the finest level, l1-Jacobi on the coarse ones, "
                          "before the coarse correction; none after")

    l1 = None       # the coarse levels' l1 diagonals (set_richardson_cycle)

    def _l1_update(self):
        """The l1-Jacobi diagonals from the current coarse operators."""
        for l in range(1, self.nlevels):
            if self.l1[l] is None:
                continue
            A, D = self.ops[l], self.l1[l]
            indptr, _, vals = A.getValuesCSR()
            np.abs(vals, out=vals)
            counts = np.diff(indptr)
            sums = np.bincount(np.repeat(np.arange(len(counts)), counts), weights=vals,
                               minlength=len(counts))
            sums[counts == 0] = 1.0
            d = A.createVecLeft()
            d.setArray(sums)
            D.setDiagonal(d)
            D.assemble()
            d.destroy()

    @staticmethod
    def set_smoother(ksp):
        """One SOR sweep (local to each rank) before the coarse correction, forward,
        and one after it, backward: together one symmetric sweep (the V-cycle stays
        symmetric), half the work of an SSOR sweep on either side, for the same
        iterations (runs/benchmarks/bending.py, `sor_fb` against SSOR; Chebyshev with
        Jacobi, two iterations, costs more for the same iterations).  No eigenvalue
        estimate, so nothing to recompute when A_t changes.  -mg_levels_* options
        override it (for both smoothers)."""
        ksp.setType("richardson")
        ksp.getPC().setType("sor")
        ksp.setTolerances(max_it=1)

    def galerkin(self):
        """(Re)compute the coarse operators P^T A P from the current A_t."""
        from mpi4py import MPI
        top = self.A
        if self.pinned_rows is not None:
            if self.S is None:
                self.S = self.A.duplicate(copy=True)
            else:
                self.A.copy(self.S, structure=self.PETSc.Mat.Structure.SAME_NONZERO_PATTERN)
            d = self.A.getDiagonal()
            lo = self.A.getOwnershipRange()[0]
            c = d.getArray(readonly=True)[self.pinned_rows - lo] if len(self.pinned_rows) else np.zeros(0)
            cmax = self.A.getComm().tompi4py().allreduce(float(c.max()) if c.size else 0.0, op=MPI.MAX)
            d.destroy()
            self.S.zeroRowsColumns(self.pinned_rows, diag=cmax)
            top = self.S
        for l in range(self.nlevels - 1, 0, -1):
            fine = top if l == self.nlevels - 1 else self.ops[l]
            if self.ops[l - 1] is None:
                self.ops[l - 1] = fine.ptap(self.P[l])
            else:
                fine.ptap(self.P[l], result=self.ops[l - 1])
        if self.l1 is not None:
            self._l1_update()
