"""The simulation loop: Scene -> state -> integrator -> writer (one-way).

Each step is attempted from (R_t, V_t) with the current dt.  An attempt fails on
a linear or nonlinear solver failure, a non-finite state, or an edge stretched
beyond -max_stretch times its rest length (the blow-up criterion); with
-adapt_contact it is also rejected when a node would end closer than
-contact_clearance to the obstacle; with -adapt also when an edge's stretch
changes by more than -adapt_max_change in one step (the scheme's instability
shows up there long before the blow-up bound).  A rejected attempt is repeated
at dt/2 when -adapt (failures) or -adapt_contact (contact) allows it, down to
-dt_min (at -dt_min a step beyond -adapt_max_change is accepted: it is an
accuracy limit, not a failure); after GROW_AFTER accepted steps in a row dt doubles back, but after a
failure at dt_f not above dt_f/2 until RELAX_AFTER steps have passed without
one (then that ceiling doubles, up to -dt).  Otherwise a
failure stops the run with one message naming the step, the time and the cause.
A rejected state is never written.  V_{t+dt} = (R_{t+dt} - R_t)/dt with the dt
actually used, so eq. 24 of the next step uses the actual previous dt.
"""
import math
import os
import sys
import time
from dataclasses import dataclass

import numpy as np

from ..errors import RunFailed, SolveFailure
from ..io.restart import read_restart
from ..io.writer import Writer
from ..mesh.grid import Grid
from ..mesh.restshape import make_rest_shape
from ..mesh.stencil import Operators
from ..model.constraints import PinSet
from ..model.elastic import ElasticModel
from .semi_implicit import SemiImplicit

GROW_AFTER = 4          # accepted steps in a row before a reduced dt doubles back
RELAX_AFTER = 64        # accepted steps after a failure before dt may exceed half the failed dt


@dataclass
class RunStats:
    """What a run did (returned by Simulation.run, carried by RunFailed)."""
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
    output: str = ""
    solver: str = ""
    max_stretch: float = float("nan")   # over the accepted steps
    frames: int = 0


class _Rejected(Exception):
    """A step attempt that must not be accepted; kind is 'failure' or 'contact'."""

    def __init__(self, kind, reason):
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


class Simulation:
    def __init__(self, PETSc, cfg, attrs):
        self.PETSc = PETSc
        self.cfg = cfg
        stage = PETSc.Log.Stage("setup")
        stage.push()
        try:
            self._setup(PETSc, cfg, attrs)
        finally:
            stage.pop()
        # 'step' holds what is not assembly, solve or collision (ghost exchange,
        # state update, step checks); 'diagnostics' is -monitor's cost
        self.stages = {k: PETSc.Log.Stage(k) for k in ("step", "output", "diagnostics")}
        if self.obstacle is not None:
            self.stages["collision"] = PETSc.Log.Stage("collision")

    def _setup(self, PETSc, cfg, attrs):
        M, N = cfg.grid
        # the rest shape decides periodicity; the DMDA may refine the grid (-da_refine)
        probe = make_rest_shape(cfg, M, N)
        self.grid = grid = Grid(PETSc, M, N, cfg.stencil_width, probe.periodic)
        self.comm = grid.comm.tompi4py()
        self.shape = shape = make_rest_shape(cfg, grid.M, grid.N)
        p = grid.patch
        self.ops = Operators(p, grid.M, grid.N, shape.periodic, shape.h1, shape.h2)
        rest_g = shape.positions(p.global_m(), p.global_n())
        self.rest_g = rest_g
        self.model = ElasticModel(self.ops, rest_g, cfg.eta, cfg.xi, cfg.beta)
        self.rest_lengths = self.model.rest_lengths(rest_g)
        self.pins = PinSet(p, cfg.pins, grid.M, grid.N)
        self.obstacle = None
        if cfg.obstacle != "none":      # no collision code at all without an obstacle
            from ..model.obstacles import make_obstacle
            self.obstacle = make_obstacle(cfg, self.comm)
        if cfg.integrator == "implicit":
            from .newton import Implicit
            self.integrator = Implicit(PETSc, grid, self.model, self.pins, cfg)
        else:
            self.integrator = SemiImplicit(PETSc, grid, self.model, self.pins, cfg)
        self.R = grid.da.createGlobalVec()
        self.R.setName("position")
        self.V = grid.da.createGlobalVec()
        self.V.setName("velocity")
        self._trial = grid.da.createGlobalVec()
        self.restart = read_restart(cfg.restart, grid) if cfg.restart else None
        self._initial_state()
        self.area = shape.h1 * shape.h2
        attrs = dict(attrs)
        attrs["solver"] = self.integrator.describe()
        attrs["integrator"] = self.integrator.name
        attrs["grid"] = np.array([grid.M, grid.N])
        attrs["h"] = np.array([shape.h1, shape.h2])
        attrs["stencil_width"] = grid.width
        attrs["pins"] = np.array(cfg.pins, dtype=np.int64).reshape(-1, 2)
        if self.obstacle is not None:
            attrs["obstacle"] = self.obstacle.describe()
        self.append = bool(cfg.restart) and os.path.realpath(cfg.output) == os.path.realpath(cfg.restart)
        self.writer = Writer(PETSc, grid, cfg.output, attrs, shape.periodic, append=self.append)

    def _initial_state(self):
        cfg, grid = self.cfg, self.grid
        p = grid.patch
        pinned = self.pins.owned_mask.reshape(-1)
        if self.restart is not None:
            js = slice(p.ys, p.ye)
            is_ = slice(p.xs, p.xe)
            pos = self.restart.position[js, is_].reshape(-1, 3)
            vel = self.restart.velocity[js, is_].reshape(-1, 3)
        else:
            pos = self.rest_g[p.owned].reshape(-1, 3)
            if cfg.initial_scale != 1.0:
                from mpi4py import MPI
                centroid = self.comm.allreduce(pos.sum(axis=0), op=MPI.SUM) / (grid.M * grid.N)
                pos = centroid + cfg.initial_scale * (pos - centroid)
            vel = np.tile(np.asarray(cfg.initial_velocity, float), (pos.shape[0], 1))
            vel[pinned] = 0.0                                       # section 5.1: V_0 = 0
        self.R.setArray(np.ascontiguousarray(pos).reshape(-1))
        self.V.setArray(np.ascontiguousarray(vel).reshape(-1))
        self.gravity_force = np.tile(cfg.mass * np.asarray(cfg.gravity, float), (pos.shape[0], 1))
        self.gravity_force[pinned] = 0.0                            # section 5.1: F = 0

    def destroy(self):
        """Drop this run's PETSc objects (in-process studies run many cases)."""
        import gc
        # solver objects first and explicitly: left to the garbage collector, a
        # SuperLU_DIST factor can be freed after the communicator it borrowed
        # (heap corruption at the next DMDestroy on 2 ranks, PETSc 3.18)
        integ = getattr(self, "integrator", None)
        for owner, attr in ((integ, "snes"), (getattr(integ, "solver", None), "ksp"),
                            (getattr(integ, "assembler", None), "A"), (integ, "J")):
            obj = getattr(owner, attr, None) if owner is not None else None
            if obj is not None:
                obj.destroy()
        for name in ("integrator", "writer", "R", "V", "_trial", "grid", "obstacle"):
            if hasattr(self, name):
                delattr(self, name)
        gc.collect()

    # ---- forces and diagnostics ---------------------------------------
    def force(self, Rg, R):
        """F_t at R_t (owned rows): mu g plus the obstacle's force (MODEL.md 5, 8)."""
        if self.obstacle is None:
            return self.gravity_force
        self.stages["collision"].push()
        try:
            normal = self.ops.normal(Rg)[self.grid.patch.owned].reshape(-1, 3)
            f, _ = self.obstacle.force_and_clearance(R, normal)
            F = self.gravity_force + f
            F[self.pins.owned_mask.reshape(-1)] = 0.0
        finally:
            self.stages["collision"].pop()
        return F

    def clearance(self, R):
        """(min h over every node, number of nodes with h < 0), collective."""
        from mpi4py import MPI
        self.stages["collision"].push()
        try:
            lo, inside = self.obstacle.closest(R)
            lo = self.comm.allreduce(lo, op=MPI.MIN)
            inside = self.comm.allreduce(inside, op=MPI.SUM)
        finally:
            self.stages["collision"].pop()
        return lo, inside

    def stretch(self, Rg, before=None):
        """Largest edge stretch (length / rest length) over all ranks; with
        `before` (the (s1, s2) of R_t) also the largest one-step change of an
        edge's stretch.  Returns st, or (st, change, (s1, s2))."""
        from mpi4py import MPI
        o = self.grid.patch.owned
        s1, s2 = self.model.max_stretch(Rg, self.rest_lengths)
        s1, s2 = s1[o], s2[o]
        st = max(float(s1.max(initial=0.0)), float(s2.max(initial=0.0)))
        if before is None:
            return self.comm.allreduce(st, op=MPI.MAX)
        change = max(float(np.abs(s1 - before[0]).max(initial=0.0)),
                     float(np.abs(s2 - before[1]).max(initial=0.0)))
        st, change = self.comm.allreduce(np.array([st, change]), op=MPI.MAX)
        return st, change, (s1, s2)

    def stretch_fields(self, Rg):
        o = self.grid.patch.owned
        s1, s2 = self.model.max_stretch(Rg, self.rest_lengths)
        return s1[o], s2[o]

    def diagnostics(self, Rg):
        from mpi4py import MPI
        o = self.grid.patch.owned
        stretch = self.stretch(Rg)
        V = self.V.getArray(readonly=True).reshape(-1, 3)
        kin = 0.5 * self.cfg.mass * self.area * float(np.sum(V * V))
        el = self.area * float(self.model.energy_density(Rg)[o].sum())
        kin, el = self.comm.allreduce(np.array([kin, el]), op=MPI.SUM)
        return stretch, kin, el

    def say(self, text, err=False):
        if self.grid.rank == 0:
            stream = sys.stderr if err else sys.stdout
            stream.write(text + "\n")
            stream.flush()

    # ---- one step -----------------------------------------------------
    def attempt(self, Rg, R, V, F, dt, check_contact=True, before=None, check_change=True):
        """(Rn, Vn, stretch) of one step, or _Rejected.  At -dt_min a contact
        rejection cannot shrink dt further: the step is then redone without the
        contact check and accepted (nodes_inside reports it)."""
        from mpi4py import MPI
        try:
            Rn, Vn = self.integrator.step(Rg, R, V, F, dt)
        except SolveFailure as exc:
            raise _Rejected("failure", str(exc)) from None
        finite = bool(np.all(np.isfinite(Rn)) and np.all(np.isfinite(Vn)))
        if not self.comm.allreduce(finite, op=MPI.LAND):
            raise _Rejected("failure", "the new state is not finite")
        self._trial.setArray(Rn.reshape(-1))
        Rg_new = self.grid.ghosted(self._trial)
        self._trial_ghosted = Rg_new         # the next step's R_t, if this one is accepted
        if before is None:
            st = self.stretch(Rg_new)
            change = 0.0
        else:
            st, change, _ = self.stretch(Rg_new, before)
        if not st <= self.cfg.max_stretch:
            raise _Rejected("failure", f"an edge stretched to {st:.4g} times its rest length, beyond "
                                       f"-max_stretch {self.cfg.max_stretch:g} (blow-up)")
        if check_change and not change <= self.cfg.adapt_max_change:
            raise _Rejected("change", f"an edge's stretch changed by {change:.4g} in one step, more "
                                       f"than -adapt_max_change {self.cfg.adapt_max_change:g}")
        if self.cfg.adapt_contact and check_contact:
            lo, inside = self.clearance(Rn)
            if lo < self.cfg.contact_clearance:
                raise _Rejected("contact", f"a node would end at clearance {lo:.4g} < "
                                           f"-contact_clearance {self.cfg.contact_clearance:g} "
                                           f"({inside} inside)")
        return Rn, Vn, st

    # ---- the loop -----------------------------------------------------
    def run(self):
        cfg, grid = self.cfg, self.grid
        dt_nominal = cfg.dt
        t_end = cfg.steps * dt_nominal
        stats = RunStats(output=cfg.output, solver=self.integrator.describe())
        if self.restart is not None:
            t = self.restart.t
            dt = min(self.restart.dt or dt_nominal, dt_nominal)
            k = self.restart.step if self.restart.step is not None else int(round(t / dt_nominal))
            self.t_written = t
        else:
            t, dt, k = 0.0, dt_nominal, 0
        t0, k0 = t, k
        adapted = dt != dt_nominal
        streak = calm = 0
        ceiling = dt_nominal
        stats.t = t
        self._out_time = self._diag_time = 0.0
        if not self.append:
            self._write(t, dt, k)
        self._monitor(0, t, dt, k)
        self._out_time = self._diag_time = 0.0      # the loop's own share only
        start = last_report = time.monotonic()
        tol = 1e-9 * dt_nominal
        max_st = 0.0
        accepted_ghosted = None
        while t < t_end - tol:
            self.stages["step"].push()
            try:
                Rg = accepted_ghosted if accepted_ghosted is not None else grid.ghosted(self.R)
                accepted_ghosted = None
                R = self.R.getArray(readonly=True).reshape(-1, 3)
                V = self.V.getArray(readonly=True).reshape(-1, 3)
                F = self.force(Rg, R)
                before = self.stretch_fields(Rg) if cfg.adapt else None
                while True:
                    step_dt = dt if t + dt <= t_end + tol else t_end - t
                    try:
                        Rn, Vn, st = self.attempt(Rg, R, V, F, step_dt, before=before)
                        stats.linear_its += self.integrator.linear_iterations
                        stats.newton_its += getattr(self.integrator, "newton_iterations", 0)
                        break
                    except _Rejected as rej:
                        stats.linear_its += self.integrator.linear_iterations
                        stats.newton_its += getattr(self.integrator, "newton_iterations", 0)
                        allowed = cfg.adapt_contact if rej.kind == "contact" else cfg.adapt
                        if allowed and dt / 2 >= cfg.dt_min * (1 - 1e-12):
                            if rej.kind != "contact":     # dt stays below this for a while
                                ceiling, calm = min(ceiling, step_dt / 2), 0
                            dt = min(dt, step_dt) / 2
                            adapted = True
                            streak = 0
                            stats.reductions += 1
                            stats.contact_reductions += rej.kind == "contact"
                            continue
                        if rej.kind == "contact":       # at the floor: accept, reported by nodes_inside
                            Rn, Vn, st = self.attempt(Rg, R, V, F, step_dt, check_contact=False,
                                                      before=before)
                            break
                        if rej.kind == "change":        # an accuracy limit, not a failure: at the
                            Rn, Vn, st = self.attempt(Rg, R, V, F, step_dt, before=before,   # floor
                                                      check_change=False)              # accept it
                            stats.floor_steps += 1
                            break
                        raise
            except _Rejected as rej:
                self.stages["step"].pop()
                why = rej.reason
                if cfg.adapt:
                    why += f" (even at -dt_min {cfg.dt_min:g})"
                reason = f"step {k + 1} (t = {t + step_dt:.6g}, dt = {step_dt:g}): {why}"
                stats.status = f"failed: {reason}"
                stats.steps, stats.t = k - k0, t
                self._finish_stats(stats, start, max_st)
                self.writer.finish(f"failed: {reason}")
                raise RunFailed(f"{reason}. {self.writer.frames} frame(s) up to t = {self.t_written:.6g} "
                                f"are in {cfg.output} and stay readable", stats) from None
            self.R.setArray(Rn.reshape(-1))
            self.V.setArray(Vn.reshape(-1))
            accepted_ghosted = self._trial_ghosted      # = grid.ghosted(self.R), already exchanged
            self.stages["step"].pop()
            k += 1
            max_st = max(max_st, st)
            t = t0 + (k - k0) * dt_nominal if not adapted else t + step_dt
            if abs(t - t_end) <= tol:
                t = t_end
            calm += 1
            if calm >= RELAX_AFTER and ceiling < dt_nominal:
                ceiling, calm = min(2 * ceiling, dt_nominal), 0
            if dt < ceiling:
                streak += 1
                if streak >= GROW_AFTER:
                    dt = min(2 * dt, ceiling)
                    streak = 0
            last = t >= t_end - tol
            if k % cfg.output_every == 0 or last:
                self._write(t, dt, k)
            self._monitor(k, t, step_dt, k)
            now = time.monotonic()
            if not cfg.quiet and now - last_report >= 2.0 and not last:
                rate = (t - t0) / (now - start)
                eta = (t_end - t) / rate if rate > 0 else math.inf
                self.say(f"[petscdeform] step {k} t={t:.4g}/{t_end:.4g} dt={step_dt:g} "
                         f"linear_its={self.integrator.linear_iterations} reductions={stats.reductions} "
                         f"ETA {eta:.0f} s")
                last_report = now
        stats.steps, stats.t = k - k0, t
        self._finish_stats(stats, start, max_st)
        self.writer.finish("completed")
        if not cfg.quiet:
            red = f", {stats.reductions} dt reduction(s)" if (cfg.adapt or cfg.adapt_contact) else ""
            if stats.floor_steps:
                red += f", {stats.floor_steps} step(s) at -dt_min beyond -adapt_max_change"
            newton = f", {stats.newton_its} Newton" if stats.newton_its else ""
            self.say(f"[petscdeform] done: {stats.steps} steps to t={t:.6g} in {stats.wall_total:.3g} s "
                     f"({self.integrator.describe()}{newton}, {stats.linear_its} linear iterations{red}); "
                     f"{self.writer.frames} frames in {cfg.output}")
        return stats

    def _finish_stats(self, stats, start, max_st):
        stats.wall_total = time.monotonic() - start
        stats.wall_loop = stats.wall_total - self._out_time - self._diag_time
        stats.max_stretch = max_st
        stats.frames = self.writer.frames

    def _monitor(self, k, t, dt, _k):
        if not self.cfg.monitor:
            return
        t0 = time.monotonic()
        self.stages["diagnostics"].push()
        st, ke, ee = self.diagnostics(self.grid.ghosted(self.R))
        line = f"step {k} t={t:.6g} dt={dt:g} stretch_max={st:.6g} E_kin={ke:.6g} E_el={ee:.6g}"
        if k > 0:
            its = ",".join(str(i) for i in getattr(self.integrator, "iterations", ()))
            line += f" linear_its={its or self.integrator.linear_iterations}"
            if self.integrator.name == "implicit":
                line += f" newton_its={self.integrator.newton_iterations}"
        if self.obstacle is not None:
            lo, inside = self.clearance(self.R.getArray(readonly=True).reshape(-1, 3))
            line += f" min_clearance={lo:.6g} nodes_inside={inside}"
        self.stages["diagnostics"].pop()
        self.say(line)
        self._diag_time += time.monotonic() - t0

    def _write(self, t, dt, k):
        t0 = time.monotonic()
        self.t_written = t
        self.stages["output"].push()
        scalars = {"dt": dt, "step": k}
        if self.obstacle is not None:
            lo, inside = self.clearance(self.R.getArray(readonly=True).reshape(-1, 3))
            scalars["min_clearance"] = lo
            scalars["nodes_inside"] = inside
        self.writer.write_frame(t, self.R, self.V, scalars)
        self.stages["output"].pop()
        self._out_time += time.monotonic() - t0
