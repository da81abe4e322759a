"""A stiff case's converged reference by scipy's Radau with the Jacobian's sparsity
(issue 13, item 5: xi 1000, whose DOP853 reference is unaffordable).

    .venv/bin/python runs/stability/radau_reference.py [--case xi_1e3] [--tols 1e-8 1e-10]

petscdeform/reference.py's ODE (the same semi-discrete model, y = (R, V)) integrated
by solve_ivp(method="Radau") with jac_sparsity: node forces depend on the nodes within
2 x the stencil width, so the finite-difference Jacobian takes a few hundred
right-hand sides instead of one per unknown, and the linear algebra is sparse.  For each
tolerance (rtol = atol/W) the positions at T are stored in out/radau-<case>-<tol>.npz
(read by ts_rerun.py --ref-method Radau-sparse) and the distances between them printed.
"""
import argparse
import os
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
sys.path.insert(0, ROOT)
sys.path.insert(0, HERE)
os.chdir(ROOT)

from study import CASES  # noqa: E402

OUT = os.path.join(HERE, "out")


def path(case, tol):
    return os.path.join(OUT, f"radau-{case.name}-{tol:g}.npz")


def sparsity(ode, radius):
    """The (2n, 2n) sparsity of d rhs / d y for y = (R, V) on the ode's grid."""
    from scipy.sparse import bmat, coo_matrix, identity, kron
    ny, nx = ode.shape
    jj, ii = np.meshgrid(np.arange(ny), np.arange(nx), indexing="ij")
    rows, cols = [], []
    for dj in range(-radius, radius + 1):
        for di in range(-radius, radius + 1):
            j2, i2 = jj + dj, ii + di
            ok = (j2 >= 0) & (j2 < ny) & (i2 >= 0) & (i2 < nx)
            rows.append((jj * nx + ii)[ok])
            cols.append((j2 * nx + i2)[ok])
    r, c = np.concatenate(rows), np.concatenate(cols)
    nodes = coo_matrix((np.ones(r.size), (r, c)), shape=(ny * nx,) * 2)
    KK = kron(nodes, np.ones((3, 3)))
    eye = identity(ode.n)
    return bmat([[None, eye], [KK, eye]]).tocsc()


def solve(PETSc, case, tol):
    from scipy.integrate import solve_ivp
    from petscdeform.reference import ODE, _config
    cfg = _config(PETSc, case.tokens())
    ode = ODE(PETSc, cfg)
    try:
        sp = sparsity(ode, 2 * cfg.stencil_width)
        t0 = time.monotonic()
        s = solve_ivp(ode.rhs, (0.0, case.t_final), ode.y0, method="Radau", t_eval=[case.t_final],
                      rtol=tol, atol=tol * ode.L, jac_sparsity=sp)
        wall = time.monotonic() - t0
        if not s.success:
            raise RuntimeError(f"Radau {tol:g}: {s.message}")
        R = s.y[:ode.n, -1].reshape(ode.shape + (3,))
        os.makedirs(OUT, exist_ok=True)
        np.savez(path(case, tol), position=R, nfev=ode.nfev, wall_s=wall, njev=s.njev, nlu=s.nlu)
        print(f"[radau] {case.name} rtol {tol:g}: {ode.nfev} right-hand sides, {s.njev} Jacobians, "
              f"{s.nlu} LU, {wall:.1f} s", flush=True)
        return R
    finally:
        ode.destroy()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--case", default="xi_1e3")
    ap.add_argument("--tols", type=float, nargs="+", default=[1e-8, 1e-10])
    a = ap.parse_args()
    from petscdeform import _petsc
    PETSc = _petsc.init([sys.argv[0]])
    case = {c.name: c for c in CASES}[a.case]
    finals = [solve(PETSc, case, t) for t in a.tols]
    for k in range(1, len(finals)):
        d = float(np.linalg.norm(finals[k] - finals[k - 1], axis=-1).max()) / case.size
        print(f"[radau] {case.name}: rtol {a.tols[k - 1]:g} vs {a.tols[k]:g}: {d:.3e} W at T", flush=True)


if __name__ == "__main__":
    main()
