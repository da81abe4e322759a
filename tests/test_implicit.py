"""The fully implicit integrator (-integrator implicit, petscdeform/newton.py) through
the real program, on the paper's Figure 1 sheet at h = 1/20 (docs/model.md section 9):
options/fig1_two_pins.opts with -sheet_size 1,1 (21 x 21 nodes, xz plane, pins
0,-1 and -1,-1, eta 0.3, dt 0.03), mass 0.01 and damping 0.005 (the options file's
gamma/mu = 0.5 /s).  S = mu h^2/(eta dt^2) = 0.093: the semi-implicit scheme blows
up within a few steps; the implicit one settles.
"""
import os
import re

import numpy as np
import pytest

from conftest import DIRECT, FIG1, OPTIONS_DIR, input_error, read_h5, run, run_inprocess

H20 = ["-options_file", FIG1, "-sheet_size", "1,1", "-mass", "0.01", "-damping", "0.005"]
H = 1.0 / 20
STEPS = 600                 # 18 s: the sheet falls, swings and comes to rest
EVERY = 10


def edge_stretch(pos):
    """Largest edge length over the rest length h, per frame (T,)."""
    e1 = np.linalg.norm(np.diff(pos, axis=2), axis=-1).max(axis=(1, 2))
    e2 = np.linalg.norm(np.diff(pos, axis=1), axis=-1).max(axis=(1, 2))
    return np.maximum(e1, e2) / H


@pytest.fixture(scope="module")
def settled(tmp_path_factory):
    d = tmp_path_factory.mktemp("implicit")
    proc = run(H20 + ["-integrator", "implicit", "-steps", STEPS, "-output_every", EVERY,
                      "-output", "h20.h5"], cwd=d, quiet=False, timeout=300)
    return proc, read_h5(d / "h20.h5")


def test_implicit_settles_the_h20_sheet(settled):
    """Completed; every frame finite; the largest edge stretch stays bounded (< 2;
    docs/model.md 9 reports 1.6); the pins never move; the sheet ends hanging below its
    pins (lowest node ~1.18 below them: a 1 m sheet stretched by its weight) and at
    rest: over the last 10% of the run the fastest node moves at under 1% of the
    peak speed of the fall, and the shape changes by under 5e-3 of the sheet size
    (measured: 2e-3, against displacements of 1.2 during the fall)."""
    proc, d = settled
    assert d["attrs"]["status"] == "completed"
    assert d["attrs"]["integrator"] == "implicit"
    m = re.search(r"(\d+) Newton, (\d+) linear iterations", proc.stdout)
    assert m, proc.stdout
    newton = int(m.group(1))
    assert STEPS <= newton <= 4 * STEPS, f"{newton / STEPS:.2f} Newton iterations per step"
    pos, vel, t = d["position"], d["velocity"], d["time"]
    assert pos.shape == (STEPS // EVERY + 1, 21, 21, 3) and abs(t[-1] - 0.03 * STEPS) < 1e-9
    assert np.isfinite(pos).all() and np.isfinite(vel).all()
    st = edge_stretch(pos)
    assert st.max() < 2.0, f"max stretch {st.max():.3g}"
    assert np.array_equal(pos[:, -1, 0], np.broadcast_to(pos[0, -1, 0], pos[:, -1, 0].shape))
    assert np.array_equal(pos[:, -1, -1], np.broadcast_to(pos[0, -1, -1], pos[:, -1, -1].shape))
    drop = pos[0, -1, 0, 1] - pos[-1, ..., 1].min()          # gravity is -y
    assert 1.0 < drop < 1.5, drop
    speed = np.linalg.norm(vel, axis=-1).max(axis=(1, 2))
    tail = t >= 0.9 * t[-1]
    assert speed[tail].max() < 1e-2 * speed.max(), (speed[tail].max(), speed.max())
    assert np.abs(pos[tail] - pos[-1]).max() < 5e-3


def test_implicit_same_state_on_2_ranks(settled, tmp_path):
    """On 2 ranks (default solver, GMRES + block Jacobi ILU, which differs with the
    decomposition) the implicit run passes through the same states as on 1 rank:
    the frame at t = 2.4 s, after the fall and the first swing, agrees to 1e-6 of
    the sheet size (measured 4e-10 over the whole 600 steps).  2 ranks run 80 steps
    only, to keep the suite fast on a 2-core machine."""
    _, d1 = settled
    steps = 80
    run(H20 + ["-integrator", "implicit", "-steps", steps, "-output_every", EVERY, "-output", "r2.h5"],
        nranks=2, cwd=tmp_path, timeout=300)
    d2 = read_h5(tmp_path / "r2.h5")
    assert d2["attrs"]["mpi_ranks"] == 2
    k = steps // EVERY
    assert abs(d2["time"][-1] - d1["time"][k]) < 1e-12
    assert np.abs(d2["position"][-1] - d1["position"][k]).max() < 1e-6
    assert np.abs(d2["position"] - d1["position"][:k + 1]).max() < 1e-6


def test_semi_implicit_stops_with_finite_frames(tmp_path):
    """The paper's scheme on the same scene stops (exit 3) with one line naming the
    step, its time and the cause (the stretch bound); every frame written is finite
    and the file says 'failed'."""
    proc = run(H20 + ["-steps", STEPS, "-output_every", 1, "-output", "semi.h5"], cwd=tmp_path, check=False)
    assert proc.returncode == 3, proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    m = re.search(r"step (\d+) \(t = ([0-9.e+-]+), dt = 0.03\): (.*)", lines[0])
    assert m, lines[0]
    step = int(m.group(1))
    assert step < 50 and abs(float(m.group(2)) - 0.03 * step) < 1e-9
    assert "max_stretch" in m.group(3) or "did not converge" in m.group(3) or "not finite" in m.group(3)
    d = read_h5(tmp_path / "semi.h5")
    assert d["position"].shape[0] == step            # frames 0 .. step-1
    assert np.isfinite(d["position"]).all() and np.isfinite(d["velocity"]).all()
    assert d["attrs"]["status"].startswith(f"failed: step {step}")


def test_snes_ksp_pc_options_reach_the_newton_solver(tmp_path):
    """-snes_*, -ksp_*, -pc_* options configure the implicit step: a trust-region
    Newton with MUMPS LU (named in the file's solver attribute and the final line)
    and -monitor's per-step Newton counts; it reaches the default solver's state to
    1e-6 after 20 steps of the fall."""
    base = H20 + ["-integrator", "implicit", "-steps", "20", "-output_every", "20"]
    run(base + ["-output", "a.h5"], cwd=tmp_path)
    proc = run(base + ["-output", "b.h5", "-snes_type", "newtontr", "-monitor"] + DIRECT,
               cwd=tmp_path, quiet=False)
    a, b = read_h5(tmp_path / "a.h5"), read_h5(tmp_path / "b.h5")
    assert b["attrs"]["solver"].startswith("newtontr+preonly+lu(mumps)"), b["attrs"]["solver"]
    assert "newtontr+preonly+lu(mumps)" in proc.stdout
    steps = re.findall(r"^step (\d+) .* newton_its=(\d+)", proc.stdout, re.M)
    assert [int(s) for s, _ in steps] == list(range(1, 21)) and all(int(n) >= 1 for _, n in steps)
    assert np.abs(a["position"][-1] - b["position"][-1]).max() < 1e-6


def test_symmetric_only_solver_refused_on_a_nonsymmetric_jacobian(in_tmp):
    """CG needs a symmetric Jacobian: on the SNES path with the paper's pin rows (or
    xi) it is not, and the run is refused up front (one line naming the cause and
    what works; in-process); with -constraint_method symmetric the membrane
    Jacobian is symmetric and CG runs.  The potential path (the default) solves row
    pins as symmetric ones (the same solution), so CG runs there with row pins."""
    base = H20 + ["-integrator", "implicit", "-steps", "3", "-implicit_globalization", "snes"]
    input_error(base + ["-ksp_type", "cg", "-output", "x.h5"], ["-integrator"],
                ["non-symmetric", "-constraint_method symmetric"], cwd=in_tmp)
    stats = run_inprocess(base + ["-ksp_type", "cg", "-pc_type", "jacobi", "-constraint_method", "symmetric",
                                  "-output", "y.h5"])
    assert stats.status == "ok" and stats.steps == 3
    assert read_h5(in_tmp / "y.h5")["attrs"]["status"] == "completed"
    stats = run_inprocess(base[:-2] + ["-ksp_type", "cg", "-pc_type", "jacobi", "-output", "z.h5"])
    z = read_h5(in_tmp / "z.h5")
    assert stats.status == "ok" and z["attrs"]["status"] == "completed"
    assert "newton-trust(potential)+cg" in z["attrs"]["solver"]   # the shifted (LM) trust region


def test_trust_region_completes_where_the_line_search_stops(in_tmp):
    """The peer implementation's scene (options/peer_sheet.opts) at 65^2: SNES's
    line search on the residual stops at step 14; the default trust region on the
    step's potential takes those steps (and the run's 100 steps at 65^2, 97^2 and
    129^2: docs/implicit.md) without a reduction of dt."""
    base = ["-options_file", os.path.join(OPTIONS_DIR, "peer_sheet.opts"), "-da_grid_x", "65", "-da_grid_y", "65",
            "-steps", "16", "-output_every", "16", "-quiet"]
    snes = run_inprocess(base + ["-implicit_globalization", "snes", "-output", "snes.h5"])
    assert snes.failure is not None and snes.failure.step <= 16, snes.status
    trust = run_inprocess(base + ["-output", "trust.h5"])
    assert trust.status == "ok" and trust.steps == 16 and trust.reductions == 0
    assert "newton-trust" in trust.solver
    P = read_h5(in_tmp / "trust.h5")["position"]
    assert np.all(np.isfinite(P)) and P[-1][..., 1].min() < P[0][..., 1].min()   # it fell


def test_acceleration_predictor_follows_accepted_steps_only():
    """Implicit.displacement with predictor 'acceleration': dt V at the first step and
    after a jump (no accepted step ending where this one starts); dt V + dt^2 (V - V')/dt'
    after an accepted one (V', dt' its); a retry from the same start (the check rejected
    the attempt, -adapt halves dt) keeps that history; forget_history (a frame) drops it;
    'velocity' is dt V bitwise, 'position' 0."""
    from petscdeform.timestep.newton import Implicit
    integ = object.__new__(Implicit)
    integ.predictor = "acceleration"
    rng = np.random.default_rng(2)
    V0, V1, V2 = (rng.normal(size=(5, 3)) for _ in range(3))
    assert np.array_equal(integ.displacement(None, V0, 0.1, t=0.1), V0 * 0.1)      # no history
    d = integ.displacement(None, V1, 0.1, t=0.2)                                  # after 0 -> 0.1
    np.testing.assert_allclose(d, 0.1 * V1 + 0.1 * (V1 - V0), rtol=1e-14)
    d = integ.displacement(None, V1, 0.05, t=0.15)                                # a retry at dt/2
    np.testing.assert_allclose(d, 0.05 * V1 + (0.05 ** 2 / 0.1) * (V1 - V0), rtol=1e-14)
    d = integ.displacement(None, V2, 0.05, t=0.2)                                 # after 0.1 -> 0.15
    np.testing.assert_allclose(d, 0.05 * V2 + (0.05 ** 2 / 0.05) * (V2 - V1), rtol=1e-14)
    assert np.array_equal(integ.displacement(None, V2, 0.05, t=0.9), 0.05 * V2)   # a jump
    integ.displacement(None, V1, 0.05, t=0.95)
    integ.forget_history()
    assert np.array_equal(integ.displacement(None, V2, 0.05, t=1.0), 0.05 * V2)   # after a frame
    integ.predictor = "velocity"
    assert np.array_equal(integ.displacement(None, V2, 0.05, t=1.05), V2 * 0.05)
    integ.predictor = "position"
    assert not integ.displacement(None, V2, 0.05, t=1.1).any()


@pytest.mark.parametrize("globalization", ["trust", "snes"])
def test_acceleration_predictor_restarts_exactly(in_tmp, globalization):
    """With the 'acceleration' guess (runs/stability/predictor.py) a run restarted from a
    frame takes the same steps as the run that wrote it: the history starts afresh after
    every frame written.  Control: the guess does change the iterates (the same run with
    'velocity' differs, at the Newton tolerance's level)."""
    import petscdeform
    from petscdeform.app import run_case
    from conftest import PETSc

    def with_guess(kind):
        def prepare(sim):
            sim.integrator.predictor = kind
        return prepare

    base = H20 + ["-integrator", "implicit", "-implicit_globalization", globalization, "-da_grid_x", "11",
                  "-da_grid_y", "11", "-output_every", "6", "-quiet"]
    assert run_case(PETSc, base + ["-steps", "18"], output="full.h5", prepare=with_guess("acceleration")).status == "ok"
    assert run_case(PETSc, base + ["-steps", "12"], output="part.h5", prepare=with_guess("acceleration")).status == "ok"
    assert run_case(PETSc, base + ["-steps", "18", "-restart", "part.h5"], output="part.h5",
                    prepare=with_guess("acceleration")).status == "ok"
    assert run_case(PETSc, base + ["-steps", "18"], output="vel.h5", prepare=with_guess("velocity")).status == "ok"
    a, b, v = (petscdeform.load(f) for f in ("full.h5", "part.h5", "vel.h5"))
    assert a.frames == b.frames == 4
    assert np.array_equal(a.position, b.position)
    assert np.abs(a.position[-1] - v.position[-1]).max() > 0.0


@pytest.mark.parametrize("extra", [[], ["-obstacle", "plane", "-obstacle_point", "0,-0.6,0", "-obstacle_normal", "0,1,0"],
                                   ["-pin_velocity", "0.1,0,0"], ["-implicit_globalization", "snes"],
                                   ["-implicit_globalization", "snes", "-snes_linesearch_type", "bt"],
                                   ["-implicit_globalization", "snes", "-snes_type", "newtontr"]],
                         ids=["pins", "floor", "moving-pins", "snes", "snes-bt", "snes-newtontr"])
def test_step_check_takes_the_residuals_stretch(in_tmp, extra):
    """The implicit steps give the step check their result's largest stretch from the
    last residual (StepResult.stretch; SNES with newtonls only): the frames are bitwise those of a run whose
    check computes it itself, and the run's largest stretch the same to roundoff (with
    moving pins, wherever the iterate put them exactly at their targets; elsewhere the
    check computes it)."""
    import petscdeform
    from petscdeform.app import run_case
    from conftest import PETSc
    seen = {}

    def untracked(sim):
        sim.integrator.system.stretch_weights = None

    def tracked(sim):
        seen["integ"] = sim.integrator
        orig = sim.check.stretch

        def spy(Rg, before=None, floor=0.0, known=None):
            seen.setdefault("known", []).append(known)
            return orig(Rg, before, floor, known)
        sim.check.stretch = spy
    base = H20 + ["-integrator", "implicit", "-da_grid_x", "11", "-da_grid_y", "11", "-steps", "12",
                  "-output_every", "4", "-quiet"] + extra
    a = run_case(PETSc, base, output="a.h5", prepare=tracked)
    b = run_case(PETSc, base, output="b.h5", prepare=untracked)
    assert a.status == b.status == "ok"
    fa, fb = petscdeform.load("a.h5"), petscdeform.load("b.h5")
    assert np.array_equal(fa.position, fb.position) and np.array_equal(fa.velocity, fb.velocity)
    known = seen["known"]
    assert len(known) == 12
    if "newtontr" in extra:
        assert all(k is None for k in known)                   # (not newtonls: the check's own)
    elif "-pin_velocity" not in extra:
        assert all(k is not None for k in known)
    assert abs(a.max_stretch - b.max_stretch) <= 1e-14 * b.max_stretch and a.max_stretch > 1.0
