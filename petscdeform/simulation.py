"""The simulation loop: Scene -> state -> integrator -> writer (one-way)."""
import math
import sys
import time

import numpy as np

from .assembly import PinSet
from .elastic import ElasticModel, Operators
from .grid import Grid
from .integrators import SemiImplicit
from .output import Writer
from .restshape import make_rest_shape
from .solver import SolveFailure


class RunFailed(Exception):
    pass


class Simulation:
    def __init__(self, PETSc, cfg, attrs):
        self.PETSc = PETSc
        self.cfg = cfg
        stage = PETSc.Log.Stage("setup")
        stage.push()
        M, N = cfg.grid
        # the rest shape decides periodicity; the DMDA may refine the grid (-da_refine)
        probe = make_rest_shape(cfg, M, N)
        self.grid = grid = Grid(PETSc, M, N, cfg.stencil_width, probe.periodic)
        self.shape = shape = make_rest_shape(cfg, grid.M, grid.N)
        p = grid.patch
        self.ops = Operators(p, grid.M, grid.N, shape.periodic, shape.h1, shape.h2)
        rest_g = shape.positions(p.global_m(), p.global_n())
        self.rest_g = rest_g
        self.model = ElasticModel(self.ops, rest_g, cfg.eta, cfg.xi, cfg.beta)
        self.rest_lengths = self.model.rest_lengths(rest_g)
        self.pins = PinSet(p, cfg.pins, grid.M, grid.N)
        self.integrator = SemiImplicit(PETSc, grid, self.model, self.pins, cfg)
        self.R = grid.da.createGlobalVec()
        self.R.setName("position")
        self.V = grid.da.createGlobalVec()
        self.V.setName("velocity")
        self._initial_state()
        self.area = shape.h1 * shape.h2
        attrs = dict(attrs)
        attrs["solver"] = self.integrator.describe()
        attrs["grid"] = np.array([grid.M, grid.N])
        attrs["h"] = np.array([shape.h1, shape.h2])
        attrs["stencil_width"] = grid.width
        attrs["pins"] = np.array(cfg.pins, dtype=np.int64).reshape(-1, 2)
        self.writer = Writer(PETSc, grid, cfg.output, attrs, shape.periodic)
        stage.pop()
        # 'step' holds what is not assembly or solve (ghost exchange, state update);
        # 'diagnostics' is -monitor's cost
        self.stages = {k: PETSc.Log.Stage(k) for k in ("step", "output", "diagnostics")}
        self.comm = grid.comm.tompi4py()

    def _initial_state(self):
        cfg, grid = self.cfg, self.grid
        rest = self.rest_g[grid.patch.owned].reshape(-1, 3)
        if cfg.initial_scale != 1.0:
            from mpi4py import MPI
            comm = grid.comm.tompi4py()
            centroid = comm.allreduce(rest.sum(axis=0), op=MPI.SUM) / (grid.M * grid.N)
            rest = centroid + cfg.initial_scale * (rest - centroid)
        pinned = self.pins.owned_mask.reshape(-1)
        vel = np.tile(np.asarray(cfg.initial_velocity, float), (rest.shape[0], 1))
        vel[pinned] = 0.0                                           # section 5.1: V_0 = 0
        self.R.setArray(rest.reshape(-1))
        self.V.setArray(vel.reshape(-1))
        self.force = np.tile(cfg.mass * np.asarray(cfg.gravity, float), (rest.shape[0], 1))
        self.force[pinned] = 0.0                                    # section 5.1: F = 0

    # ---- diagnostics --------------------------------------------------
    def diagnostics(self, Rg):
        from mpi4py import MPI
        o = self.grid.patch.owned
        s1, s2 = self.model.max_stretch(Rg, self.rest_lengths)
        stretch = max(float(s1[o].max(initial=0.0)), float(s2[o].max(initial=0.0)))
        V = self.V.getArray(readonly=True).reshape(-1, 3)
        kin = 0.5 * self.cfg.mass * self.area * float(np.sum(V * V))
        el = self.area * float(self.model.energy_density(Rg)[o].sum())
        stretch = self.comm.allreduce(stretch, op=MPI.MAX)
        kin, el = self.comm.allreduce(np.array([kin, el]), op=MPI.SUM)
        return stretch, kin, el

    def say(self, text, err=False):
        if self.grid.rank == 0:
            stream = sys.stderr if err else sys.stdout
            stream.write(text + "\n")
            stream.flush()

    # ---- the loop -----------------------------------------------------
    def run(self):
        cfg, grid = self.cfg, self.grid
        dt, steps = cfg.dt, cfg.steps
        t = 0.0
        self._write(t)
        if cfg.monitor:
            st, ke, ee = self.diagnostics(grid.ghosted(self.R))
            self.say(f"step 0 t={t:.6g} stretch_max={st:.6g} E_kin={ke:.6g} E_el={ee:.6g}")
        start = last_report = time.monotonic()
        lin_total = 0
        for k in range(1, steps + 1):
            self.stages["step"].push()
            try:
                Rg = grid.ghosted(self.R)
                R = self.R.getArray(readonly=True).reshape(-1, 3)
                V = self.V.getArray(readonly=True).reshape(-1, 3)
                Rn, Vn = self.integrator.step(Rg, R, V, self.force, dt)
            except SolveFailure as exc:
                self.stages["step"].pop()
                reason = f"step {k} (t = {t + dt:.6g}, dt = {dt:g}): {exc}"
                self.writer.finish(f"failed: {reason}")
                raise RunFailed(f"{reason}. {self.writer.frames} frame(s) up to t = {self.t_written:.6g} "
                                f"are in {cfg.output} and stay readable") from None
            self.R.setArray(Rn.reshape(-1))
            self.V.setArray(Vn.reshape(-1))
            self.stages["step"].pop()
            t = k * dt
            lin = self.integrator.linear_iterations
            lin_total += lin
            if k % cfg.output_every == 0 or k == steps:
                self._write(t)
            if cfg.monitor:
                self.stages["diagnostics"].push()
                st, ke, ee = self.diagnostics(grid.ghosted(self.R))
                self.stages["diagnostics"].pop()
                its = ",".join(str(i) for i in self.integrator.solver.iterations)
                self.say(f"step {k} t={t:.6g} stretch_max={st:.6g} E_kin={ke:.6g} E_el={ee:.6g} "
                         f"linear_its={its}")
            now = time.monotonic()
            if not cfg.quiet and now - last_report >= 2.0 and k < steps:
                rate = k / (now - start)
                eta = (steps - k) / rate if rate > 0 else math.inf
                self.say(f"[petscdeform] step {k}/{steps} t={t:.4g} dt={dt:g} linear_its={lin} "
                         f"{rate:.3g} steps/s ETA {eta:.0f} s")
                last_report = now
        wall = time.monotonic() - start
        self.writer.finish("completed")
        if not cfg.quiet:
            self.say(f"[petscdeform] done: {steps} steps to t={t:.6g} in {wall:.3g} s "
                     f"({self.integrator.describe()}, {lin_total} linear iterations); "
                     f"{self.writer.frames} frames in {cfg.output}")
        return wall

    def _write(self, t):
        self.t_written = t
        self.stages["output"].push()
        self.writer.write_frame(t, self.R, self.V)
        self.stages["output"].pop()
