"""The membrane step's fused passes (issue 14 item 3), collective: the metric computed
strip by strip equals the metric from the whole difference arrays, the check's
largest stretch equals the largest value of the stretch fields, and a non-finite
position anywhere propagates into both (the step check's finiteness test rests on
it).  Runs under `mpiexec -n 2 python tests/mpi/run.py` (and on 1 rank)."""
import numpy as np
import pytest

from test_model import PETSc, Setup, comm, perturbed


def all_ranks(flag):
    return all(comm().allgather(bool(flag)))


@pytest.mark.parametrize("grid", [(7, 6), (40, 33)])
def test_metric_strips_equal_the_difference_path(grid):
    s = Setup("xz", "membrane", grid=grid)
    s.ops.STRIP_NODES = 16          # several strips even on the small patch
    Rg = s.ghosted(perturbed(s.rest, 11, 0.05))
    G = s.ops.metric(Rg)
    want = s.ops.metric(Rg, s.ops.differences(Rg))
    assert all_ranks(np.abs(G - want).max() <= 1e-15 * np.abs(want).max())
    out = np.full_like(G, 7.0)
    assert all_ranks(s.ops.metric(Rg, out=out) is out and np.array_equal(out, G))


def test_largest_stretch_and_nan():
    s = Setup("xz", "membrane", grid=(40, 33))
    model, owned = s.model, s.patch.owned
    rest = model.rest_lengths(s.rest_g)
    full = perturbed(s.rest, 12, 0.05)
    Rg = s.ghosted(full)
    l1, l2 = model.max_stretch(Rg, rest, owned)
    want = max(l1.max(), l2.max())
    got = model.largest_stretch(Rg, rest, owned)
    assert all_ranks(abs(got - want) <= 1e-15 * want)
    # a NaN at any node of the grid but the far corner makes some owned edge's stretch NaN
    # on the rank that owns the edge: the largest over the ranks is NaN
    for j, i in ((0, 0), (20, 17), (32, 38), (32, 0), (0, 39)):
        bad = full.copy()
        bad[j, i, 1] = np.nan
        Rb = s.ghosted(bad)
        got = model.largest_stretch(Rb, rest, owned)
        assert not all_ranks(np.isfinite(got)), (j, i)
