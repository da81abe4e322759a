"""-output_fields: the per-node point data written with each frame (docs/interface.md
sections 10 and 11): /stretch, /energy_density, /clearance (T, N, M) in natural
order whatever the number of ranks, and their declaration (with /velocity) in
each frame's XDMF Grid.
"""
import re
import xml.etree.ElementTree as ET

import h5py
import numpy as np
import pytest

from conftest import DIRECT, check_exit_2, input_error, read_h5, run, run_inprocess

# a 9 x 7 sheet hanging from two corners, falling onto a tilted plane
SCENE = ["-da_grid_x", 9, "-da_grid_y", 7, "-pin", "0,-1,-1,-1", "-mass", 0.1, "-steps", 8]
NORMAL = np.array([0.3, 1.0, 0.0])
POINT = np.array([0.0, -0.4, 0.0])
PLANE = ["-obstacle", "plane", "-obstacle_point", ",".join(map(str, POINT)),
         "-obstacle_normal", ",".join(map(str, NORMAL))]
FIELDS = ("stretch", "energy_density", "clearance")
MONITOR = re.compile(r"step (\d+) t=\S+ dt=\S+ stretch_max=\S+ E_kin=\S+ E_el=(\S+)")


def numpy_stretch(P, P0):
    """The largest stretch of each node's edges (up to four: to and from its a1 and
    a2 neighbours) on an open sheet."""
    s = np.zeros(P.shape[:2])
    l1 = np.linalg.norm(np.diff(P, axis=1), axis=-1) / np.linalg.norm(np.diff(P0, axis=1), axis=-1)
    l2 = np.linalg.norm(np.diff(P, axis=0), axis=-1) / np.linalg.norm(np.diff(P0, axis=0), axis=-1)
    s[:, :-1] = np.maximum(s[:, :-1], l1)
    s[:, 1:] = np.maximum(s[:, 1:], l1)
    s[:-1, :] = np.maximum(s[:-1, :], l2)
    s[1:, :] = np.maximum(s[1:, :], l2)
    return s


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    d = tmp_path_factory.mktemp("fields")
    out = {}
    for k in (1, 2):
        # MUMPS on both: the two runs' states agree to rounding
        proc = run(SCENE + PLANE + DIRECT + ["-monitor", "-output", d / f"r{k}.h5"], nranks=k)
        out[k] = (read_h5(d / f"r{k}.h5"), proc.stdout, d / f"r{k}.xmf")
    return out


def test_layout_and_ranks(runs):
    one, two = runs[1][0], runs[2][0]
    T = len(one["time"])
    assert T == 9
    for name in FIELDS:
        assert one[name].shape == (T, 7, 9) and one[name].dtype == np.float64, name
        # 2 ranks write the same natural-order arrays
        assert np.allclose(two[name], one[name], rtol=0, atol=1e-12), name
    assert one["attrs"]["option:-output_fields"] == "velocity,stretch,energy_density,clearance"


@pytest.mark.parametrize("k", [1, 2])
def test_stretch_is_the_edge_stretch(runs, k):
    data = runs[k][0]
    P = data["position"]
    for f in range(len(data["time"])):
        assert np.allclose(data["stretch"][f], numpy_stretch(P[f], P[0]), rtol=0, atol=1e-12), f
    assert np.all(data["stretch"][0] == pytest.approx(1.0, abs=1e-12))       # the rest shape


@pytest.mark.parametrize("k", [1, 2])
def test_energy_density_sums_to_monitor(runs, k):
    data, stdout, _ = runs[k]
    h1, h2 = data["attrs"]["h"]
    printed = {int(m.group(1)): float(m.group(2)) for m in MONITOR.finditer(stdout)}
    assert printed
    for f, step in enumerate(data["step"]):
        if int(step) in printed:
            total = h1 * h2 * data["energy_density"][f].sum()
            assert total == pytest.approx(printed[int(step)], rel=5e-6, abs=1e-12), step
    assert np.all(data["energy_density"] >= 0.0)
    assert np.all(data["energy_density"][0] == 0.0)         # starts at rest
    assert data["energy_density"][-1].sum() > 0.0


@pytest.mark.parametrize("k", [1, 2])
def test_clearance_is_the_plane_distance(runs, k):
    data = runs[k][0]
    u = NORMAL / np.linalg.norm(NORMAL)
    want = (data["position"] - POINT) @ u
    assert np.allclose(data["clearance"], want, rtol=0, atol=1e-14)
    assert np.allclose(data["clearance"].min(axis=(1, 2)), data["min_clearance"], rtol=0, atol=1e-14)


def test_xdmf_declares_the_fields(runs):
    data, _, xmf = runs[2]
    T = len(data["time"])
    grids = ET.parse(xmf).getroot().find("Domain/Grid").findall("Grid")
    assert len(grids) == T
    for k, g in enumerate(grids):
        attrs = {a.get("Name"): a for a in g.findall("Attribute")}
        assert list(attrs) == ["velocity", "stretch", "energy_density", "clearance"]
        for name in ("velocity",) + FIELDS:
            a, item = attrs[name], attrs[name].find("DataItem")
            vector = name == "velocity"
            assert a.get("AttributeType") == ("Vector" if vector else "Scalar") and a.get("Center") == "Node"
            assert item.get("Dimensions") == ("63 3" if vector else "63") and item.get("Format") == "HDF"
            assert item.text == f"r2.h5:/xdmf/frame{k}/{name}"
            # the virtual dataset it names is frame k of /<name>, without a copy
            with h5py.File(xmf.with_suffix(".h5"), "r") as f:
                view = f[f"xdmf/frame{k}/{name}"]
                assert view.is_virtual
                assert np.array_equal(view[()], data[name][k].reshape(63, -1).squeeze())
    # meshio reads every frame's point data
    import meshio
    with meshio.xdmf.TimeSeriesReader(str(xmf)) as reader:
        reader.read_points_cells()
        for k in range(T):
            t, point_data, _ = reader.read_data(k)
            assert t == data["time"][k]
            for name in ("velocity",) + FIELDS:
                assert np.array_equal(point_data[name], data[name][k].reshape(63, -1).squeeze()), (k, name)


def test_defaults_without_obstacle_and_none(tmp_path):
    run(SCENE + ["-steps", 2, "-output", tmp_path / "a.h5"])
    a = read_h5(tmp_path / "a.h5")
    assert "stretch" in a and "energy_density" in a and "clearance" not in a
    assert a["attrs"]["option:-output_fields"] == "velocity,stretch,energy_density"
    run(SCENE + PLANE + ["-steps", 2, "-output_fields", "none", "-output", tmp_path / "b.h5"])
    b = read_h5(tmp_path / "b.h5")
    for name in FIELDS:
        assert name not in b, name
    assert "velocity" in b                                   # restart needs it
    assert "<Attribute" not in (tmp_path / "b.xmf").read_text()
    with h5py.File(tmp_path / "b.h5", "r") as f:
        assert "xdmf" not in f
    assert b["attrs"]["option:-output_fields"] == "none"


def test_a_subset(in_tmp):
    run_inprocess(SCENE + ["-steps", 1, "-output_fields", "stretch", "-output", "c.h5"], check=True)
    c = read_h5(in_tmp / "c.h5")
    assert "stretch" in c and "energy_density" not in c
    text = (in_tmp / "c.xmf").read_text()
    assert 'Name="stretch"' in text and 'Name="velocity"' not in text


@pytest.mark.parametrize("value", ["stretch,bogus", "Stretch", ","])
def test_bad_name_in_process(in_tmp, value):
    input_error(SCENE + ["-output_fields", value], names=["-output_fields"],
                contains=["velocity, stretch, energy_density, clearance"], cwd=in_tmp)


def test_clearance_needs_an_obstacle(in_tmp):
    input_error(SCENE + ["-output_fields", "clearance"], names=["-output_fields", "-obstacle"], cwd=in_tmp)


def test_bad_name_exit_2(tmp_path):
    proc = run(SCENE + ["-output_fields", "stretch,strain"], cwd=tmp_path, check=False)
    line = check_exit_2(proc, names=["-output_fields"], cwd=tmp_path)
    assert "'strain'" in line and "energy_density" in line
