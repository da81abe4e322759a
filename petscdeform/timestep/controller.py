"""The step size: halving after a rejected step, growth after good ones, the
landing on the final time (README 'Divergence, -adapt and restart').

A rejected attempt is repeated at dt/2 when its kind allows it ('failure' and
'change' under -adapt, 'contact' under -adapt_contact) and dt/2 >= dt_min.
After GROW_AFTER accepted steps in a row a reduced dt doubles, but after a
failure at dt_f it stays at most dt_f/2 (the ceiling) until RELAX_AFTER steps
have passed without one; then the ceiling doubles, up to the nominal dt.  The
last step is shortened to land on t_end.
"""
GROW_AFTER = 4          # accepted steps in a row before a reduced dt doubles back
RELAX_AFTER = 64        # accepted steps after a failure before dt may exceed half the failed dt


class StepController:
    def __init__(self, dt, t_end, dt_min, adapt=False, adapt_contact=False, t0=0.0, k0=0, dt0=None):
        self.dt_nominal = dt
        self.t_end = t_end
        self.dt_min = dt_min
        self.allow = {"failure": adapt, "change": adapt, "contact": adapt_contact, "inside": adapt_contact}
        self.tol = 1e-9 * dt
        self.t, self.k = t0, k0
        self.t0, self.k0 = t0, k0
        self.dt = min(dt0 or dt, dt)
        self.adapted = self.dt != dt
        self.streak = self.calm = 0
        self.ceiling = dt
        self.reductions = 0
        self.contact_reductions = 0

    @property
    def done(self):
        return self.t >= self.t_end - self.tol

    def step_size(self):
        """The dt of the next attempt: the current one, or what is left to t_end."""
        return self.dt if self.t + self.dt <= self.t_end + self.tol else self.t_end - self.t

    def can_retry(self, kind):
        return self.allow[kind] and self.dt / 2 >= self.dt_min * (1 - 1e-12)

    def reject(self, kind, step_dt):
        """An attempt at step_dt was rejected: halve dt and return True, or
        return False when it cannot be retried smaller."""
        if not self.can_retry(kind):
            return False
        if kind not in ("contact", "inside"):     # dt stays below this for a while
            self.ceiling, self.calm = min(self.ceiling, step_dt / 2), 0
        self.dt = min(self.dt, step_dt) / 2
        self.adapted = True
        self.streak = 0
        self.reductions += 1
        self.contact_reductions += kind in ("contact", "inside")
        return True

    def accept(self, step_dt):
        """An attempt at step_dt was accepted: advance t and k, maybe grow dt."""
        self.k += 1
        if self.adapted or step_dt != self.dt_nominal:     # halved, or the last step shortened
            self.t += step_dt
        else:                               # no drift over many equal steps
            self.t = self.t0 + (self.k - self.k0) * self.dt_nominal
        if abs(self.t - self.t_end) <= self.tol:
            self.t = self.t_end
        self.calm += 1
        if self.calm >= RELAX_AFTER and self.ceiling < self.dt_nominal:
            self.ceiling, self.calm = min(2 * self.ceiling, self.dt_nominal), 0
        if self.dt < self.ceiling:
            self.streak += 1
            if self.streak >= GROW_AFTER:
                self.dt = min(2 * self.dt, self.ceiling)
                self.streak = 0


class TSController(StepController):
    """-integrator ts: the TS's TSAdapt picks dt (StepResult.dt_next after each step);
    this keeps t, k and the landing on t_end, and halves dt (down to dt_min) after a
    step the loop's check rejected ('failure': non-finite, blow-up).  A step that
    cannot meet the tolerance above dt_min ('tolerance') is never retried.  With a
    fixed dt (-ts_adapt_type none) t is t0 + k dt, without drift, and a step cut
    by a failure doubles back to -dt after GROW_AFTER good steps."""

    def __init__(self, dt, t_end, dt_min, fixed, t0=0.0, k0=0, dt0=None):
        super().__init__(dt, t_end, dt_min, adapt=True, t0=t0, k0=k0, dt0=dt0)
        self.allow["tolerance"] = False
        self.fixed = fixed
        self.dt = dt0 or dt               # TSAdapt may grow it beyond -dt
        self.adapted = False

    def may_end_within(self, m):
        """False when the run certainly takes more than m further steps from t (at a
        fixed dt no step is longer than -dt; TSAdapt may grow its dt: always True)."""
        if not self.fixed:
            return True
        return self.t_end - self.t <= m * self.dt_nominal * (1 + 1e-9) + self.tol

    def reject(self, kind, step_dt):
        if not self.can_retry(kind):
            return False
        self.dt = min(self.dt, step_dt) / 2
        self.adapted = True
        self.reductions += 1
        return True

    def accept(self, step_dt, t_new=None, dt_next=None):
        self.k += 1
        if self.fixed and not self.adapted and step_dt == self.dt_nominal:
            self.t = self.t0 + (self.k - self.k0) * self.dt_nominal
        else:
            self.t = t_new if t_new is not None else self.t + step_dt
        if abs(self.t - self.t_end) <= self.tol:
            self.t = self.t_end
        if not self.fixed:
            if dt_next is not None:
                self.dt = dt_next
            return
        # fixed dt: a step the TS cut (a failed Newton solve) or the check halved
        # doubles back after GROW_AFTER good steps, up to -dt
        if step_dt < self.dt_nominal * (1 - 1e-9) and not self.done:
            self.adapted = True
        if self.adapted:
            self.dt = min(self.dt, step_dt)
            self.streak += 1
            if self.streak >= GROW_AFTER:
                self.dt = min(2 * self.dt, self.dt_nominal)
                self.streak = 0
