"""Self-collision (-self_collision, docs/selfcontact.md), serial suite."""
import numpy as np
import pytest

from conftest import PETSc
from test_contact_integration import built, vec, gradient

# a 9 x 5 sheet in the xz plane, h = 0.125 x 0.25 -> d = 0.0625 by default
FOLD = ["-da_grid_x", "9", "-da_grid_y", "5", "-sheet_size", "1,1", "-sheet_plane", "xz", "-mass", "0.5",
        "-eta", "3", "-damping", "0.2", "-dt", "0.02", "-integrator", "implicit", "-self_collision",
        "-gravity", "0,0,0"]


def folded(sim, gap):
    """The sheet folded in the middle (x = 0.5) so that its right half lies `gap`
    above its left half, a little skewed so that every pair type occurs."""
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    x = R.copy()
    right = R[:, 0] > 0.5 + 1e-9
    x[right, 0] = 1.0 - R[right, 0] + 0.03 * R[right, 2]
    x[right, 1] = gap
    mid = np.isclose(R[:, 0], 0.5)
    x[mid, 1] = 0.5 * gap
    return x


def prepared(sim, x):
    R = sim.R.getArray(readonly=True).reshape(-1, 3).copy()
    V = np.zeros_like(R)
    F = np.zeros_like(R)
    integ = sim.integrator
    integ.prepare(R, V, F, sim.cfg.dt)
    sc = sim.self_contact
    sc.begin_step(vec(sim, x), 0.0)
    return integ, sc


@pytest.mark.parametrize("project", [False, True])
def test_gradient_and_hessian(tmp_path, project):
    rng = np.random.default_rng(3)
    with built(FOLD, tmp_path / "f.h5") as sim:
        sc = sim.self_contact
        d = sc.d
        x = folded(sim, 0.6 * d) + 0.002 * rng.uniform(-1, 1, (45, 3))
        integ, sc = prepared(sim, x)
        sc.project = project
        e = sc.energy(vec(sim, x))
        assert e > 0 and np.isfinite(e)
        assert sc.pairs_last[0] > 5 and sc.pairs_last[1] > 5, sc.pairs_last
        phi = lambda y: integ.potential(vec(sim, y))            # noqa: E731
        g = gradient(sim, x)
        eps = 1e-7
        fd = np.zeros_like(x)
        for i in range(x.shape[0]):
            for a in range(3):
                xp, xm = x.copy(), x.copy()
                xp[i, a] += eps
                xm[i, a] -= eps
                fd[i, a] = (phi(xp) - phi(xm)) / (2 * eps)
        err = np.abs(fd - g).max() / np.abs(g).max()
        assert err < 1e-6, err
        mz = integ.minimizer
        mz.assemble(vec(sim, x))
        v = rng.normal(size=x.shape)
        Hv = sim.R.duplicate()
        mz.H.mult(vec(sim, v), Hv)
        Hv = Hv.getArray(readonly=True).reshape(-1, 3)
        h = 1e-6 / np.abs(v).max()
        fdH = (gradient(sim, x + h * v) - gradient(sim, x - h * v)) / (2 * h)
        errH = np.abs(fdH - Hv).max() / np.abs(Hv).max()
        print("grad err", err, "hess err", errH)
        if not project:
            assert errH < 1e-5, errH
