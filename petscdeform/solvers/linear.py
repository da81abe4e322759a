"""The per-step linear solver: one KSP for the scalar matrix A_t, three
right-hand sides (x, y, z) that share one factorisation / preconditioner set-up.

Defaults are set in code and then overridden by -ksp_* / -pc_* options
(setFromOptions is called once).  The scene-aware default and the presets are in
presets.py.

Reused preconditioners (presets with `reuse`: `mg`, the bending default, and
`mumps_reuse`): the preconditioner built for one A_t is kept for the following
steps (the bending part of A_t is constant with -beta; only the membrane part
and, with -xi, the bending coefficients change).  It is rebuilt from the
current A_t when a solve needs more than `rebuild_its` iterations: a solve that
reaches that bound with the old preconditioner stops there and is repeated
with the rebuilt one, so a stale preconditioner costs at most `rebuild_its`
iterations and never fails a run.  The bound is REBUILD_FACTOR times the
iterations the last rebuilt preconditioner needed, at least REBUILD_MIN.

Error tolerance (presets with `error_tol`, 1e-7): besides -ksp_rtol, a solve
stops when its preconditioned residual norm, which with a preconditioner close
to A_t^-1 (multigrid, a factorisation) is the 2-norm of the iterate's error to
within a few per cent, is below error_tol * L, L the bounding-box diagonal of
the start (the R_t + dt V_t prediction): no node's error exceeds error_tol * L
(1e-4 of the size after 1000 steps at the most).  The residual itself cannot
certify much more: with bending its roundoff floor is ~ 1e-16 beta/h^4 |R| per
node, and a tolerance relative to ||b|| alone makes the in-plane coordinates,
whose prediction is already right, iterate down to that floor.

The multigrid preset (`mg`, the bending default) runs its own Richardson
iteration instead (_richardson: x <- x + one V-cycle of the residual), which
stops on a bound of the error's max norm, rho / (1 - rho) ||z||_inf <= error_tol
L, not its 2-norm: the same per-node promise at a third of the V-cycles (the
2-norm is up to sqrt(nodes) larger).  With -xi (A_t possibly indefinite) or an
explicit -ksp_type it is PETSc's KSP with the 2-norm stop above.

Richardson with point Jacobi (`-ksp_type richardson -pc_type jacobi -ksp_norm_type
unpreconditioned`, options/bench_1m.opts) solves the three coordinates together
(_solve_jacobi3): the iteration x <- x + D^-1 (b - A x) of PETSc's KSPRICHARDSON
with PCJACOBI, with KSP's convergence test (KSPConvergedDefault: the true residual
against max(rtol ||b||, atol), divergence at divtol ||b||, max_it, the same
converged reasons), but the three norms of an iteration take one reduction, the
Jacobi diagonal comes from the assembler (no PCSetUp) and each residual of two or
three coordinates reads A_t once for all three (MatMatMult with the (n, 3) dense
block of the coordinates' planes; on more ranks the on-rank block's product and the
off-rank terms added by the program, _residual3).  The iterates are bitwise
PETSc's (the same sums in the same order; the same vector operations).  Any other -ksp_*/-pc_* option than
the type, norm type and tolerances (a monitor, -pc_jacobi_type, a Richardson
scale, ...) leaves the solve to PETSc's KSP; monitors set from Python are called
with each solve's residual history, x, y, z in turn, after the three are done.
"""
import numpy as np

from ..errors import InputError, SolveFailure, petsc_error
from ..timing import event
from .presets import DEFAULT_BENDING, apply_preset, default_preset

REBUILD_MIN = 6          # iterations a reused preconditioner may take before it is rebuilt...
REBUILD_FACTOR = 2       # ...or this multiple of the iterations with a fresh one, if larger
RHO_START = 0.5          # the multigrid Richardson's contraction estimate before it has measured one...
RHO_FAIL = 0.9           # ...and the measured contraction at which it counts as failing

# The dense (n, 3) operands of the three-coordinate product A_t X (_solve_jacobi3), laid
# out so that PETSc's SeqAIJ x SeqDense kernel (MatMatMultNumericAdd_SeqAIJ_SeqDense: per
# row, three sums over the row's columns of X, stored into the three columns of AX) does
# not hit 4K aliasing: a load whose address agrees in its low 12 bits with a store still
# in flight waits for it, and with X's and AX's columns at the same offsets modulo 4096
# every load of X[:, k] does (both were numpy's and PETSc's page-aligned allocations, 16
# or 32 bytes apart: the product took 3.5-4.5x its time otherwise).  Each column of X and
# of AX starts at its own offset modulo a page, LAYOUT_STEP bytes apart (X at 0,
# 2 LAYOUT_STEP, 4 LAYOUT_STEP; AX at LAYOUT_STEP, ...): the leading dimension padded so
# that it is 2 LAYOUT_STEP modulo 4096 bytes, which also keeps the three columns' rows
# in different cache sets (at lda = n they share one: n = 1025 x 512 is 0 modulo 4096).
PAGE = 4096
LAYOUT_STEP = 672           # bytes; 6 columns spread over the page (6 x 672 = 4032)


def padded_planes(rows, n, offset=0):
    """A (rows, n) float array whose rows start offset, offset + 2 LAYOUT_STEP, ...
    bytes past a page boundary (modulo 4096): a view of a padded buffer, each row
    contiguous, the leading dimension (strides[0] / 8) at least n."""
    lda = n + ((2 * LAYOUT_STEP // 8 - n) % (PAGE // 8))
    raw = np.empty(rows * lda * 8 + 2 * PAGE, dtype=np.uint8)
    start = (offset - raw.ctypes.data) % PAGE
    return raw[start:start + rows * lda * 8].view(np.float64).reshape(rows, lda)[:, :n]


def _dense_on(PETSc, X, comm):
    """A dense (n, k) Mat on the (k, n) planes X (column-major: column k is X[k]), whose
    rows may be padded (X.strides[0] / 8 is the leading dimension)."""
    k, n = X.shape
    if X.strides[1] != 8 or X.strides[0] % 8 or X.strides[0] < 8 * n:
        raise ValueError("the planes must be rows of doubles, equally spaced")
    lda = X.strides[0] // 8
    flat = np.lib.stride_tricks.as_strided(X, shape=(k * n,), strides=(8,))   # from X's first entry
    D = PETSc.Mat().createDense((n, k), array=flat, comm=comm)
    if lda != n:
        D.setDenseLDA(lda)
    D.assemble()
    return D


def apply_default_solver(ksp, cfg, nranks=None):
    """Set the configuration's solver types (the -solver preset, or the
    scene-aware default) on ksp; setFromOptions, called after this, lets every
    -ksp_*/-pc_* option override them.  (The implicit integrators' KSPs: the
    semi-implicit LinearSolver resolves its multigrid itself.)"""
    preset = cfg.solver_preset or default_preset(cfg.bending)
    apply_preset(ksp, DEFAULT_BENDING if preset.multigrid else preset)


def _mg_levels_options(PETSc, prefix):
    """Whether the options database sets any -[prefix]mg_levels_* option."""
    head = f"{prefix or ''}mg_levels_"
    return any(k.startswith(head) for k in PETSc.Options().getAll())


def reason_name(enum, reason):
    """The name of a converged reason (PETSc.KSP.ConvergedReason, SNES's, ...)."""
    for k, v in vars(enum).items():
        if not k.startswith("_") and k.isupper() and v == reason:
            return k
    return str(reason)


def needs_symmetric(ksp):
    """Whether the solver (CG, MINRES, SYMMLQ, CR; Cholesky, ICC) needs a symmetric matrix:
    on a non-symmetric one it silently gives wrong answers."""
    return ksp.getType() in ("cg", "minres", "symmlq", "cr") or ksp.getPC().getType() in ("cholesky", "icc")


def describe_ksp(ksp):
    """'ksp+pc' with the sub-PC of block Jacobi or the factor package, e.g.
    'gmres+bjacobi(ilu)', 'preonly+lu(mumps)'."""
    pc = ksp.getPC()
    desc = f"{ksp.getType()}+{pc.getType()}"
    if pc.getType() == "bjacobi":
        try:
            desc += f"({pc.getBJacobiSubKSP()[0].getPC().getType()})"
        except Exception:
            pass
    if pc.getType() in ("lu", "cholesky"):
        try:
            desc += f"({pc.getFactorSolverType()})"
        except Exception:
            pass
    return desc


class LinearSolver:
    def __init__(self, PETSc, grid, A, cfg, prefix=None, pinned_rows=None):
        self.PETSc = PETSc
        self.grid = grid
        ksp = PETSc.KSP().create(comm=grid.comm)
        if prefix:
            ksp.setOptionsPrefix(prefix)
        ksp.setOperators(A)
        preset = cfg.solver_preset or default_preset(cfg.bending)
        self.mg = None
        self.fallback = None
        plan = None
        if preset.multigrid:
            from .multigrid import plan_levels, usable
            plan = plan_levels(grid)
            if not usable(plan[0]):
                # a grid that does not coarsen (e.g. 2^k nodes): the direct solver
                sizes, why = plan
                self.fallback = (f"no multigrid: {why}; coarsest grid {sizes[-1][0]} x {sizes[-1][1]}")
                preset = DEFAULT_BENDING
        apply_preset(ksp, preset)
        if preset.multigrid:
            from .multigrid import DMDAMultigrid
            self.mg = DMDAMultigrid(PETSc, grid, ksp.getPC(), A, pinned_rows, plan=plan)
        xi = any(x != 0.0 for x in cfg.xi)
        if self.mg is not None and xi:
            ksp.setType("gmres")            # not the Richardson iteration (below)
        ksp.setTolerances(rtol=1e-10, atol=1e-50, max_it=1000)
        ksp.setFromOptions()
        self.ksp = ksp
        self.max_it = ksp.getTolerances()[3]
        self._check_symmetry_needs(A, cfg)
        self.b = A.createVecLeft()
        self.x = A.createVecRight()
        self.iterations = [0, 0, 0]
        self._ev_io = event(PETSc, "pdSolveIO")
        # reuse policy (module docstring); -ksp_type preonly has no iterations to watch
        self.reuse = preset.reuse and ksp.getType() != "preonly"
        self.rebuild_its = None         # the bound; None: rebuild before the next solve
        self.rebuilds = 0               # preconditioner builds so far
        self.fresh = False              # the current preconditioner was built for the current A_t
        self.error_tol = preset.error_tol if ksp.getType() != "preonly" else 0.0
        # the multigrid preset's Richardson iteration is the program's own (_richardson:
        # a max-norm error stop); another -ksp_type (e.g. gmres) is PETSc's with the
        # 2-norm stop above.  Not with -xi: its bending coefficients follow the curvature
        # and change sign, A_t can be indefinite, and a measured contraction is then no
        # bound (a 256 x 129 welded cylinder with -xi 50 blew up at step 5 with it, where
        # MUMPS runs); there the solve is PETSc's GMRES (set before setFromOptions, so
        # an explicit -ksp_type wins), which fails loudly instead
        self.own_richardson = (self.mg is not None and ksp.getType() == "richardson"
                               and ksp.getPC().getType() == "mg" and self.error_tol > 0)
        if self.own_richardson and not _mg_levels_options(PETSc, prefix):
            # V(1,0) cycles (DMDAMultigrid.set_richardson_cycle); any -mg_levels_* option
            # keeps PCMG's smoothers before and after as the options set them
            self.mg.set_richardson_cycle()
        self._rho = RHO_START
        self._gmres = None
        self._rz = None
        self._tol = 0.0
        if self.mg is not None and xi:
            # with xi the bending coefficients change with the state (and start at 0 on the
            # rest shape): a kept multigrid's preconditioned residual stops measuring the
            # error, so the hierarchy is rebuilt for every A_t
            self.reuse = False
        # Richardson + point Jacobi: the three coordinates in one iteration (_solve_jacobi3)
        self.jacobi3 = self.mg is None and not self.reuse and self._jacobi3_options(PETSc)
        self.diagonal = None            # () -> A_t's owned diagonal (n,) (the assembler's), or None: MatGetDiagonal
        self.blocks = None              # () -> A_t's split CSR blocks (the assembler's), or None
        self._j3 = None
        self.reductions = 0             # _solve_jacobi3's reductions (its norms; PETSc's are logged by PETSc)
        self._ev_j3 = event(PETSc, "pdSolveJacobi3")

    # the KSP options _solve_jacobi3 reproduces; any other -ksp_*/-pc_* option leaves
    # the solve to PETSc's KSP
    JACOBI3_OPTIONS = ("ksp_type", "pc_type", "ksp_norm_type", "ksp_rtol", "ksp_atol", "ksp_divtol",
                       "ksp_max_it")

    def _jacobi3_options(self, PETSc):
        """Whether the KSP is PETSc's Richardson (scale 1) with point Jacobi on the
        unpreconditioned residual and no option that _solve_jacobi3 does not reproduce."""
        ksp = self.ksp
        if (ksp.getType() != "richardson" or ksp.getPC().getType() != "jacobi"
                or ksp.getNormType() != PETSc.KSP.NormType.UNPRECONDITIONED
                or ksp.getPCSide() != PETSc.PC.Side.LEFT):
            return False
        prefix = ksp.getOptionsPrefix() or ""
        for key in PETSc.Options().getAll():
            if key.startswith(prefix):
                k = key[len(prefix):]
                if k.startswith(("ksp_", "pc_", "sub_")) and k not in self.JACOBI3_OPTIONS:
                    return False
        return True

    def _check_symmetry_needs(self, A, cfg):
        """CG, MINRES and Cholesky/ICC silently give wrong answers on the
        non-symmetric matrix of the paper's pin rows: refuse them."""
        known, flag = A.isSymmetricKnown()
        if needs_symmetric(self.ksp) and not (known and flag):
            raise InputError(f"-constraint_method: '{cfg.constraint_method}' with pins makes A_t "
                             f"non-symmetric, but the solver {self.describe()} needs a symmetric "
                             "matrix; accepted: -constraint_method symmetric (same solution) or a "
                             "non-symmetric solver (LU, GMRES)")

    def describe(self):
        desc = describe_ksp(self.ksp)
        if self.mg is not None and self.ksp.getPC().getType() == "mg":
            desc += f"({self.mg.nlevels} levels)"
        if self.fallback:
            desc += f" [{self.fallback}]"
        return desc

    def planes(self, n):
        """The right-hand sides' and solutions' (3, n) planes for solve_planar, each row
        contiguous: the solutions' laid out for the three-coordinate product (padded_planes)."""
        return np.empty((3, n)), padded_planes(3, n)

    @property
    def uses_guess(self):
        """Whether solve() starts from a given guess (an iterative solver)."""
        return self.ksp.getType() != "preonly"

    def solve(self, rhs, guess=None):
        """Solve A x = rhs[:, k] for k = 0, 1, 2; returns (n_own, 3).  `guess`
        (n_own, 3) starts an iterative solver (ignored by a direct one).  The same
        solves as solve_planar (one code), plus a finiteness test of the result.
        Raises SolveFailure."""
        with self._ev_io:
            B = np.ascontiguousarray(rhs.T)
            X = np.ascontiguousarray(guess.T) if guess is not None else np.zeros_like(B)
        self.solve_planar(B, X, guess=guess is not None)
        with self._ev_io:
            out = np.ascontiguousarray(X.T)
            finite = bool(np.all(np.isfinite(out)))
            from mpi4py import MPI
            finite = self.grid.comm.tompi4py().allreduce(finite, op=MPI.LAND)
        if not finite:
            raise SolveFailure(f"the linear solve returned non-finite positions ({self.describe()})")
        return out

    def solve_planar(self, B, X, guess=True):
        """Solve A x_k = B[k] for k = 0, 1, 2 in place: B and X are (3, n_own) arrays
        (one coordinate plane per row, each row contiguous: planes()); X holds the guesses (used
        with `guess` by an iterative solver) and receives the solutions.  The Vecs are
        placed on the rows of B and X, so nothing is copied.  The solutions are not
        tested for finiteness here: the step check (timestep/checks.py) tests every
        trial state in its stretch reduction.  Raises SolveFailure."""
        PETSc = self.PETSc
        use_guess = guess and self.uses_guess
        if self.jacobi3:
            with self._ev_j3:
                return self._solve_jacobi3(B, X, use_guess)
        self.ksp.setInitialGuessNonzero(use_guess)
        self.fresh = False                   # A_t has changed since the last call
        if self.mg is not None and not self.reuse:
            self._rebuild()
        if self.error_tol > 0 and use_guess:
            self._tol = self.error_tol * self._box(X.T)
            if not self.own_richardson:
                self.ksp.setTolerances(atol=self._tol)
        for k in range(3):
            self.b.placeArray(B[k])
            self.x.placeArray(X[k])
            try:
                if self.reuse and self.rebuild_its is None:
                    self._rebuild()
                start = X[k].copy() if self.reuse and use_guess else None
                reason, its = last = self._solve_one(k)
                if self.reuse and not self.fresh and reason < 0:
                    # the kept preconditioner reached its bound: rebuild it for this A_t, solve again
                    self._rebuild()
                    if start is not None:
                        X[k] = start
                    reason, again = last = self._solve_one(k)
                    its += again
            finally:
                self.b.resetArray()
                self.x.resetArray()
            if self.reuse and self.fresh and reason > 0:
                self._fresh_its = max(self._fresh_its, last[1])
                self.rebuild_its = max(REBUILD_MIN, REBUILD_FACTOR * self._fresh_its)
            self.iterations[k] = its
            if reason < 0:
                raise SolveFailure(f"linear solve of the {'xyz'[k]} coordinate did not converge: "
                                   f"{reason_name(PETSc.KSP.ConvergedReason, reason)} after {self.iterations[k]} "
                                   f"iterations ({self.describe()})")
        return X

    def _box(self, X):
        """The bounding-box diagonal of the positions X (n_own, 3), on every rank."""
        from mpi4py import MPI
        ext = np.concatenate([-X.min(axis=0), X.max(axis=0)]) if len(X) else np.full(6, -np.inf)
        out = np.empty(6)
        self.grid.comm.tompi4py().Allreduce(np.ascontiguousarray(ext, dtype=float), out, op=MPI.MAX)
        ext = out
        return float(np.linalg.norm(ext[3:] + ext[:3]))

    def _rebuild(self):
        """Build the preconditioner from the current A_t at the next solve (the
        multigrid's Galerkin coarse operators now)."""
        if self.mg is not None:
            self.mg.galerkin()
        self.fresh = True
        self.rebuilds += 1
        self.rebuild_its = None
        self._fresh_its = 0
        self._rho = RHO_START

    def _solve_one(self, k):
        """One solve of self.b into self.x: (converged reason, iterations).  A kept
        (not fresh) preconditioner is given at most rebuild_its iterations."""
        PETSc, ksp = self.PETSc, self.ksp
        if self.reuse:
            ksp.getPC().setReusePreconditioner(not self.fresh)
            ksp.setTolerances(max_it=self.max_it if self.fresh else self.rebuild_its)
        try:
            if self.own_richardson:
                return self._richardson(k)
            ksp.solve(self.b, self.x)
        except PETSc.Error as exc:
            raise SolveFailure(f"{petsc_error(exc)} in the {'xyz'[k]} solve "
                               f"({self.describe()})") from None
        return ksp.getConvergedReason(), ksp.getIterationNumber()

    def _richardson(self, k):
        """The multigrid preset's iteration x <- x + z, z = B (b - A x), B one V-cycle
        (PCApply of the PCMG): one MatMult and one V-cycle per iteration.  With B close
        to A^-1 the iteration contracts the error by rho per step, and the error left
        after the update is at most rho / (1 - rho) ||z||_inf (the a-posteriori bound of
        a contraction; rho measured as ||z_k|| / ||z_(k-1)||, on the first iteration the
        last solve's).  It stops when that bound is below error_tol L: the max-norm of
        the error, what the tolerance promises, instead of the 2-norm (which is up to
        sqrt(nodes) larger and made the solves iterate for it).  An iteration that stops
        contracting (rho > RHO_FAIL) or reaches the iteration bound returns a negative
        reason; with a fresh preconditioner the solve then continues with GMRES on the
        same PC (2-norm stop, PETSc's KSP) from where it stands."""
        PETSc, ksp = self.PETSc, self.ksp
        A = ksp.getOperators()[0]
        if self._rz is None:
            self._rz = (A.createVecLeft(), A.createVecRight())
        (r, z), x, b = self._rz, self.x, self.b
        pc = ksp.getPC()
        ksp.setUp()
        max_it = ksp.getTolerances()[3]
        if not ksp.getInitialGuessNonzero():
            x.set(0.0)
        tol = self._tol
        prev = None
        its = 0
        reason = PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT
        while its < max_it:
            A.mult(x, r)
            r.aypx(-1.0, b)                     # r = b - A x
            pc.apply(r, z)
            its += 1
            zn = z.norm(PETSc.NormType.INFINITY)
            x.axpy(1.0, z)
            if not np.isfinite(zn):
                reason = PETSc.KSP.ConvergedReason.DIVERGED_NANORINF
                break
            rho = self._rho if prev is None else (zn / prev if prev > 0 else 0.0)
            if prev is not None and rho > RHO_FAIL:
                reason = PETSc.KSP.ConvergedReason.DIVERGED_BREAKDOWN
                break
            if prev is not None:
                self._rho = rho
            if zn * rho / (1.0 - min(rho, RHO_FAIL)) <= tol or zn == 0.0:
                reason = PETSc.KSP.ConvergedReason.CONVERGED_ATOL
                break
            prev = zn
        if reason < 0 and self.fresh and reason != PETSc.KSP.ConvergedReason.DIVERGED_NANORINF:
            again_reason, again = self._gmres_solve()
            return again_reason, its + again
        return reason, its

    def _gmres_solve(self):
        """GMRES on the same (fresh) preconditioner from the current self.x, stopping
        at the 2-norm error tolerance: the fallback of _richardson."""
        PETSc = self.PETSc
        if self._gmres is None:
            g = self._gmres = PETSc.KSP().create(comm=self.grid.comm)
            g.setOperators(*self.ksp.getOperators())
            g.setType("gmres")
            g.setPC(self.ksp.getPC())
        g = self._gmres
        g.setInitialGuessNonzero(True)
        g.setTolerances(rtol=1e-10, atol=self._tol if self._tol > 0 else 1e-50, max_it=self.max_it)
        g.solve(self.b, self.x)
        return g.getConvergedReason(), g.getIterationNumber()

    # ---- Richardson + Jacobi, the three coordinates together ------------------------
    def _jacobi3_setup(self, B, X):
        """Dense (n, 3) matrices on the planes X (column-major (n, 3) with X's row stride as
        leading dimension) and on the product's planes AX (padded_planes, placed against
        X's columns modulo a page: the layout note above), the inverse diagonal, a
        residual buffer and a Vec pair for a single coordinate's MatMult."""
        PETSc, A = self.PETSc, self.ksp.getOperators()[0]
        n = X.shape[1]
        j = self._j3
        if j is not None and j["X"] is X and j["n"] == n:
            return j
        comm = self.grid.comm
        Xd = AXd = AX = off = None
        one = comm.getSize() == 1
        if one or self.blocks is not None:
            # AX's first column LAYOUT_STEP bytes past X's, its rows as far apart as X's
            AX = padded_planes(3, n, offset=(X.ctypes.data + LAYOUT_STEP) % PAGE)
            AX[...] = 0.0                        # (first touch here, not inside the product)
        if one:                                  # one rank: A_t's own product
            Xd, AXd = _dense_on(PETSc, X, comm), _dense_on(PETSc, AX, comm)
        elif self.blocks is not None:            # more: the on-rank block's product + the rest
            (di, dj, dv), (oi, oj, ov) = self.blocks()
            Ad = PETSc.Mat().createAIJWithArrays((n, n), (di, dj, dv), comm=PETSc.COMM_SELF)
            Xd, AXd = _dense_on(PETSc, X, PETSc.COMM_SELF), _dense_on(PETSc, AX, PETSc.COMM_SELF)
            off = self._offrank_plan(A, oi, oj, ov)
            off["Ad"] = Ad
        x, y = A.createVecRight(), A.createVecLeft()
        j = self._j3 = dict(X=X, n=n, Xd=Xd, AXd=AXd, AX=AX, off=off, x=x, y=y, R=np.empty((3, n)),
                            inv=np.empty(n), d=A.createVecLeft() if self.diagonal is None else None)
        return j

    def _offrank_plan(self, A, oi, oj, ov):
        """What the off-rank columns need: their values from the ranks that own them
        (each rank sends the entries the others' rows read, once per product, with
        mpi4py on a duplicate of the grid's communicator) and, per position within a
        row, the rows that have one and where their value and column are."""
        from mpi4py import MPI
        comm = self.grid.comm.tompi4py().Dup()
        me, size = comm.Get_rank(), comm.Get_size()
        needed = np.unique(oj)
        opos = np.searchsorted(needed, oj)
        lo, hi = A.getOwnershipRange()
        ends = np.array([r[1] for r in comm.allgather((lo, hi))])
        owner = np.searchsorted(ends, needed, side="right")
        incoming = comm.alltoall([needed[owner == r] for r in range(size)])
        send = {r: (np.asarray(incoming[r]) - lo).astype(np.intp) for r in range(size)
                if r != me and len(incoming[r])}
        recv = {r: np.flatnonzero(owner == r) for r in range(size) if r != me and np.any(owner == r)}
        cnt = np.diff(np.asarray(oi, dtype=np.int64))
        steps = []
        for q in range(int(cnt.max()) if len(cnt) else 0):
            rows = np.flatnonzero(cnt > q)
            pos = np.asarray(oi, dtype=np.int64)[rows] + q
            steps.append((rows, pos, opos[pos]))
        return dict(comm=comm, MPI=MPI, send=send, recv=recv, ov=ov, steps=steps,
                    sbuf={r: np.empty((3, len(v))) for r, v in send.items()},
                    rbuf={r: np.empty((3, len(v))) for r, v in recv.items()},
                    xg=np.empty((3, len(needed))))

    @staticmethod
    def _offrank_start(off, X):
        """Send the entries of X the other ranks' rows read and post the receives of the
        ones this rank's rows read (before the on-rank product, which they overlap)."""
        comm = off["comm"]
        reqs = [comm.Irecv(off["rbuf"][r], source=r, tag=77) for r in off["recv"]]
        for r, idx in off["send"].items():
            buf = off["sbuf"][r]
            for k in range(len(X)):         # row by row: np.take copies a non-contiguous X whole
                np.take(X[k], idx, out=buf[k])
            reqs.append(comm.Isend(buf, dest=r, tag=77))
        return reqs

    @staticmethod
    def _offrank_finish(off, reqs, AX):
        """AX += the off-rank block times X (the values _offrank_start exchanged), each
        row's off-rank terms added one by one in column order to its on-rank sum (as
        MatMult_MPIAIJ's MatMultAdd does)."""
        off["MPI"].Request.Waitall(reqs)
        xg = off["xg"]
        for r, where in off["recv"].items():
            xg[:, where] = off["rbuf"][r]
        ov = off["ov"]
        for rows, pos, col in off["steps"]:
            AX[:, rows] += ov[pos] * xg[:, col]

    @classmethod
    def _offrank_add(cls, off, X, AX):
        """AX += the off-rank block times X: _offrank_start and _offrank_finish at once."""
        cls._offrank_finish(off, cls._offrank_start(off, X), AX)

    def _solve_jacobi3(self, B, X, use_guess):
        """KSPRICHARDSON + PCJACOBI (unpreconditioned norm) on the three planes at once:
        the same iterates, tests and reasons as PETSc's KSPSolve_Richardson with
        KSPConvergedDefault (module docstring); fills self.iterations, raises
        SolveFailure for the first coordinate (x, y, z) that did not converge."""
        PETSc, ksp = self.PETSc, self.ksp
        from mpi4py import MPI
        KR = PETSc.KSP.ConvergedReason
        A = ksp.getOperators()[0]
        j = self._jacobi3_setup(B, X)
        R, inv = j["R"], j["inv"]
        rtol, atol, divtol, max_it = ksp.getTolerances()
        # PCJACOBI's set-up: 1/diag, 1 where the diagonal is 0
        if self.diagonal is not None:
            d = self.diagonal()
        else:
            A.getDiagonal(j["d"])
            d = j["d"].getArray(readonly=True)
        with np.errstate(divide="ignore"):
            np.divide(1.0, d, out=inv)
        if not d.all():
            inv[d == 0.0] = 1.0
        comm = self.grid.comm.tompi4py()
        if use_guess:
            self._residual3(A, j, B, X, R, (0, 1, 2))
        else:
            X[...] = 0.0
            R[...] = B
        sq = np.empty(6)
        for k in range(3):
            sq[k] = np.dot(B[k], B[k])
            sq[3 + k] = np.dot(R[k], R[k])
        tot = np.empty(6)
        comm.Allreduce(sq, tot, op=MPI.SUM)
        self.reductions += 1
        bnorm, rnorm = np.sqrt(tot[:3]), list(np.sqrt(tot[3:]))
        rnorm0 = [float(rnorm[k] if (not use_guess or bnorm[k] == 0.0) else bnorm[k]) for k in range(3)]
        ttol = [max(rtol * r0, atol) for r0 in rnorm0]
        history = [[] for _ in range(3)]
        reason = [0, 0, 0]
        its = [0, 0, 0]

        def test(k, n):
            """KSPConvergedDefault for coordinate k at iteration n."""
            r = rnorm[k]
            history[k].append(r)
            if not np.isfinite(r):
                return KR.DIVERGED_NANORINF
            if r <= ttol[k]:
                return KR.CONVERGED_ATOL if r < atol else KR.CONVERGED_RTOL
            if r >= divtol * rnorm0[k]:
                return KR.DIVERGED_DTOL
            return 0

        active = [0, 1, 2]
        for i in range(max_it):
            for k in active:
                reason[k] = test(k, i)
            active = [k for k in active if reason[k] == 0]
            if not active:
                break
            for k in active:                   # x <- x + D^-1 r (PCApply_Jacobi, VecAXPY)
                z = np.multiply(R[k], inv, out=R[k])
                X[k] += z
                its[k] += 1
            self._residual3(A, j, B, X, R, active)
            sq = np.array([np.dot(R[k], R[k]) for k in active])
            tot = np.empty_like(sq)
            comm.Allreduce(sq, tot, op=MPI.SUM)
            self.reductions += 1
            for k, t in zip(active, tot):
                rnorm[k] = float(np.sqrt(t))
        else:
            for k in active:                   # max_it iterations: a last test, else DIVERGED_MAX_IT (KSP_DIVERGED_ITS)
                reason[k] = test(k, max_it) or KR.DIVERGED_MAX_IT
        monitors = ksp.getMonitor()
        if monitors:
            for k in range(3):
                for n, r in enumerate(history[k]):
                    ksp.monitor(n, r)
        self.iterations[:] = its
        for k in range(3):
            if reason[k] < 0:
                raise SolveFailure(f"linear solve of the {'xyz'[k]} coordinate did not converge: "
                                   f"{reason_name(KR, reason[k])} after {its[k]} iterations ({self.describe()})")
        return X

    def _residual3(self, A, j, B, X, R, rows):
        """R[k] = B[k] - A X[k] for k in rows: for two or three coordinates one
        MatMatMult (A read once), on more ranks of the on-rank block (SeqAIJ on the
        assembler's arrays) with the off-rank terms added here (_offrank_add: the
        MatMult's sums in its order, bitwise); for one coordinate (or without the
        assembler's blocks) a MatMult each.  (PETSc 3.18's MPIAIJ x MPIDense product,
        which adds its off-rank part in a second pass over every row of the product,
        took 0.69-1.05 times three MatMults on 2 ranks, the split product 0.56-0.69,
        the product on 1 rank 0.52-0.63: runs/benchmarks/matmatmult_vs_matmult.py.)"""
        if len(rows) == 1 or j["Xd"] is None:
            x, y = j["x"], j["y"]
            for k in rows:
                x.placeArray(X[k])
                try:
                    A.mult(x, y)
                finally:
                    x.resetArray()
                np.subtract(B[k], y.getArray(readonly=True), out=R[k])
            return
        off = j["off"]
        reqs = self._offrank_start(off, X) if off is not None else None
        (A if off is None else off["Ad"]).matMult(j["Xd"], j["AXd"])    # into the planes AX
        AX = j["AX"]
        if off is not None:
            self._offrank_finish(off, reqs, AX)
        for k in rows:
            np.subtract(B[k], AX[k], out=R[k])
