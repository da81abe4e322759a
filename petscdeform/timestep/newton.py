"""The fully implicit step: Newton's method (PETSc SNES) on (docs/model.md section 5)

    F(R) = K(R) R + c R - G_t = 0,      c = mu/dt^2 + gamma/(2 dt),
    G_t  = F_t + c R_t + (mu/dt - gamma/2) V_t,      V_{t+dt} = (R - R_t)/dt,

with the pinned rows replaced by c (R_i - R_t,i) (docs/model.md section 6).  The
unknown is a dof-3 DMDA global Vec (grid.da), so the Jacobian is 3N x 3N, stored
as AIJ with block size 3 (one 3x3 block per pair of neighbouring nodes).

The residual and the exact Jacobian (dF/dR including the derivatives of
alpha_ij and, for xi, of the normal) are solvers.jacobian.ImplicitSystem's, on
the stencils of mesh/stencil.py; Implicit is the SNES driver around it.

Pins (constraint_method):
  row        pinned rows of J are c I, residual c (R_i - R_t,i) (the paper's rows);
  symmetric  also zero the pinned columns of the free rows: exact, because the
             initial guess satisfies the pins so every Newton update is 0 there;
             J stays symmetric for the membrane and constant beta;
  celniker   docs/model.md section 6's elimination without moving known values: the
             free rows see K(R) R~ with R~ = R with the pinned entries set to 0
             (K's coefficients still come from the true R), the implicit
             counterpart of the semi-implicit step's dropped rows and columns.

Solvers: SNES newtonls with the bt line search; the linear solver default is
solvers.presets' scene-aware default (GMRES + block Jacobi ILU(0) for membranes, MUMPS LU
with bending), KSP rtol 1e-6; Newton stops at ||F|| < ATOL_H c h_min sqrt(3N),
||F|| < 1e-9 ||F_0|| or an update below 1e-10 ||R||; every -snes_*, -ksp_*,
-pc_* option overrides these (snes.setFromOptions()).  Initial guess R_t + dt V_t.
"""
import numpy as np

from ..errors import SolveFailure, petsc_error
from ..solvers.jacobian import ImplicitSystem
from ..solvers.linear import apply_default_solver, needs_symmetric, reason_name
from . import potential
from .base import Integrator, StepResult, step_coefficient

# The Krylov solve of a Newton iteration stops once its residual |J p + F| is below
# this fraction of Newton's atol (as well as at rtol 1e-6): the new iterate's |F| is then
# that plus the (small) nonlinear remainder, so solving further cannot save a Newton
# iteration, only cost Krylov ones (runs/benchmarks/README.md section 5 measures it)
# KSPs that test a preconditioned residual (left-preconditioned GMRES, CG: the default
# norm) measure P^-1 (J p + F), a position correction, not a force: there the stop is
# KSP_ATOL_FRACTION of Newton's atol divided by c (the same RMS position correction, in
# grid spacings).  Testing P^-1 r against a force-sized atol stopped GMRES at 0 iterations
# at small dt (a zero Newton direction, 'converged' with the state unsolved).
KSP_ATOL_FRACTION = 0.1

# Newton's absolute tolerance: ||F|| < ATOL_H * c * h_min * sqrt(3N), i.e. an RMS position
# correction F/c below ATOL_H grid spacings where c dominates J.  1e-8 takes one Newton
# iteration per step on the paper's sheet (1e-10 took two) and moves its state after 600
# steps by 4e-8 of its size
ATOL_H = 1e-8


_PC_SET_FAILED_REASON = []


def default_solver(cfg, nranks):
    """configure(ksp) for predicted_layout: the configuration's solver defaults
    (apply_default_solver), then setFromOptions, as the SNES's and TS's KSPs get them."""
    def configure(ksp):
        apply_default_solver(ksp, cfg, nranks)
        ksp.setFromOptions()
    return configure


def predicted_layout(PETSc, comm, configure, want="auto"):
    """J's layout for -implicit_matrix `want` ('auto' or 'baij'), from a KSP configured by
    configure(ksp) as the step's will be (setFromOptions included; made and destroyed
    here, before J exists; configure returns True where the preconditioner will read a
    matrix of its own, not J).  auto: 'baij' when its preconditioner reads only the
    diagonal blocks of its matrix (potential.reads_diagonal_blocks_only), else 'aij'.
    baij: 'baij', refused (InputError) where the preconditioner reads J and is one PETSc
    has for AIJ only (GAMG, MUMPS's Cholesky)."""
    from ..errors import InputError
    ksp = PETSc.KSP().create(comm=comm)
    try:
        pc_reads_j = not configure(ksp)
        ok = potential.reads_diagonal_blocks_only(PETSc, ksp)
        pc = ksp.getPC()
        kind = pc.getType()
        solver = pc.getFactorSolverType() if kind in ("cholesky", "icc") else None
    finally:
        ksp.destroy()
    if want == "baij":
        if pc_reads_j and (kind == "gamg" or (kind == "cholesky" and solver == "mumps")):
            what = "-pc_type gamg" if kind == "gamg" else "MUMPS's Cholesky"
            raise InputError(f"-implicit_matrix: 'baij' with {what}, which PETSc has for AIJ matrices "
                             "only; accepted: aij or auto (or another -pc_type)")
        return "baij"
    return "baij" if ok else "aij"


def clear_pc_failure(PETSc, pc):
    """Reset a PC's failed reason before a new solve.  PETSc 3.18 leaves it set once a
    set-up failed (block Jacobi's PC_SUBPC_ERROR, say), and ILU's factor keeps its
    zero-pivot error, which the next set-up reads as a failed symbolic factorisation:
    every later solve reported DIVERGED_PC_FAILED even with a new, sound matrix, so a
    retry (a fresh Jacobian, or -adapt's dt/2) could never succeed.  The step resets the
    PC (destroying the factor) after a failure, and this clears the reason; petsc4py
    3.18 does not wrap PCSetFailedReason."""
    if not _PC_SET_FAILED_REASON:
        import ctypes
        try:
            f = ctypes.CDLL(PETSc.__file__).PCSetFailedReason
            f.argtypes = [ctypes.c_void_p, ctypes.c_int]
        except (OSError, AttributeError):
            f = None
        _PC_SET_FAILED_REASON.append(f)
    f = _PC_SET_FAILED_REASON[0]
    if f is not None:
        f(pc.handle, 0)                      # PC_NOERROR


_LINESEARCH_FUNCS = []


def set_linesearch(PETSc, snes, kind):
    """Set the SNES's line search type (newer petsc4py: SNES.getLineSearch; petsc4py
    3.18 wraps no SNESLineSearch, so there SNESGetLineSearch + SNESLineSearchSetType
    through ctypes, as clear_pc_failure)."""
    get = getattr(snes, "getLineSearch", None)
    if get is not None:
        get().setType(kind)
        return
    if not _LINESEARCH_FUNCS:
        import ctypes
        lib = ctypes.CDLL(PETSc.__file__)
        g, st = lib.SNESGetLineSearch, lib.SNESLineSearchSetType
        g.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p)]
        st.argtypes = [ctypes.c_void_p, ctypes.c_char_p]
        g.restype = st.restype = ctypes.c_int
        _LINESEARCH_FUNCS.extend([ctypes, g, st])
    ctypes, g, st = _LINESEARCH_FUNCS
    ls = ctypes.c_void_p()
    if g(snes.handle, ctypes.byref(ls)) or st(ls, kind.encode()):
        raise PETSc.Error(1)


class Implicit(Integrator):
    name = "implicit"
    # Newton's initial guess: R_t + dt V_t ('velocity'), R_t ('position') or
    # R_t + dt V_t + dt^2 a ('acceleration', a = (V_t - V_{t-dt'}) / dt' from the last
    # accepted step, dt' its step; R_t + dt V_t where there is none: the first step, and
    # the first after each frame written, so that a restart from any frame takes the same
    # steps).  runs/stability/newton_cost.py and predictor.py measure them: 'acceleration'
    # saves 16% of the Newton iterations on the paper's sheet with SNES and 7% on a sheet
    # settling on a floor, but costs 8-10% more on the drape and the 33^2 peer sheet, so
    # the default stays 'velocity'
    predictor = "velocity"
    # the step reads neither the loop's ghosted R_t (Rg) nor writes into its R and V inputs;
    # each StepResult's R and V are new arrays, unchanged after the step (base.Integrator)
    holds_ghosted = False
    results_placeable = True
    # owned nodes per chunk of prepare's fused pass
    PREPARE_CHUNK = 8192
    # the residual and Jacobian (tests substitute a variant)
    system_class = ImplicitSystem

    def __init__(self, PETSc, grid, model, pins, cfg, timers=None, contact=None, self_contact=None):
        from ..errors import InputError
        self.PETSc = PETSc
        self.grid = grid
        self.model = model
        self.pins = pins
        self.cfg = cfg
        self.mu = cfg.mass
        self.gamma = cfg.damping
        self.method = cfg.constraint_method
        self.contact = contact             # the contact barrier (model/contact.py), in the potential
        self.self_contact = self_contact   # the self-collision barrier (model/selfcontact.py), likewise
        if timers is None:
            from ..timing import Timers
            timers = Timers(PETSc)
        self.stages = timers
        self.globalization = getattr(cfg, "implicit_globalization", None) or "snes"
        if self.globalization != "snes" and self.method == "row":
            self.method = "symmetric"      # the same solution (the pins' updates are 0); H symmetric
        if self.method not in ("row", "symmetric", "celniker"):
            raise InputError(f"-constraint_method: unknown value '{self.method}'; accepted: row, symmetric, celniker")
        wind = None
        if getattr(cfg, "wind", None) is not None:
            from ..model.forces import Wind
            wind = Wind(cfg.wind, cfg.wind_drag)
        layout = self._matrix_layout(PETSc, cfg)
        if layout == "aij":
            self.system = self.system_class(grid, model, pins, self.method, wind)
        else:
            self.system = self.system_class(grid, model, pins, self.method, wind, layout=layout)
        self.structure = self.system.structure
        self.J = self.system.J
        self.symmetric = self.system.symmetric
        self.pinned = self.system.pinned
        self.c = self.coefficient(cfg.dt)
        self.G = None
        self.Rt = None
        self.x = grid.da.createGlobalVec()
        self.f = grid.da.createGlobalVec()
        self.h_min = min(model.ops.h1, model.ops.h2)
        self.n_dofs = 3 * grid.M * grid.N
        self._setup_snes(PETSc, cfg)
        if self.globalization != "snes":
            potential.setup(self, PETSc, cfg)
        self.linear_iterations = 0
        self.newton_iterations = 0
        self.history = []
        # -implicit_jacobian reuse: the step coefficient c the assembled J belongs to
        # (None: J must be assembled at the next Newton iteration)
        self.jacobian_policy = getattr(cfg, "implicit_jacobian", None) or "fresh"
        self._jacobian_c = None
        self._reuse_ok = False
        self.jacobian_builds = self.jacobian_reuses = 0
        self.fullstep_retries = 0          # steps solved again with bt (-snes_linesearch_type unset)

    def _matrix_layout(self, PETSc, cfg):
        """-implicit_matrix: 'aij' or 'baij' for J.  auto: baij where the solve's
        preconditioner reads only the diagonal blocks of the matrix it is given (point or
        block Jacobi, or none: reads_diagonal_blocks_only), found on a KSP configured as
        the step's will be (made and destroyed here, before J exists, so that J is made
        once: its set-up is the run's memory peak); not with self-contact (its operator is
        J plus AIJ contact blocks).  The trust path's default preconditioner reads its own
        matrix of J's diagonal blocks where it reads only those, so there J is the
        operator alone."""
        from ..errors import InputError
        want = getattr(cfg, "implicit_matrix", None) or "auto"
        if want == "aij":
            return "aij"
        if self.self_contact is not None:
            if want == "baij":
                raise InputError("-implicit_matrix: 'baij' is not available with -self_collision (its "
                                 "operator adds AIJ contact blocks to J); accepted: aij, auto")
            return "aij"
        if self.globalization == "snes":
            configure = default_solver(cfg, self.grid.size)
        else:
            # (True for the trust path's default: its preconditioner reads the positive part,
            # an AIJ of its own unless only its diagonal blocks are read)
            def configure(ksp):
                return potential.configure_ksp(PETSc, ksp, cfg)
        return predicted_layout(PETSc, self.grid.comm, configure, want)

    @property
    def iterations(self):
        """Krylov iterations of each Newton iteration of the last step (-monitor)."""
        return list(self.history)

    # ---- set-up ----------------------------------------------------------
    def _setup_snes(self, PETSc, cfg):
        snes = PETSc.SNES().create(comm=self.grid.comm)
        snes.setDM(self.grid.da)
        snes.setType("newtonls")
        # the line search: 'fullstep' (the default, no -snes_linesearch_type): the full
        # Newton step (PETSc's basic line search: no slope MatMult, no backtracking
        # residual), accepted while it decreases ||F|| (_fullstep_test); a step whose full
        # Newton step does not is solved again from its start with a fresh J and bt.
        # Otherwise newtonls' own line search (bt, or -snes_linesearch_type's)
        self.fullstep = getattr(cfg, "snes_linesearch", "bt") == "fullstep"
        if self.fullstep:
            set_linesearch(PETSc, snes, "basic")
            snes.setConvergenceTest(self._fullstep_test)
        snes.setFunction(self._residual_cb, self.f)
        snes.setJacobian(self._jacobian_cb, self.J, self.J)
        # defaults; -snes_rtol/-snes_atol/-snes_stol/-snes_max_it override them.  atol is
        # set per step (it scales with c, see ATOL_H) unless -snes_atol is given
        self.user_atol = cfg.snes_atol is not None
        self.user_ksp_atol = getattr(cfg, "ksp_atol", None) is not None
        snes.setTolerances(rtol=1e-9, atol=self._atol(self.c), stol=1e-10, max_it=50)
        # at least one Newton iteration per step: at small dt the predictor R_t + dt V_t can
        # pass the absolute test unsolved, and its error, divided by dt in V_{t+dt}, grows
        # step after step (a 7 x 7 sheet at dt 0.03/64: 0 iterations, 160x the error)
        snes.setForceIteration(True)
        ksp = snes.getKSP()
        apply_default_solver(ksp, cfg, self.grid.size)
        # the SNES tests the true nonlinear residual, so the linear tolerance only sets the
        # cost: 1e-6 needs the same Newton iterations as 1e-10 on the hanging sheet at
        # h = 10 and h = 1/20 (runs/stability/newton_cost.py) with ~40% fewer Krylov ones
        ksp.setTolerances(rtol=1e-6, atol=1e-50, max_it=1000)
        snes.setConvergenceHistory(length=1000, reset=True)
        snes.setFromOptions()
        if self.fullstep and snes.getType() != "newtonls":
            self.fullstep = False              # -snes_type newtontr, ngmres, ...: their own tests
            snes.setConvergenceTest("default")
        self.snes = snes
        self.ksp = snes.getKSP()
        self._check_symmetry_needs()

    def _fullstep_test(self, snes, it, norms):
        """SNESConvergedDefault's tests (PETSc 3.18, with the forced first iteration),
        and a full step that did not decrease ||F|| ends the solve (DIVERGED_LINE_SEARCH:
        the step is then solved with bt)."""
        xnorm, snorm, fnorm = norms
        R = self.PETSc.SNES.ConvergedReason
        rtol, atol, stol, _ = snes.getTolerances()
        if it == 0:
            self._f0 = self._fprev = fnorm
        if not np.isfinite(fnorm):
            return R.DIVERGED_FNORM_NAN
        if it == 0:
            return R.ITERATING
        if fnorm < atol:
            return R.CONVERGED_FNORM_ABS
        if fnorm >= self._fprev:
            return R.DIVERGED_LINE_SEARCH
        if fnorm <= rtol * self._f0:
            return R.CONVERGED_FNORM_RELATIVE
        if snorm < stol * xnorm:
            return R.CONVERGED_SNORM_RELATIVE
        self._fprev = fnorm
        return R.ITERATING

    def _atol(self, c):
        return ATOL_H * c * self.h_min * np.sqrt(self.n_dofs)

    def _check_symmetry_needs(self):
        """CG, MINRES and Cholesky/ICC need a symmetric Jacobian: refuse them where it is not."""
        from ..errors import InputError
        if needs_symmetric(self.ksp) and not self.symmetric:
            why = ("xi (eq. 17) makes the implicit Jacobian non-symmetric" if self.model.use_xi else
                   f"-constraint_method '{self.method}' with pins makes the implicit Jacobian non-symmetric")
            accepted = ("a non-symmetric solver (LU, GMRES)" if self.model.use_xi else
                        "-constraint_method symmetric (same solution) or a non-symmetric solver (LU, GMRES)")
            raise InputError(f"-integrator implicit: {why}, but the solver {self.describe()} needs "
                             f"a symmetric matrix; accepted: {accepted}")

    def coefficient(self, dt):
        return step_coefficient(self.mu, self.gamma, dt)

    def petsc_objects(self):
        return (self.snes, getattr(self, "min_ksp", None), self.J)

    def describe(self):
        from ..solvers.linear import describe_ksp
        if self.globalization != "snes":
            return f"newton-{self.globalization}(potential)+{describe_ksp(self.min_ksp)}"
        ls = ""
        if self.snes.getType() == "newtonls":
            ls = self.cfg.snes_linesearch
        from ..solvers.linear import describe_ksp
        return f"{self.snes.getType()}{'(' + ls + ')' if ls else ''}+{describe_ksp(self.ksp)}"

    # ---- the residual and the Jacobian (ImplicitSystem) --------------------
    def prepare(self, R, V, F, dt, t=None):
        """Set the step's constants from the owned (n_own, 3) R_t, V_t, F_t; the
        pinned rows of `Rt` hold where the pins are at time t (moving pins)."""
        self.c = c = self.coefficient(dt)
        # Rt and G in two arrays kept from step to step (nothing holds them beyond a step);
        # G = F + c R + (mu/dt - gamma/2) V (eq. 24) in that order, the V term in Rt's array
        if self.Rt is None or self.Rt.shape != np.shape(R):
            self.Rt, self.G = np.empty(np.shape(R)), np.empty(np.shape(R))
        Rt, G = self.Rt, self.G
        k = self.mu / dt - 0.5 * self.gamma
        F = np.asarray(F)
        whole = F.ndim < 2 or F.shape[0] == 1             # one force row for every node
        step = self.PREPARE_CHUNK                          # (each chunk's operands stay in cache)
        for j in range(0, len(G), step):
            sl = slice(j, j + step)
            g, rt = G[sl], Rt[sl]
            np.multiply(R[sl], c, out=g)
            np.add(F if whole else F[sl], g, out=g)
            g += np.multiply(V[sl], k, out=rt)
            rt[...] = R[sl]
        if self.pins and self.pin_motion is not None and t is not None:
            p = self.system.pin_nodes
            self.Rt[p] = self.pin_targets(R, None, t)[0][p]
        if self.system.wind is not None:
            self.system.wind_step = (np.array(R, float), dt)
        if not self.user_atol:
            rtol, _, stol, max_it = self.snes.getTolerances()
            self.snes.setTolerances(rtol=rtol, atol=self._atol(c), stol=stol, max_it=max_it)
        if self.globalization == "snes" and not self.user_ksp_atol:
            rtol, _, dtol, max_it = self.ksp.getTolerances()
            atol = KSP_ATOL_FRACTION * self.snes.getTolerances()[1]
            if self.ksp.getNormType() == self.PETSc.KSP.NormType.PRECONDITIONED:
                atol /= c
            self.ksp.setTolerances(rtol=rtol, atol=atol, divtol=dtol, max_it=max_it)

    def residual(self, Rg):
        """F(R) for the owned nodes (n_own, 3) from the ghosted iterate Rg."""
        return self.system.residual(Rg, self.c, self.G, self.Rt)

    def assemble_jacobian(self, Rg):
        self.system.assemble(Rg, self.c)

    # ---- SNES callbacks --------------------------------------------------
    def _residual_cb(self, snes, x, f):
        self.stages["assembly"].push()
        try:
            with f as fa:                      # (written in f's own array: no copy)
                self.system.residual(self.grid.ghosted(x), self.c, self.G, self.Rt, out=fa.reshape(-1, 3))
        finally:
            self.stages["assembly"].pop()

    def _jacobian_cb(self, snes, x, J, P):
        self.stages["assembly"].push()
        try:
            if J.handle != P.handle:
                J.assemble()               # e.g. -snes_mf_operator: J is matrix-free
            if (self.jacobian_policy == "reuse" and snes.getIterationNumber() == 0
                    and self._jacobian_c == self.c):
                # the last step's J: P's values, and so its preconditioner, unchanged
                self.jacobian_reuses += 1
                return
            self.assemble_jacobian(self.grid.ghosted(x))
            self._jacobian_c = self.c
            self.jacobian_builds += 1
        finally:
            self.stages["assembly"].pop()

    def _newton(self, PETSc, x0):
        """One SNES solve from x0 into self.x: (converged reason, Newton iterations)."""
        clear_pc_failure(PETSc, self.ksp.getPC())
        self.x.setArray(x0.reshape(-1))
        self.stages["solve"].push()
        try:
            self.snes.solve(None, self.x)
        except PETSc.Error as exc:
            self._jacobian_c = None
            raise SolveFailure(f"{petsc_error(exc)} in the Newton solve ({self.describe()})") from None
        finally:
            self.stages["solve"].pop()
        reason = self.snes.getConvergedReason()
        self.newton_iterations = its = self.snes.getIterationNumber()
        self.linear_iterations = self.snes.getLinearSolveIterations()
        fn, lits = self.snes.getConvergenceHistory()
        self.history = [int(v) for v in lits[1:its + 1]] if len(lits) > its else [int(v) for v in lits]
        self.fnorms = [float(v) for v in fn]
        return reason, its

    # ---- one step ----------------------------------------------------------
    # the last attempt (t_start, t_end, V_t, dt) and the last accepted step's (V, dt):
    # the acceleration predictor's history
    _attempt = None
    _accepted = None

    def track_stretch(self, weights):
        """The steps report their result's largest stretch from the last residual
        (StepResult.stretch, ImplicitSystem.track_stretch), so that the step check needs no
        metric pass of its own (SNES: with newtonls, whose last residual is at the accepted
        iterate; another -snes_type leaves it to the check)."""
        self.system.track_stretch(weights)

    def pin_result(self, Rn, stretch):
        """Set the solution Rn's pinned rows to their targets (exact to roundoff already;
        kept exact) and return the step check's stretch for it: `stretch` (the last
        residual's, ImplicitSystem.track_stretch, at the solver's final iterate) where the
        pins already sat exactly there, else None (the check computes it)."""
        if self.pins:
            p = self.system.pin_nodes
            if stretch is not None and not np.array_equal(Rn[p], self.Rt[p]):
                stretch = None
            Rn[p] = self.Rt[p]
        return stretch

    def forget_history(self):
        """After a frame is written (and before a restart's first step): the next step
        predicts with R_t + dt V_t, as the restarted run's first step must."""
        self._attempt = self._accepted = None

    def displacement(self, R, V, dt, t=None):
        """Newton's initial guess minus R_t (owned (n, 3), a new array): dt V_t, plus
        dt^2 (V_t - V') / dt' for 'acceleration' with the last accepted step's V' and dt'.
        An attempt starting where the last one ended follows it (it was accepted); one
        starting where the last one started retries it (rejected: the same history);
        any other start (t None, a jump) has none."""
        if self.predictor == "position":
            return np.zeros_like(R)
        d = V * dt
        if self.predictor != "acceleration":
            return d
        a = self._attempt
        hist = None
        if a is not None and t is not None:
            t0 = t - dt
            tol = 1e-9 * max(dt, a[3])
            if abs(t0 - a[1]) <= tol:
                hist = self._accepted = (a[2], a[3])     # the last attempt was accepted
            elif abs(t0 - a[0]) <= tol:
                hist = self._accepted                    # a retry of it
        if hist is not None and hist[0].shape == V.shape:
            Vp, dtp = hist
            d += (dt * dt / dtp) * (V - Vp)
        else:
            self._accepted = None
        if t is not None:
            # (V_t copied: the loop's state array changes when the step is accepted)
            self._attempt = (t - dt, t, np.array(V), dt)
        return d

    def step(self, Rg, R, V, F, dt, t=None):
        """One fully implicit step from (R_t, V_t) to time t; returns a StepResult."""
        if self.globalization != "snes":
            return potential.step(self, Rg, R, V, F, dt, t)
        PETSc = self.PETSc
        self.newton_iterations = self.linear_iterations = 0
        self.history = []
        self.prepare(R, V, F, dt, t)
        x0 = self.displacement(R, V, dt, t)             # initial guess R_t + d (d a new array)
        np.add(R, x0, out=x0)
        if self.pins:
            p = self.system.pin_nodes
            x0[p] = self.Rt[p]                 # the pins hold: the updates are 0 there
        if not self._reuse_ok:
            self._jacobian_c = None            # the last step needed > 1 iteration: assemble
        reused = self.jacobian_policy == "reuse" and self._jacobian_c == self.c
        reuses_before = self.jacobian_reuses
        retry = reused or self.fullstep
        try:
            reason, its = self._newton(PETSc, x0)
        except SolveFailure:
            if not retry:
                raise
            reason, its = -1, self.snes.getIterationNumber()
        if reason < 0 and retry:
            # the first iteration used the last step's J, or the full Newton step failed:
            # retry from the start with a fresh J (and the bt line search)
            prior_lin, prior_its = self.snes.getLinearSolveIterations(), its
            self._jacobian_c = None
            self.ksp.getPC().reset()           # a failed factorisation's error would stick
            if self.fullstep:
                set_linesearch(PETSc, self.snes, "bt")
                self.snes.setConvergenceTest("default")
                self.fullstep_retries += 1
            try:
                reason, its = self._newton(PETSc, x0)
            finally:
                if self.fullstep:
                    set_linesearch(PETSc, self.snes, "basic")
                    self.snes.setConvergenceTest(self._fullstep_test)
            fresh_its = its
            self.linear_iterations += prior_lin
            self.newton_iterations = its = its + prior_its
        else:
            fresh_its = its - (1 if reused and self.jacobian_reuses > reuses_before else 0)
        # keep the J for the next step only while a fresh J converges in one iteration
        # (after the kept one's, if that fell short): where a step needs more (a stiff
        # step, K >> c) a kept J would cost an iteration and save none
        self._reuse_ok = reason > 0 and fresh_its <= 1
        if reason < 0:
            self._jacobian_c = None            # the next attempt (dt/2, say) starts afresh,
            self.ksp.getPC().reset()           # with a new factorisation (see clear_pc_failure)
            kr = self.ksp.getConvergedReason()
            raise SolveFailure(
                f"Newton did not converge: {reason_name(PETSc.SNES.ConvergedReason, reason)} after "
                f"{its} iteration(s) (last linear solve: {reason_name(PETSc.KSP.ConvergedReason, kr)} "
                f"after {self.ksp.getIterationNumber()} iterations; {self.describe()})",
                linear_its=self.linear_iterations, newton_its=its)
        Rn = self.x.getArray(readonly=True).reshape(-1, 3).copy()
        from mpi4py import MPI
        finite = bool(np.all(np.isfinite(Rn)))
        if not self.grid.comm.tompi4py().allreduce(finite, op=MPI.LAND):
            self._jacobian_c = None
            raise SolveFailure(f"the Newton solve returned non-finite positions ({self.describe()})",
                               linear_its=self.linear_iterations, newton_its=its)
        # (newtonls evaluates F at each accepted iterate last: its stretch is the solution's)
        stretch = self.pin_result(Rn, self.system.last_stretch if self.snes.getType() == "newtonls" else None)
        Vn = (Rn - R) / dt                                                  # eq. 25
        return StepResult(Rn, Vn, linear_its=self.linear_iterations, newton_its=its,
                          solves=list(self.history), stretch=stretch)
