"""Whether a trial step may be accepted (README 'Divergence, -adapt and restart').

A trial state is rejected, with a kind the controller acts on, when
  'failure'  it is not finite (on any rank), or an edge grew beyond
             -max_stretch times its rest length (the blow-up bound);
  'change'   (-adapt) an edge's stretch changed by more than -adapt_max_change
             in one step: the semi-implicit scheme's instability shows there
             long before the blow-up bound, while the state is still sound;
  'contact'  (-adapt_contact) a node would end closer than -contact_clearance
             to the obstacle;
  'inside'   (-contact_strict) a node would end inside the obstacle.
With an obstacle every trial's penetration (nodes inside, deepest h) is
measured, so that a run never reports a plain success with the surface inside.
Every test is collective, so all ranks reject alike.
"""
import math

import numpy as np

from ..timing import event


class Rejected(Exception):
    """A trial step that must not be accepted (kind: failure, change, contact)."""

    def __init__(self, kind, reason):
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


class StepCheck:
    def __init__(self, comm, grid, model, rest_lengths, max_stretch=100.0, adapt_max_change=math.inf,
                 clearance=None, contact_clearance=0.0, adapt_contact=False, penetration=None,
                 contact_strict=False):
        """comm: mpi4py communicator; grid: the Grid (for the trial's ghost
        exchange); model: the ElasticModel (edge stretch) and rest_lengths its
        rest shape's edges; clearance: a
        collective R -> (min h, nodes inside) for -adapt_contact; penetration: a
        collective R -> (nodes inside, deepest h), with an obstacle."""
        self.comm = comm
        self.grid = grid
        self.model = model
        self.rest_lengths = rest_lengths
        self.max_stretch = max_stretch
        self.max_change = adapt_max_change
        self.clearance = clearance
        self.contact_clearance = contact_clearance
        self.adapt_contact = adapt_contact
        self.tracks_change = math.isfinite(adapt_max_change)
        self.penetration = penetration
        self.contact_strict = contact_strict
        self.last_penetration = (0, 0.0)
        # keep the trial's metric for the next step (ElasticModel's cache): set from the
        # integrator's reads_check_metric (simulation.py); without it, the stretch alone
        self.keep_metric = True
        self._trial = grid.da.createGlobalVec()
        self._ev = event(getattr(grid, "PETSc", None), "pdCheck")

    def stretch_fields(self, Rg):
        """Each owned node's edge stretch along a1 and a2 (for the change test)."""
        return self.model.max_stretch(Rg, self.rest_lengths, self.grid.patch.owned)

    def stretch(self, Rg, before=None, floor=0.0, known=None):
        """The largest edge stretch over all ranks (at least `floor`), and with `before`
        (the stretch_fields of R_t) the largest one-step change of an edge's stretch.
        known: this rank's largest stretch of Rg as the step computed it (StepResult.stretch),
        taken instead of the metric's pass when neither the change nor the metric is wanted."""
        from mpi4py import MPI
        if before is None:              # the largest stretch alone, without the fields
            if known is not None and not self.keep_metric:
                st = max(known, floor)  # (a NaN stays NaN: max(nan, x) is nan)
            else:
                st = max(self.model.largest_stretch(Rg, self.rest_lengths, self.grid.patch.owned,
                                                    keep=self.keep_metric), floor)
            if math.isnan(st):
                st = math.inf           # MPI's MAX need not propagate a NaN; inf it does
            return self.comm.allreduce(st, op=MPI.MAX), 0.0
        s1, s2 = self.stretch_fields(Rg)
        st = float(np.max([s1.max(initial=floor), s2.max(initial=floor)]))   # NaN stays NaN
        if math.isnan(st):
            st = math.inf               # MPI's MAX need not propagate a NaN; inf it does
        change = max(float(np.abs(s1 - before[0]).max(initial=0.0)),
                     float(np.abs(s2 - before[1]).max(initial=0.0)))
        out = np.empty(2)           # buffer reduction: the pickled allreduce would compare arrays
        self.comm.Allreduce(np.array([st, change]), out, op=MPI.MAX)
        return float(out[0]), float(out[1])

    def evaluate(self, result, before=None, check_change=True, check_contact=True, keep=None):
        """(largest stretch, the trial R on the ghosted patch) of an acceptable
        trial; raises Rejected otherwise.  keep: the ghosted array the caller still
        holds (the loop's R_t): the trial's is then one of two arrays kept here, the
        one that is not `keep` (no new full-size array per step); without it, a new one."""
        with self._ev:
            return self._evaluate(result, before, check_change, check_contact, keep)

    def _ghost_buffer(self, keep):
        """The one of this check's two ghosted arrays that is not `keep`."""
        pool = self.__dict__.setdefault("_pool", [])     # (a copy.copy of the check gets its own)
        for buf in pool:
            if buf is not keep:
                break
        else:
            buf = np.empty(self.grid.patch.ghost_shape + (3,))
            pool.append(buf)
        self.model.forget_metric(buf)               # its contents change: a cached metric of it is stale
        return buf

    def _evaluate(self, result, before, check_change, check_contact, keep=None):
        from mpi4py import MPI
        trial = np.ascontiguousarray(result.R).reshape(-1)
        if not trial.flags.writeable:               # placeArray wants a writeable array
            trial = trial.copy()
        out = self._ghost_buffer(keep) if keep is not None else None
        self._trial.placeArray(trial)               # the trial state under the Vec: no copy
        try:
            Rg = self.grid.ghosted(self._trial, out=out)    # the next step's R_t, if accepted
        finally:
            self._trial.resetArray()
        # finiteness: a non-finite owned position makes the stretch of the edges that
        # start at it (the D1+, D2+ differences, masked by a multiplication, so NaN
        # stays NaN) and so st, a max over all ranks, NaN or inf; the one owned node no
        # such edge starts from, where the patch ends in both directions (the grid's
        # far corner), is tested on its own.  So the full test (R and V on every rank)
        # runs only when st fails the blow-up bound anyway: no extra pass or reduction
        last = result.R[-1] if len(result.R) else np.zeros(3)
        st, change = self.stretch(Rg, before, floor=0.0 if np.all(np.isfinite(last)) else math.inf,
                                  known=getattr(result, "stretch", None))
        if not st <= self.max_stretch:
            finite = bool(np.all(np.isfinite(result.R)) and np.all(np.isfinite(result.V)))
            if not self.comm.allreduce(finite, op=MPI.LAND):
                raise Rejected("failure", "the new state is not finite")
            raise Rejected("failure", f"an edge stretched to {st:.4g} times its rest length, beyond "
                                      f"-max_stretch {self.max_stretch:g} (blow-up)")
        if check_change and not change <= self.max_change:
            raise Rejected("change", f"an edge's stretch changed by {change:.4g} in one step, more "
                                     f"than -adapt_max_change {self.max_change:g}")
        if self.adapt_contact and check_contact:
            lo, inside = self.clearance(result.R)
            if lo < self.contact_clearance:
                raise Rejected("contact", f"a node would end at clearance {lo:.4g} < "
                                          f"-contact_clearance {self.contact_clearance:g} ({inside} inside)")
        if self.penetration is not None:
            inside, deepest = self.last_penetration = self.penetration(result.R)
            if inside and self.contact_strict:
                raise Rejected("inside", f"{inside} node(s) would end inside the obstacle (deepest h = "
                                         f"{deepest:.4g}) and -contact_strict is set")
        return st, Rg

