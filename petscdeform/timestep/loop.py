"""The time loop: ask the integrator for a step, the check whether to accept it,
the controller for the next dt, and the callbacks for output and monitors.

A rejected state is never accepted or written.  V_{t+dt} = (R_{t+dt} - R_t)/dt
with the dt actually used, so eq. 24 of the next step uses the actual previous
dt.  A rejection the controller cannot retry ends the run with a Failure
(step, t, dt, kind, message) in RunStats; two rejections are accepted at the
floor instead: 'contact' (nodes_inside reports it) and 'change' (an accuracy
limit, counted in floor_steps).
"""
import time
from dataclasses import dataclass, field
from typing import Callable, List, Optional

import numpy as np

from ..errors import RunFailed, SolveFailure, ToleranceFailure
from ..timing import event
from .checks import Rejected


@dataclass
class Failure:
    """Why and where a run stopped (RunStats.failure)."""
    step: int               # the step that failed (1-based)
    t: float                # the time it would have reached
    dt: float
    kind: str               # 'failure' (solver, non-finite, blow-up), 'change', 'contact', 'inside'
    message: str

    def __str__(self):
        return f"step {self.step} (t = {self.t:.6g}, dt = {self.dt:g}): {self.message}"


@dataclass
class RunStats:
    """What a run did (returned by run(), carried by RunFailed)."""
    status: str = "ok"            # 'ok' or 'failed: <reason>'
    steps: int = 0                # accepted steps
    t: float = 0.0                # time reached
    wall_loop: float = 0.0        # s, the time loop without output and diagnostics
    wall_total: float = 0.0       # s, the whole loop
    linear_its: int = 0
    newton_its: int = 0
    reductions: int = 0           # dt halvings (failures and contact)
    contact_reductions: int = 0
    floor_steps: int = 0          # steps accepted at -dt_min beyond -adapt_max_change
    rejected_steps: int = 0       # -integrator ts: steps rejected (TSAdapt's and the check's)
    error_estimate: Optional[float] = None   # -ts_error_estimate: the last estimated global error
    output: str = ""
    solver: str = ""
    max_stretch: float = float("nan")   # over the accepted steps
    frames: int = 0
    failure: Optional[Failure] = None
    # with an obstacle: accepted steps that ended with nodes inside it, the most
    # nodes inside after one step, the deepest h, and the first such (step, t)
    inside_steps: int = 0
    inside_max: int = 0
    inside_deepest: float = 0.0
    inside_first: Optional[tuple] = None
    timers: dict = field(default_factory=dict)        # s per phase over the loop (timing.Timers)
    timer_counts: dict = field(default_factory=dict)


@dataclass
class Callbacks:
    """frame(t, dt, k): write the state; monitor(k, t, dt, result): per-step
    diagnostics (result None at k = 0); progress(k, t, dt, result, stats);
    end(stats): the run is over (stats.failure says how); sync(t, k): at every output
    time, before the frame (-ts_error_estimate's companion; raises EstimateFailed)."""
    frame: Optional[Callable] = None
    monitor: Optional[Callable] = None
    progress: Optional[Callable] = None
    end: List[Callable] = field(default_factory=list)
    sync: Optional[Callable] = None


class TimeLoop:
    def __init__(self, grid, integrator, check, controller, forces, R, V, timers,
                 callbacks, output_every=1, write_initial=True, dt_min=None, dt_min_option="-dt_min",
                 recent=None):
        self.grid = grid
        self.integrator = integrator
        self.check = check
        self.ctl = controller
        self.forces = forces            # (Rg, R) -> F_t, owned (n, 3)
        self.R, self.V = R, V           # dof-3 global Vecs: the accepted state
        self.timers = timers
        self.cb = callbacks
        self.output_every = output_every
        self.write_initial = write_initial
        self.dt_min = dt_min
        self.dt_min_option = dt_min_option
        # -integrator ts: a deque (maxlen m) of the accepted states before the current one,
        # (R, V, t, k) owned copies, oldest first: the frame's /restart_history (docs/ts.md)
        self.recent = recent
        PETSc = getattr(grid, "PETSc", None)
        self._ev_forces, self._ev_copy = event(PETSc, "pdForces"), event(PETSc, "pdStateCopy")

    def _call(self, phase, fn, *args):
        if fn is not None:
            with self.timers[phase]:
                fn(*args)

    def run(self):
        ctl, timers = self.ctl, self.timers
        stats = RunStats(solver=self.integrator.describe())
        stats.t = ctl.t
        if self.write_initial:
            self._call("output", self.cb.frame, ctl.t, ctl.dt, ctl.k)
        self._call("diagnostics", self.cb.monitor, ctl.k, ctl.t, ctl.dt, None)
        timers.reset()                      # the loop's own share only
        start = time.monotonic()
        max_st = 0.0
        Rg = self.grid.ghosted(self.R)
        # the ring buffer's free slots, made and written (paged in) here: a state is
        # copied into one when a frame can follow (_remember), which at a fixed dt is
        # only the last m steps of a run, where new arrays' page faults fell into the step
        self._spare = []
        if self.recent is not None and self.recent.maxlen:
            shape = self.R.getArray(readonly=True).reshape(-1, 3).shape
            for _ in range(self.recent.maxlen - len(self.recent)):
                pair = (np.empty(shape), np.empty(shape))
                for a in pair:
                    a.fill(0.0)
                self._spare.append(pair)
        try:
            while not ctl.done:
                with timers["step"]:
                    R = self.R.getArray(readonly=True).reshape(-1, 3)
                    V = self.V.getArray(readonly=True).reshape(-1, 3)
                    with self._ev_forces:
                        F = self.forces(Rg, R, V)
                    before = self.check.stretch_fields(Rg) if self.check.tracks_change else None
                    try:
                        result, st, Rg_next, step_dt = self._step(Rg, R, V, F, before, stats)
                    except Rejected as rej:
                        failure = Failure(ctl.k + 1, ctl.t + self._last_dt, self._last_dt, rej.kind, rej.reason)
                        if ctl.allow[rej.kind]:
                            failure.message += f" (even at {self.dt_min_option} {self.dt_min:g})"
                        self._finish(stats, start, max_st, failure)
                        raise RunFailed(str(failure), stats) from None
                    with self._ev_copy:
                        if self.recent is not None:
                            self._remember(R, V)
                        self._accept_state(result)
                    Rg = Rg_next                # = grid.ghosted(self.R), already exchanged
                if self.integrator.chooses_dt:
                    ctl.accept(step_dt, result.t, result.dt_next)
                else:
                    ctl.accept(step_dt)
                max_st = max(max_st, st)
                inside, deepest = self.check.last_penetration
                if inside:
                    stats.inside_steps += 1
                    stats.inside_max = max(stats.inside_max, inside)
                    stats.inside_deepest = min(stats.inside_deepest, deepest)
                    if stats.inside_first is None:
                        stats.inside_first = (ctl.k, ctl.t)
                if ctl.k % self.output_every == 0 or ctl.done:
                    stop = self._sync(stats, start, max_st, step_dt)
                    self._call("output", self.cb.frame, ctl.t, ctl.dt, ctl.k)
                    reuse = getattr(self.integrator, "reuse", None)
                    if reuse is not None:
                        reuse.reset()           # a restart from this frame: the same steps (reuse.py)
                    forget = getattr(self.integrator, "forget_history", None)
                    if forget is not None:
                        forget()                # (the implicit step's predictor: Implicit.displacement)
                    if stop is not None:        # the estimate exceeds its tolerance: after its frame
                        self._stop(stats, start, max_st, stop)
                self._call("diagnostics", self.cb.monitor, ctl.k, ctl.t, step_dt, result)
                if self.cb.progress is not None and not ctl.done:
                    self.cb.progress(ctl.k, ctl.t, step_dt, result, stats)
        finally:
            self._restore_state()     # also when a callback or an error ends the loop
        self._finish(stats, start, max_st, None)
        return stats

    def _remember(self, R, V):
        """Append copies of the step's start state to `recent`; when it is full, into the
        arrays of the state it drops (its oldest: nothing else holds them, the writer
        reads the history during write_frame only), not new ones (at 1M nodes two new
        25 MB arrays per step and their page faults)."""
        ctl, recent = self.ctl, self.recent
        m = recent.maxlen or 0
        # a state is written only with a frame in the next m steps: at a multiple of
        # -output_every, or at the run's end, which a fixed-dt TS run knows (no step
        # longer than -dt); otherwise it is dropped before any frame could hold it
        if m and not any((ctl.k + i) % self.output_every == 0 for i in range(1, m + 1)):
            ends = getattr(ctl, "may_end_within", None)
            if ends is not None and not ends(m):
                return
        if recent.maxlen and len(recent) == recent.maxlen and recent[0][0].shape == R.shape:
            oR, oV = recent[0][0], recent[0][1]
        elif self._spare:
            oR, oV = self._spare.pop()
        else:
            recent.append((R.copy(), V.copy(), ctl.t, ctl.k))
            return
        np.copyto(oR, R)
        np.copyto(oV, V)
        recent.append((oR, oV, ctl.t, ctl.k))

    def _step(self, Rg, R, V, F, before, stats):
        """One accepted step: attempts at the controller's dt until one passes
        the check (or is accepted at the floor).  Raises Rejected."""
        ctl = self.ctl
        chooses = self.integrator.chooses_dt
        while True:
            step_dt = self._last_dt = ctl.step_size()
            taken = False
            try:
                try:
                    if chooses:     # the integrator takes the dt it chooses (at most step_dt)
                        result = self.integrator.step(Rg, R, V, F, step_dt, ctl.t + step_dt, t0=ctl.t)
                        step_dt = self._last_dt = result.dt
                        taken = True
                    else:
                        result = self.integrator.step(Rg, R, V, F, step_dt, ctl.t + step_dt)
                except SolveFailure as exc:
                    stats.linear_its += exc.linear_its
                    stats.newton_its += exc.newton_its
                    kind = "tolerance" if isinstance(exc, ToleranceFailure) else "failure"
                    raise Rejected(kind, str(exc)) from None
                stats.linear_its += result.linear_its
                stats.newton_its += result.newton_its
                st, Rg_next = self.check.evaluate(result, before, keep=self._keep(Rg))
                return result, st, Rg_next, step_dt
            except Rejected as rej:
                if taken:           # the integrator's state holds the rejected step: take it back
                    self.integrator.undo()
                if ctl.reject(rej.kind, step_dt):
                    continue
                if rej.kind == "contact":       # at the floor: accept, reported by nodes_inside
                    st, Rg_next = self.check.evaluate(result, before, check_contact=False, keep=self._keep(Rg))
                    return result, st, Rg_next, step_dt
                if rej.kind == "change":        # an accuracy limit, not a failure: accept at the floor
                    st, Rg_next = self.check.evaluate(result, before, check_change=False, keep=self._keep(Rg))
                    stats.floor_steps += 1
                    return result, st, Rg_next, step_dt
                raise

    def _accept_state(self, result):
        """The accepted result becomes the state Vecs' contents: placed under them
        (Vec.placeArray, no copy) for an integrator whose results allow it
        (results_placeable), else copied in.  _finish copies a placed state back into
        the Vecs' own arrays."""
        if not getattr(self.integrator, "results_placeable", False):
            self.R.setArray(result.R.reshape(-1))
            self.V.setArray(result.V.reshape(-1))
            return
        R, V = result.R.reshape(-1), result.V.reshape(-1)
        if not (R.flags.c_contiguous and R.flags.writeable and V.flags.c_contiguous and V.flags.writeable):
            self._restore_state()
            self.R.setArray(R)
            self.V.setArray(V)
            return
        for vec, a in ((self.R, R), (self.V, V)):
            if self._placed:
                vec.resetArray()
            vec.placeArray(a)
        self._placed = True

    _placed = False

    def _restore_state(self):
        """Copy a placed state into the state Vecs' own arrays and unplace it."""
        if not self._placed:
            return
        for vec in (self.R, self.V):
            a = vec.getArray(readonly=True).copy()
            vec.resetArray()
            vec.setArray(a)
        self._placed = False

    def _keep(self, Rg):
        """The check's `keep` (StepCheck.evaluate): R_t's ghosted array, which the trial's
        must not overwrite, when the integrator holds no reference to it beyond the step
        (its trial state then goes into one of the check's two arrays); else None."""
        return None if self.integrator.holds_ghosted else Rg

    def _sync(self, stats, start, max_st, dt):
        """-ts_error_estimate at an output time: the Failure to stop with after this
        frame (the estimate exceeds -ts_global_tol), or None; a companion that failed
        stops the run before the frame (there is no estimate for it)."""
        if self.cb.sync is None:
            return None
        from .ts_estimate import EstimateFailed
        try:
            with self.timers["error_estimate"]:
                self.cb.sync(self.ctl.t, self.ctl.k)
        except EstimateFailed as exc:
            failure = Failure(self.ctl.k, self.ctl.t, dt, "estimate", str(exc))
            if not exc.exceeded:
                self._stop(stats, start, max_st, failure)
            return failure
        return None

    def _stop(self, stats, start, max_st, failure):
        self._finish(stats, start, max_st, failure)
        raise RunFailed(str(failure), stats) from None

    def _finish(self, stats, start, max_st, failure):
        self._restore_state()           # the Vecs hold their own arrays again after the loop
        ctl = self.ctl
        stats.steps, stats.t = ctl.k - ctl.k0, ctl.t
        stats.reductions, stats.contact_reductions = ctl.reductions, ctl.contact_reductions
        if self.integrator.chooses_dt:
            stats.rejected_steps = ctl.reductions + getattr(self.integrator, "rejected", 0)
        stats.wall_total = time.monotonic() - start
        sec = self.timers.seconds()
        stats.wall_loop = stats.wall_total - sec.get("output", 0.0) - sec.get("diagnostics", 0.0)
        stats.max_stretch = max_st
        stats.timers, stats.timer_counts = sec, self.timers.counts()
        stats.failure = failure
        if failure is not None:
            stats.status = f"failed: {failure}"
        for fn in self.cb.end:
            fn(stats)
