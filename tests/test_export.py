"""petscdeform.export: one mesh file per frame (obj, ply, stl, vtu + pvd).

A small results file is made by the real program (end to end), given a few
per-node datasets by h5py (the program writes none yet), exported to each
format and read back with meshio: positions (every format writes float64
exactly except that STL is ASCII with repr precision), connectivity, point
data, file names and order, -frames selection; bad input gives exit 2 and one
line (two cases end to end, the rest in-process through export.main).
"""
import os
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET

import h5py
import meshio
import numpy as np
import pytest

from conftest import ROOT, SMALL, run
from runner import child_env
from petscdeform import export as ex


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """sheet.h5: 9 x 7 nodes, 6 frames, with the program's per-node stretch and
    energy_density (T, N, M), plus a vector field (T, N, M, 3) and a (T,) dataset
    (that must not be exported as point data) added here."""
    d = tmp_path_factory.mktemp("export_src")
    run(SMALL + ["-steps", "5", "-pin", "0,-1", "-output", "sheet.h5"], cwd=d)
    path = d / "sheet.h5"
    with h5py.File(path, "r+") as f:
        T, N, M, _ = f["position"].shape
        rng = np.random.default_rng(1)
        f["normal_field"] = rng.random((T, N, M, 3))
        f["some_scalar"] = rng.random(T)
    with h5py.File(path, "r") as f:
        ref = {k: f[k][()] for k in ("position", "velocity", "time", "stretch", "energy_density",
                                     "normal_field")}
        ref["quads"] = f["mesh/quadrilaterals"][()]
    assert ref["position"].shape[0] == 6
    return path, ref


def do_export(path, fmt, out, frames=None, capsys=None):
    argv = [str(path), "-format", fmt, "-o", str(out)] + ([] if frames is None else ["-frames", frames])
    assert ex.main(argv) == 0
    if capsys is not None:
        lines = capsys.readouterr().out.strip().splitlines()
        assert len(lines) == 1 and str(out) in lines[0], lines
        return lines[0]


def mesh_files(out, ext):
    return sorted(f for f in os.listdir(out) if f.endswith("." + ext))


def check_frame(fmt, m, ref, k):
    P = ref["position"][k].reshape(-1, 3)
    Q = ref["quads"]
    if fmt == "stl":
        # meshio's STL reader merges equal points (np.unique): compare triangle corners
        assert [c.type for c in m.cells] == ["triangle"]
        tri = m.cells[0].data
        want = np.stack([Q[:, [0, 1, 2]], Q[:, [0, 2, 3]]], axis=1).reshape(-1, 3)
        assert tri.shape == want.shape
        np.testing.assert_allclose(m.points[tri], P[want], rtol=0, atol=1e-12)
        return
    assert [c.type for c in m.cells] == ["quad"]
    np.testing.assert_array_equal(m.cells[0].data, Q)
    np.testing.assert_allclose(m.points, P, rtol=0, atol=1e-12)
    V = ref["velocity"][k].reshape(-1, 3)
    if fmt == "ply":
        assert set(m.point_data) == {"vx", "vy", "vz"}
        np.testing.assert_allclose(np.column_stack([m.point_data[c] for c in ("vx", "vy", "vz")]),
                                   V, rtol=0, atol=1e-12)
    if fmt == "vtu":
        assert set(m.point_data) == {"velocity", "stretch", "energy_density", "normal_field"}
        np.testing.assert_allclose(m.point_data["velocity"], V, rtol=0, atol=1e-12)
        for name in ("stretch", "energy_density"):
            np.testing.assert_allclose(m.point_data[name].reshape(-1), ref[name][k].reshape(-1),
                                       rtol=0, atol=1e-12)
        np.testing.assert_allclose(m.point_data["normal_field"], ref["normal_field"][k].reshape(-1, 3),
                                   rtol=0, atol=1e-12)


@pytest.mark.parametrize("fmt", ["obj", "ply", "stl", "vtu"])
def test_every_frame(results, tmp_path, fmt, capsys):
    path, ref = results
    T = ref["position"].shape[0]
    out = tmp_path / "out"
    line = do_export(path, fmt, out, capsys=capsys)
    assert line.startswith(f"wrote {T} {fmt} files")
    names = mesh_files(out, fmt)
    assert names == [f"sheet_{k:06d}.{fmt}" for k in range(T)]
    for k, name in enumerate(names):
        check_frame(fmt, meshio.read(out / name), ref, k)
    if fmt == "ply":
        with open(out / names[0], "rb") as f:
            assert f.read(40).splitlines()[1].startswith(b"format binary_")
    expected = set(names) | ({"sheet.pvd"} if fmt == "vtu" else set())
    assert set(os.listdir(out)) == expected


def test_pvd_lists_files_and_times(results, tmp_path):
    path, ref = results
    out = tmp_path / "out"
    do_export(path, "vtu", out, frames="1::2")
    root = ET.parse(out / "sheet.pvd").getroot()
    assert root.get("type") == "Collection"
    ds = root.find("Collection").findall("DataSet")
    assert [d.get("file") for d in ds] == ["sheet_000001.vtu", "sheet_000003.vtu", "sheet_000005.vtu"]
    assert [float(d.get("timestep")) for d in ds] == [float(t) for t in ref["time"][1::2]]
    for d in ds:
        assert (out / d.get("file")).is_file()


@pytest.mark.parametrize("frames", ["1:5:2", "-2:", ":3", "::3", "-1", "2", "-4:-1", "0:100"])
@pytest.mark.parametrize("fmt", ["obj", "stl"])
def test_frames_selection(results, tmp_path, frames, fmt):
    path, ref = results
    T = ref["position"].shape[0]
    parts = [int(p) if p else None for p in frames.split(":")]
    if len(parts) == 1:
        want = [range(T)[parts[0]]]
    else:
        want = list(range(T))[slice(*parts)]
    out = tmp_path / "out"
    do_export(path, fmt, out, frames=frames)
    names = mesh_files(out, fmt)
    assert names == [f"sheet_{k:06d}.{fmt}" for k in want]
    for k, name in zip(want, names):
        check_frame(fmt, meshio.read(out / name), ref, k)


def test_frames_negative_end_to_end(results, tmp_path):
    """'-frames -3:' on a real command line (argparse would take '-3:' for an option)."""
    path, ref = results
    out = tmp_path / "out"
    proc = subprocess.run([sys.executable, "-m", "petscdeform.export", str(path), "-format", "ply",
                           "-o", str(out), "-frames", "-3:"], cwd=ROOT, env=child_env(),
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert proc.stderr == ""
    assert proc.stdout.strip().splitlines() == [f"wrote 3 ply files to {out}"]
    assert mesh_files(out, "ply") == ["sheet_000003.ply", "sheet_000004.ply", "sheet_000005.ply"]


def test_partial_file_exports_complete_frames(results, tmp_path):
    """A killed run's file: the `frames` attribute counts the complete frames."""
    path, ref = results
    p = tmp_path / "partial.h5"
    shutil.copy(path, p)
    with h5py.File(p, "r+") as f:
        f.attrs["frames"] = 4
    out = tmp_path / "out"
    do_export(p, "obj", out)
    assert mesh_files(out, "obj") == [f"partial_{k:06d}.obj" for k in range(4)]
    out2 = tmp_path / "out2"
    do_export(p, "obj", out2, frames="-1")
    assert mesh_files(out2, "obj") == ["partial_000003.obj"]


# ---- bad input -------------------------------------------------------------------------

def refused(argv, capsys, names=(), contains=()):
    with pytest.raises(SystemExit) as info:
        sys.exit(ex.main([str(a) for a in argv]))
    assert info.value.code == 2
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1, cap.err
    assert lines[0].startswith("petscdeform.export: error: "), lines[0]
    assert "Traceback" not in cap.err
    assert cap.out == ""
    for n in names:
        assert n in lines[0], (n, lines[0])
    for c in contains:
        assert c in lines[0], (c, lines[0])
    return lines[0]


def test_bad_format(results, tmp_path, capsys):
    path, _ = results
    refused([path, "-format", "fbx", "-o", tmp_path / "o"], capsys, names=["-format"],
            contains=["fbx", "obj, ply, stl, vtu"])
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("frames", ["1:2:0", "1:2:-1", "a:b", "1:2:3:4", "", "1.5", "4:2", "10",
                                    "-7", "100:"])
def test_bad_frames(results, tmp_path, capsys, frames):
    path, _ = results
    refused([path, "-format", "obj", "-o", tmp_path / "o", "-frames", frames], capsys,
            names=["-frames"])
    assert not (tmp_path / "o").exists()


def test_missing_and_not_results_file(tmp_path, capsys):
    refused([tmp_path / "none.h5", "-format", "obj", "-o", tmp_path / "o"], capsys,
            contains=["none.h5", "no such file", "accepted"])
    txt = tmp_path / "text.h5"
    txt.write_text("not hdf5\n")
    refused([txt, "-format", "obj", "-o", tmp_path / "o"], capsys, contains=["text.h5", "accepted"])
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f["x"] = np.zeros(3)
    refused([other, "-format", "vtu", "-o", tmp_path / "o"], capsys,
            contains=["other.h5", "not a petscdeform results file"])
    assert not (tmp_path / "o").exists()


def test_unwritable_output(results, tmp_path, capsys):
    path, _ = results
    afile = tmp_path / "afile"
    afile.write_text("x")
    refused([path, "-format", "obj", "-o", afile], capsys, names=["-o"], contains=["directory"])
    refused([path, "-format", "obj", "-o", afile / "sub"], capsys, names=["-o"])


def test_missing_arguments(results, tmp_path, capsys):
    path, _ = results
    refused([path, "-format", "obj"], capsys, names=["-o"])
    refused([path, "-o", tmp_path / "o"], capsys, names=["-format"])
    refused([path, "-format", "obj", "-o", tmp_path / "o", "-bogus", "1"], capsys, contains=["-bogus"])


@pytest.mark.parametrize("args,name", [(["-format", "dae"], "-format"),
                                       (["-format", "obj", "-frames", "::0"], "-frames")])
def test_bad_input_end_to_end(results, tmp_path, args, name):
    path, _ = results
    out = tmp_path / "o"
    proc = subprocess.run([sys.executable, "-m", "petscdeform.export", str(path), "-o", str(out)] + args,
                          cwd=ROOT, env=child_env(), capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stdout == ""
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("petscdeform.export: error: "), proc.stderr
    assert name in lines[0]
    assert "Traceback" not in proc.stderr
    assert not out.exists()


@pytest.mark.skipif(shutil.which("pvpython") is None, reason="pvpython not installed")
def test_paraview_reads_pvd(results, tmp_path):
    """ParaView (pvpython, offscreen) opens the .pvd: the selected frames' times, the grid, the fields."""
    path, ref = results
    out = tmp_path / "out"
    do_export(path, "vtu", out, frames="::2")
    script = tmp_path / "pv.py"
    script.write_text(
        "from paraview.simple import OpenDataFile, servermanager\n"
        f"r = OpenDataFile({str(out / 'sheet.pvd')!r})\n"
        "r.UpdatePipeline()\n"
        "print('times', *r.TimestepValues)\n"
        "d = servermanager.Fetch(r)\n"
        "pd = d.GetPointData()\n"
        "print('sizes', d.GetNumberOfPoints(), d.GetNumberOfCells())\n"
        "print('arrays', *sorted(pd.GetArrayName(i) for i in range(pd.GetNumberOfArrays())))\n")
    proc = subprocess.run(["pvpython", "--force-offscreen-rendering", str(script)],
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    got = {ln.split()[0]: ln.split()[1:] for ln in proc.stdout.splitlines() if ln.strip()}
    np.testing.assert_allclose([float(t) for t in got["times"]], ref["time"][::2], rtol=1e-12)
    N, M = ref["position"].shape[1:3]
    assert got["sizes"] == [str(N * M), str(len(ref["quads"]))]
    assert got["arrays"] == sorted(["velocity", "stretch", "energy_density", "normal_field"])
