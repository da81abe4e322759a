"""The paper's semi-implicit step (eqs. 22-25, docs/model.md section 5).

alpha and beta are lagged at R_t, so each step is one scalar linear solve
A_t R_{t+dt} = G_t shared by x, y and z: one assembly, one preconditioner set-up
(or factorisation), three solves.
"""
import numpy as np

from ..errors import SolveFailure
from ..solvers.assembly import StiffnessAssembler
from ..solvers.linear import LinearSolver
from ..timing import Timers
from .base import Integrator, StepResult, step_coefficient


class SemiImplicit(Integrator):
    name = "semi-implicit"

    def __init__(self, PETSc, grid, model, pins, cfg, timers=None):
        self.grid = grid
        self.pins = pins
        self.mu = cfg.mass
        self.gamma = cfg.damping
        self.assembler = StiffnessAssembler(PETSc, grid, model, pins, cfg.constraint_method,
                                            step_coefficient(self.mu, self.gamma, cfg.dt))
        self.solver = LinearSolver(PETSc, grid, self.assembler.A, cfg,
                                   pinned_rows=self.assembler.pinned_rows())
        self.timers = timers if timers is not None else Timers(PETSc)
        self.pinned = pins.owned_mask.reshape(-1)

    def step(self, Rg, R, V, F, dt, t=None):
        c = step_coefficient(self.mu, self.gamma, dt)
        self.assembler.c = c
        P, Pg = self.pin_targets(R, Rg, t)          # where the pins are at t + dt
        with self.timers["assembly"]:
            corr = self.assembler.assemble(Rg, Pg)                          # eq. 23
            # eq. 24, G = F + c R + (mu/dt - gamma/2) V, in place (no full-size temporaries)
            G = np.multiply(V, self.mu / dt - 0.5 * self.gamma)
            G += F
            tmp = np.multiply(R, c, out=self._buffer(R))
            G += tmp
            if corr is not None:
                G -= corr
            G[self.pinned] = c * P[self.pinned]                              # section 5.1
            guess = None
            if self.solver.uses_guess:
                # start iterative solvers from the constant-velocity prediction R + dt V
                guess = np.multiply(V, dt, out=tmp)
                guess += R
        with self.timers["solve"]:
            try:
                Rn = self.solver.solve(G, guess=guess)                       # eq. 22
            except SolveFailure as exc:
                exc.linear_its = sum(self.solver.iterations)
                raise
        Rn[self.pinned] = P[self.pinned]   # the pin rows give their targets to roundoff; keep them exact
        Vn = np.subtract(Rn, R, out=G)                                       # eq. 25
        Vn /= dt
        its = list(self.solver.iterations)
        return StepResult(Rn, Vn, linear_its=sum(its), solves=its)

    def _buffer(self, like):
        b = getattr(self, "_buf", None)
        if b is None or b.shape != like.shape:
            b = self._buf = np.empty_like(like)
        return b

    def describe(self):
        return self.solver.describe()

    def petsc_objects(self):
        return (self.solver.ksp, self.assembler.A)
