"""-integrator ts: the time step is a PETSc TS (docs/ts.md).

The semi-discrete model (docs/model.md section 5) is written once,

    mu r'' + gamma r' + K(r) X - f = 0       (X = r, or r~ for 'celniker' pins)

with f = mu g + the paper's obstacle force f_o(r) (sphere, plane, points) or, with
-contact barrier, -grad B(r) of model/contact.py's barrier (its Hessian in the
Jacobian, every Newton update and first guess cut by the obstacle's CCD: no iterate
reaches h <= 0; docs/ts.md "Contact barrier") + the wind's f_w(r, r') (0 on the
pinned nodes), all at the TS's current iterate, and handed to
the TS in one of two forms:

  second order (TSALPHA2): the I2 function F(t, r, r', r'') above, and its
      Jacobian dF/dr + v dF/dr' + a dF/dr'' = J_K(r) + (mu a + gamma v) I: the Newton
      integrator's matrix (solvers.jacobian.ImplicitSystem) with c = mu a + gamma v.
      The unknown is the dof-3 DMDA Vec; the TS's SNES/KSP solve the 3N system
      (every -snes_*, -ksp_*, -pc_* option applies).
  first order (TSBDF, TSTHETA, TSBEULER, TSCN): u = (r, v) (a Vec of 6 entries per
      owned node: this rank's 3n positions, then its 3n velocities),
      F(t, u, u') = (r' - v, mu v' + gamma v + K(r) X - f), whose Jacobian
      dF/du + a dF/du' = [[a I, -I], [J_K, b I]], b = mu a + gamma, is a shell
      matrix; the TS's KSP is preonly with a shell preconditioner that eliminates
      v exactly: (J_K + a b I) dr = h + b g, dv = a dr - g, the 3N solve again
      the Newton integrator's matrix (c = a b) with the scene's default solver
      (-ksp_*, -pc_* apply to it; the outer 6N KSP has the prefix ts_schur_).

Pinned nodes are algebraic rows r - r_pin(t) = 0 (and v - v_pin(t) = 0 in the first
order form), their Jacobian rows I (ImplicitSystem's pin_scale 1), and after every
accepted step they are set to r_pin(t), v_pin(t) exactly (PinMotion for moving pins).

One call of `step` is one accepted TS step (TSStep: TSAdapt picks dt, rejects and
retries inside it); the StepResult carries the dt taken, the time reached and the
next dt TSAdapt proposes.  `undo()` takes the last step back (TSRollBack) when the
loop's StepCheck rejects it (non-finite, blow-up), and the loop retries at dt/2.
"""
import numpy as np

from ..errors import SolveFailure, ToleranceFailure, petsc_error
from ..model.obstacles import EXP_CLAMP
from ..solvers.jacobian import ImplicitSystem
from ..solvers.linear import apply_default_solver, describe_ksp, reason_name
from .base import Integrator, StepResult
from .newton import (ATOL_H, KSP_ATOL_FRACTION, Implicit, clear_pc_failure, default_solver, predicted_layout,
                     set_linesearch)

# -implicit_jacobian reuse: a TS shift within this relative distance of the kept J's
# is the same shift.  At a fixed dt the shift is computed from the times, which carry
# a roundoff of eps t: TSBDF's 3/(2 dt) came out as 50, then 49.99999999999997 and
# 49.99999999999996 at dt 0.03 after 10 steps, each change a new assembly (5 in 16
# steps instead of 3); the drift is about eps t/dt, 1e-9 after some 5e6 steps, and any
# change of dt TSAdapt makes is far larger
SHIFT_RTOL = 1e-9

# the -ts_type values petscdeform solves; "cn" and "beuler" are TSTHETA variants
TS_TYPES = ("alpha2", "bdf", "theta", "beuler", "cn")
# PETSc TS types that are explicit (or need a right-hand-side form): refused
EXPLICIT_TS_TYPES = ("euler", "rk", "ssp", "mprk", "glee", "rosw", "arkimex", "eimex", "sundials",
                     "pseudo", "alpha", "glle", "radau5", "irk", "discgrad", "basicsymplectic", "python")


def _writable(a):
    """A writable numpy view of the memory of a C-contiguous float64 array that is
    read-only only by its flag (a Vec's getArray(readonly=True)): for placing it under
    a Vec that PETSc only reads (petsc4py's placeArray copies a read-only array)."""
    import ctypes
    a = np.asarray(a)
    if a.flags.writeable:
        return a.reshape(-1)
    assert a.flags.c_contiguous and a.dtype == np.float64
    if a.size == 0:
        return np.zeros(0)
    buf = (ctypes.c_double * a.size).from_address(a.__array_interface__["data"][0])
    return np.ctypeslib.as_array(buf)


def restart_replay(cfg):
    """-restart of a TS run (docs/ts.md "Restart"): (m, cause).  m: the steps before the
    restart frame that the TS replays (from the file's frames) to rebuild what its next
    step uses beyond (r, v): TSBDF's history of the last k states (its extrapolation and
    error estimate), TSTHETA's and TSALPHA2's previous state (their error estimate).
    cause: why the continuation cannot equal the uninterrupted run with petsc4py's API
    whatever the file holds, and the expected size of the difference (None: it can)."""
    adaptive = cfg.ts_adapt_type != "none"
    m = cfg.ts_bdf_order if cfg.ts_type == "bdf" else (1 if adaptive else 0)
    cause = None
    if cfg.ts_type == "alpha2" and cfg.ts_alpha_radius < 1:
        cause = ("TSALPHA2 with -ts_alpha_radius < 1 carries an acceleration that petsc4py cannot set: it is "
                 "estimated again from the restart state (a difference up to about alpha2's own error)")
    return m, cause


def restart_gap(cfg, m):
    """The cause (with the expected difference) when the file lacks the m steps the
    replay needs (RestartState.history shorter than m and not reaching step 0)."""
    if cfg.ts_type == "bdf":
        return (f"TSBDF needs the states of the {m} step(s) before the restart frame and the file does not hold "
                f"them (neither as frames nor in a /restart_history of that frame{_WHY}): its history starts "
                "again (a difference up to about bdf's own error)")
    return ("the error estimate needs the state of the step before the restart frame and the file does not hold "
            f"it (neither as a frame nor in a /restart_history of that frame{_WHY}): the first step is taken "
            "unchecked (a difference up to about the tolerance)")


# why a file may lack the history (restart_gap)
_WHY = ": a run killed while writing its next frame, or a file from before /restart_history; -output_every 1 holds it"


class _PinnedOptions:
    """Set a PETSc option for the duration of a setFromOptions call when the user did
    not give it (our defaults for PETSc's own options: -ts_adapt_type basic, which
    TSALPHA2 and TSTHETA would otherwise default to none; petsc4py 3.18 has no
    TSAdapt API), and remove it afterwards so that it does not leak into later
    in-process runs."""

    def __init__(self, PETSc, defaults):
        self.opts = PETSc.Options()
        self.added = [k for k, v in defaults.items() if not self.opts.hasName(k)]
        self.defaults = defaults

    def __enter__(self):
        for k in self.added:
            self.opts.setValue(k, self.defaults[k])

    def __exit__(self, *exc):
        for k in self.added:
            self.opts.delValue(k)


class TSIntegrator(Integrator):
    name = "ts"
    chooses_dt = True
    # step() never reads the loop's ghosted R_t (the TS holds its own state): the step
    # check may reuse its two arrays for the trial states (no new full-size array per step)
    holds_ghosted = False

    def __init__(self, PETSc, grid, model, pins, cfg, gravity, t_end, timers=None, obstacle=None,
                 barrier=None):
        from ..timing import Timers
        self.PETSc = PETSc
        self.grid = grid
        self.model = model
        self.pins = pins
        self.cfg = cfg
        self.mu = cfg.mass
        self.gamma = cfg.damping
        self.stages = timers if timers is not None else Timers(PETSc)
        self.wind = None
        if getattr(cfg, "wind", None) is not None:
            from ..model.forces import Wind
            self.wind = Wind(cfg.wind, cfg.wind_drag)
        # the wind's Jacobian is ImplicitSystem's with v = (R - R_t)/dt: the TS sets
        # R_t = R - V/s, dt = 1/s for the shift s of dF/dv (wind_step)
        # J's layout (-implicit_matrix, newton.Implicit._matrix_layout): BAIJ where the
        # Newton solve's preconditioner (alpha2: the SNES's; the first-order form: the 3N
        # inner solve's) reads only the diagonal blocks of J
        want = getattr(cfg, "implicit_matrix", None) or "auto"
        if want != "aij":
            want = predicted_layout(PETSc, grid.comm, default_solver(cfg, grid.size), want)
        self.system = ImplicitSystem(grid, model, pins, cfg.constraint_method, self.wind, layout=want)
        self.pinned = self.system.pinned
        # the owned pinned nodes and their dofs as indices (a few entries, where the
        # boolean masks over every node cost a pass each: np.repeat of the 3n mask took
        # 9 ms per call at 1M nodes)
        self._pin_nodes = self.system.pin_nodes
        self._pin_dofs = (3 * self._pin_nodes[:, None] + np.arange(3)).reshape(-1)
        self.n = n = int(np.prod(grid.patch.owned_shape))
        self.f = np.array(gravity, float).reshape(-1, 3)          # mu g, 0 on the pins
        # the same mu g on every free node: one (1, 3) row (the residual's pinned rows are
        # replaced after it is summed, so what f holds there does not matter; no (n, 3)
        # array to keep and read at every evaluation)
        free = self.f[~self.pinned]
        if len(free) and np.all(free == free[0]):
            self.f = free[:1].copy()
        # the paper's obstacle force (eq. 26) at r, in the residual (sphere, plane)
        self.obstacle = obstacle if barrier is None else None
        # -contact barrier (model/contact.py): the force -grad B(r) in the residual, its
        # exact Hessian in the Jacobian, every Newton update cut by the obstacle's CCD
        self.barrier = barrier
        self._start = None                       # positions at the step's start (owned (n, 3))
        self._stage = None                       # alpha2: the positions of the last I2Function
        self.type = cfg.ts_type
        self.second = self.type == "alpha2"
        self.adaptive = cfg.ts_adapt_type != "none"
        self.dt_min = cfg.ts_adapt_dt_min
        self.t_end = t_end
        self.c = None
        self.loaded = False
        self.pin_pos = None                      # fixed pins: their positions (the pinned rows)
        self._ghosts = None                      # the residual's ghosted positions (_residual_ghosted)
        self.h_min = min(model.ops.h1, model.ops.h2)
        comm = grid.comm
        ts = PETSc.TS().create(comm=comm)
        ts.setProblemType(PETSc.TS.ProblemType.NONLINEAR)
        if self.type == "beuler":
            ts.setType(PETSc.TS.Type.BEULER)
        elif self.type == "cn":
            ts.setType(PETSc.TS.Type.CN)
        else:
            ts.setType(self.type)
        self.inner = None
        self.wn = None
        if self.second:
            self.X = grid.da.createGlobalVec()
            self.Xdot = grid.da.createGlobalVec()
            self.Fv = grid.da.createGlobalVec()
            ts.setI2Function(self._i2function, self.Fv)
            ts.setI2Jacobian(self._i2jacobian, self.system.J, self.system.J)
            ksp = ts.getSNES().getKSP()
            apply_default_solver(ksp, cfg, grid.size)
            ksp.setTolerances(rtol=1e-6, atol=1e-50, max_it=1000)
            self.ksp = ksp
        else:
            self.U = PETSc.Vec().createMPI((6 * n, PETSc.DECIDE), comm=comm)
            self.Fv = self.U.duplicate()
            self.J6 = PETSc.Mat().createPython(((6 * n, PETSc.DECIDE), (6 * n, PETSc.DECIDE)),
                                               context=_FirstOrderJacobian(self), comm=comm)
            self.J6.setUp()
            ts.setIFunction(self._ifunction, self.Fv)
            ts.setIJacobian(self._ijacobian, self.J6, self.J6)
            outer = ts.getSNES().getKSP()
            outer.setOptionsPrefix("ts_schur_")
            outer.setType("preonly")
            pc = outer.getPC()
            pc.setType("python")
            pc.setPythonContext(_SchurPC(self))
            inner = PETSc.KSP().create(comm=comm)
            inner.setOperators(self.system.J, self.system.J)
            apply_default_solver(inner, cfg, grid.size)
            inner.setTolerances(rtol=1e-6, atol=1e-50, max_it=1000)
            inner.setFromOptions()
            self.inner = self.ksp = inner
            # 3N Vecs without storage of their own (made over U's r half, which they
            # never write: each use places its own array): the Schur PC's right-hand
            # side and solution go in the halves of its output Vec (_SchurPC.apply), r of
            # u is exchanged from u's memory (_ghost_r), and the shell matrix writes J x_r
            # into its output; its input r is copied into _x, made at its first use
            # (only bt's slope and a Krylov outer KSP multiply by the shell)
            r_half = self.U.getArray()[:3 * n]
            self._v3a, self._v3b = (PETSc.Vec().createWithArray(r_half, size=(3 * n, PETSc.DECIDE), bsize=3,
                                                                 comm=comm) for _ in range(2))
            self._x = None
        snes = ts.getSNES()
        # Newton: ||F|| below 1e-9 of the first, an update below 1e-10 ||u||, or the
        # Newton integrator's absolute test at -dt: an RMS position correction below
        # ATOL_H grid spacings (F ~ c dr in the second-order form, F_r ~ dr/dt in the
        # first-order one); every -snes_* option overrides these
        scale = (self.mu / cfg.dt ** 2 + self.gamma / cfg.dt) if self.second else 1.0 / cfg.dt
        snes.setTolerances(rtol=1e-9, atol=ATOL_H * scale * self.h_min * np.sqrt(3 * grid.M * grid.N),
                           stol=1e-10, max_it=50)
        # at least one Newton iteration per stage: the TS's initial guess (BDF's extrapolation,
        # the previous state) can pass the absolute test while the force imbalance it leaves
        # is ~ 1e-8 h/dt^2, so at small dt steps were accepted unsolved (measured: bdf2 on the
        # welded cylinder at dt 0.03/16, 1082 of 1600 steps with 0 iterations, error 3.8e-7
        # against 4.4e-8 with this; runs/solver_study/accuracy.md)
        snes.setForceIteration(True)
        ts.setTimeStep(cfg.dt)
        ts.setMaxTime(t_end)
        ts.setExactFinalTime(PETSc.TS.ExactFinalTime.MATCHSTEP)
        ts.setMaxSNESFailures(-1)          # a failed Newton solve is a rejected step, retried smaller
        ts.setErrorIfStepFails(False)
        defaults = {"ts_adapt_type": cfg.ts_adapt_type}
        # the line search: 'fullstep' (no -snes_linesearch_type, as the Newton integrator's
        # SNES path, newton.py): PETSc's basic line search (no slope MatMult of J, no
        # backtracking residual) under a convergence test that ends the solve when a full
        # step does not decrease ||F||; such a step is taken back and solved again from its
        # start with bt and a fresh J (step()), so a step bt completes still completes
        self.fullstep = getattr(cfg, "snes_linesearch", "bt") == "fullstep"
        if self.fullstep:
            set_linesearch(PETSc, snes, "basic")
            snes.setConvergenceTest(self._fullstep_test)
        with _PinnedOptions(PETSc, defaults):
            ts.setFromOptions()
        if self.fullstep and snes.getType() != "newtonls":
            self.fullstep = False              # -snes_type newtontr, ...: their own tests
            snes.setConvergenceTest("default")
        self.fullstep_retries = 0
        # the 3N Krylov solve's stop at |J p + F| < KSP_ATOL_FRACTION x the Newton
        # integrator's atol for this c (an RMS position correction of 0.1 ATOL_H grid
        # spacings; divided by c for a preconditioned norm), set with each Jacobian;
        # -ksp_atol overrides it.  Only with the full step (bt fails a solve whose
        # direction is 0, a Krylov solve stopped at 0 iterations; the full step's test
        # sees |F| below atol there), and not in a step solved again (step(): as before).
        # In the first-order form (bdf, theta) the 3N solve's residual (J_K + a b I) dr -
        # (h + b g) is the linearised F after the update (its r' - v part is then 0), so
        # its stop is KSP_ATOL_FRACTION x the SNES's own atol on ||F|| (not c times the
        # position scale: the SNES's atol for this form is the position scale over dt,
        # a b dt times smaller, and with the c-scaled stop a solve could end at 0
        # iterations while ||F|| was above the SNES's atol: the Crank-Nicolson scene of
        # tests/test_ts.py then ended its first step with a zero update and a failed
        # line search, then a NaN)
        self.ksp_atol = None
        if self.fullstep and getattr(cfg, "ksp_atol", None) is None:
            if self.second:
                self.ksp_atol = KSP_ATOL_FRACTION * ATOL_H * self.h_min * np.sqrt(3 * grid.M * grid.N)
            else:
                self.ksp_atol = KSP_ATOL_FRACTION * snes.getTolerances()[1]
        if self.adaptive:
            # TSAdapt may go below -ts_adapt_dt_min by a factor 4: a step it takes there
            # means the tolerance cannot be met above it, and the run stops (step())
            ts.setStepLimits(self.dt_min / 4.0, t_end if t_end > 0 else 1.0)
        if self.second:
            ts.setSolution2(self.X, self.Xdot)
        else:
            ts.setSolution(self.U)
        self.ts = ts
        # Newton's first iterate: r + tau v from the step's start (the Newton integrator's
        # predictor; TS would start from r), tau the distance to the stage TS solves for;
        # TSBDF extrapolates its history itself
        self.tau = None
        if self.second:
            self.tau = 1.0
        elif self.type in ("theta", "beuler", "cn"):
            self.tau = 1.0 if ts.getThetaEndpoint() or self.type != "theta" else ts.getTheta()
        if self.tau is not None or barrier is not None:
            snes.setInitialGuess(self._guess)
        if barrier is not None:
            # the residual's point: alpha2 evaluates at r_n + alpha_f (r - r_n), alpha_f =
            # 1/(1 + rho); the midpoint theta's unknown is the stage, its end r_n + (r - r_n)/theta
            self.alpha_f = 1.0 / (1.0 + cfg.ts_alpha_radius) if self.second else None
            self.end_factor = (1.0 / ts.getTheta() if self.type == "theta" and not ts.getThetaEndpoint()
                               else None)
            snes.setLineSearchPreCheck(self._precheck)
        # -ts_error_per unit_step: TSAdapt's tolerances scaled by the step tried over t_final
        # (step()), so that the local errors add up to the tolerance (docs/ts.md)
        self.per_unit_step = self.adaptive and getattr(cfg, "ts_error_per", "step") == "unit_step"
        self.tolerances = ts.getTolerances()
        # -restart: [(R, V, t), ...] of the steps before the restart frame (owned (n, 3)), replayed
        # before the first step (_replay)
        self.history = []
        self._replaying = False
        # -implicit_jacobian reuse (the Newton integrator's policy, newton.py): the first
        # Newton iteration of a step keeps the last assembled J (and its preconditioner)
        # while the TS's shift is unchanged (fixed dt) and the last step converged in one
        # iteration of a fresh J; a step whose solve fails with it is taken back and
        # solved again with a fresh J (step())
        # (reuse.py: when a kept J fell short, the next steps wait before trying again)
        from .reuse import JacobianReuse
        self.reuse = JacobianReuse(getattr(cfg, "implicit_jacobian", None) or "fresh")
        self._reuse_off = False            # this attempt assembles at every iteration
        self._reused = False               # this step's first iteration used the kept J
        self._fresh = []                   # per Newton solve of the step: its assemblies
        self.jacobian_builds = self.jacobian_reuses = 0
        self.jacobian_retries = 0          # steps solved again with a fresh J
        self.rejected = 0                  # TSAdapt's rejections (the loop adds its own)
        self.inner_its = 0                 # the first-order form's 3N Krylov iterations
        self.last_taken = None             # the dt of the last accepted step
        # True: step()'s StepResult holds views of the TS's state, not copies (the time
        # loop, which copies them into its own Vecs at once: Simulation sets it for its
        # integrator; the error estimate's companion keeps its results, so copies)
        self.result_views = False

    # ---- description ----------------------------------------------------
    def describe(self):
        adapt = "adapt" if self.adaptive else "fixed dt"
        order = str(self.cfg.ts_bdf_order) if self.type == "bdf" else ""
        return f"ts-{self.type}{order}({adapt})+{describe_ksp(self.ksp)}"

    def petsc_objects(self):
        return (self.ts, self.inner, getattr(self, "J6", None), self.system.J)

    # ---- pins ------------------------------------------------------------
    def _pins_at(self, t):
        """(positions, velocities) of the owned pinned nodes (the rows _pin_nodes) at
        time t: (k, 3) arrays, the velocities 0.0 for fixed pins."""
        if self.pin_motion is None:
            return self.pin_pos, 0.0
        pm = self.pin_motion
        p = self._pin_nodes
        return (pm.ghosted(t)[pm.owned].reshape(-1, 3)[p], pm.velocities(t)[pm.owned].reshape(-1, 3)[p])

    def _residual_ghosted(self, x):
        """The ghosted (n, m, 3) copy of the dof-3 Vec x for a residual evaluation, in
        one array kept for them (a new array per evaluation cost its page faults: the
        residual uses it during the call only, and no cache is keyed on it)."""
        if self._ghosts is None:
            self._ghosts = np.empty(self.grid.patch.ghost_shape + (3,))
        self.model.forget_metric(self._ghosts)
        return self.grid.ghosted(x, out=self._ghosts)

    # ---- the residual ------------------------------------------------------
    # owned nodes per chunk of _force's sums (its (chunk, 3) pieces stay in cache)
    CHUNK = 8192

    def _chunks(self, size):
        """Slices of 3 CHUNK entries covering a flat array of `size` (the passes over
        3n- and 6n-sized arrays, a cache-sized piece of every operand at a time)."""
        step = 3 * self.CHUNK
        return [slice(j, j + step) for j in range(0, size, step)]

    def _force(self, Rg, R, V, A, out):
        """mu A + gamma V + K(R) X - f into out, owned (n, 3) (the F Vec's array: no
        copy); pinned rows left to the caller."""
        # ((K X + mu A) + gamma V) - f: K X written into out, then the rest CHUNK nodes at
        # a time (one pass over the arrays, not five): the same operations on the same
        # numbers as on the whole arrays (K X + mu A is mu A + K X bitwise), so bitwise
        # the same
        r = self.system.elastic_force(Rg, out=out)
        mu, gamma, f = self.mu, self.gamma, self.f
        step = self.CHUNK
        buf = self.__dict__.get("_chunk_buf")
        if buf is None:
            buf = self._chunk_buf = np.empty((step, 3))
        for j in range(0, len(r), step):
            sl = slice(j, j + step)
            o = r[sl]
            b = buf[:len(o)]
            o += np.multiply(A[sl], mu, out=b)
            o += np.multiply(V[sl], gamma, out=b)
            o -= f[sl] if len(f) > 1 else f
        if self.barrier is not None:
            with self.stages["collision"]:
                # +inf energy, NaN gradient at h <= 0: a NaN residual, which the line search
                # cuts back from (and a NaN first residual fails the step: TSAdapt retries it)
                r += self.barrier.gradient(R)
        if self.obstacle is not None or self.wind is not None:
            n = self.model.ops.normal(Rg)[self.system.owned].reshape(-1, 3)
            if self.obstacle is not None:
                with self.stages["collision"]:
                    r -= self.obstacle.force_and_clearance(R, n)[0]
            if self.wind is not None:
                r -= self.wind.force(n, V)
        return r

    def _wind_at(self, Rg, R, V, s):
        """Set the wind's Jacobian to v = V with dF/dv scaled by s (see __init__);
        return the unit normals (owned (n, 3)) for the first-order form's W = c_w n n^T."""
        if self.wind is None:
            return None
        self.system.wind_step = (np.asarray(R, float) - np.asarray(V, float) / s, 1.0 / s)
        return self.model.ops.normal(Rg)[self.system.owned].reshape(-1, 3)

    def _obstacle_blocks(self, Rg, R):
        """-d f/dr of the obstacle force f = m(h) (g . n) n through h (m' = -m/eps):
        (1/eps) f g^T per node (the normal's own dependence on r is left out: an
        inexact Newton where the force acts, exact elsewhere)."""
        with self.stages["collision"]:
            n = self.model.ops.normal(Rg)[self.system.owned].reshape(-1, 3)
            if self.obstacle.kind == "points":
                return self._cloud_blocks(np.asarray(R, float).reshape(-1, 3), n)
            f, _ = self.obstacle.force_and_clearance(R, n)
            h, g = self.obstacle.distance(np.asarray(R, float).reshape(-1, 3))
            eps = self.obstacle.eps
            live = (-h / eps < EXP_CLAMP)[:, None, None]       # the clamped law is flat beyond
            return np.where(live, f[:, :, None] * g[:, None, :] / eps, 0.0)

    def _diagonal(self, Rg, R):
        """The nodes' own 3x3 blocks beyond ImplicitSystem's: the paper force's
        -df/dr, or the barrier's exact Hessian (non-finite entries, h <= 0, are 0: the
        residual there is NaN already)."""
        if self.obstacle is not None:
            return self._obstacle_blocks(Rg, R)
        if self.barrier is not None:
            with self.stages["collision"]:
                H = np.array(self.barrier.hessian(R))
                H[~np.isfinite(H)] = 0.0
                return H
        return None

    def _positions(self, v):
        a = v.getArray(readonly=True)
        return a.reshape(-1, 3) if self.second else a[:3 * self.n].reshape(-1, 3)

    def _safe_fraction(self, paths):
        """min over ranks and free nodes of the barrier's max_step over the paths
        [(X, P), ...] (X + s P, s in [0, 1]; owned (n, 3)): the CCD_SAFETY fraction of
        the first impact, 1 without one (collective)."""
        from mpi4py import MPI
        free = ~self.pinned
        t = 1.0
        with self.stages["collision"]:
            for X, P in paths:
                if X[free].shape[0]:
                    t = min(t, float(self.barrier.max_step(X[free], P[free]).min()))
        return self.grid.comm.tompi4py().allreduce(t, op=MPI.MIN)

    def _precheck(self, x, y):
        """The line search's pre-check: SNES's next iterate is x - lambda y (lambda <= 1);
        scale y so that neither the unknown's path nor that of the point where the
        residual is evaluated (alpha2's stage) or the step's end (the midpoint theta's)
        reaches the obstacle (CCD, model/contact.py)."""
        X = self._positions(x)
        P = -self._positions(y)
        paths = [(X, P)]
        if self.second and self._stage is not None and not np.array_equal(self._stage, X):
            paths.append((self._stage, self.alpha_f * P))    # (TSALPHA2's start-up steps: stage = X)
        if self.end_factor is not None and self._start is not None:
            k = self.end_factor
            paths.append((self._start + k * (X - self._start), k * P))
        t = self._safe_fraction(paths)
        if t < 1.0:
            y.scale(t)
            return True
        return False

    def _cloud_blocks(self, R, n):
        """The point cloud's -df/dr through each pair's h_k (as _obstacle_blocks per
        point): f = sum_k m(h_k) (g_k . n) n, so the block is (1/eps) n q^T with
        q = sum_k m(h_k) (g_k . n) g_k over the live pairs (-h_k/eps below the clamp)."""
        ob = self.obstacle
        i, j, r = ob.near_pairs(R)
        nn = R.shape[0]
        D = R[i] - ob.points[j]
        g = D / np.where(r > 0.0, r, np.inf)[:, None]           # g = 0 at r = 0
        h = r - ob.delta
        w = ob.magnitude(h) * np.einsum("ij,ij->i", g, n[i])
        w[-h / ob.eps >= EXP_CLAMP] = 0.0
        q = np.stack([np.bincount(i, weights=w * g[:, c], minlength=nn) for c in range(3)], axis=1)
        return n[:, :, None] * q[:, None, :] / ob.eps

    def _i2function(self, ts, t, x, xdot, xdotdot, f):
        self.stages["assembly"].push()
        try:
            Rg = self._residual_ghosted(x)
            R = x.getArray(readonly=True).reshape(-1, 3)
            if self.barrier is not None:
                self._stage = R.copy()
            V = xdot.getArray(readonly=True).reshape(-1, 3)
            A = xdotdot.getArray(readonly=True).reshape(-1, 3)
            r = self._force(Rg, R, V, A, f.getArray().reshape(-1, 3))
            if self.pins:
                P, _ = self._pins_at(t)
                p = self._pin_nodes
                r[p] = R[p] - P
        finally:
            self.stages["assembly"].pop()

    # SNESConvergedDefault's tests and "a full step that did not decrease ||F|| ends the
    # solve": the Newton integrator's (it reads self.PETSc, sets self._f0, self._fprev)
    _fullstep_test = Implicit._fullstep_test

    def _krylov_stop(self):
        """The 3N KSP's absolute tolerance for the step's c (self.ksp_atol)."""
        if self.ksp_atol is None:
            return
        atol = self.ksp_atol * self.c if self.second else self.ksp_atol
        if self.ksp.getNormType() == self.PETSc.KSP.NormType.PRECONDITIONED:
            atol /= self.c
        if self._reuse_off:
            atol = 1e-50                       # a step solved again: the KSP's own atol
        rtol, _, dtol, max_it = self.ksp.getTolerances()
        self.ksp.setTolerances(rtol=rtol, atol=atol, divtol=dtol, max_it=max_it)

    def _keep_jacobian(self, ts, key):
        """-implicit_jacobian reuse: (keep, key).  keep: this Jacobian evaluation keeps
        the assembled J (the step's first Newton iteration, the same shift, the last step
        converged in one iteration of a fresh J); else the caller assembles it.  key: the
        shift (a tuple for alpha2) the caller's J is for, the kept J's when kept: a shift
        the same as the kept one but for the roundoff of the times (SHIFT_RTOL) counts as
        the same, and the kept J's shift is then the Newton matrix's throughout (the
        first-order form's a, b, c)."""
        kept = self.reuse.key
        if kept is not None and kept != key and np.allclose(key, kept, rtol=SHIFT_RTOL, atol=0.0):
            same = kept
        else:
            same = key
        first = self.ts.getSNES().getIterationNumber() == 0
        if first or not self._fresh:
            self._fresh.append(0)              # a new Newton solve (alpha2's start-up: three)
        keep = not self._reuse_off and self.reuse.allowed(same) and first
        if keep:
            self._reused = True
            return True, same
        self.reuse.assembled(key)
        self._fresh[-1] += 1
        return False, key

    def _i2jacobian(self, ts, t, x, xdot, xdotdot, shift_v, shift_a, J, P):
        self.stages["assembly"].push()
        try:
            keep, (shift_v, shift_a) = self._keep_jacobian(ts, (shift_v, shift_a))
            self.c = self.mu * shift_a + self.gamma * shift_v
            self._krylov_stop()
            if keep:
                return
            Rg = self.grid.ghosted(x)
            R = x.getArray(readonly=True).reshape(-1, 3)
            self._wind_at(Rg, R, xdot.getArray(readonly=True).reshape(-1, 3), shift_v)
            diag = self._diagonal(Rg, R)
            self.system.assemble(Rg, self.c, pin_scale=1.0, diagonal=diag)
        finally:
            self.stages["assembly"].pop()

    def _split(self, u):
        a = u.getArray(readonly=True)
        return a[:3 * self.n].reshape(-1, 3), a[3 * self.n:].reshape(-1, 3)

    def _ghost_r(self, R, out=None):
        """The ghosted copy of r of u (R: its read-only owned view), exchanged from u's
        own memory (placed under a storage-less Vec: no copy of r, no Vec of its own)."""
        v = self._v3a
        v.placeArray(_writable(R))
        try:
            return self.grid.ghosted(v, out=out)
        finally:
            v.resetArray()

    def _ifunction(self, ts, t, u, udot, f):
        self.stages["assembly"].push()
        try:
            R, V = self._split(u)
            Rd, Vd = self._split(udot)
            out = f.getArray()
            fr = out[:3 * self.n].reshape(-1, 3)
            fv = out[3 * self.n:].reshape(-1, 3)
            np.subtract(Rd, V, out=fr)
            if self._ghosts is None:
                self._ghosts = np.empty(self.grid.patch.ghost_shape + (3,))
            self.model.forget_metric(self._ghosts)      # (as _residual_ghosted)
            self._force(self._ghost_r(R, out=self._ghosts), R, V, Vd, fv)
            if self.pins:
                P, Pv = self._pins_at(t)
                p = self._pin_nodes
                fr[p] = R[p] - P
                fv[p] = V[p] - Pv
        finally:
            self.stages["assembly"].pop()

    def _ijacobian(self, ts, t, u, udot, shift, J, P):
        self.stages["assembly"].push()
        try:
            keep, shift = self._keep_jacobian(ts, shift)
            self.a = shift
            self.b = self.mu * shift + self.gamma
            self.c = shift * self.b
            self._krylov_stop()
            if keep:
                return                     # (a, b, c as the kept J's: its shift)
            R, V = self._split(u)
            Rg = self._ghost_r(R)
            self.wn = self._wind_at(Rg, R, V, shift)
            diag = self._diagonal(Rg, R)
            self.system.assemble(Rg, self.c, pin_scale=1.0, diagonal=diag)
        finally:
            self.stages["assembly"].pop()

    def _guess(self, snes, x):
        if self.tau is not None:
            h = self.tau * self.ts.getTimeStep()
            if self.second:
                self.X.copy(x)
                x.axpy(h, self.Xdot)
            else:
                self.U.copy(x)
                a = x.getArray()
                r, v = a[:3 * self.n], a[3 * self.n:]
                buf = self.__dict__.get("_guess_buf")
                if buf is None:
                    buf = self._guess_buf = np.empty(3 * self.CHUNK)
                for sl in self._chunks(len(r)):     # r += h v (no full-size temporary)
                    vj = v[sl]
                    r[sl] += np.multiply(h, vj, out=buf[:len(vj)])
        if self.barrier is not None:
            # the guess (TSBDF: its extrapolation) must be reachable from the step's start
            # without crossing the obstacle, up to the step's end (the midpoint theta's
            # stage extrapolates to r_n + (r - r_n)/theta): cut to the CCD's safe fraction
            # where that path reaches h = 0, as the Newton integrator's potential path does
            from ..model.contact import CCD_SAFETY
            X0 = self._positions(self.X if self.second else self.U)
            a = x.getArray()
            R = a.reshape(-1, 3) if self.second else a[:3 * self.n].reshape(-1, 3)
            P = R - X0
            k = self.end_factor or 1.0
            frac = self._safe_fraction([(X0, k * P)])
            if frac <= CCD_SAFETY * (1.0 + 1e-12):
                R[:] = X0 + frac * P

    # ---- the state ---------------------------------------------------------
    def load(self, R, V, t0):
        """Put (R_t, V_t) (owned (n, 3)) at time t0 into the TS."""
        if self.pins and self.pin_motion is None:
            self.pin_pos = np.array(np.asarray(R).reshape(-1, 3)[self._pin_nodes], float)
        if self.pins and self.pin_motion is not None:
            # moving pins start at their path's velocity (the program's V_0 is 0 on every
            # pin), so that the first step's error estimate sees a consistent state
            V = np.array(V, float)
            V[self._pin_nodes] = self._pins_at(t0)[1]
        if self.second:
            self.X.setArray(np.ascontiguousarray(R).reshape(-1))
            self.Xdot.setArray(np.ascontiguousarray(V).reshape(-1))
        else:
            a = self.U.getArray()
            a[:3 * self.n] = np.ascontiguousarray(R).reshape(-1)
            a[3 * self.n:] = np.ascontiguousarray(V).reshape(-1)
        self.ts.setTime(t0)
        self.loaded = True

    def _state(self, t):
        """(R, V) of the TS after a step, owned (n, 3), with the pins set to their exact
        positions and velocities at t (in the TS too): copies, or with `result_views`
        views of the TS's own state, valid until its next step or undo()."""
        if self.second:
            R = self.X.getArray().reshape(-1, 3)
            V = self.Xdot.getArray().reshape(-1, 3)
        else:
            a = self.U.getArray()
            R = a[:3 * self.n].reshape(-1, 3)
            V = a[3 * self.n:].reshape(-1, 3)
        if self.pins:
            P, Pv = self._pins_at(t)
            p = self._pin_nodes
            R[p] = P
            V[p] = Pv
        if self.result_views:
            return R, V
        return R.copy(), V.copy()

    # ---- one step ----------------------------------------------------------
    def step(self, Rg, R, V, F, dt, t=None, t0=None):
        """One accepted TS step from (R_t, V_t) at t0, of at most dt (the loop's
        landing on t_end); returns a StepResult with dt (taken), t and dt_next."""
        PETSc = self.PETSc
        ts = self.ts
        if not self.loaded:
            self.load(R, V, t0)
            if self.history:
                self._replay(R, V, t0)
        ts.setTime(t0)
        ts.setTimeStep(dt)
        if self.per_unit_step and self.t_end > 0 and not self._replaying:
            scale = dt / self.t_end
            ts.setTolerances(rtol=self.tolerances[0] * scale, atol=self.tolerances[1] * scale)
        if self.barrier is not None:
            self._start = self._positions(self.X if self.second else self.U).copy()
            self._stage = None
        rej0, fail0, steps0 = ts.getStepRejections(), ts.getSNESFailures(), ts.getStepNumber()
        snes0, ksp0, inner0 = ts.getSNESIterations(), ts.getKSPIterations(), self.inner_its
        self._reused = False
        self._fresh = []
        self._reuse_off = False
        self.stages["solve"].push()
        try:
            try:
                ts.step()
                tried = self._reused
                retry = (tried or self.fullstep) and (ts.getSNESFailures() > fail0 or ts.getConvergedReason() < 0)
            except PETSc.Error:
                tried = self._reused
                if not (tried or self.fullstep):
                    raise
                retry = True
            if retry:
                # a solve that started from the kept J, or took a full step that did not
                # decrease ||F||, failed (TSAdapt then cut dt): take the step back and solve
                # it again from its start with a fresh J at every iteration and bt, so that
                # the run is the one those give
                if tried:
                    self.jacobian_retries += 1
                self.reuse.forget()
                self._reuse_off = True
                self._reused = False
                self.ksp.getPC().reset()
                clear_pc_failure(PETSc, self.ksp.getPC())
                if self.inner is not None:         # (PCReset drops the operators; SNES sets alpha2's again)
                    self.inner.setOperators(self.system.J, self.system.J)
                if ts.getStepNumber() > steps0:
                    ts.rollBack()          # (a failed step left the state at its start)
                ts.setConvergedReason(0)
                ts.setTime(t0)
                ts.setTimeStep(dt)
                snes = ts.getSNES()
                if self.fullstep:
                    self.fullstep_retries += 1
                    set_linesearch(PETSc, snes, "bt")
                    snes.setConvergenceTest("default")
                try:
                    ts.step()
                finally:
                    if self.fullstep:
                        set_linesearch(PETSc, snes, "basic")
                        snes.setConvergenceTest(self._fullstep_test)
        except PETSc.Error as exc:
            self.reuse.forget()
            raise SolveFailure(f"{petsc_error(exc)} in the TS step ({self.describe()})") from None
        finally:
            self._reuse_off = False
            self.stages["solve"].pop()
        self.rejected += ts.getStepRejections() - rej0
        newton = ts.getSNESIterations() - snes0
        # the first-order form's outer KSP is preonly: its linear iterations are the 3N solves'
        linear = ts.getKSPIterations() - ksp0 if self.second else self.inner_its - inner0
        reason = ts.getConvergedReason()
        # keep J for the next step only while a fresh J converges in one iteration (after
        # the kept one's) and the step was taken at once
        # (per Newton solve: TSALPHA2's first step solves three times, two backward-Euler
        # half steps and the step, each in one iteration; counted together they read as a
        # step that needs more, and the second step assembled J again for nothing)
        clean = ts.getStepRejections() == rej0 and ts.getSNESFailures() == fail0
        self.reuse.finished(reason >= 0, clean, max(self._fresh, default=0), tried)
        self.jacobian_builds, self.jacobian_reuses = self.reuse.builds, self.reuse.reuses
        if reason < 0:
            raise SolveFailure(f"the TS step failed: {reason_name(PETSc.TS.ConvergedReason, reason)} "
                               f"(dt down to {ts.getTimeStep():.3g}; {self.describe()})",
                               linear_its=linear, newton_its=newton)
        t1 = ts.getTime()
        taken = t1 - t0
        if abs(t1 - self.t_end) <= 1e-12 * max(1.0, abs(self.t_end)):
            t1 = self.t_end
            ts.setTime(t1)
        Rn, Vn = self._state(t1)
        res = StepResult(Rn, Vn, linear_its=linear, newton_its=newton)
        res.dt, res.t, res.dt_next = taken, t1, ts.getTimeStep()
        self.last_taken = taken
        if self.adaptive and taken < self.dt_min * (1 - 1e-9) and self.t_end - t0 > 2 * self.dt_min:
            self.undo()
            raise ToleranceFailure(f"the error control needs a step of {taken:.3g}, below -ts_adapt_dt_min "
                                   f"{self.dt_min:g}: -ts_rtol/-ts_atol cannot be met above it "
                                   f"({self.describe()})", linear_its=linear, newton_its=newton)
        return res

    def _replay(self, R, V, t0):
        """-restart: take the steps between the history's frames again, each from the
        stored state and accepted whatever its error estimate (tolerances of 1e30), and
        put the stored state back after each: the TS then holds what the uninterrupted
        run's next step uses (TSBDF's history, the previous state of the error
        estimates) and continues as it would have (docs/ts.md "Restart")."""
        tol = self.ts.getTolerances()
        frames = self.history + [(R, V, t0)]
        self._replaying = True
        try:
            self.ts.setTolerances(rtol=1e30, atol=1e30)
            for (Ra, Va, ta), (_, _, tb) in zip(frames, frames[1:]):
                self.load(Ra, Va, ta)
                self.step(None, Ra, Va, None, tb - ta, t0=ta)
            self.load(R, V, t0)
        finally:
            self._replaying = False
            self.reuse.reset()                 # as after the frame in the run that wrote it
            self.ts.setTolerances(rtol=tol[0], atol=tol[1])
        self.history = []

    def wind_apply(self, z):
        """W z for the flat owned array z: c_w n (n . z) per node (the first-order
        form's dF_v/dv beyond b I)."""
        z = np.asarray(z).reshape(-1, 3)
        n = self.wn
        return (self.wind.cw * np.einsum("ij,ij->i", n, z)[:, None] * n).reshape(-1)

    def undo(self):
        """Take the last accepted step back (the loop's check rejected it)."""
        self.ts.rollBack()


class _FirstOrderJacobian:
    """The first-order form's [[a I, -I], [J_K, b I]] (pinned rows I) as a shell
    matrix, J_K x = J x - c x on the free rows of the assembled 3N matrix J."""

    def __init__(self, integ):
        self.i = integ

    def mult(self, mat, x, y):
        i = self.i
        n3 = 3 * i.n
        xa = x.getArray(readonly=True)
        xr, xv = xa[:n3], xa[n3:]
        if i._x is None:                # made at the first product (see __init__)
            i._x = i.grid.da.createGlobalVec()
        i._x.setArray(xr)
        out = y.getArray()
        ov = out[n3:]
        i._v3b.placeArray(ov)           # J x_r straight into y's v half
        try:
            i.system.J.mult(i._x, i._v3b)
        finally:
            i._v3b.resetArray()
        out[:n3] = i.a * xr - xv
        ov[:] = ov - i.c * xr + i.b * xv
        if i.wind is not None:          # + W (y - a x), W = c_w n n^T per node
            ov += i.wind_apply(xv - i.a * xr)
        if i.pins:
            p = i._pin_dofs
            out[:n3][p] = xr[p]
            ov[p] = xv[p]


class _SchurPC:
    """Exact elimination of dv: (J_K + a b I) dr = h + b g, dv = a dr - g (pinned
    rows: dr = g, dv = h), the 3N solve by the inner KSP."""

    def __init__(self, integ):
        self.i = integ

    def apply(self, pc, x, y):
        # the 3N right-hand side is made in y's v half and the 3N solve writes dr into
        # its r half (Vecs placed there: no 3N Vecs of their own, no copies in or out);
        # the same operations on the same numbers as through separate arrays
        i = self.i
        n3 = 3 * i.n
        xa = x.getArray(readonly=True)
        g, h = xa[:n3], xa[n3:]
        out = y.getArray()
        dr, rhs = out[:n3], out[n3:]
        for sl in i._chunks(n3):        # h + b g (b g + h: the same sum), a chunk at a time
            np.multiply(g[sl], i.b, out=rhs[sl])
            rhs[sl] += h[sl]
        if i.wind is not None:          # h + (b I + W) g
            rhs += i.wind_apply(g)
        p = i._pin_dofs
        if i.pins:
            rhs[p] = g[p]
        b, s = i._v3a, i._v3b
        b.placeArray(rhs)
        s.placeArray(dr)
        try:
            i.inner.solve(b, s)
        finally:
            b.resetArray()
            s.resetArray()
        i.inner_its += i.inner.getIterationNumber()
        if i.inner.getConvergedReason() < 0:
            # a failed inner solve: PETSc's SNES sees a NaN update and fails the step
            dr[:] = np.nan
        for sl in i._chunks(n3):        # dv = a dr - g
            np.multiply(dr[sl], i.a, out=rhs[sl])
            rhs[sl] -= g[sl]
        if i.pins:
            rhs[p] = h[p]
