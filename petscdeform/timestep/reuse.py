"""-implicit_jacobian reuse for the potential path (potential.py) and the TS integrator
(ts.py): when a step's first Newton iteration may keep the last assembled Jacobian.

A step may start from the kept J when
  - its key (the step coefficient c, or the TS's shift) equals the kept J's;
  - the last step converged, unrejected, with at most one iteration of a fresh J (a
    stiff step, K >> c, needs several: there a kept J would cost an iteration and save
    none);
  - no recent attempt fell short: a step that started from the kept J and needed a
    further (fresh) iteration makes the next `wait` steps assemble afresh, `wait`
    doubling (1, 2, 4, ... up to MAX_WAIT) while attempts keep falling short and
    reset by one that does not, so that a scene where the kept J never suffices (the
    barrier's Hessian changing fast as the sheet nears the floor) pays for a
    logarithmic number of attempts, not one per step.
After each frame written (and after a restart's replay) the policy starts afresh
(reset), so that a restart from any frame is exact.
The kept J only changes which iterates Newton proposes: every step still meets the
same convergence test on the true residual (and, on the potential path, the same
acceptance test on Phi)."""

MAX_WAIT = 32


class JacobianReuse:
    def __init__(self, policy):
        self.enabled = policy == "reuse"
        self.key = None            # the key of the assembled J (None: none kept)
        self.ok = False            # the last step converged with <= 1 fresh iteration
        self.wait = 0              # steps to assemble afresh before the next attempt
        self.backoff = 0
        self.builds = self.reuses = 0

    def allowed(self, key):
        """True when the next step's first iteration may keep the assembled J."""
        return self.enabled and self.ok and self.wait == 0 and self.key is not None and key == self.key

    def assembled(self, key):
        self.key = key
        self.builds += 1

    def reset(self):
        """Start afresh (after a frame is written, and after a restart's replay): the next
        step assembles, and the policy's state comes from the steps after this point
        only, so that a run restarted from a frame takes the same steps as the run that
        wrote it (docs/ts.md "Restart": bitwise)."""
        self.key = None
        self.ok = False
        self.wait = self.backoff = 0

    def forget(self):
        """The kept J is not to be used again (a failed step; a rebuilt operator)."""
        self.key = None
        self.ok = False

    def finished(self, converged, clean, fresh, tried):
        """After a step: converged, clean (no rejection or retry), its Newton iterations
        with a freshly assembled J, and whether its first iteration tried the kept J."""
        if tried and fresh == 0:
            self.reuses += 1
        self.ok = converged and clean and fresh <= 1
        if tried and fresh >= 1:               # the kept J fell short
            self.backoff = min(MAX_WAIT, 2 * self.backoff if self.backoff else 1)
            self.wait = self.backoff
        elif tried:
            self.backoff = 0
        elif self.wait > 0:
            self.wait -= 1
        if not converged:
            self.key = None
