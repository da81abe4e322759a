"""What a time integrator is to the loop (docs/model.md section 5).

An integrator advances the owned state one step:

    result = integrator.step(Rg, R, V, F, dt, t)

from R_t (`R`, owned (n, 3); `Rg` the same on the ghosted patch), V_t and the
external force density F_t (owned, (n, 3)) to the time t (= t_n + dt; moving
pins, `pin_motion`, are at their positions of time t), and returns a StepResult with
R_{t+dt}, V_{t+dt} and the work it did.  A step that cannot be taken raises
SolveFailure (errors.py) whose `linear_its`/`newton_its` count the work spent
on it.  `name` is the -integrator value, `describe()` the solver in one line
(the file's `solver` attribute), `destroy()` frees its PETSc objects.
The loop never looks inside an integrator beyond this.
"""
from dataclasses import dataclass, field
from typing import List, Optional

import numpy as np


@dataclass
class StepResult:
    R: np.ndarray                  # R_{t+dt}, owned (n, 3)
    V: np.ndarray                  # V_{t+dt}
    linear_its: int = 0            # Krylov iterations of the step
    newton_its: int = 0            # nonlinear iterations (0 for a linear step)
    solves: List[int] = field(default_factory=list)   # linear iterations per solve (-monitor)
    # an integrator that chooses its own step (chooses_dt, -integrator ts): the dt it
    # took, the time it reached and the dt it proposes for the next step
    dt: Optional[float] = None
    t: Optional[float] = None
    dt_next: Optional[float] = None
    # the largest edge stretch of R over this rank's owned nodes, where the step computed
    # it on its way (the implicit step's last residual: ImplicitSystem.track_stretch); the
    # step check then takes it instead of a pass of its own.  None: the check computes it
    stretch: Optional[float] = None


def step_coefficient(mu, gamma, dt):
    """c = mu/dt^2 + gamma/(2 dt): the diagonal added to K in eq. 23."""
    return mu / dt ** 2 + gamma / (2.0 * dt)


class Integrator:
    name = "integrator"

    pin_motion = None              # model.constraints.PinMotion, or None: pins stay at R_t
    # True for an integrator whose step() takes the dt it chooses (at most the dt it is
    # given, from t0 = the loop's time) and reports it in StepResult.dt; undo() then
    # takes an accepted step back when the loop's check rejects it
    chooses_dt = False
    # False for an integrator that keeps no reference to (nor cache keyed on) the ghosted
    # R_t it is given beyond its step: the loop then lets the step check reuse two arrays
    # for the trial states' ghosted copies (StepCheck.evaluate's keep)
    holds_ghosted = True
    # True for an integrator whose next step reads the metric of the state the step check
    # accepted (the semi-implicit assembly's alpha at R_t: ElasticModel.metric's cache);
    # the check of any other computes the largest stretch alone (Operators.edge_top)
    reads_check_metric = False
    # True for an integrator whose StepResult arrays the loop may place under its state
    # Vecs instead of copying them (Vec.placeArray): its step never writes into the
    # arrays its R and V inputs lie in, and each result's arrays stay unchanged until a
    # step is given other inputs (semi-implicit: two pairs of result arrays, the one
    # that does not hold the input written)
    results_placeable = False

    def step(self, Rg, R, V, F, dt, t=None):
        raise NotImplementedError

    def pin_targets(self, R, Rg, t):
        """(owned, ghosted) positions the pinned nodes take at the end of the step:
        R_t's (R, Rg) for fixed pins, the PinMotion's at time t for moving ones."""
        if self.pin_motion is None or t is None:
            return R, Rg
        g = self.pin_motion.ghosted(t)
        return g[self.pin_motion.owned].reshape(-1, 3), g

    def describe(self):
        raise NotImplementedError

    def destroy(self):
        """Drop the PETSc objects (in-process studies run many cases).  Solver
        objects go first and explicitly: left to the garbage collector, a
        SuperLU_DIST factor can be freed after the communicator it borrowed
        (heap corruption at the next DMDestroy on 2 ranks, PETSc 3.18)."""
        for obj in self.petsc_objects():
            if obj is not None:
                obj.destroy()

    def petsc_objects(self):
        return ()
