"""End-to-end runs of the closed scenes (docs/model.md section 7, docs/interface.md
'Scene'): cylinder and sphere with an open or a welded seam, and the torus.

The real program runs in a temporary directory (`python -m petscdeform ...`,
optionally under mpiexec); results are read back with h5py.  Grids are small
(12 x 6 to 12 x 8; the paper scenes' own 32 x 11 and 33 x 17 for 20 steps)
so the file takes well under a minute on two cores.
"""
import glob
import os
import re
import subprocess

import numpy as np
import pytest

from conftest import DIRECT, error_lines, input_error, read_h5, run, run_inprocess, size_of
from runner import run_program

R_CYL, L_CYL = 10.0, 20.0
CYL = ["-scene", "cylinder", "-da_grid_x", "12", "-da_grid_y", "6", "-cylinder_radius", R_CYL,
       "-cylinder_length", L_CYL, "-mass", "0.005", "-damping", "0.0025"]
CYL_M, CYL_N = 12, 6


# --------------------------------------------------------------------------
# docs/interface.md's exact node positions
# --------------------------------------------------------------------------
def seam_angles(M, welded):
    return 2 * np.pi * np.arange(M) / (M if welded else M - 1)


def cylinder_nodes(M, N, R, L, welded):
    """(R cos t_m, n h2, R sin t_m), h2 = L/(N-1); welded t_m = 2 pi m/M, open 2 pi m/(M-1)."""
    t, n = np.meshgrid(seam_angles(M, welded), np.arange(N))
    return np.stack([R * np.cos(t), n * L / (N - 1), R * np.sin(t)], axis=-1)


def sphere_nodes(M, N, R, welded):
    """R (cos s_n cos t_m, sin s_n, cos s_n sin t_m), s_n = -pi/2 + pi n/(N-1)."""
    t, s = np.meshgrid(seam_angles(M, welded), -np.pi / 2 + np.pi * np.arange(N) / (N - 1))
    return R * np.stack([np.cos(s) * np.cos(t), np.sin(s), np.cos(s) * np.sin(t)], axis=-1)


def torus_nodes(M, N, R, r):
    """((R + r cos s_n) cos t_m, r sin s_n, (R + r cos s_n) sin t_m), t_m = 2 pi m/M, s_n = 2 pi n/N."""
    t, s = np.meshgrid(2 * np.pi * np.arange(M) / M, 2 * np.pi * np.arange(N) / N)
    ring = R + r * np.cos(s)
    return np.stack([ring * np.cos(t), r * np.sin(s), ring * np.sin(t)], axis=-1)


def rotation_y(angle):
    """Rotation about the y axis taking (cos t, ., sin t) to (cos(t + a), ., sin(t + a))."""
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])


# --------------------------------------------------------------------------
# an open seam tears, a welded one holds
# --------------------------------------------------------------------------
HANG_STEPS = 40
SHIFT = 5                      # the welded cylinder hung from m = SHIFT instead of m = 0


@pytest.fixture(scope="module")
def cylinders(tmp_path_factory):
    """The 12 x 6 cylinder hanging from one rim node, open and welded (pin at the
    seam column m = 0), and welded with the pin at m = SHIFT (run once per
    module, in-process)."""
    d = tmp_path_factory.mktemp("cylinders")
    out = {}
    for name, extra in (("open", ["-seam", "open", "-pin", "0,-1"]),
                        ("welded", ["-seam", "welded", "-pin", "0,-1"]),
                        ("welded_shifted", ["-seam", "welded", "-pin", f"{SHIFT},-1"])):
        run_inprocess(CYL + extra + ["-steps", HANG_STEPS, "-output", f"{name}.h5"] + DIRECT, cwd=d, check=True)
        out[name] = read_h5(d / f"{name}.h5")
    return out


def test_open_seam_coincides_at_rest_and_tears(cylinders):
    """Open seam (paper Figure 2): frame 0 is docs/interface.md's open cylinder
    (t_m = 2 pi m/(M-1), h1 = 2 pi R/(M-1)), whose duplicated seam columns m = 0
    and m = M-1 coincide exactly; nothing holds them together (natural boundary),
    so hanging from the pin at (0, N-1) they separate: the gap starts at exactly
    0, grows, and after 40 steps exceeds 1% of the radius."""
    d = cylinders["open"]
    P = d["position"]
    M, N = CYL_M, CYL_N
    assert P.shape == (HANG_STEPS + 1, N, M, 3)
    assert np.allclose(d["attrs"]["h"], [2 * np.pi * R_CYL / (M - 1), L_CYL / (N - 1)], rtol=1e-14, atol=0)
    assert np.abs(P[0] - cylinder_nodes(M, N, R_CYL, L_CYL, welded=False)).max() <= 1e-14 * size_of(P[0])
    assert np.array_equal(P[0][:, 0], P[0][:, M - 1]), "the duplicated seam columns must coincide at rest"
    gap = np.linalg.norm(P[:, :, 0] - P[:, :, M - 1], axis=-1).max(axis=1)    # per frame, max over n
    assert gap[0] == 0.0
    assert 0.0 < gap[HANG_STEPS // 2] < gap[-1], f"the gap should grow: {gap[::10]}"
    assert gap[-1] > 0.01 * R_CYL, f"the open seam gap is only {gap[-1]:.3g} after {HANG_STEPS} steps"


def test_welded_seam_stays_closed(cylinders):
    """Welded seam (paper Figure 4): frame 0 is docs/interface.md's welded cylinder
    (t_m = 2 pi m/M, h1 = 2 pi R/M; no duplicated column), and under the same
    load the seam edge r[n, M-1] -> r[n, 0] stays an ordinary edge: within a
    factor 3 of its rest length h1 in every frame, and no longer than 1.2 times
    the longest other a1 edge, while the open cylinder's gap grows from 0."""
    d = cylinders["welded"]
    P = d["position"]
    M, N = CYL_M, CYL_N
    h1 = 2 * np.pi * R_CYL / M
    assert np.allclose(d["attrs"]["h"], [h1, L_CYL / (N - 1)], rtol=1e-14, atol=0)
    assert np.abs(P[0] - cylinder_nodes(M, N, R_CYL, L_CYL, welded=True)).max() <= 1e-14 * size_of(P[0])
    seam = np.linalg.norm(P[:, :, M - 1] - P[:, :, 0], axis=-1).max(axis=1)
    assert np.allclose(seam[0], 2 * R_CYL * np.sin(np.pi / M), rtol=1e-13)   # the chord at rest
    assert np.all(seam / h1 < 3.0), f"the welded seam opened: edge / h1 = {(seam / h1).max():.3g}"
    inner = np.linalg.norm(np.diff(P, axis=2), axis=-1).max(axis=(1, 2))
    assert np.all(seam <= 1.2 * inner), "the seam edge should stretch like any other a1 edge"
    # the same load really deforms: the open one tears by more than its seam edge grows here
    gap_open = np.linalg.norm(cylinders["open"]["position"][-1][:, 0]
                              - cylinders["open"]["position"][-1][:, M - 1], axis=-1).max()
    assert gap_open > 0.01 * R_CYL and seam[-1] - seam[0] > 0.0


def test_welded_seam_is_invisible(cylinders):
    """A welded seam is just another column: hanging the welded cylinder from
    rim node m = 5 instead of m = 0 gives the same motion turned by 2 pi 5/M
    about the axis, node m <-> m + 5 (mod M), to 1e-10 of the size, although
    the seam now sits 5 nodes from the pin instead of at it."""
    P0 = cylinders["welded"]["position"]
    P5 = cylinders["welded_shifted"]["position"]
    M = CYL_M
    Q = rotation_y(2 * np.pi * SHIFT / M)
    want = np.roll(P0 @ Q.T, SHIFT, axis=2)        # want[..., (m + SHIFT) % M, :] = Q P0[..., m, :]
    L = size_of(P0)
    assert np.abs(P0[-1] - P0[0]).max() > 0.01 * L, "the cylinder should have moved"
    diff = np.abs(P5 - want).max()
    assert diff <= 1e-10 * L, f"moving the pin along the welded ring changed the motion by {diff:.3g}"


# --------------------------------------------------------------------------
# the decomposition does not change the answer
# --------------------------------------------------------------------------
PAR_CASES = {
    "cylinder-open": (CYL + ["-seam", "open", "-pin", "0,-1"], {"2": []}),
    # xi: width 2, normals and curvature across the seam; 2 x 1 (also PETSc's
    # default split of 12 x 6 on 2 ranks) puts the seam m = M-1 -> 0 on the rank
    # boundary (rank 0 owns m = 0..5, rank 1 m = 6..11)
    "cylinder-welded": (CYL + ["-seam", "welded", "-pin", "0,-1,6,-1", "-xi", "2"],
                        {"2x1": ["-da_processors_x", "2", "-da_processors_y", "1"],
                         "1x2": ["-da_processors_x", "1", "-da_processors_y", "2"]}),
    "sphere-welded": (["-scene", "sphere", "-seam", "welded", "-da_grid_x", "12", "-da_grid_y", "7",
                       "-sphere_radius", "10", "-mass", "0.005", "-damping", "0.0025", "-pin", "0,3"],
                      {"2": []}),
    # both directions welded; 1 x 2 puts the a2 seam n = N-1 -> 0 on the rank boundary
    "torus": (["-scene", "torus", "-da_grid_x", "12", "-da_grid_y", "8", "-torus_radii", "10,4",
               "-mass", "0.005", "-damping", "0.0025", "-pin", "0,2", "-beta", "0.5"],
              {"2": [], "1x2": ["-da_processors_x", "1", "-da_processors_y", "2"]}),
}


@pytest.mark.parametrize("case", list(PAR_CASES))
def test_ranks_give_the_same_positions(tmp_path, case):
    """With a direct solver, 2 ranks (and the layouts 2 x 1, 1 x 2, where the
    seam is a rank boundary) give the serial positions and velocities to 1e-11
    of the size, for the open and the welded cylinder, the welded sphere and
    the torus.  (The serial reference runs in-process.)"""
    args, layouts = PAR_CASES[case]
    args = args + ["-steps", "20"] + DIRECT
    run_inprocess(args + ["-output", "serial.h5"], cwd=tmp_path, check=True)
    P1 = read_h5(tmp_path / "serial.h5")
    L = size_of(P1["position"])
    assert np.all(np.isfinite(P1["position"]))
    assert np.abs(P1["position"][-1] - P1["position"][0]).max() > 0.01 * L, "the surface should have moved"
    for name, extra in layouts.items():
        run(args + extra + ["-output", f"{name}.h5"], nranks=2, cwd=tmp_path)
        d = read_h5(tmp_path / f"{name}.h5")
        assert int(d["attrs"]["mpi_ranks"]) == 2
        assert d["position"].shape == P1["position"].shape
        dp = np.abs(d["position"] - P1["position"]).max()
        assert dp <= 1e-11 * L, f"{case} on 2 ranks ({name}): positions differ from serial by {dp:.3g}"
        assert np.abs(d["velocity"] - P1["velocity"]).max() <= 1e-11 * L / 0.03


def test_rest_positions_of_sphere_and_torus(tmp_path):
    """Frame 0 is docs/interface.md's sphere (welded and open; the pole rows are
    single points) and torus, to 1e-14 of the size, with the documented h1, h2."""
    M, N = 12, 7
    for seam in ("welded", "open"):
        run_inprocess(["-scene", "sphere", "-seam", seam, "-da_grid_x", M, "-da_grid_y", N, "-sphere_radius", "2",
                       "-steps", "0", "-output", f"s_{seam}.h5"], cwd=tmp_path, check=True)
        d = read_h5(tmp_path / f"s_{seam}.h5")
        P = d["position"][0]
        assert np.abs(P - sphere_nodes(M, N, 2.0, seam == "welded")).max() <= 1e-14 * size_of(P)
        for row in (0, N - 1):
            assert np.all(P[row] == P[row, 0]), "a pole row must be one point"
        h1 = 2 * np.pi * 2.0 / (M if seam == "welded" else M - 1)
        assert np.allclose(d["attrs"]["h"], [h1, np.pi * 2.0 / (N - 1)], rtol=1e-14, atol=0)
    run(["-scene", "torus", "-da_grid_x", 12, "-da_grid_y", 8, "-torus_radii", "2,0.5", "-steps", "0",
         "-output", "t.h5"], cwd=tmp_path)           # the real program, for the closed scenes' serial CLI path
    d = read_h5(tmp_path / "t.h5")
    P = d["position"][0]
    assert np.abs(P - torus_nodes(12, 8, 2.0, 0.5)).max() <= 1e-14 * size_of(P)
    assert np.allclose(d["attrs"]["h"], [2 * np.pi * 2.0 / 12, 2 * np.pi * 0.5 / 8], rtol=1e-14, atol=0)


# paper Figures 2-4 against stored output: tests/test_regression.py


# --------------------------------------------------------------------------
# bad input
# --------------------------------------------------------------------------
BAD = [
    ("seam_unknown", ["-scene", "cylinder", "-seam", "glued"], "-seam"),
    ("seam_on_sheet", ["-seam", "open"], "-seam"),
    ("cylinder_radius_zero", ["-scene", "cylinder", "-cylinder_radius", "0"], "-cylinder_radius"),
    ("sphere_radius_negative", ["-scene", "sphere", "-sphere_radius", "-1"], "-sphere_radius"),
    ("torus_r_equals_R", ["-scene", "torus", "-torus_radii", "1,1"], "-torus_radii"),
    ("torus_r_above_R", ["-scene", "torus", "-torus_radii", "1,2"], "-torus_radii"),
]


@pytest.mark.parametrize("case,name", [(c, n) for _, c, n in BAD], ids=[i for i, _, _ in BAD])
def test_bad_closed_input(in_tmp, case, name):
    """A bad seam or shape is refused before anything runs: InputError, one
    line naming the option, no file (in-process; the exit status and stderr of
    bad input are checked end to end in test_runs.py)."""
    input_error(["-da_grid_x", "9", "-da_grid_y", "7", "-steps", "2", "-output", "out.h5"] + case,
                [name], cwd=in_tmp)


# --------------------------------------------------------------------------
# a decomposition DMDA cannot make
# --------------------------------------------------------------------------
def run_with_timeout(args, nranks, cwd, timeout):
    """Like conftest.run, but a hung job (killed as a whole by run_program:
    mpiexec and every rank) is reported as None."""
    try:
        return run_program(args, nranks=nranks, cwd=cwd, timeout=timeout)
    except subprocess.TimeoutExpired:
        return None


THIN = ["-scene", "torus", "-da_grid_x", "4", "-beta", "1", "-steps", "2", "-output", "t.h5"] + DIRECT
UNDECOMPOSABLE = [
    # every rank owns 1 column < stencil width 2: all ranks fail alike
    pytest.param(4, ["-da_processors_x", "4", "-da_processors_y", "1"], id="all-ranks-too-thin"),
    # 4 columns on 3 ranks: 2, 1, 1 -- PETSc's own check fails on two ranks only, and the
    # third would wait in DMSetUp forever: grid.py must refuse on every rank alike
    pytest.param(3, ["-da_processors_x", "3", "-da_processors_y", "1"], id="some-ranks-too-thin"),
]


@pytest.mark.parametrize("nranks,layout", UNDECOMPOSABLE)
def test_undecomposable_periodic_grid(tmp_path, nranks, layout):
    """A torus of 4 x 16 nodes with bending (stencil width 2) split 4 x 1 or
    3 x 1 along its periodic a1: some rank owns fewer than 2 columns, which
    DMDA cannot do.  The run must end promptly (within 20 s) with status 2
    and one clear 'petscdeform: error:' line (no traceback, no file)."""
    proc = run_with_timeout(THIN + layout, nranks, tmp_path, timeout=20)
    assert proc is not None, f"petscdeform on {nranks} ranks hung (killed after 20 s)"
    assert proc.returncode == 2, f"exit {proc.returncode}, stderr:\n{proc.stderr}"
    errs = error_lines(proc.stderr)
    assert len(errs) == 1, f"want one error line, stderr:\n{proc.stderr}"
    assert re.search(r"decompose", errs[0]) and re.search(r"stencil width", errs[0]), errs[0]
    assert "Traceback" not in proc.stderr and "Traceback" not in proc.stdout
    assert "PETSC ERROR" not in proc.stderr
    assert not glob.glob(os.path.join(str(tmp_path), "*.h5"))
