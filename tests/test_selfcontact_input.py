"""Bad input of -self_collision (issue 12, "Tests"), beyond tests/test_selfcontact.py's
cases: each a one-line error naming the option (and where), exit 2 through the real
program.  -integrator ts (an implicit integrator, but not the step potential the
barrier is part of); a start shape closer than d between pairs that count, on 2
ranks (the message is made from every rank's pairs: one line, the closest pair);
a restart state in which two parts of the surface touch."""
import h5py

from conftest import check_exit_2, input_error, run, run_inprocess

BASE = ["-da_grid_x", "6", "-da_grid_y", "5", "-steps", "1"]
# a torus whose hole is 0.02 wide: its inner equator's opposite sides are closer than d
THIN_TORUS = ["-scene", "torus", "-torus_radii", "1,0.99", "-da_grid_x", "16", "-da_grid_y", "8",
              "-integrator", "implicit", "-self_collision", "-self_collision_distance", "0.05", "-steps", "1"]


def test_ts_integrator_is_refused():
    input_error(BASE + ["-integrator", "ts", "-self_collision"], ["-self_collision"], contains=["implicit"])


def test_rest_shape_closer_than_d_on_two_ranks_exits_2(tmp_path):
    proc = run(THIN_TORUS + ["-output", "t.h5"], nranks=2, cwd=tmp_path, check=False)
    check_exit_2(proc, ["-self_collision_distance"], cwd=tmp_path, only_line=False,
                 contains=["start shape", "the edges ("])


def test_restart_state_that_touches_says_where(tmp_path):
    """A frame in which node (0,0) lies on node (4,4) (a file of a run without
    -self_collision, edited): -restart with -self_collision refuses it, naming the
    pair by its grid nodes; the same file restarts without -self_collision."""
    args = ["-da_grid_x", "9", "-da_grid_y", "9", "-integrator", "implicit", "-dt", "0.01", "-quiet"]
    f = tmp_path / "f.h5"
    run_inprocess(args + ["-steps", "1"], output=f, check=True)
    with h5py.File(f, "r+") as h:
        P = h["position"][-1]
        P[0, 0] = P[4, 4]                     # (n, m) = (0, 0) onto (4, 4)
        h["position"][-1] = P
    msg = input_error(args + ["-steps", "2", "-self_collision", "-restart", str(f), "-output",
                              str(tmp_path / "g.h5")], ["-self_collision_distance"],
                      contains=["restart state", "(4,4)"])
    assert "(0,0)" in msg, msg
    run_inprocess(args + ["-steps", "2", "-restart", str(f), "-output", str(tmp_path / "h.h5")], check=True)
