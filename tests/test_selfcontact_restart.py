"""-restart with -self_collision (docs/selfcontact.md, "Restart"): the open seam's
held pairs are saved with every frame (/self_contact/held) and restored, so that a
run interrupted and restarted equals the uninterrupted one; and a closed surface
(the welded sphere, no held pairs) restarts alike.  Serial, in-process; the 2-rank
and cross-rank-count versions are in tests/mpi/test_selfcontact_restart_parallel.py."""
import h5py
import numpy as np

from conftest import DIRECT, run_inprocess, size_of
from selfcontact_scenes import SCENES, COMMON, seam_restart_scene

RESTART_AT, STEPS = 9, 12


def held_sets(path):
    with h5py.File(path, "r") as f:
        return [tuple(np.asarray(h, np.int64)) for h in f["self_contact/held"]]


def uninterrupted(args, tmp_path, name, steps):
    import petscdeform
    a = tmp_path / f"{name}_a.h5"
    run_inprocess(args + ["-steps", str(steps)], output=a, check=True)
    return petscdeform.load(a), a


def restarted(args, tmp_path, name, at, steps, strip_held=False):
    """The results of the run interrupted after `at` steps and restarted to `steps`
    (appending to its file), and the file; strip_held: the held set removed from
    the file before the restart."""
    import petscdeform
    b = tmp_path / f"{name}_b.h5"
    run_inprocess(args + ["-steps", str(at)], output=b, check=True)
    if strip_held:
        with h5py.File(b, "r+") as f:
            del f["self_contact"]
    run_inprocess(args + ["-steps", str(steps), "-restart", str(b)], output=b, check=True)
    return petscdeform.load(b), b


def test_open_seam_restart_equals_uninterrupted(tmp_path):
    args = seam_restart_scene(tmp_path) + DIRECT
    a, fa = uninterrupted(args, tmp_path, "seam", STEPS)
    b, fb = restarted(args, tmp_path, "seam", RESTART_AT, STEPS)
    L = size_of(a.position)
    assert b.position.shape == a.position.shape
    assert np.abs(a.position - b.position).max() <= 1e-10 * L
    assert np.abs(a.velocity[-1] - b.velocity[-1]).max() <= 1e-10 * np.abs(a.velocity[-1]).max()
    # the held set of every frame, the restart frame's restored
    ha, hb = held_sets(fa), held_sets(fb)
    assert ha == hb
    assert len(ha[0]) > 0 and len(ha[RESTART_AT]) < len(ha[0]), "the seam is held, then partly released"
    # the scene depends on the held set: the seam's pairs re-derived from the restart
    # state (a file without /self_contact/held) move the surface otherwise
    c, fc = restarted(args, tmp_path, "strip", RESTART_AT, STEPS, strip_held=True)
    assert held_sets(fc)[RESTART_AT + 1] != ha[RESTART_AT + 1]
    assert np.abs(a.position[-1] - c.position[-1]).max() > 1e-3 * L


def test_closed_sphere_restart_equals_uninterrupted(tmp_path):
    args = SCENES["sphere"] + COMMON
    a, fa = uninterrupted(args, tmp_path, "sphere", 10)
    b, fb = restarted(args, tmp_path, "sphere", 5, 10)
    L = size_of(a.position)
    assert np.abs(a.position - b.position).max() <= 1e-8 * L
    assert held_sets(fa) == held_sets(fb) and all(len(h) == 0 for h in held_sets(fa))
    np.testing.assert_allclose(a.fields["min_self_distance"], b.fields["min_self_distance"], rtol=1e-8)
