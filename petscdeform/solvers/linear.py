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
"""
import numpy as np

from ..errors import InputError, SolveFailure
from ..timing import event
from .presets import DEFAULT_BENDING, apply_preset, default_preset

REBUILD_MIN = 6          # iterations a reused preconditioner may take before it is rebuilt...
REBUILD_FACTOR = 2       # ...or this multiple of the iterations with a fresh one, if larger
RHO_START = 0.5          # the multigrid Richardson's contraction estimate before it has measured one...
RHO_FAIL = 0.9           # ...and the measured contraction at which it counts as failing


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
        """Solve A x_k = B[k] for k = 0, 1, 2 in place: B and X are C-contiguous
        (3, n_own) arrays (one coordinate plane per row); X holds the guesses (used
        with `guess` by an iterative solver) and receives the solutions.  The Vecs are
        placed on the rows of B and X, so nothing is copied.  The solutions are not
        tested for finiteness here: the step check (timestep/checks.py) tests every
        trial state in its stretch reduction.  Raises SolveFailure."""
        PETSc = self.PETSc
        use_guess = guess and self.uses_guess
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
            raise SolveFailure(f"PETSc error {exc.ierr} in the {'xyz'[k]} solve "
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
