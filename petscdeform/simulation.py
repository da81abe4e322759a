"""One run, put together: Config -> scene (grid, rest shape, model, pins,
obstacle, initial state) -> integrator, step check, step controller -> the
time loop, with the writer, the monitor and the progress line as callbacks.

This is the only place that knows every part; each part knows only the ones
below it (errors <- mesh <- model <- solvers <- timestep <- io <- here).
"""
import os

import numpy as np

from .errors import RunFailed
from .io.monitor import Monitor, Progress, closing_line, say
from .io.options import resolve_pins
from .io.restart import read_restart
from .io.writer import Writer
from .mesh.grid import Grid
from .mesh.restshape import make_rest_shape
from .mesh.stencil import Operators
from .model.constraints import PinSet
from .model.elastic import ElasticModel
from .model.forces import ExternalForces
from .timestep.checks import StepCheck
from .timestep.controller import StepController
from .timestep.loop import Callbacks, TimeLoop
from .timing import Timers


class Simulation:
    def __init__(self, PETSc, cfg, attrs):
        self.PETSc = PETSc
        self.cfg = cfg
        self.timers = Timers(PETSc, ("setup",))
        with self.timers["setup"]:
            self._setup(PETSc, cfg, attrs)
        # 'step' holds what is not assembly, solve or collision (ghost exchange,
        # state update, step checks); 'diagnostics' is -monitor's cost
        for k in ("step", "output", "diagnostics"):
            self.timers[k]

    # ---- the scene -----------------------------------------------------
    def _setup(self, PETSc, cfg, attrs):
        M, N = cfg.grid
        # the rest shape decides periodicity; the DMDA may refine the grid (-da_refine)
        probe = make_rest_shape(cfg, M, N)
        self.grid = grid = Grid(PETSc, M, N, cfg.stencil_width, probe.periodic)
        self.comm = grid.comm.tompi4py()
        self.pin_nodes = resolve_pins(cfg.pins, grid.M, grid.N)     # on the refined grid
        self.shape = shape = make_rest_shape(cfg, grid.M, grid.N)
        p = grid.patch
        self.ops = Operators(p, grid.M, grid.N, shape.periodic, shape.h1, shape.h2)
        self.rest_g = shape.positions(p.global_m(), p.global_n())
        self.model = ElasticModel(self.ops, self.rest_g, cfg.eta, cfg.xi, cfg.beta)
        self.pins = PinSet(p, self.pin_nodes, grid.M, grid.N)
        self.obstacle = None
        if cfg.obstacle != "none":      # no collision code at all without an obstacle
            from .model.obstacles import make_obstacle
            self.obstacle = make_obstacle(cfg, self.comm)
            self.timers["collision"]
            if self.obstacle.kind == "points":
                spacing, hole = self.obstacle.holes()
                if hole > 0.0:
                    say(grid.rank, f"petscdeform: warning: -obstacle_delta {cfg.obstacle_delta:g} leaves holes "
                                   f"between the spheres of -obstacle_file's points (median spacing "
                                   f"{spacing:.4g}; holes of radius up to {hole:.3g}): a surface can pass "
                                   f"through them; a closed cloud needs -obstacle_delta >= "
                                   f"{spacing / 2 ** 0.5:.4g}", err=True)
        self.barrier = None
        if self.obstacle is not None and cfg.contact == "barrier":
            self.barrier = self._barrier(cfg, shape)
        self.self_contact = self._self_contact(PETSc, cfg, shape) if cfg.self_collision else None
        if cfg.integrator == "ts":
            pass                            # made below, once the external force is known
        elif cfg.integrator == "implicit":
            from .timestep.newton import Implicit
            self.integrator = Implicit(PETSc, grid, self.model, self.pins, cfg, self.timers, self.barrier,
                                       self.self_contact)
        else:
            from .timestep.semi_implicit import SemiImplicit
            self.integrator = SemiImplicit(PETSc, grid, self.model, self.pins, cfg, self.timers)
        self.R = grid.da.createGlobalVec()
        self.R.setName("position")
        self.V = grid.da.createGlobalVec()
        self.V.setName("velocity")
        replay = 0
        if cfg.restart and cfg.integrator == "ts":      # the steps a TS restart replays (docs/ts.md)
            from .timestep.ts import restart_replay
            replay = restart_replay(cfg)[0]
        self.restart = read_restart(cfg.restart, grid, history=replay) if cfg.restart else None
        self.t_end = cfg.t_final if cfg.t_final is not None else cfg.steps * cfg.dt
        self._initial_state()
        pin_motion = None
        if cfg.pin_velocity is not None or cfg.pin_keyframes is not None:
            from .model.constraints import PinMotion, read_keyframes
            keys = read_keyframes(cfg.pin_keyframes, grid.M, grid.N, set(self.pin_nodes)) \
                if cfg.pin_keyframes is not None else None
            pin_motion = PinMotion(p, self.pins, self._start_g, cfg.pin_velocity, keys, grid.M, grid.N)
            if cfg.integrator != "ts":
                self.integrator.pin_motion = pin_motion
        # the paper's explicit contact force, unless the barrier (in the implicit step) replaces it
        paper = self.obstacle if self.barrier is None else None
        wind = None
        if cfg.wind is not None:
            from .model.forces import Wind
            wind = Wind(cfg.wind, cfg.wind_drag)
            if cfg.integrator in ("implicit", "ts"):  # with its Jacobian, in the step (newton.py, ts.py)
                wind = None
        self.forces = ExternalForces(self.ops, p, self.pins, cfg.mass, cfg.gravity, paper, self.timers, wind)
        if cfg.integrator == "ts":
            self.integrator = self._ts_integrator(self.timers, pin_motion)
            self.integrator.result_views = True     # the loop copies each result at once
            self.restart_note = self._ts_restart(cfg, replay) if self.restart is not None else None
            self.recent = self._ts_recent(cfg)
        if self.barrier is not None:
            self._check_start()
        if self.self_contact is not None:
            if self.restart is not None and self.restart.self_held is not None:
                self.self_contact.restore_held(self.restart.self_held)     # the open seam's held pairs
            self.self_contact.check_start(self.R, restart=self.restart is not None)
        has = self.obstacle is not None
        self.check = StepCheck(self.comm, grid, self.model, self.model.rest_lengths(self.rest_g),
                               cfg.max_stretch, cfg.adapt_max_change, self.clearance if has else None,
                               cfg.contact_clearance, cfg.adapt_contact, self.penetration if has else None,
                               cfg.contact_strict)
        self.check.keep_metric = self.integrator.reads_check_metric
        track = getattr(self.integrator, "track_stretch", None)
        if track is not None and not self.integrator.reads_check_metric:
            track(self.model.stretch_weights(self.check.rest_lengths))   # (StepResult.stretch)
        self.estimate = None
        if cfg.integrator == "ts" and cfg.ts_error_estimate:      # the companion run (timestep/ts_estimate.py)
            from .timestep.ts_estimate import GlobalErrorEstimate
            self.estimate = GlobalErrorEstimate(PETSc, grid, cfg, lambda timers: self._ts_integrator(timers,
                                                pin_motion), self.check, self.rest_g, self.R, self.V, 0.0)
        attrs = dict(attrs)
        if getattr(self, "restart_note", None):
            attrs["restart_exact"] = self.restart_note
        attrs["solver"] = self.integrator.describe()
        attrs["integrator"] = self.integrator.name
        attrs["grid"] = np.array([grid.M, grid.N])
        attrs["h"] = np.array([shape.h1, shape.h2])
        attrs["stencil_width"] = grid.width
        attrs["pins"] = np.array(self.pin_nodes, dtype=np.int64).reshape(-1, 2)
        if self.obstacle is not None:
            attrs["obstacle"] = self.obstacle.describe(law=self.barrier is None)
            attrs["contact"] = self.barrier.describe() if self.barrier is not None else "paper (eq. 26)"
            if self.barrier is not None:
                attrs["contact_distance"] = self.barrier.d
                attrs["contact_stiffness"] = self.barrier.kappa
        if self.self_contact is not None:
            attrs["self_collision"] = self.self_contact.describe()
            attrs["self_collision_distance"] = self.self_contact.d
            attrs["self_collision_stiffness"] = self.self_contact.kappa
        self.append = bool(cfg.restart) and os.path.realpath(cfg.output) == os.path.realpath(cfg.restart)
        self.writer = Writer(PETSc, grid, cfg.output, attrs, shape.periodic, append=self.append,
                             fields=cfg.output_fields)
        # -output_fields' per-node scalars: dof-1 Vecs on da1, written with each frame
        self.field_vecs = {}
        for name in cfg.output_fields:
            if name != "velocity":
                v = grid.da1.createGlobalVec()
                v.setName(name)
                self.field_vecs[name] = v

    def _ts_integrator(self, timers, pin_motion):
        from .timestep.ts import TSIntegrator
        integ = TSIntegrator(self.PETSc, self.grid, self.model, self.pins, self.cfg, self.forces.gravity,
                             self.t_end, timers, self.obstacle, self.barrier)
        integ.pin_motion = pin_motion
        return integ

    def _initial_state(self):
        cfg, grid = self.cfg, self.grid
        p = grid.patch
        pinned = self.pins.owned_mask.reshape(-1)
        # the positions at t = 0 on the ghosted patch (moving pins start there, also on restart)
        self._start_g = self.rest_g
        if cfg.initial_scale != 1.0:
            from mpi4py import MPI
            own = self.rest_g[p.owned].reshape(-1, 3)
            centroid = self.comm.allreduce(own.sum(axis=0), op=MPI.SUM) / (grid.M * grid.N)
            self._start_g = centroid + cfg.initial_scale * (self.rest_g - centroid)
        if self.restart is not None:
            js, is_ = slice(p.ys, p.ye), slice(p.xs, p.xe)
            pos = self.restart.position[js, is_].reshape(-1, 3)
            vel = self.restart.velocity[js, is_].reshape(-1, 3)
        else:
            pos = self._start_g[p.owned].reshape(-1, 3)
            vel = np.tile(np.asarray(cfg.initial_velocity, float), (pos.shape[0], 1))
            vel[pinned] = 0.0                                       # section 5.1: V_0 = 0
        self.R.setArray(np.ascontiguousarray(pos).reshape(-1))
        self.V.setArray(np.ascontiguousarray(vel).reshape(-1))

    def _ts_restart(self, cfg, m):
        """-restart of a TS run: hand the integrator the stored steps it replays; say
        (one line) and return "no: <cause>" when the continuation cannot equal the
        uninterrupted run, else "yes" (the file's restart attribute)."""
        from .timestep.ts import restart_gap, restart_replay
        rs, p = self.restart, self.grid.patch
        js, is_ = slice(p.ys, p.ye), slice(p.xs, p.xe)
        self.integrator.history = [(R[js, is_].reshape(-1, 3), V[js, is_].reshape(-1, 3), t)
                                   for R, V, t in rs.history]
        cause = restart_replay(cfg)[1]
        if cause is None and len(rs.history) < m and (rs.step is None or rs.step - len(rs.history) != 0):
            cause = restart_gap(cfg, m)
        if cause is None and cfg.ts_adapt_type != "none" and (rs.status or "").startswith("completed"):
            cause = ("the stored run completed at its -t_final, its last step cut to land there (an uninterrupted "
                     "run to this -t_final steps across it: a difference up to about the tolerance)")
        if cause is None:
            return "yes"
        say(self.grid.rank, f"petscdeform: warning: -restart is not exact: {cause}", err=True)
        return f"no: {cause}"

    def _ts_recent(self, cfg):
        """-integrator ts whose restart replays m > 0 steps: the ring buffer (deque of m)
        of the accepted states before the current one that every frame writes to
        /restart_history (docs/ts.md "Restart"), seeded on an exact restart with the
        stored steps; None when a restart would not use it."""
        from collections import deque
        from .timestep.ts import restart_replay
        m, cause = restart_replay(cfg)
        if m == 0 or cause is not None:
            return None
        recent = deque(maxlen=m)
        rs = self.restart
        if rs is not None and self.restart_note == "yes" and rs.step is not None:
            k0 = rs.step - len(self.integrator.history)
            for i, (R, V, t) in enumerate(self.integrator.history):
                recent.append((R.copy(), V.copy(), t, k0 + i))
        return recent

    def _barrier(self, cfg, shape):
        """The contact barrier: d = -contact_distance (default half the smallest
        grid spacing), kappa = -contact_stiffness or chosen from the scene."""
        from .model.contact import Barrier
        h = min(shape.h1, shape.h2)
        d = cfg.contact_distance if cfg.contact_distance is not None else 0.5 * h
        if cfg.contact_stiffness:
            return Barrier(self.obstacle, d, cfg.contact_stiffness)
        c = cfg.mass / cfg.dt ** 2 + cfg.damping / (2.0 * cfg.dt)
        return Barrier.auto(self.obstacle, d, cfg.mass, cfg.gravity, c, eta=max(abs(e) for e in cfg.eta),
                            h_grid=h)

    def _self_contact(self, PETSc, cfg, shape):
        """The self-collision barrier: d = -self_collision_distance (default half the
        smallest grid spacing), kappa by the node-obstacle barrier's rule (in d^2)."""
        from .model import proximity
        from .model.contact import auto_stiffness
        from .model.selfcontact import SelfContact
        grid = self.grid
        h = min(shape.h1, shape.h2)
        d = cfg.self_collision_distance if cfg.self_collision_distance is not None else 0.5 * h
        c = cfg.mass / cfg.dt ** 2 + cfg.damping / (2.0 * cfg.dt)
        kappa = auto_stiffness(d, cfg.mass, cfg.gravity, c, eta=max(abs(e) for e in cfg.eta), h_grid=h)
        pinned = np.zeros(grid.M * grid.N, bool)
        for i, j in self.pin_nodes:
            pinned[j * grid.M + i] = True
        with self.timers["self_contact"]:
            return SelfContact(PETSc, grid, shape, d, proximity.squared_stiffness(kappa, d), pinned,
                               self.timers, auto=True)

    def _check_start(self):
        """Every node must start outside the obstacle with -contact barrier (collective)."""
        from mpi4py import MPI
        from .errors import InputError
        p = self.grid.patch
        X = self.R.getArray(readonly=True).reshape(-1, 3)
        m, n = np.meshgrid(np.arange(p.xs, p.xe), np.arange(p.ys, p.ye))
        ids = np.stack([m.reshape(-1), n.reshape(-1)], axis=1)
        try:
            self.barrier.check_start(X, ids)
            msg = None
        except InputError as exc:
            msg = str(exc)
        msgs = [x for x in self.comm.allgather(msg) if x]
        if msgs:
            raise InputError(msgs[0])

    def _reduced(self, query, R, ops):
        """The obstacle query's rank-local values at R, reduced over the ranks
        with the MPI operations `ops` ('min' or 'sum', one per value)."""
        from mpi4py import MPI
        with self.timers["collision"]:
            return tuple(self.comm.allreduce(v, op=MPI.MIN if op == "min" else MPI.SUM)
                         for v, op in zip(query(R), ops))

    def clearance(self, R):
        """(min h over every node, number of nodes with h < 0), collective."""
        return self._reduced(self.obstacle.closest, R, ("min", "sum"))

    def penetration(self, R):
        """(nodes inside the obstacle, deepest h), collective."""
        return self._reduced(self.obstacle.penetration, R, ("sum", "min"))

    # ---- the run -------------------------------------------------------
    def controller(self):
        cfg = self.cfg
        t_end = self.t_end
        if cfg.integrator == "ts":
            from .timestep.controller import TSController
            fixed = cfg.ts_adapt_type == "none"
            rs = self.restart
            if rs is None:
                return TSController(cfg.dt, t_end, cfg.ts_adapt_dt_min, fixed)
            k = rs.step if rs.step is not None else int(round(rs.t / cfg.dt))
            return TSController(cfg.dt, t_end, cfg.ts_adapt_dt_min, fixed, t0=rs.t, k0=k,
                                dt0=(rs.dt_next or rs.dt or cfg.dt) if not fixed else cfg.dt)
        if self.restart is not None:
            rs = self.restart
            k = rs.step if rs.step is not None else int(round(rs.t / cfg.dt))
            return StepController(cfg.dt, t_end, cfg.dt_min, cfg.adapt, cfg.adapt_contact,
                                  t0=rs.t, k0=k, dt0=rs.dt or cfg.dt)
        return StepController(cfg.dt, t_end, cfg.dt_min, cfg.adapt, cfg.adapt_contact)

    def _frame(self, t, dt, k):
        self.t_written = t
        scalars = {"dt": dt, "step": k}
        if self.cfg.integrator == "ts":   # the dt taken to reach t, and TSAdapt's next one (restart)
            taken = self.integrator.last_taken
            scalars = {"dt": taken if taken is not None else dt, "dt_next": dt, "step": k}
        if self.estimate is not None:       # -ts_error_estimate: the global error estimated at t
            scalars["error_estimate"] = self.estimate.value
        if self.obstacle is not None:
            lo, inside = self.clearance(self.R.getArray(readonly=True).reshape(-1, 3))
            scalars["min_clearance"] = lo
            scalars["nodes_inside"] = inside
        lists = None
        if self.self_contact is not None:
            scalars["min_self_distance"] = self.self_contact.min_distance(self.R)
            lists = {"self_contact/held": self.self_contact.held_keys()}     # for -restart
        recent = getattr(self, "recent", None)
        self.writer.write_frame(t, self.R, self.V, scalars, self._fields(), lists,
                                history=list(recent) if recent is not None else None)

    def _fields(self):
        """The frame's per-node scalars (-output_fields) in their da1 Vecs: stretch
        (the largest stretch of the node's up to four edges), energy_density
        (ElasticModel.energy_density) and clearance (the obstacle's exact h).
        A frame of a state on its way to blow-up holds inf/NaN there, silently."""
        with np.errstate(over="ignore", invalid="ignore"):
            return self._compute_fields(self.field_vecs)

    def _compute_fields(self, vecs):
        if "stretch" in vecs or "energy_density" in vecs:
            Rg = self.grid.ghosted(self.R)
            if "stretch" in vecs:
                # the largest stretch of the node's edges: the ones starting at the node
                # (along a1, a2) and the ones ending there (from the a1 and a2 neighbours)
                from .mesh.stencil import window
                l1, l2 = self.model.max_stretch(Rg, self.check.rest_lengths)     # over the patch
                o = self.grid.patch.owned
                st = np.maximum.reduce([l1[o], l2[o], window(l1, -1, 0, o), window(l2, 0, -1, o)])
                vecs["stretch"].setArray(st.reshape(-1))
            if "energy_density" in vecs:
                e = self.model.energy_density(Rg)[self.grid.patch.owned]
                vecs["energy_density"].setArray(np.ascontiguousarray(e).reshape(-1))
        if "clearance" in vecs:
            X = self.R.getArray(readonly=True).reshape(-1, 3)
            vecs["clearance"].setArray(np.asarray(self.obstacle.clearance(X), float).reshape(-1))
        return vecs

    def _end_attrs(self, stats):
        """-integrator ts: the steps rejected over the run (restarts add theirs)."""
        if self.cfg.integrator != "ts":
            return None
        before = 0
        if self.append and self.grid.rank == 0:
            import h5py
            with h5py.File(self.cfg.output, "r") as f:
                before = int(f.attrs.get("rejected_steps", 0))
        attrs = {"rejected_steps": before + stats.rejected_steps}
        if self.estimate is not None:
            attrs.update(self.estimate.attrs())
        return attrs

    def _sync(self, t, k):
        """-ts_error_estimate at an output time (the loop's Callbacks.sync)."""
        self.estimate.sync(t, k, self.R.getArray(readonly=True).reshape(-1, 3))

    def run(self, on_step=None):
        """Run the time loop.  on_step(k, t, dt, result), if given, is called after every
        step (and with result None before the first), outside the step's timers, in the
        'diagnostics' phase (runs/benchmarks/bending.py times a MatMult there)."""
        cfg, grid = self.cfg, self.grid
        ctl = self.controller()
        self.t_written = ctl.t
        cb = Callbacks(frame=self._frame, sync=self._sync if self.estimate is not None else None)
        if cfg.monitor:
            cb.monitor = Monitor(grid, self.model, self.check, self.V, cfg.mass, self.shape.h1 * self.shape.h2,
                                 self.integrator.name, self.clearance if self.obstacle is not None else None,
                                 self.R, estimate=self.estimate)
        if on_step is not None:
            monitor = cb.monitor
            cb.monitor = on_step if monitor is None else (lambda *a: (monitor(*a), on_step(*a)))
        if not cfg.quiet:
            cb.progress = Progress(grid.rank, ctl.t, ctl.t_end)
        loop = TimeLoop(grid, self.integrator, self.check, ctl, self.forces, self.R, self.V, self.timers,
                        cb, cfg.output_every, write_initial=not self.append, dt_min=cfg.dt_min,
                        recent=getattr(self, "recent", None))
        try:
            stats = loop.run()
        except RunFailed as exc:
            stats = exc.stats
            stats.output, stats.frames = cfg.output, self.writer.frames
            if self.estimate is not None:
                stats.error_estimate = self.estimate.value
            self.writer.finish(stats.status, self._end_attrs(stats))
            raise RunFailed(f"{stats.failure}. {self.writer.frames} frame(s) up to t = {self.t_written:.6g} "
                            f"are in {cfg.output} and stay readable", stats) from None
        stats.output, stats.frames = cfg.output, self.writer.frames
        note = ""
        if self.estimate is not None:
            stats.error_estimate = self.estimate.value
            note = self.estimate.closing()
        elif cfg.integrator == "ts" and cfg.ts_adapt_type == "basic":
            note = "global error not estimated (-ts_error_estimate)"
        status = "completed"
        if stats.inside_steps:          # never a plain success with the surface inside an obstacle
            k, t = stats.inside_first
            status = (f"completed with nodes inside the obstacle: {stats.inside_steps} step(s) ended with "
                      f"nodes inside, up to {stats.inside_max} node(s), first at step {k} (t = {t:.6g}), "
                      f"deepest h = {stats.inside_deepest:.4g} (per frame: /nodes_inside, /min_clearance; "
                      "-contact_strict makes this a failure)")
        stats.status = "ok" if status == "completed" else status
        self.writer.finish(status, self._end_attrs(stats))
        if not cfg.quiet:
            say(grid.rank, closing_line(stats, self.integrator.describe(), cfg.adapt or cfg.adapt_contact,
                                        self.writer.frames, cfg.output, note))
        if status != "completed":
            say(grid.rank, f"petscdeform: warning: {status}", err=True)
        return stats

    def destroy(self):
        """Drop this run's PETSc objects (in-process studies run many cases)."""
        import gc
        integ = getattr(self, "integrator", None)
        if integ is not None:
            integ.destroy()
        if getattr(self, "estimate", None) is not None:
            self.estimate.destroy()
        for v in getattr(self, "field_vecs", {}).values():
            v.destroy()
        for name in ("integrator", "estimate", "writer", "R", "V", "check", "grid", "obstacle", "forces", "field_vecs"):
            if hasattr(self, name):
                delattr(self, name)
        gc.collect()
