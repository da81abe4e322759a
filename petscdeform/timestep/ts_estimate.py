"""-ts_error_estimate: the global error of an error-controlled TS run, estimated by a
companion solution (docs/ts.md "Global error estimate").

TSAdapt bounds the error each step adds, not the error at the end.  The companion
is the same TSIntegrator (same scene, grid, layout, pins, seams, contact, wind) at
the tolerances -ts_rtol x q, -ts_atol x q (q = -ts_error_estimate_ratio), integrated
side by side in the same process and synchronised with the main run at every
output time and at t_final.  With the final-time error of each run proportional to
tol^s (s = 1 for alpha2 with rho 1, cn and the midpoint theta, and for bdf and
beuler under -ts_error_per unit_step, their default; with per-step control k/(k+1)
for bdf k and 1/2 for the first-order methods: docs/ts.md's tolerance table), the main run's
error is

    E = max_nodes |r_main - r_companion| / |1 - q^s| / L

(L the bounding-box diagonal of the rest shape, as in petscdeform/reference.py).
E is written per frame (/error_estimate) and, when it exceeds -ts_global_tol, the
run stops (RunFailed, exit 3) after writing that frame.  A companion that fails
(its tolerance unreachable above -ts_adapt_dt_min, a solver failure, a blow-up) is
a failed estimate and stops the run too: never a silently missing estimate.
"""
import copy
import math

import numpy as np

from ..errors import SolveFailure, ToleranceFailure
from .checks import Rejected

DEFAULT_ON = False           # -ts_error_estimate's default with error control
DEFAULT_RATIO = 0.1          # the companion's tolerance / the main run's (tighter: reliable)
DEFAULT_GLOBAL_FACTOR = 10.0  # -ts_global_tol = this x -ts_rtol unless given


def tolerance_exponent(cfg):
    """s in error ~ tol^s for the run's method under its local error control
    (TSAdapt's per step, or -ts_error_per unit_step)."""
    t = cfg.ts_type
    if getattr(cfg, "ts_error_per", "step") == "unit_step" and t in ("bdf", "beuler"):
        return 1.0              # -ts_error_per unit_step: their error follows the tolerance (docs/ts.md)
    if t == "alpha2":
        return 1.0 if cfg.ts_alpha_radius == 1.0 else 0.5      # rho < 1: first order (docs/ts.md)
    if t == "cn" or (t == "theta" and cfg.ts_theta_theta == 0.5):
        return 1.0
    if t == "bdf":
        k = cfg.ts_bdf_order
        return k / (k + 1.0)
    return 0.5                                                  # beuler, theta != 1/2: first order


class EstimateFailed(Exception):
    """The estimate exceeds -ts_global_tol (exceeded=True, the frame is written
    first) or the companion failed (no estimate)."""

    def __init__(self, message, exceeded):
        super().__init__(message)
        self.exceeded = exceeded


class GlobalErrorEstimate:
    """The companion run and the estimate (collective).

    make_integrator(): a new TSIntegrator of the scene (the main run's arguments);
    check: the main run's StepCheck (copied, with its own trial Vec)."""

    def __init__(self, PETSc, grid, cfg, make_integrator, check, rest_g, R, V, t0):
        from mpi4py import MPI
        from ..timing import Timers
        self.grid, self.cfg = grid, cfg
        self.comm = grid.comm.tompi4py()
        self.ratio = cfg.ts_error_estimate_ratio
        self.global_tol = cfg.ts_global_tol
        self.exponent = tolerance_exponent(cfg)
        self.factor = 1.0 / abs(1.0 - self.ratio ** self.exponent)
        self.integ = make_integrator(Timers(PETSc))
        self.integ.ts.setTolerances(rtol=cfg.ts_rtol * self.ratio, atol=cfg.ts_atol * self.ratio)
        self.check = copy.copy(check)
        self.check._trial = grid.da.createGlobalVec()
        own = rest_g[grid.patch.owned].reshape(-1, 3)
        lo, hi = np.empty(3), np.empty(3)         # buffer reductions (a pickled one would compare arrays)
        self.comm.Allreduce(own.min(axis=0) if own.size else np.full(3, np.inf), lo, op=MPI.MIN)
        self.comm.Allreduce(own.max(axis=0) if own.size else np.full(3, -np.inf), hi, op=MPI.MAX)
        self.L = float(np.linalg.norm(hi - lo))
        self.R = R.getArray(readonly=True).reshape(-1, 3).copy()
        self.V = V.getArray(readonly=True).reshape(-1, 3).copy()
        self.t = t0
        self.dt = cfg.dt
        self.dt_min = cfg.ts_adapt_dt_min
        self.steps = 0                 # the companion's accepted steps
        self.rejected = 0              # its check's rejections (TSAdapt's: integ.rejected)
        self.value = self.max = 0.0    # at t0 the two runs are equal
        self.at = t0                   # the time of the last estimate
        self.k = None                  # the loop step of the last estimate (-monitor)

    # ---- the companion -----------------------------------------------------
    def _fail(self, why):
        raise EstimateFailed(f"the global error estimate failed at t = {self.t:.6g}: the companion run "
                             f"(-ts_rtol/-ts_atol x {self.ratio:g}) {why}; there is no estimate of this run's "
                             "error: use -ts_error_estimate_ratio closer to 1, a larger -ts_rtol or another "
                             "-ts_type, or run without -ts_error_estimate", exceeded=False)

    def advance(self, t_target):
        """Step the companion to exactly t_target (its own TSAdapt steps, the last
        ones cut to land there)."""
        eps = 1e-12 * max(1.0, abs(t_target))
        while t_target - self.t > eps:
            left = t_target - self.t
            # the last steps to t_target: all that is left, or half of it (no sliver)
            dt = left if left <= self.dt * (1 + 1e-9) else (0.5 * left if left < 2 * self.dt else self.dt)
            try:
                res = self.integ.step(None, self.R, self.V, None, dt, self.t + dt, t0=self.t)
            except ToleranceFailure as exc:
                self._fail(f"cannot meet its tolerance: {exc}")
            except SolveFailure as exc:
                if dt / 2 >= self.dt_min:
                    self.dt = dt / 2
                    self.rejected += 1
                    continue
                self._fail(f"failed: {exc}")
            try:
                self.check.evaluate(res, None)
            except Rejected as rej:
                # as the main run's loop (TSController): a failed check ('failure': not finite,
                # blow-up) is retried at half the step down to -ts_adapt_dt_min; others stop it
                self.integ.undo()
                if rej.kind == "failure" and dt / 2 >= self.dt_min:
                    self.dt = dt / 2
                    self.rejected += 1
                    continue
                self._fail(f"was rejected: {rej.reason}")
            t1 = res.t
            if abs(t1 - t_target) <= eps:
                t1 = t_target
            self.R, self.V, self.t = res.R, res.V, t1
            self.steps += 1
            self.dt = res.dt_next if res.dt_next and res.dt_next > 0 else dt

    # ---- the estimate -------------------------------------------------------
    def sync(self, t, k, R):
        """At an output time t (loop step k): bring the companion to t and estimate
        the main run's error from its positions R (owned (n, 3)).  Raises
        EstimateFailed when the companion fails, or when the estimate exceeds
        -ts_global_tol (self.value is set: the frame at t records it)."""
        from mpi4py import MPI
        self.advance(t)
        d = float(np.sqrt(((np.asarray(R) - self.R) ** 2).sum(axis=1)).max(initial=0.0))
        d = self.comm.allreduce(d if math.isfinite(d) else math.inf, op=MPI.MAX)
        self.value = self.factor * d / self.L
        self.max = max(self.max, self.value)
        self.at, self.k = t, k
        if not self.value <= self.global_tol:
            raise EstimateFailed(self.exceeded_message(), exceeded=True)

    def exceeded_message(self):
        return (f"the estimated global error {self.value:.3g} (of the size {self.L:.3g}) at t = {self.at:.6g} "
                f"exceeds -ts_global_tol {self.global_tol:g}: the error control's local tolerance (-ts_rtol "
                f"{self.cfg.ts_rtol:g}) does not give this run that accuracy; use a smaller -ts_rtol/-ts_atol "
                + ("or another -ts_type" if self.exponent == 1.0 else
                   "or another -ts_type (alpha2 and cn: error in proportion to the tolerance)")
                + ", or a larger -ts_global_tol")

    def attrs(self):
        """The file's root attributes for the estimate."""
        return {"error_estimate": self.value, "error_estimate_max": self.max, "ts_global_tol": self.global_tol,
                "error_estimate_ratio": self.ratio, "error_estimate_companion_steps": self.steps,
                "error_estimate_companion_rejected": self.rejected + self.integ.rejected}

    def closing(self):
        """The closing line's clause."""
        return (f"estimated global error {self.value:.3g} <= -ts_global_tol {self.global_tol:g} "
                f"(companion: {self.steps} steps)")

    def destroy(self):
        self.integ.destroy()
        self.check._trial.destroy()
