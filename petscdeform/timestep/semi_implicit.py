"""Time integration (MODEL.md section 5, paper eqs. 19-25).

SemiImplicit is the paper's scheme: alpha and beta are lagged at R_t, so each
step is one scalar linear solve A_t R_{t+dt} = G_t shared by x, y and z.
"""
import numpy as np

from ..solvers.assembly import StiffnessAssembler
from ..solvers.linear import LinearSolver


class SemiImplicit:
    name = "semi-implicit"

    def __init__(self, PETSc, grid, model, pins, cfg):
        self.grid = grid
        self.pins = pins
        self.mu = cfg.mass
        self.gamma = cfg.damping
        self.assembler = StiffnessAssembler(PETSc, grid, model, pins, cfg.constraint_method,
                                            self.coefficient(cfg.dt))
        self.solver = LinearSolver(PETSc, grid, self.assembler.A, cfg)
        self.linear_iterations = 0
        self.newton_iterations = 0
        self.stages = {k: PETSc.Log.Stage(k) for k in ("assembly", "solve")}

    def coefficient(self, dt):
        """c = mu/dt^2 + gamma/(2 dt): the diagonal added to K in eq. 23."""
        return self.mu / dt ** 2 + self.gamma / (2.0 * dt)

    def step(self, Rg, R, V, F, dt):
        """One step from (R_t, V_t).  Rg is R_t on the ghosted patch, R, V, F the
        owned (n_own, 3) arrays.  Returns (R_{t+dt}, V_{t+dt})."""
        c = self.coefficient(dt)
        self.assembler.c = c
        self.stages["assembly"].push()
        try:
            corr = self.assembler.assemble(Rg)                              # eq. 23
            G = F + c * R + (self.mu / dt - 0.5 * self.gamma) * V            # eq. 24
            if corr is not None:
                G -= corr
            pinned = self.pins.owned_mask.reshape(-1)
            G[pinned] = c * R[pinned]                                        # section 5.1
        finally:
            self.stages["assembly"].pop()
        self.stages["solve"].push()
        try:
            # start iterative solvers from the constant-velocity prediction
            Rn = self.solver.solve(G, guess=R + dt * V)                      # eq. 22
        finally:
            self.stages["solve"].pop()
        Rn[pinned] = R[pinned]       # the pin rows give R_t to roundoff; keep it exact
        self.linear_iterations = sum(self.solver.iterations)
        Vn = (Rn - R) / dt                                                   # eq. 25
        return Rn, Vn

    @property
    def iterations(self):
        """Linear iterations of the last step's x, y, z solves."""
        return self.solver.iterations

    def describe(self):
        return self.solver.describe()
