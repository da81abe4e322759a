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

from ..errors import SolveFailure
from ..solvers.jacobian import ImplicitSystem
from ..solvers.linear import apply_default_solver, needs_symmetric, reason_name
from . import potential
from .base import Integrator, StepResult, step_coefficient

# Newton's absolute tolerance: ||F|| < ATOL_H * c * h_min * sqrt(3N), i.e. an RMS position
# correction F/c below ATOL_H grid spacings where c dominates J.  1e-8 takes one Newton
# iteration per step on the paper's sheet (1e-10 took two) and moves its state after 600
# steps by 4e-8 of its size
ATOL_H = 1e-8


class Implicit(Integrator):
    name = "implicit"
    # Newton's initial guess: R_t + dt V_t ('velocity') or R_t ('position'); see
    # runs/stability/newton_cost.py for the measurement behind the default
    predictor = "velocity"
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
        self.system = self.system_class(grid, model, pins, self.method, wind)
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

    @property
    def iterations(self):
        """Krylov iterations of each Newton iteration of the last step (-monitor)."""
        return list(self.history)

    # ---- set-up ----------------------------------------------------------
    def _setup_snes(self, PETSc, cfg):
        snes = PETSc.SNES().create(comm=self.grid.comm)
        snes.setDM(self.grid.da)
        snes.setType("newtonls")
        # newtonls defaults to the bt line search (petsc4py 3.18 has no SNESLineSearch API)
        snes.setFunction(self._residual_cb, self.f)
        snes.setJacobian(self._jacobian_cb, self.J, self.J)
        # defaults; -snes_rtol/-snes_atol/-snes_stol/-snes_max_it override them.  atol is
        # set per step (it scales with c, see ATOL_H) unless -snes_atol is given
        self.user_atol = cfg.snes_atol is not None
        snes.setTolerances(rtol=1e-9, atol=self._atol(self.c), stol=1e-10, max_it=50)
        ksp = snes.getKSP()
        apply_default_solver(ksp, cfg, self.grid.size)
        # the SNES tests the true nonlinear residual, so the linear tolerance only sets the
        # cost: 1e-6 needs the same Newton iterations as 1e-10 on the hanging sheet at
        # h = 10 and h = 1/20 (runs/stability/newton_cost.py) with ~40% fewer Krylov ones
        ksp.setTolerances(rtol=1e-6, atol=1e-50, max_it=1000)
        snes.setConvergenceHistory(length=1000, reset=True)
        snes.setFromOptions()
        self.snes = snes
        self.ksp = snes.getKSP()
        self._check_symmetry_needs()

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
        self.Rt = np.array(R, float)
        if self.pins and self.pin_motion is not None and t is not None:
            self.Rt[self.pinned] = self.pin_targets(R, None, t)[0][self.pinned]
        if self.system.wind is not None:
            self.system.wind_step = (np.array(R, float), dt)
        self.G = F + c * R + (self.mu / dt - 0.5 * self.gamma) * V          # eq. 24
        if not self.user_atol:
            rtol, _, stol, max_it = self.snes.getTolerances()
            self.snes.setTolerances(rtol=rtol, atol=self._atol(c), stol=stol, max_it=max_it)

    def residual(self, Rg):
        """F(R) for the owned nodes (n_own, 3) from the ghosted iterate Rg."""
        return self.system.residual(Rg, self.c, self.G, self.Rt)

    def assemble_jacobian(self, Rg):
        self.system.assemble(Rg, self.c)

    # ---- SNES callbacks --------------------------------------------------
    def _residual_cb(self, snes, x, f):
        self.stages["assembly"].push()
        try:
            f.setArray(self.residual(self.grid.ghosted(x)).reshape(-1))
        finally:
            self.stages["assembly"].pop()

    def _jacobian_cb(self, snes, x, J, P):
        self.stages["assembly"].push()
        try:
            self.assemble_jacobian(self.grid.ghosted(x))
            if J.handle != P.handle:
                J.assemble()               # e.g. -snes_mf_operator: J is matrix-free
        finally:
            self.stages["assembly"].pop()

    # ---- one step ----------------------------------------------------------
    def step(self, Rg, R, V, F, dt, t=None):
        """One fully implicit step from (R_t, V_t) to time t; returns a StepResult."""
        if self.globalization != "snes":
            return potential.step(self, Rg, R, V, F, dt, t)
        PETSc = self.PETSc
        self.newton_iterations = self.linear_iterations = 0
        self.history = []
        self.prepare(R, V, F, dt, t)
        x0 = R + dt * V if self.predictor == "velocity" else np.array(R)   # initial guess
        if self.pins:
            x0[self.pinned] = self.Rt[self.pinned]   # the pins hold: the updates are 0 there
        self.x.setArray(x0.reshape(-1))
        self.stages["solve"].push()
        try:
            self.snes.solve(None, self.x)
        except PETSc.Error as exc:
            raise SolveFailure(f"PETSc error {exc.ierr} in the Newton solve ({self.describe()})") from None
        finally:
            self.stages["solve"].pop()
        reason = self.snes.getConvergedReason()
        self.newton_iterations = its = self.snes.getIterationNumber()
        self.linear_iterations = self.snes.getLinearSolveIterations()
        fn, lits = self.snes.getConvergenceHistory()
        self.history = [int(v) for v in lits[1:its + 1]] if len(lits) > its else [int(v) for v in lits]
        self.fnorms = [float(v) for v in fn]
        if reason < 0:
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
            raise SolveFailure(f"the Newton solve returned non-finite positions ({self.describe()})",
                               linear_its=self.linear_iterations, newton_its=its)
        if self.pins:
            Rn[self.pinned] = self.Rt[self.pinned]   # exact to roundoff already; keep it exact
        Vn = (Rn - R) / dt                                                  # eq. 25
        return StepResult(Rn, Vn, linear_its=self.linear_iterations, newton_its=its,
                          solves=list(self.history))
