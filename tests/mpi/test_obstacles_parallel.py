"""Collective checks of the obstacle force in parallel (issue 4: each rank
computes the forces on its own nodes).  `make test` runs them under `mpiexec -n
2 python tests/mpi/run.py` (on 1 rank the comparison with a COMM_SELF grid
would be trivially true); every asserted quantity is
first gathered to all ranks, so the ranks assert on identical data.
"""
import os
import sys

import numpy as np
import pytest

from petscdeform import _petsc
from petscdeform.io.options import Config, InputError
from petscdeform.mesh.stencil import Operators
from petscdeform.mesh.grid import Grid
from petscdeform.model.obstacles import make_obstacle, read_points_collective
from petscdeform.mesh.restshape import make_rest_shape

PETSc = _petsc.init([sys.argv[0]])
ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
MESH = os.path.join(ROOT, "options", "data", "fig5_sphere.ply")
M, N = 17, 13


def comm():
    return PETSc.COMM_WORLD.tompi4py()


def draped(cfg):
    """A sheet over the Figure 5 sphere: the rest shape pushed onto a dome that
    passes within a few eps of the delta-spheres (some nodes inside)."""
    shape = make_rest_shape(cfg, M, N)
    full = shape.positions(np.arange(M), np.arange(N))
    x, z = full[..., 0], full[..., 2]
    full[..., 1] = -80 + np.sqrt(np.maximum(60.0 ** 2 - x ** 2 - z ** 2, 0.0)) + 0.4 * np.cos(0.3 * x) - 0.2
    return shape, full


def forces(cfg, grid, shape, full, obstacle):
    """(F, h, pairs) on this grid's owned nodes, as the simulation computes them."""
    p = grid.patch
    ops = Operators(p, grid.M, grid.N, shape.periodic, shape.h1, shape.h2)
    Rg = full[np.ix_(p.global_n() % N, p.global_m() % M)]
    n = ops.normal(Rg)[p.owned].reshape(-1, 3)
    R = Rg[p.owned].reshape(-1, 3)
    F, h = obstacle.force_and_clearance(R, n)
    return F, h, getattr(obstacle, "pairs_last", 0), p


def natural(piece, p):
    """The owned (n_own, 3) rows of every rank assembled in natural order, on every rank."""
    out = np.full((N, M) + piece.shape[1:], np.nan)
    for ys, ye, xs, xe, a in comm().allgather((p.ys, p.ye, p.xs, p.xe, piece)):
        out[ys:ye, xs:xe] = a.reshape((ye - ys, xe - xs) + piece.shape[1:])
    return out


@pytest.mark.parametrize("kind", ["points", "sphere"])
def test_each_rank_computes_its_own_nodes(kind):
    """The forces each rank computes on its own nodes, gathered, equal the forces
    on the whole sheet computed by one rank alone (a COMM_SELF grid), and the
    near pairs are split between the ranks, not repeated."""
    cfg = Config(grid=(M, N), sheet_size=(200.0, 200.0), sheet_plane="xz", origin=(-100.0, 0.0, -100.0),
                 obstacle=kind, obstacle_center=(0.0, -80.0, 0.0), obstacle_radius=60.0,
                 obstacle_file=MESH, obstacle_delta=4.0, obstacle_epsilon=0.3)
    obstacle = make_obstacle(cfg, PETSc.COMM_WORLD)
    shape, full = draped(cfg)
    F, h, pairs, p = forces(cfg, Grid(PETSc, M, N, 1), shape, full, obstacle)
    Fs, hs, pairs_self, _ = forces(cfg, Grid(PETSc, M, N, 1, comm=PETSc.COMM_SELF), shape, full, obstacle)
    Fpar, hpar = natural(F, p), natural(h[:, None], p)[..., 0]
    Fser, hser = Fs.reshape(N, M, 3), hs.reshape(N, M)
    assert np.abs(Fser).max() > 0 and np.isfinite(hser).any()
    np.testing.assert_allclose(Fpar, Fser, rtol=1e-13, atol=1e-13 * np.abs(Fser).max())
    np.testing.assert_array_equal(hpar, hser)
    if kind == "points":
        from mpi4py import MPI
        assert comm().allreduce(pairs, op=MPI.SUM) == pairs_self
        assert obstacle.points.shape == (10242, 3)


def test_a_bad_file_fails_on_every_rank_alike(tmp_path_factory):
    """Rank 0 reads the file; every rank raises the same InputError (no rank is
    left waiting in a collective)."""
    where = os.path.join(str(tmp_path_factory.getbasetemp()), "no_such_cloud.stl")
    with pytest.raises(InputError) as info:
        read_points_collective(where, PETSc.COMM_WORLD)
    msgs = comm().allgather(str(info.value))
    assert len(set(msgs)) == 1 and "-obstacle_file" in msgs[0] and "does not exist" in msgs[0]
    pts = read_points_collective(MESH, PETSc.COMM_WORLD)
    assert all(np.array_equal(pts, q) for q in comm().allgather(pts))
