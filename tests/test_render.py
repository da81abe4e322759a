"""petscdeform.render: the still picture and the animation (-animate, -color).

The results file is made by the real program (a small two-pin sheet that falls
and swings, so the frames differ); the animation is read back with Pillow."""
import os
import subprocess
import sys

import h5py
import numpy as np
import pytest

from conftest import ROOT, SMALL, run

from petscdeform import render as R

PIL = pytest.importorskip("PIL.Image", reason="Pillow (python3-pil) writes the GIFs")

STEPS, EVERY = 12, 2


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    d = tmp_path_factory.mktemp("render")
    run(SMALL + ["-sheet_plane", "xz", "-pin", "0,-1,-1,-1", "-steps", str(STEPS),
                 "-output_every", str(EVERY), "-dt", "0.03", "-output", "s.h5"], cwd=d)
    return d / "s.h5"


def frames_in(path):
    with h5py.File(path, "r") as f:
        return int(f.attrs["frames"])


def render_cli(*args):
    return subprocess.run([sys.executable, "-m", "petscdeform.render", *map(str, args)],
                          cwd=ROOT, capture_output=True, text=True, timeout=120)


def check_refused(proc, *contains):
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("petscdeform.render: error: "), proc.stderr
    assert "Traceback" not in proc.stderr
    for text in contains:
        assert text in lines[0], lines[0]
    return lines[0]


def test_still_picture(results, tmp_path):
    out = tmp_path / "s.png"
    proc = render_cli(results, "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert PIL.open(out).format == "PNG"
    proc = render_cli(results, "-frame", "1", "-color", "stretch", "-o", tmp_path / "c.png")
    assert proc.returncode == 0, proc.stderr


def test_animation_has_every_frame_and_fixed_axes(results, tmp_path):
    T = frames_in(results)
    assert T == STEPS // EVERY + 1
    out = tmp_path / "s.gif"
    info = R.animate(str(results), str(out), dpi=50)
    assert PIL.open(out).n_frames == T == info["frames"]
    # the axes drawn on every picture are the same, and hold every frame
    assert len(info["frame_limits"]) == T
    assert all(lim == info["frame_limits"][0] for lim in info["frame_limits"])
    lo, hi = info["limits"]
    for (xl, yl, zl) in info["frame_limits"][:1]:
        for (a, b), l, h in zip((xl, yl, zl), lo, hi):
            assert a <= l + 1e-12 and h <= b + 1e-12
    # the limits are the bounding box of all frames (plot axes x, z, y)
    P = np.concatenate([R._load(str(results), [k]).position for k in range(T)]).reshape(-1, 3)
    np.testing.assert_allclose(lo, P[:, [0, 2, 1]].min(axis=0))
    np.testing.assert_allclose(hi, P[:, [0, 2, 1]].max(axis=0))
    assert hi[2] > lo[2]  # the sheet fell: the frames differ


def test_animation_command_line(results, tmp_path):
    out = tmp_path / "cli.gif"
    proc = render_cli(results, "-animate", "-dpi", "40", "-o", out)
    assert proc.returncode == 0, proc.stderr
    assert PIL.open(out).n_frames == frames_in(results)


@pytest.mark.parametrize("color", ["velocity", "stretch"])
def test_color_fields(results, tmp_path, color):
    out = tmp_path / f"{color}.gif"
    info = R.animate(str(results), str(out), color=color, dpi=40)
    assert PIL.open(out).n_frames == frames_in(results)
    vmin, vmax = info["color_range"]
    r = R._load(str(results), None)
    if color == "velocity":
        speed = np.linalg.norm(r.velocity, axis=-1)
        assert (vmin, vmax) == pytest.approx((speed.min(), speed.max()))
    else:
        assert vmin == pytest.approx(1.0)  # frame 0 is the rest shape
        assert vmax > 1.0


def test_node_stretch():
    rest = np.stack(np.meshgrid(np.arange(3.0), np.arange(2.0), indexing="xy") + [np.zeros((2, 3))],
                    axis=-1)  # (N=2, M=3, 3), unit edges
    P = rest.copy()
    P[:, 2, 0] += 1.0  # the last column's edges along m are twice as long
    s = R.node_stretch(P, R.edge_lengths(rest))
    np.testing.assert_allclose(s, [[1, 2, 2], [1, 2, 2]])


def test_color_dataset_from_file(results, tmp_path):
    """A (T, N, M) dataset is a -color field; a /stretch dataset replaces the computed one."""
    copy = tmp_path / "f.h5"
    copy.write_bytes(results.read_bytes())
    with h5py.File(copy, "a") as f:
        T, N, M = f["position"].shape[:3]
        for name in ("energy_density", "stretch"):          # the program writes both: replace them
            if name in f:
                del f[name]
        f["energy_density"] = np.arange(T * N * M, dtype=float).reshape(T, N, M)
        f["stretch"] = np.full((T, N, M), 3.0)
    assert R.color_choices(str(copy)) == ["height", "stretch", "velocity", "energy_density"]
    info = R.animate(str(copy), str(tmp_path / "e.gif"), color="energy_density", dpi=40)
    assert info["color_range"] == (0.0, T * N * M - 1.0)
    assert R.animate(str(copy), str(tmp_path / "t.gif"), color="stretch",
                     dpi=40)["color_range"] == (3.0, 3.0)


def test_bad_color_is_one_line_exit_2(results, tmp_path):
    out = tmp_path / "x.gif"
    line = check_refused(render_cli(results, "-animate", "-color", "nope", "-o", out),
                         "-color", "'nope'", "height, stretch, velocity")
    assert "min_clearance" not in line
    assert not out.exists()
    check_refused(render_cli(results, "-color", "nope", "-o", tmp_path / "x.png"), "-color")


def test_bad_animation_output(results, tmp_path, monkeypatch):
    check_refused(render_cli(results, "-animate", "-o", tmp_path / "x.avi"), ".gif or .mp4")
    check_refused(render_cli(results, "-o", tmp_path / "x.gif"), "-animate")
    # mp4 without ffmpeg: one line naming the package
    monkeypatch.setattr(R.shutil, "which", lambda name: None)
    with pytest.raises(R.RenderError, match="apt-get install ffmpeg"):
        R.animate(str(results), str(tmp_path / "x.mp4"))
    assert not (tmp_path / "x.mp4").exists()


@pytest.mark.skipif(not __import__("shutil").which("ffmpeg"), reason="ffmpeg is not installed")
def test_mp4(results, tmp_path):
    out = tmp_path / "s.mp4"
    R.animate(str(results), str(out), dpi=40)
    assert os.path.getsize(out) > 0


# the closing quads of a periodic direction: a welded seam and the torus are drawn closed,
# an open seam and a sheet are not (the results files of the real program, 1 step)
CLOSED = {"cylinder welded": (["-scene", "cylinder", "-seam", "welded"], (True, False)),
          "cylinder open": (["-scene", "cylinder", "-seam", "open"], (False, False)),
          "sphere welded": (["-scene", "sphere", "-seam", "welded"], (True, False)),
          "torus": (["-scene", "torus"], (True, True)),
          "sheet": ([], (False, False))}


@pytest.fixture(scope="module")
def closed_results(tmp_path_factory):
    d = tmp_path_factory.mktemp("closed")
    out = {}
    for k, (name, (args, _)) in enumerate(CLOSED.items()):
        run(["-da_grid_x", "8", "-da_grid_y", "5", "-steps", "1", "-dt", "0.01", "-eta", "1"] + args
            + ["-output", f"c{k}.h5"], cwd=d)
        out[name] = d / f"c{k}.h5"
    return out


@pytest.mark.parametrize("name", list(CLOSED))
def test_periodic_directions_draw_their_closing_quads(closed_results, name):
    import matplotlib.pyplot as plt
    from petscdeform import load
    a = load(closed_results[name])
    P = np.asarray(a.position[-1], float)
    N, M = P.shape[:2]
    periodic = R.periodic_directions(a.mesh_quads, M, N)
    assert periodic == CLOSED[name][1]
    fig = plt.figure()
    ax = R._axes(fig, 20, -60)
    surface = R._draw(ax, P, np.zeros((0, 2), np.int64), 20, -60, periodic=periodic)[0]
    drawn = surface._vec[:3].T.reshape(-1, 3)              # plot coordinates (x, z, y)
    plt.close(fig)
    # one facet per quad of the file, the closing ones included (and no more)
    assert len(surface.get_facecolor()) == len(a.mesh_quads)
    # every quad of the file is drawn: its centre is the centre of a drawn facet
    Q = P.reshape(-1, 3)[a.mesh_quads][..., [0, 2, 1]].mean(axis=1)
    corners = drawn.reshape(len(a.mesh_quads), -1, 3)
    centres = corners.mean(axis=1)
    gap = np.linalg.norm(Q[:, None, :] - centres[None, :, :], axis=-1).min(axis=1)
    assert gap.max() < 1e-9 * np.abs(P).max(), f"{name}: a quad of the file is not drawn"


def test_closed_grid():
    A = np.arange(12.0).reshape(3, 4)
    assert R.closed_grid(A, (False, False)).shape == (3, 4)
    B = R.closed_grid(A, (True, True))
    assert B.shape == (4, 5) and np.array_equal(B[:3, 4], A[:, 0]) and np.array_equal(B[3, :4], A[0])
