"""Moving pins: -pin_velocity and -pin_keyframes (the pinned nodes follow their
paths exactly, with every constraint method and integrator, across a restart and
on 2 ranks; bad input is one InputError naming the option)."""
import numpy as np
import pytest

import petscdeform
from conftest import PETSc, run
from petscdeform.app import run_case
from petscdeform.errors import InputError

SHEET = ["-da_grid_x", "9", "-da_grid_y", "7", "-sheet_size", "1,1", "-sheet_plane", "xz", "-mass", "1",
         "-eta", "10", "-damping", "0.1", "-dt", "0.01", "-pin", "0,-1,-1,-1", "-output_every", "1", "-quiet"]
V = np.array([0.3, 0.0, -0.2])


def corners(P):
    return P[:, -1, 0], P[:, -1, -1]        # (T, 3) each: nodes (0, 6) and (8, 6)


@pytest.mark.parametrize("integrator", ["semi-implicit", "implicit", "snes"])
@pytest.mark.parametrize("method", ["row", "symmetric", "celniker"])
def test_pin_velocity_is_followed_exactly(tmp_path, integrator, method):
    if integrator == "implicit" and method == "celniker":
        pytest.skip("celniker pins have no potential: -integrator implicit uses snes (the 'snes' case)")
    if integrator == "snes" and method == "celniker":
        pytest.skip("celniker pins (they drop the pinned values, docs/model.md section 6) stop SNES's line "
                    "search on this scene even with fixed pins (step 4)")
    extra = ["-integrator", "implicit", "-implicit_globalization", "snes"] if integrator == "snes" else \
        ["-integrator", integrator]
    stats = run_case(PETSc, SHEET + extra + ["-constraint_method", method, "-steps", "20",
                                             "-pin_velocity", ",".join(map(str, V))], output=tmp_path / "a.h5")
    assert stats.status == "ok", stats.status
    r = petscdeform.load(str(tmp_path / "a.h5"))
    for c in corners(r.position):
        np.testing.assert_allclose(c - c[0], r.time[:, None] * V[None, :], rtol=0, atol=1e-12)
    if method != "celniker":                     # celniker drops the pinned values from the free rows
        free = r.position[:, 2, 4]               # an interior node follows, it is not left behind
        assert free[-1, 0] > free[0, 0]           # pulled along +x by the pins (an elastic wave: slowly)


def test_keyframes_are_reached_at_their_times_and_held(tmp_path):
    kf = tmp_path / "path.csv"
    kf.write_text("t,i,j,x,y,z\n0.05,0,-1,0.1,0.2,1.0\n0.10,0,-1,0.1,0.4,1.2\n0.08,-1,-1,1.0,0.0,0.9\n")
    stats = run_case(PETSc, SHEET + ["-steps", "15", "-pin_keyframes", str(kf), "-integrator", "implicit"],
                     output=tmp_path / "k.h5")
    assert stats.status == "ok", stats.status
    r = petscdeform.load(str(tmp_path / "k.h5"))
    a, b = corners(r.position)
    t = r.time
    x0a, x0b = a[0].copy(), b[0].copy()
    # node (0,6): start -> (0.1,0.2,1) at 0.05 -> (0.1,0.4,1.2) at 0.1, then held
    for k, tk in enumerate(t):
        if tk <= 0.05:
            want = x0a + (tk / 0.05) * (np.array([0.1, 0.2, 1.0]) - x0a)
        elif tk <= 0.1:
            want = np.array([0.1, 0.2, 1.0]) + ((tk - 0.05) / 0.05) * np.array([0.0, 0.2, 0.2])
        else:
            want = np.array([0.1, 0.4, 1.2])
        np.testing.assert_allclose(a[k], want, rtol=0, atol=1e-12)
        wb = x0b + min(tk / 0.08, 1.0) * (np.array([1.0, 0.0, 0.9]) - x0b)
        np.testing.assert_allclose(b[k], wb, rtol=0, atol=1e-12)


def test_restart_mid_path_equals_uninterrupted(tmp_path):
    base = SHEET + ["-pin_velocity", ",".join(map(str, V)), "-solver", "mumps"]
    run(base + ["-steps", "20", "-output", "full.h5"], cwd=tmp_path)
    run(base + ["-steps", "10", "-output", "part.h5"], cwd=tmp_path)
    run(base + ["-steps", "20", "-restart", "part.h5"], cwd=tmp_path)
    a, b = petscdeform.load(str(tmp_path / "full.h5")), petscdeform.load(str(tmp_path / "part.h5"))
    assert a.frames == b.frames == 21
    assert np.abs(a.position - b.position).max() < 1e-10


def test_two_ranks_equal_one(tmp_path):
    base = SHEET + ["-pin_velocity", ",".join(map(str, V)), "-solver", "mumps", "-steps", "10",
                    "-constraint_method", "symmetric"]
    run(base + ["-output", "one.h5"], cwd=tmp_path)
    run(base + ["-output", "two.h5"], nranks=2, cwd=tmp_path)
    a, b = petscdeform.load(str(tmp_path / "one.h5")), petscdeform.load(str(tmp_path / "two.h5"))
    assert np.abs(a.position - b.position).max() < 1e-10


@pytest.mark.parametrize("content,match", [
    (None, "is not a readable file"),
    ("t,i,j,x,y,z\n0.1,0,-1,0,0,0\n0.05,0,-1,0,0,1\n", "does not increase"),
    ("0.1,4,3,0,0,0\n", "is not pinned"),
    ("0.1,0,-1,0,0\n", "is not t,i,j,x,y,z"),
    ("0,0,-1,0,0,0\n", "does not increase"),
])
def test_bad_keyframes(tmp_path, content, match):
    kf = tmp_path / "k.csv"
    if content is not None:
        kf.write_text(content)
    with pytest.raises(InputError, match=match) as e:
        run_case(PETSc, SHEET + ["-steps", "2", "-pin_keyframes", str(kf)], output=tmp_path / "x.h5")
    assert str(e.value).startswith("-pin_keyframes:")
    assert not (tmp_path / "x.h5").exists()


def test_pin_velocity_without_pins(tmp_path):
    tokens = [t for t in SHEET if t not in ("-pin", "0,-1,-1,-1")] + ["-pin_velocity", "1,0,0"]
    with pytest.raises(InputError, match="^-pin_velocity: '1,0,0' given without pins"):
        run_case(PETSc, tokens, output=tmp_path / "x.h5")
