"""What a run prints: -monitor's per-step line, the progress line (at most
every 2 s, rank 0) and the closing line.  Callbacks of the time loop."""
import math
import sys
import time

import numpy as np


def say(rank, text, err=False):
    if rank == 0:
        stream = sys.stderr if err else sys.stdout
        stream.write(text + "\n")
        stream.flush()


class Monitor:
    """-monitor: the largest edge stretch, the kinetic energy 1/2 mu h1 h2 sum |V|^2,
    the elastic energy, the iterations, and with an obstacle the closest approach."""

    def __init__(self, grid, model, check, V, mass, area, integrator_name, clearance=None, R=None, estimate=None):
        self.grid, self.model, self.check = grid, model, check
        self.V, self.R = V, R
        self.mass, self.area = mass, area
        self.implicit = integrator_name != "semi-implicit"
        self.clearance = clearance
        self.estimate = estimate        # -ts_error_estimate: shown at the steps it is computed
        self.comm = grid.comm.tompi4py()

    def energies(self, Rg):
        from mpi4py import MPI
        o = self.grid.patch.owned
        V = self.V.getArray(readonly=True).reshape(-1, 3)
        kin = 0.5 * self.mass * self.area * float(np.sum(V * V))
        el = self.area * float(self.model.energy_density(Rg)[o].sum())
        kin, el = self.comm.allreduce(np.array([kin, el]), op=MPI.SUM)
        return float(kin), float(el)

    def __call__(self, k, t, dt, result):
        Rg = self.grid.ghosted(self.R)
        st, _ = self.check.stretch(Rg)
        ke, ee = self.energies(Rg)
        line = f"step {k} t={t:.6g} dt={dt:g} stretch_max={st:.6g} E_kin={ke:.6g} E_el={ee:.6g}"
        if result is not None:
            its = ",".join(str(i) for i in result.solves)
            line += f" linear_its={its or result.linear_its}"
            if self.implicit:
                line += f" newton_its={result.newton_its}"
        if self.clearance is not None:
            lo, inside = self.clearance(self.R.getArray(readonly=True).reshape(-1, 3))
            line += f" min_clearance={lo:.6g} nodes_inside={inside}"
        if self.estimate is not None and self.estimate.k == k and result is not None:
            line += f" error_estimate={self.estimate.value:.3g}"
        say(self.grid.rank, line)


class Progress:
    """The progress line: step/total, t, dt, linear iterations, reductions, ETA."""

    def __init__(self, rank, t0, t_end, every=2.0):
        self.rank, self.t0, self.t_end, self.every = rank, t0, t_end, every
        self.start = self.last = time.monotonic()

    def __call__(self, k, t, dt, result, stats):
        now = time.monotonic()
        if now - self.last < self.every:
            return
        rate = (t - self.t0) / (now - self.start)
        eta = (self.t_end - t) / rate if rate > 0 else math.inf
        say(self.rank, f"[petscdeform] step {k} t={t:.4g}/{self.t_end:.4g} dt={dt:g} "
                       f"linear_its={result.linear_its} reductions={stats.reductions} ETA {eta:.0f} s")
        self.last = now


def closing_line(stats, describe, adaptive, frames, output, note=""):
    red = f", {stats.reductions} dt reduction(s)" if adaptive else ""
    if stats.floor_steps:
        red += f", {stats.floor_steps} step(s) at -dt_min beyond -adapt_max_change"
    newton = f", {stats.newton_its} Newton" if stats.newton_its else ""
    if "ts-" in describe:
        red = f", {stats.rejected_steps} rejected step(s)"
    return (f"[petscdeform] done: {stats.steps} steps to t={stats.t:.6g} in {stats.wall_total:.3g} s "
            f"({describe}{newton}, {stats.linear_its} linear iterations{red}); {frames} frames in {output}"
            + (f"; {note}" if note else ""))
