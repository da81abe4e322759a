"""The potential minimiser (timestep/potential.py) on a small analytic potential:
a step that the trust radius or the step limit cuts short is no evidence of
convergence (found on the 32 x 17 self-colliding sphere: a radius carried over from
a hard step made the next steps stop after one tiny iterate, "converged")."""
import math

import numpy as np
import pytest

from petscdeform import _petsc
from petscdeform.timestep.potential import Minimizer

PETSc = _petsc.init([])

N = 8
A = np.linspace(1.0, 3.0, N)            # Phi(x) = sum a x^2/2 + x^4/4 - b x
B = np.linspace(2.0, 5.0, N)


def _problem():
    x = PETSc.Vec().createSeq(N)
    H = PETSc.Mat().createAIJ([N, N], nnz=1, comm=PETSc.COMM_SELF)
    H.setUp()

    def residual(xv, g):
        a = xv.getArray(readonly=True)
        g.setArray(A * a + a ** 3 - B)

    def assemble(xv):
        a = xv.getArray(readonly=True)
        for i, v in enumerate(A + 3.0 * a ** 2):      # 8 entries: a test, not a hot path
            H.setValue(i, i, v)
        H.assemble()

    def potential(xv):
        a = xv.getArray(readonly=True)
        return float(np.sum(0.5 * A * a ** 2 + 0.25 * a ** 4 - B * a))

    return x, H, residual, assemble, potential


def _grad_norm(x):
    a = x.getArray(readonly=True)
    return float(np.linalg.norm(A * a + a ** 3 - B))


@pytest.mark.parametrize("method,ksp_type", [("trust", "stcg"), ("trust", "gmres"),
                                             ("linesearch", "gmres")])
def test_a_cut_short_step_is_not_convergence(method, ksp_type):
    x, H, residual, assemble, potential = _problem()
    x.set(1.0)                           # |x| ~ 3: a radius of 1e-13 is below stol |x|
    g0 = _grad_norm(x)
    ksp = PETSc.KSP().create(comm=PETSc.COMM_SELF)
    ksp.setOperators(H)
    ksp.setType(ksp_type)
    ksp.getPC().setType("jacobi")
    ksp.setTolerances(rtol=1e-12)
    limit = {"t": 1e-11}

    def max_step(xv, p):                 # a step limit that binds hard once, as a CCD cut
        t, limit["t"] = limit["t"], 1.0
        return t

    mz = Minimizer(PETSc, H, ksp, residual, assemble, potential,
                   max_step=None if ksp_type == "stcg" else max_step,
                   method=method, rtol=1e-9, stol=1e-10)
    if ksp_type == "stcg":
        mz.delta = 1e-13                 # the radius a hard previous step left behind
    assert mz.solve(x), mz.reason
    assert mz.reason.startswith("CONVERGED_FNORM"), mz.reason
    assert _grad_norm(x) <= 1e-8 * g0
    assert mz.its > 1 and math.isfinite(potential(x))
    ksp.destroy()
    H.destroy()
    x.destroy()
