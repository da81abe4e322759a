"""End-to-end runs of the real program (`python -m petscdeform ...`, optionally
under mpiexec) in a temporary directory; results are read back with h5py.

Grids are small (9 x 7 to 11 x 11) and runs short, so the whole file takes
well under a minute on two cores.
"""
import glob
import os
import re
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from conftest import (DIRECT, SMALL, PETSc, check_exit_2, error_lines, input_error, read_h5, rest_shape,
                      run, run_inprocess, size_of)


# --------------------------------------------------------------------------
# 4. rest stays at rest
# --------------------------------------------------------------------------
def test_rest_state_stays_at_rest(tmp_path):
    """Without gravity the rest shape is an equilibrium (K(r0) r0 = 0, V0 = 0):
    every frame equals frame 0 to 1e-12 times the sheet size, the velocities
    stay ~0, and frame 0 is docs/interface.md's sheet (origin + (m h1, n h2, 0))."""
    size, origin = (1.3, 0.9), (0.25, -0.5, 0.125)
    run(SMALL + ["-gravity", "0,0,0", "-steps", "5", "-sheet_size", "1.3,0.9",
                 "-origin", "0.25,-0.5,0.125", "-beta", "5", "-output", "rest.h5"] + DIRECT, cwd=tmp_path)
    d = read_h5(tmp_path / "rest.h5")
    P, V = d["position"], d["velocity"]
    L = size_of(P)
    assert P.shape == (6, 7, 9, 3)
    assert np.abs(P[0] - rest_shape(9, 7, size, "xy", origin)).max() <= 1e-14 * L
    assert np.abs(P - P[0]).max() <= 1e-12 * L
    assert np.abs(V).max() <= 1e-12 * L / 0.03


# --------------------------------------------------------------------------
# 5. free fall
# --------------------------------------------------------------------------
@pytest.mark.parametrize("gamma,gravity", [(0.0, (0.0, -9.8, 0.0)), (0.5, (0.5, -9.8, 0.3))])
def test_free_fall(tmp_path, gamma, gravity):
    """A free sheet falls rigidly (rigid motions are force-free, docs/model.md 9):
    every node has the same displacement, and with K = 0 eqs. 22-25 reduce to
    V_{k+1} = (mu g + (mu/dt - gamma/2) V_k) / (mu/dt + gamma/2),
    R_{k+1} = R_k + dt V_{k+1}; for gamma = 0 that is V_k = k g dt and
    R_k = R_0 + g dt^2 k(k+1)/2 exactly."""
    mu, dt, steps = 0.5, 0.02, 10
    run(SMALL + ["-steps", steps, "-dt", dt, "-mass", mu, "-damping", gamma,
                 "-gravity", ",".join(map(repr, gravity)), "-output", "fall.h5"] + DIRECT, cwd=tmp_path)
    d = read_h5(tmp_path / "fall.h5")
    P, V = d["position"], d["velocity"]
    assert P.shape[0] == steps + 1
    g = np.asarray(gravity)
    v_exp = [np.zeros(3)]
    disp = [np.zeros(3)]
    for k in range(steps):
        v_exp.append((mu * g + (mu / dt - gamma / 2) * v_exp[-1]) / (mu / dt + gamma / 2))
        disp.append(disp[-1] + dt * v_exp[-1])
    v_exp, disp = np.array(v_exp), np.array(disp)
    if gamma == 0.0:
        k = np.arange(steps + 1)[:, None]
        assert np.allclose(v_exp, k * g * dt, rtol=1e-13, atol=0)
        assert np.allclose(disp, g * dt ** 2 * k * (k + 1) / 2, rtol=1e-12, atol=1e-15)
    vmax = np.abs(v_exp).max()
    assert np.abs(V - v_exp[:, None, None, :]).max() <= 1e-10 * vmax
    D = P - P[0]
    L = size_of(P)
    assert np.abs(D - D.mean(axis=(1, 2), keepdims=True)).max() <= 1e-10 * L, "the fall is not rigid"
    assert np.abs(D - disp[:, None, None, :]).max() <= 1e-10 * np.abs(disp).max()


# --------------------------------------------------------------------------
# 6, 7. constraint methods
# --------------------------------------------------------------------------
HANG = ["-da_grid_x", "9", "-da_grid_y", "9", "-steps", "20", "-sheet_plane", "xz",
        "-pin", "0,-1,-1,-1,4,3"] + DIRECT
HANG_PINS = [(0, 8), (8, 8), (4, 3)]          # (m, n) of -pin 0,-1,-1,-1,4,3 on 9 x 9


@pytest.fixture(scope="module")
def hanging(tmp_path_factory):
    """The pinned hanging sheet with each constraint method (run once per module,
    in-process)."""
    out = {}
    d = tmp_path_factory.mktemp("hanging")
    for method in ("row", "symmetric", "celniker"):
        run_inprocess(HANG + ["-constraint_method", method, "-output", f"{method}.h5"], cwd=d, check=True)
        out[method] = read_h5(d / f"{method}.h5")
    return out


def test_row_and_symmetric_elimination_agree(hanging):
    """docs/model.md 6: symmetric elimination (pinned columns moved to the right-hand
    side) solves the same system as the paper's row replacement, so the
    trajectories agree to roundoff; Celniker & Gossard's elimination (no
    right-hand-side correction) decouples the pins and gives a clearly different
    motion."""
    P = {k: v["position"] for k, v in hanging.items()}
    L = size_of(P["row"])
    tol = 1e-10 * L
    assert np.abs(P["row"] - P["row"][0]).max() > 0.01 * L, "the sheet should have moved"
    diff = np.abs(P["row"] - P["symmetric"]).max()
    assert diff <= tol, f"row and symmetric differ by {diff:.3g} (tolerance {tol:.3g})"
    dc = np.abs(P["row"] - P["celniker"]).max()
    assert dc > 1e4 * tol, f"celniker should differ clearly from row, differs by only {dc:.3g}"


@pytest.mark.parametrize("method", ["row", "symmetric", "celniker"])
def test_pinned_nodes_never_move(hanging, method):
    """Fixed points (paper 5.1): a pinned node keeps its initial position in
    every frame (exactly, or to 1e-14 of the size) and its velocity is 0, with
    every constraint method; the free nodes do move."""
    P, V = hanging[method]["position"], hanging[method]["velocity"]
    L = size_of(P)
    free = np.ones(P.shape[1:3], bool)
    for (m, n) in HANG_PINS:
        assert np.abs(P[:, n, m] - P[0, n, m]).max() <= 1e-14 * L, f"pin ({m},{n}) moved"
        assert np.abs(V[:, n, m]).max() <= 1e-14 * L, f"pin ({m},{n}) has a velocity"
        free[n, m] = False
    assert np.abs(P[-1][free] - P[0][free]).min() > 0.0
    assert np.abs(P[-1][free] - P[0][free]).max() > 0.01 * L


def test_initial_state_options(tmp_path):
    """docs/interface.md: -initial_scale s starts from the rest shape scaled by s
    about its centroid and -initial_velocity gives every free node that
    velocity; a pinned node starts with V0 = 0 (docs/model.md 6) and never moves."""
    s, v0 = 0.9, np.array([0.1, 0.2, -0.3])
    run(SMALL + ["-initial_scale", s, "-initial_velocity", "0.1,0.2,-0.3", "-gravity", "0,0,0",
                 "-pin", "0,0", "-steps", "3", "-output", "init.h5"] + DIRECT, nranks=2, cwd=tmp_path)
    d = read_h5(tmp_path / "init.h5")
    P, V = d["position"], d["velocity"]
    rest = rest_shape(9, 7)
    c = rest.reshape(-1, 3).mean(axis=0)
    L = size_of(P)
    assert np.abs(P[0] - (c + s * (rest - c))).max() <= 1e-14 * L
    free = np.ones((7, 9), bool)
    free[0, 0] = False
    assert np.array_equal(V[0][free], np.broadcast_to(v0, V[0][free].shape))
    assert np.all(V[:, 0, 0] == 0.0)
    assert np.all(P[:, 0, 0] == P[0, 0, 0])
    assert np.abs(P[-1][free] - P[0][free]).min() > 0.0


# --------------------------------------------------------------------------
# 8. parallel runs give the serial answer
# --------------------------------------------------------------------------
PAR = ["-da_grid_x", "11", "-da_grid_y", "11", "-steps", "10", "-sheet_plane", "xz", "-sheet_size", "2,2",
       "-pin", "0,-1,-1,-1", "-damping", "0.1"] + DIRECT
# (PETSc's default split of this 11 x 11 grid on 2 ranks is 1 x 2: given explicitly
# below; default 2-rank splits run in the other parallel tests)
LAYOUTS = {"1": (1, []), "3": (3, []),
           "2x1": (2, ["-da_processors_x", "2", "-da_processors_y", "1"]),
           "1x2": (2, ["-da_processors_x", "1", "-da_processors_y", "2"])}


@pytest.mark.parametrize("material", [[], ["-beta", "50"]], ids=["membrane", "beta50"])
def test_ranks_give_the_same_positions(tmp_path, material):
    """The decomposition must not change the answer: with a direct solver, 2
    ranks split 2x1 and 1x2 and 3 ranks give the serial positions and
    velocities to 1e-11 of the size, for the membrane (stencil width 1) and
    with bending beta = 50 (width 2); mpi_ranks records the run's size.  (The
    serial reference runs in-process.)"""
    res = {}
    for name, (nranks, extra) in LAYOUTS.items():
        args = PAR + material + extra + ["-output", f"{name}.h5"]
        if nranks == 1:
            run_inprocess(args, cwd=tmp_path, check=True)
        else:
            run(args, nranks=nranks, cwd=tmp_path)
        res[name] = read_h5(tmp_path / f"{name}.h5")
        assert int(res[name]["attrs"]["mpi_ranks"]) == nranks
    P1, V1 = res["1"]["position"], res["1"]["velocity"]
    L = size_of(P1)
    assert np.abs(P1[-1] - P1[0]).max() > 0.01 * L
    for name, d in res.items():
        assert d["position"].shape == P1.shape
        dp = np.abs(d["position"] - P1).max()
        assert dp <= 1e-11 * L, f"{name} ranks: positions differ from serial by {dp:.3g}"
        assert np.abs(d["velocity"] - V1).max() <= 1e-11 * L / 0.03


# --------------------------------------------------------------------------
# 9. the HDF5 and XDMF files
# --------------------------------------------------------------------------
def xdmf_geometry(item, h5file):
    """Evaluate an XDMF geometry DataItem -> (dataset name, start index, (n, 3) array).

    Accepts a plain HDF item 'file:/dset', the Xdmf3 hyperslab shorthand
    'file:/dset|start:stride:count:dims' and an ItemType="HyperSlab" item whose
    children are the (start, stride, count) rows and the HDF source."""
    import h5py
    if item.get("ItemType") == "HyperSlab":
        sel, src = list(item.findall("DataItem"))
        rows = np.array(sel.text.split(), int).reshape(3, -1)
        ref, dims = src.text.strip(), [int(x) for x in src.get("Dimensions").split()]
    else:
        ref, rows, dims = item.text.strip(), None, None
        if "|" in ref:
            ref, slab = ref.split("|")
            parts = [np.array(p.split(), int) for p in slab.split(":")]
            rows, dims = np.stack(parts[:3]), list(parts[3])
    fname, dset = ref.split(":")
    assert fname == os.path.basename(h5file), f"XDMF refers to another file: {fname}"
    with h5py.File(h5file, "r") as f:
        data = f[dset][()]
    if rows is None:
        return dset, 0, data.reshape(-1, 3)
    assert list(data.shape[1:]) == dims[1:] and data.shape[0] >= dims[0], (data.shape, dims)
    idx = tuple(slice(a, a + st * c, st) for a, st, c in rows.T)
    return dset, int(rows[0, 0]), data[idx].reshape(-1, 3)


def test_hdf5_and_xdmf_layout(tmp_path):
    """docs/interface.md 'Output': position and velocity are float64 (T, N, M, 3) in
    natural order, time is (T,); the first and last states are always written
    (-steps 10 -output_every 3 -> steps 0, 3, 6, 9, 10 in /step, the same states
    a -output_every 1 run writes); root attributes name the program, version,
    PETSc version, rank count, every option and each option in effect, and the
    status.  The XDMF sidecar opens in meshio as a T-step series of N*M points
    and quads, each frame's time matches, and each frame's geometry points at
    that frame's positions in the HDF5 file."""
    import meshio
    import petscdeform
    dt, steps, every = 0.02, 10, 3
    args = SMALL + ["-steps", steps, "-dt", dt, "-damping", "0.1", "-pin", "0,-1", "-sheet_plane", "xz"] + DIRECT
    run(args + ["-output_every", every, "-output", "res.h5"], nranks=2, cwd=tmp_path)
    run(args + ["-output", "all.h5"], cwd=tmp_path)
    path = tmp_path / "res.h5"
    d = read_h5(path)
    full = read_h5(tmp_path / "all.h5")
    kept = [0, 3, 6, 9, 10]
    T = len(kept)
    # the frames written are the kept steps (the /step dataset), and the full run's every step
    assert list(d["step"]) == kept, d["step"]
    assert list(full["step"]) == list(range(steps + 1)), full["step"]
    M, N = 9, 7
    for name in ("position", "velocity"):
        assert d[name].shape == (T, N, M, 3)
        assert d["dtypes"][name] == np.float64
    assert d["time"].shape == (T,) and d["dtypes"]["time"] == np.float64
    assert np.allclose(d["time"], dt * np.array(kept), rtol=1e-14, atol=0)
    L = size_of(full["position"])
    assert np.abs(d["position"] - full["position"][kept]).max() <= 1e-11 * L
    assert np.abs(d["velocity"] - full["velocity"][kept]).max() <= 1e-11 * L / dt
    assert np.abs(d["position"][0] - rest_shape(M, N, plane="xz")).max() <= 1e-14 * L

    a = d["attrs"]
    assert a["program"] == "petscdeform"
    assert a["version"] == petscdeform.__version__
    assert a["petsc_version"] == ".".join(str(v) for v in PETSc.Sys.getVersion())
    assert int(a["mpi_ranks"]) == 2
    assert "-output_every 3" in a["options"].splitlines()
    assert "-damping 0.1" in a["options"].splitlines()
    assert float(a["option:-dt"]) == dt
    assert int(a["option:-steps"]) == steps
    assert a["option:-constraint_method"] == "row"          # a default, recorded too
    assert a["status"] == "completed"

    # XDMF through meshio
    xmf = tmp_path / "res.xmf"
    assert xmf.exists()
    with meshio.xdmf.TimeSeriesReader(str(xmf)) as reader:
        assert reader.num_steps == T
        points, cells = reader.read_points_cells()
        assert points.shape == (N * M, 3)
        assert np.array_equal(points, d["position"][0].reshape(-1, 3))
        quads = [c for c in cells if c.type == "quad"]
        assert len(quads) == 1 and quads[0].data.shape == ((M - 1) * (N - 1), 4)
        for k in range(T):
            t, _, _ = reader.read_data(k)
            assert t == pytest.approx(d["time"][k], rel=1e-14, abs=0)
    # every quad is a grid cell (4 distinct nodes, neighbours in natural order)
    q = quads[0].data
    m, n = q % M, q // M
    assert np.all(np.ptp(m, axis=1) == 1) and np.all(np.ptp(n, axis=1) == 1)
    assert len({tuple(sorted(r)) for r in q.tolist()}) == len(q)

    # XDMF by hand: frame k's geometry is frame k of /position (frame 0: /mesh/points)
    root = ET.parse(xmf).getroot()
    frames = root.find("Domain").find("Grid").findall("Grid")
    assert len(frames) == T
    for k, g in enumerate(frames):
        assert float(g.find("Time").get("Value")) == pytest.approx(d["time"][k], rel=1e-14, abs=0)
        item = g.find("Geometry").find("DataItem")
        dset, start, xyz = xdmf_geometry(item, path)
        if dset == "/mesh/points":
            assert k == 0, "only frame 0 may use /mesh/points"
        else:
            assert dset == "/position" and start == k, f"frame {k} refers to {dset}[{start}]"
        assert np.array_equal(xyz, d["position"][k].reshape(-1, 3)), f"XDMF frame {k} is not position[{k}]"


@pytest.mark.parametrize("length,times", [(["-t_final", "0.09"], [0.0, 0.03, 0.06, 0.09]),
                                          (["-steps", "0"], [0.0])], ids=["t_final", "zero_steps"])
def test_run_length(tmp_path, length, times):
    """-t_final T runs ceil(T/dt) steps (here exactly 3 at dt = 0.03) and
    -steps 0 writes the initial state only (first = last frame)."""
    run(SMALL + length + ["-dt", "0.03", "-output", "len.h5"] + DIRECT, cwd=tmp_path)
    d = read_h5(tmp_path / "len.h5")
    assert d["position"].shape[0] == len(times)
    assert np.allclose(d["time"], times, rtol=1e-14, atol=0)
    assert d["attrs"]["status"] == "completed"


def test_options_attribute_replays(tmp_path):
    """The 'options' root attribute lists every option as it was given, so a
    flag given without a value (-quiet, -monitor) appears as just its name."""
    run(SMALL + ["-steps", "1", "-monitor", "-output", "o.h5"] + DIRECT, cwd=tmp_path)
    lines = read_h5(tmp_path / "o.h5")["attrs"]["options"].splitlines()
    assert "-quiet" in lines and "-monitor" in lines, lines


# --------------------------------------------------------------------------
# 10. bad input
# --------------------------------------------------------------------------
BAD = [
    ("scene", ["-scene", "blob"], ["-scene"]),
    ("grid_x", ["-da_grid_x", "2"], ["-da_grid_x"]),
    ("dt_negative", ["-dt", "-0.1"], ["-dt"]),
    ("dt_nan", ["-dt", "nan"], ["-dt"]),
    ("steps_negative", ["-steps", "-5"], ["-steps"]),
    ("pin_outside", ["-da_grid_x", "9", "-pin", "9,0"], ["-pin"]),
    ("pin_odd", ["-pin", "0,1,2"], ["-pin"]),
    ("beta_and_xi", ["-beta", "5", "-xi", "1"], ["-beta", "-xi"]),
    ("mass_zero", ["-mass", "0"], ["-mass"]),
    ("eta_two", ["-eta", "0.3,0.4"], ["-eta"]),
    ("gravity_two", ["-gravity", "0,-9.8"], ["-gravity"]),
    ("integrator", ["-integrator", "leapfrog"], ["-integrator"]),
    ("constraint_method", ["-constraint_method", "glue"], ["-constraint_method"]),
    ("options_file", ["-options_file", "missing.opts"], ["-options_file"]),
    ("output", ["-output", "/nonexistent_dir/x.h5"], ["-output"]),
    ("output_every_zero", ["-output_every", "0"], ["-output_every"]),
    ("steps_and_t_final", ["-steps", "3", "-t_final", "1"], ["-t_final", "-steps"]),
    ("cg_with_row_pins", ["-pin", "0,0", "-ksp_type", "cg"], ["-constraint_method"]),
]


def bad_args(case):
    base = {"-da_grid_x": "9", "-da_grid_y": "7", "-steps": "2", "-output": "out.h5"}
    args = []
    for k, v in base.items():
        if k not in case:
            args += [k, v]
    return args + case


@pytest.mark.parametrize("case,names", [(c, n) for _, c, n in BAD], ids=[i for i, _, _ in BAD])
def test_bad_input(in_tmp, case, names):
    """Bad input is refused before anything runs: an InputError whose one-line
    message names the offending option, and no output file (an unwritable
    -output path creates nothing either).  In-process (run_case): the checks
    that need a real process are test_bad_input_end_to_end below."""
    input_error(bad_args(case), names, cwd=in_tmp)
    assert not os.path.exists("/nonexistent_dir/x.h5")


# exit status 2, one line on stderr, no traceback: one case of each path through
# main() (an options file read before PETSc starts, a bad value read by config,
# an output file that cannot be made) on 1 rank, and on 2 ranks the output file
# (rank 0 finds the error, every rank must stop; a bad obstacle file on 2 ranks:
# test_obstacles.py)
END_TO_END = [("options_file", 1), ("dt_negative", 1), ("output", 1), ("output", 2)]


@pytest.mark.parametrize("which,nranks", END_TO_END, ids=[f"{w}-{n}rank" for w, n in END_TO_END])
def test_bad_input_end_to_end(tmp_path, which, nranks):
    """The real program on bad input exits with status 2 and one 'petscdeform:
    error:' line naming the option, with no traceback, and creates no output
    file.  On 1 rank stderr holds that line only (app.py: 'Errors are one line on
    stderr'; an input error must not be followed by a warning that calls the
    user's other, valid options typos); on 2 ranks rank 0 prints it once
    (mpiexec adds its own notice)."""
    case, names = {i: (c, n) for i, c, n in BAD}[which]
    proc = run(bad_args(case), nranks=nranks, cwd=tmp_path, check=False)
    check_exit_2(proc, names, tmp_path, only_line=nranks == 1)
    assert not os.path.exists("/nonexistent_dir/x.h5")


# --------------------------------------------------------------------------
# 11. a failed solve
# --------------------------------------------------------------------------
FAIL = ["-ksp_type", "cg", "-pc_type", "none", "-ksp_max_it", "1", "-ksp_rtol", "1e-14"]


PINNED_CG = ["-pin", "0,-1,-1,-1", "-constraint_method", "symmetric"]   # CG needs a symmetric A


@pytest.mark.parametrize("start,nranks", [(["-initial_scale", "1.5"], 1),
                                          (PINNED_CG, 1),
                                          (PINNED_CG, 2)],
                         ids=["stretched", "pinned", "pinned-2ranks"])
def test_failed_solve(tmp_path, start, nranks):
    """A linear solve that cannot converge (CG limited to 1 iteration) stops the
    run with exit 3 and one error line naming the step k and its time k dt;
    the frames written before (steps 0..k-1) stay readable and finite, in the
    HDF5 file and through its XDMF sidecar, and the file's status says 'failed'.  (From rest with pins, A_1 = cI and step 1
    converges, so the failure comes at step 2 after 2 frames.)"""
    dt = 0.03
    proc = run(SMALL + FAIL + start + ["-steps", "5", "-dt", dt, "-output", "f.h5"],
               nranks=nranks, cwd=tmp_path, check=False)
    assert proc.returncode == 3, f"exit {proc.returncode}, stderr:\n{proc.stderr}"
    errs = error_lines(proc.stderr)
    assert len(errs) == 1, proc.stderr
    assert "Traceback" not in proc.stderr
    m = re.search(r"step (\d+) \(t = ([^,)]+)", errs[0])
    assert m, f"the message does not name the step and time: {errs[0]!r}"
    k, t = int(m.group(1)), float(m.group(2))
    assert 1 <= k <= 5 and t == pytest.approx(k * dt, rel=1e-5)
    d = read_h5(tmp_path / "f.h5")
    assert d["position"].shape[0] == k == d["time"].shape[0] == d["velocity"].shape[0]
    assert np.allclose(d["time"], dt * np.arange(k), rtol=1e-14, atol=0)
    assert np.all(np.isfinite(d["position"])) and np.all(np.isfinite(d["velocity"]))
    assert d["attrs"]["status"].startswith("failed")
    assert f"step {k}" in d["attrs"]["status"]
    import meshio
    with meshio.xdmf.TimeSeriesReader(str(tmp_path / "f.xmf")) as reader:
        assert reader.num_steps == k
        points, _ = reader.read_points_cells()
        assert np.array_equal(points, d["position"][0].reshape(-1, 3))
        assert [reader.read_data(i)[0] for i in range(k)] == pytest.approx(list(d["time"]), rel=1e-14)
    if "-pin" in start:
        assert k == 2


# --------------------------------------------------------------------------
# 12, 13. unused options, -help
# --------------------------------------------------------------------------
def test_misspelled_option_is_reported(tmp_path):
    """A typo (-stpes) does not stop a run, but is reported at exit as never
    used, naming the option; correctly spelled options are not reported."""
    proc = run(SMALL + ["-steps", "2", "-stpes", "3", "-output", "u.h5"], cwd=tmp_path)
    warn = [ln for ln in proc.stderr.splitlines() if "never used" in ln]
    assert len(warn) == 1, proc.stderr
    assert re.search(r"-stpes\b", warn[0])
    assert not re.search(r"-steps\b|-da_grid_x\b|-output\b|-quiet\b", warn[0]), warn[0]
    d = read_h5(tmp_path / "u.h5")
    assert d["position"].shape[0] == 3 and d["attrs"]["status"] == "completed"


HELP_DEFAULTS = {"-scene": "sheet", "-pin": "none", "-constraint_method": "row", "-output_every": "1",
                 "-dt": "0.03", "-eta": "0.3", "-mass": "1", "-damping": "0", "-gravity": "0,-9.8,0",
                 "-sheet_size": "1,1", "-sheet_plane": "xy", "-integrator": "semi-implicit",
                 "-steps": "100", "-xi": "0"}
HELP_NAMES = ["-da_grid_x", "-da_grid_y", "-origin", "-initial_scale", "-initial_velocity", "-beta",
              "-obstacle", "-t_final", "-output"]


def test_help(tmp_path):
    """-help lists every petscdeform option with its default (docs/interface.md's
    defaults), exits 0 and runs nothing."""
    from petscdeform.io.options import OPTIONS
    proc = run(["-help"], cwd=tmp_path, quiet=False)
    assert proc.returncode == 0
    lines = proc.stdout.splitlines()

    def line_of(name):
        found = [ln for ln in lines if re.match(r"\s*" + re.escape(name) + r"(\s|,|$)", ln)]
        assert found, f"{name} missing from -help"
        return found[0]

    for name, default in HELP_DEFAULTS.items():
        m = re.search(r"\[default: ([^\]]*)\]", line_of(name))
        assert m, f"no default shown for {name}"
        assert m.group(1).split()[0].strip("'\"") == default, f"{name}: default {m.group(1)!r}, want {default}"
    for name in HELP_NAMES + [o.name.split(",")[0] for o in OPTIONS]:
        line_of(name)
    assert not glob.glob(str(tmp_path / "*.h5"))
