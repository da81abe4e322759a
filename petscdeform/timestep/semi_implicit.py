"""The paper's semi-implicit step (eqs. 22-25, docs/model.md section 5).

alpha and beta are lagged at R_t, so each step is one scalar linear solve
A_t R_{t+dt} = G_t shared by x, y and z: one assembly, one preconditioner set-up
(or factorisation), three solves.
"""
import numpy as np

from ..errors import SolveFailure
from ..solvers.assembly import StiffnessAssembler
from ..solvers.linear import LinearSolver
from ..timing import Timers, event
from .base import Integrator, StepResult, step_coefficient


class SemiImplicit(Integrator):
    name = "semi-implicit"
    holds_ghosted = False      # Rg is read during step() only (the metric cache: StepCheck)
    reads_check_metric = True  # the assembly's alpha at R_t: the check's metric of it
    results_placeable = True   # _results: never the pair the inputs lie in

    def __init__(self, PETSc, grid, model, pins, cfg, timers=None):
        self.grid = grid
        self.pins = pins
        self.mu = cfg.mass
        self.gamma = cfg.damping
        self.assembler = StiffnessAssembler(PETSc, grid, model, pins, cfg.constraint_method,
                                            step_coefficient(self.mu, self.gamma, cfg.dt))
        self.solver = LinearSolver(PETSc, grid, self.assembler.A, cfg,
                                   pinned_rows=self.assembler.pinned_rows())
        self.solver.diagonal = self.assembler.diagonal      # Jacobi's diagonal without MatGetDiagonal
        self.solver.blocks = self.assembler.split_blocks    # A_t X in one read of A_t on more ranks
        self.timers = timers if timers is not None else Timers(PETSc)
        self.pinned = pins.owned_mask.reshape(-1)
        self.pin_index = np.flatnonzero(self.pinned)
        self._ev_rhs, self._ev_update = event(PETSc, "pdRHS"), event(PETSc, "pdUpdate")

    def step(self, Rg, R, V, F, dt, t=None):
        c = step_coefficient(self.mu, self.gamma, dt)
        self.assembler.c = c
        P, Pg = self.pin_targets(R, Rg, t)          # where the pins are at t + dt
        B, X = self._planes(len(R))
        pins = self.pin_index
        guess = self.solver.uses_guess
        with self.timers["assembly"]:
            corr = self.assembler.assemble(Rg, Pg)                          # eq. 23
            with self._ev_rhs:
                self._rhs(R, V, F, c, dt, corr, P, B, X if guess else None)
        with self.timers["solve"]:
            try:
                self.solver.solve_planar(B, X, guess=guess)                 # eq. 22
            except SolveFailure as exc:
                exc.linear_its = sum(self.solver.iterations)
                raise
        with self._ev_update:
            Rn, Vn = self._results(R.shape, R)
            for a in range(0, len(R), self.CHUNK):      # chunk by chunk, as _rhs
                b = min(a + self.CHUNK, len(R))
                r, v = Rn[a:b], Vn[a:b]
                for k in range(3):  # column by column: numpy's (3, n) -> (n, 3) copy is 3x slower
                    r[:, k] = X[k, a:b]
                np.subtract(r, R[a:b], out=v)                                # eq. 25
                v /= dt
            if len(pins):           # the pin rows give their targets to roundoff; keep them exact
                Rn[pins] = P[pins]
                Vn[pins] = (P[pins] - R[pins]) / dt
        its = list(self.solver.iterations)
        return StepResult(Rn, Vn, linear_its=sum(its), solves=its)

    # nodes per chunk of _rhs: its two (CHUNK, 3) buffers stay in cache (whole-array
    # passes went through memory at each of the eight operations: 1.7x slower at 1M nodes;
    # 16384 rather than 8192: half the numpy calls, 5% faster on a 2-rank run's 525k nodes)
    CHUNK = 16384

    def _rhs(self, R, V, F, c, dt, corr, P, B, X):
        """Eq. 24, G = F + c R + (mu/dt - gamma/2) V (minus the pins' correction), into the
        solver's (3, n) planes B, the pin rows c P (section 5.1); with X, the
        constant-velocity prediction R + dt V that starts an iterative solve, into X.
        Chunk by chunk of CHUNK nodes: the (n, 3) arrays are read once and the planes
        written once, the same operations in the same order as on the whole arrays."""
        n = len(R)
        bufs = getattr(self, "_chunk_bufs", None)
        if bufs is None:
            bufs = self._chunk_bufs = (np.empty((self.CHUNK, 3)), np.empty((self.CHUNK, 3)))
        s = self.mu / dt - 0.5 * self.gamma
        for a in range(0, n, self.CHUNK):
            b = min(a + self.CHUNK, n)
            g, t = bufs[0][:b - a], bufs[1][:b - a]
            np.multiply(V[a:b], s, out=g)
            g += F[a:b]
            g += np.multiply(R[a:b], c, out=t)
            if corr is not None:
                g -= corr[a:b]
            B[:, a:b] = g.T
            if X is not None:
                np.multiply(V[a:b], dt, out=g)
                g += R[a:b]
                X[:, a:b] = g.T
        pins = self.pin_index
        if len(pins):
            B[:, pins] = (c * P[pins]).T

    def _planes(self, n):
        """The right-hand sides' and solutions' (3, n) planes (the solver's layout:
        LinearSolver.planes)."""
        p = getattr(self, "_plane_bufs", None)
        if p is None or p[0].shape != (3, n):
            p = self._plane_bufs = self.solver.planes(n)
        return p

    def _results(self, shape, R=None):
        """The (R, V) arrays of this step's StepResult: two pairs, so that no step
        allocates (and page-faults) new full-size arrays.  The pair whose R array holds
        the input R (the loop places each accepted result under its state Vecs,
        results_placeable, so the next step's input lies in it) is never written: the
        step writes the other one, which a rejected attempt and its retry share; an
        input in neither pair takes them in turn (a result stays valid until the step
        after the next: a caller may compare two consecutive steps' results)."""
        bufs = getattr(self, "_result_bufs", None)
        if bufs is None or bufs[0][0].shape != shape:
            bufs = self._result_bufs = [(np.empty(shape), np.empty(shape)) for _ in range(2)]
            self._turn = 0
        held = [R is not None and np.shares_memory(R, b[0]) for b in bufs]
        self._turn = held.index(True) ^ 1 if any(held) else self._turn ^ 1
        return bufs[self._turn]

    def describe(self):
        return self.solver.describe()

    def petsc_objects(self):
        return (self.solver.ksp, self.assembler.A)
