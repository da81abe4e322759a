"""Named phases of a run, each a PETSc log stage (so -log_view splits the time
the same way) and a wall-clock total that the program, the study tool and the
benchmarks read (RunStats.timers) instead of wrapping methods.

    timers = Timers(PETSc, ("assembly", "solve", "step"))
    with timers["solve"]:
        ...
    timers.seconds()   # {'assembly': s, 'solve': s, ...}, timers.counts() likewise
    timers['solve'].history   # the duration of each interval
"""
import time


class Phase:
    """One phase: push()/pop() (or `with`) time it and push its PETSc stage.
    Nested use of the same phase counts the outermost interval only."""

    def __init__(self, PETSc, name):
        self.name = name
        self.stage = PETSc.Log.Stage(name) if PETSc is not None else None
        self.seconds = 0.0
        self.count = 0
        self.history = []           # the duration of each interval (benchmarks take medians)
        self.cpu_history = []       # this process's CPU time in each interval (less load-sensitive)
        self._depth = 0
        self._start = 0.0

    def push(self):
        if self._depth == 0:
            self._start = time.perf_counter()
            self._cpu = time.process_time()
        self._depth += 1
        if self.stage is not None:
            self.stage.push()

    def pop(self):
        if self.stage is not None:
            self.stage.pop()
        self._depth -= 1
        if self._depth == 0:
            dt = time.perf_counter() - self._start
            self.seconds += dt
            self.count += 1
            self.history.append(dt)
            self.cpu_history.append(time.process_time() - self._cpu)

    def __enter__(self):
        self.push()
        return self

    def __exit__(self, *exc):
        self.pop()
        return False


class Timers(dict):
    """{name: Phase}; a phase asked for by name is made on first use."""

    def __init__(self, PETSc, names=()):
        super().__init__()
        self.PETSc = PETSc
        for n in names:
            self[n]

    def __missing__(self, name):
        phase = self[name] = Phase(self.PETSc, name)
        return phase

    def seconds(self):
        return {k: p.seconds for k, p in self.items()}

    def counts(self):
        return {k: p.count for k, p in self.items()}

    def reset(self):
        for p in self.values():
            p.seconds, p.count, p.history, p.cpu_history = 0.0, 0, [], []


# The parts of the semi-implicit step as PETSc log events (-log_view lists them under
# the phase they ran in; runs/benchmarks/bench_1m.py reads them): a finer split than
# the phases, at no cost when logging is off.
EVENTS = {
    "pdForces": "the external force F_t",
    "pdAsmStencil": "K(R_t)'s stencil values over the owned block (7 planes; alpha and its scaling from the step check's pass when it left them, else the metric and alpha too)",
    "pdAsmWrite": "the stencil written into A_t's CSR value arrays, the pins, MatAssembly",
    "pdRHS": "eq. 24's right-hand side and the R_t + dt V_t prediction",
    "pdSolveIO": "LinearSolver.solve's copies to and from the Vecs (solve_planar has none)",
    "pdSolveJacobi3": "Richardson + Jacobi on the three coordinates at once (LinearSolver._solve_jacobi3)",
    "pdUpdate": "the pins' exact targets and V = (R_new - R_t)/dt",
    "pdCheck": "the step check: the trial state's ghost exchange, its metric with the stretch maxima (and, semi-implicit, the next assembly's scaled alpha), finiteness, reduction",
    "pdStateCopy": "the accepted state placed under the loop's Vecs (semi-implicit) or copied into them",
}


class _NoEvent:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False


def event(PETSc, name):
    """The PETSc log event `name` (one of EVENTS), a context manager; a no-op without PETSc."""
    return PETSc.Log.Event(name) if PETSc is not None else _NoEvent()
