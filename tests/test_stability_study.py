"""The stability study's own machinery (runs/stability/): its numpy energies against the
program's -monitor, one study run of each outcome through run_case, and the outcome
categories.  A few seconds."""
import os
import re
import sys

import numpy as np
import pytest

from conftest import FIG1, ROOT, run_inprocess

STABILITY = os.path.join(ROOT, "runs", "stability")
if STABILITY not in sys.path:
    sys.path.insert(0, STABILITY)

import energy  # noqa: E402
import report  # noqa: E402
import study  # noqa: E402

SCENE = ["-options_file", FIG1]
MONITOR = re.compile(r"step (\d+) t=(\S+) dt=\S+ stretch_max=(\S+) E_kin=(\S+) E_el=(\S+)")


@pytest.mark.parametrize("extra", [[], ["-beta", "1e4"], ["-xi", "1e3"],
                                   ["-eta", "0.3,0.2,0.5", "-initial_scale", "1.2", "-sheet_size", "150,200"]],
                         ids=["membrane", "beta", "xi", "anisotropic"])
def test_energy_matches_monitor(tmp_path, capsys, extra):
    """energy.py (docs/model.md's energy, written independently) gives -monitor's kinetic and
    elastic energies and max stretch for the last frame, to its 6 printed digits (%.6g:
    half a unit in the 6th digit is at most 5e-6 relative).  In-process: -monitor's
    lines are this process's stdout."""
    capsys.readouterr()
    run_inprocess(SCENE + ["-steps", "20", "-output_every", "20", "-monitor", "-output", "e.h5"] + extra,
                  cwd=tmp_path, check=True)
    out = capsys.readouterr().out
    last = [m for m in map(MONITOR.match, out.splitlines()) if m][-1]
    assert int(last.group(1)) == 20
    t, st, ke, el = (float(last.group(i)) for i in (2, 3, 4, 5))
    assert ke > 0 and el > 0
    e = energy.file_energies(str(tmp_path / "e.h5"))
    assert e["finite"] and abs(e["time"][-1] - t) < 1e-9
    assert e["E_kin"][-1] == pytest.approx(ke, rel=5e-6)
    assert e["E_el"][-1] == pytest.approx(el, rel=5e-6)
    assert e["stretch"][-1] == pytest.approx(st, rel=5e-6)
    if "-initial_scale" in extra:           # a scaled start is stretched ...
        assert e["E_el"][0] > 0.0
    else:                                   # ... the rest shape is force-free
        assert e["E_el"][0] == 0.0


def test_energy_rigid_motion_is_zero():
    """A rigidly moved and rotated sheet has no elastic energy; a uniform stretch by s
    has 1/4 eta (s^2 - 1)^2 (G11 and G22 terms) per node where defined."""
    M, N, h = 7, 5, 0.5
    en = energy.SheetEnergy(M, N, h, h, mass=2.0, eta=(0.3, 0.3, 0.3))
    mm, nn = np.meshgrid(np.arange(M) * h, np.arange(N) * h)
    flat = np.stack([mm, np.zeros_like(mm), nn], -1)
    c, s = np.cos(0.7), np.sin(0.7)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert abs(en.elastic(flat @ rot.T + [1.0, 2.0, 3.0])) < 1e-12
    sc = 1.3
    expect = h * h * 0.25 * 0.3 * (sc ** 2 - 1) ** 2 * ((M - 1) * N + M * (N - 1))
    assert en.elastic(sc * flat) == pytest.approx(expect, rel=1e-12)
    V = np.ones((N, M, 3))
    assert en.kinetic(V) == pytest.approx(0.5 * 2.0 * h * h * 3 * M * N)


def test_study_records_each_outcome(tmp_path, petsc):
    """Through run_case: the Figure 1 sheet at h = 1/20 stops with the semi-implicit
    scheme (a blow-up, finite frames), completes with the implicit one, and -adapt
    records its reductions."""
    case = study.Case("t", "test", size=1.0, mass=0.01, damping=0.005, steps=12, dt_min_div=4)
    rows = {}
    for integ, adapt in (("semi-implicit", False), ("semi-implicit", True), ("implicit", False)):
        out = str(tmp_path / f"{integ}{adapt}.h5")
        stats, status = study.run_one(petsc, case.tokens() + ["-output_every", "1"], out, integ, adapt, case.dt_min)
        rows[integ, adapt] = study.record(case, integ, adapt, stats, status, out, 0.0)
    semi = rows["semi-implicit", False]
    assert semi["outcome"] == "stopped" and semi["reason"].startswith("stretch ") and "step 6" in semi["reason"]
    assert semi["frames_finite"] == 1 and semi["steps"] == 5
    ad = rows["semi-implicit", True]
    assert ad["reductions"] > 0 and "at dt_min" in ad["reason"]        # dt/4 is not enough here
    imp = rows["implicit", False]
    assert imp["outcome"] == "completed" and imp["steps"] == 12 and imp["newton_its"] >= 12
    assert 1.0 < imp["max_stretch"] < 3.0 and imp["frames_finite"] == 1
    assert imp["E_total"] == pytest.approx(imp["E_kin"] + imp["E_el"])
    assert report.category(imp) == "bounded" and report.category(semi) == "stopped"
    assert study.case_key(semi) == ("t", "semi-implicit", "0")


def test_categories():
    """blown = held at >= 90% of -max_stretch; diverging = a semi-implicit run whose
    stretch is over 1.5x the implicit one's; settled = ke_tail < 1e-2."""
    base = dict(case="c", integrator="semi-implicit", adapt="0", outcome="completed", reductions="0",
                max_stretch="2.0", ke_tail="0.5")
    imp = dict(base, integrator="implicit", max_stretch="2.0")
    assert report.category(base) == "bounded"
    assert report.category(dict(base, ke_tail="0.001")) == "settled"
    assert report.category(dict(base, outcome="adapted (3 reductions)", reductions="3")) == "adapted"
    assert report.category(dict(base, outcome="adapted (3 reductions)", max_stretch="99.5")) == "blown"
    assert report.category(dict(base, max_stretch="3.2"), imp) == "diverging"
    assert report.category(dict(base, max_stretch="2.9"), imp) == "bounded"
    assert report.category(dict(base, outcome="stopped")) == "stopped"
    assert report.category(dict(base, outcome="unavailable")) == "unavailable"
    rows = report.categorize([dict(base, max_stretch="5"), imp], report.case_key)
    assert [r["category"] for r in rows] == ["diverging", "bounded"]


def test_floor_steps_are_recorded(tmp_path, petsc):
    """With -dt_min = dt, -adapt cannot halve: a step beyond -adapt_max_change is
    accepted at the floor and counted (petscdeform b660ec1), so the run is the fixed-dt
    run bitwise, and the study records the count."""
    case = study.Case("t", "test", steps=40, dt_min_div=1)
    rows = {}
    for adapt in (False, True):
        out = str(tmp_path / f"f{int(adapt)}.h5")
        extra = ["-adapt_max_change", "0.001", "-output_every", "40"]
        stats, status = study.run_one(petsc, case.tokens() + extra, out, "semi-implicit", adapt, case.dt_min)
        rows[adapt] = (study.record(case, "semi-implicit", adapt, stats, status, out, 0.0), out)
    fixed, adapt = rows[False][0], rows[True][0]
    assert fixed["outcome"] == adapt["outcome"] == "completed" and fixed["floor_steps"] == 0
    assert 0 < adapt["floor_steps"] <= adapt["steps"] == 40 and adapt["reductions"] == 0
    _, P0, _ = study.read_frames(rows[False][1])
    _, P1, _ = study.read_frames(rows[True][1])
    assert np.array_equal(P0, P1)
    # the change the rule measures: some edge's stretch moved by more than 0.001 in one step
    assert study.stretch_rate(rows[True][1])[0] * case.dt > 0.001


def _write_frames(path, t, P, V):
    import h5py
    with h5py.File(path, "w") as f:
        f["time"], f["position"], f["velocity"] = t, P, V
        f.attrs["frames"] = len(t)


def test_reference_interpolation_and_distances(tmp_path):
    """at_time reproduces a cubic trajectory exactly from frames and velocities; a rigid
    shift by d of a sheet of size W gives node = rms = centroid = d/W; a run is at zero
    distance from itself; the reference's end bounds the comparison."""
    rng = np.random.default_rng(1)
    c = rng.normal(size=(4, 3, 5, 3))                     # R(t) = c0 + c1 t + c2 t^2 + c3 t^3
    R = lambda t: c[0] + c[1] * t + c[2] * t ** 2 + c[3] * t ** 3           # noqa: E731
    dR = lambda t: c[1] + 2 * c[2] * t + 3 * c[3] * t ** 2                  # noqa: E731
    tr = np.linspace(0.0, 1.0, 11)
    _write_frames(tmp_path / "ref.h5", tr, np.array([R(t) for t in tr]), np.array([dR(t) for t in tr]))
    t_ref, P_ref, V_ref = study.read_frames(str(tmp_path / "ref.h5"))
    for t in (0.0, 0.037, 0.5, 0.71, 1.0):
        assert np.allclose(study.at_time(t_ref, P_ref, V_ref, t), R(t), rtol=0, atol=1e-12)
    assert study.at_time(t_ref, P_ref, V_ref, 1.01) is None
    tk = np.array([0.0, 0.33, 0.77])
    shift = np.array([0.3, 0.0, 0.4])                     # |shift| = 0.5
    _write_frames(tmp_path / "run.h5", tk, np.array([R(t) + shift for t in tk]), np.array([dR(t) for t in tk]))
    d = study.distances(str(tmp_path / "run.h5"), str(tmp_path / "ref.h5"), 2.0)
    for m in study.METRICS:
        assert d[f"{m}_final"] == pytest.approx(0.25, abs=1e-12) and d[f"{m}_max"] == pytest.approx(0.25, abs=1e-12)
    same = study.distances(str(tmp_path / "ref.h5"), str(tmp_path / "ref.h5"), 2.0)
    assert all(v == 0.0 for v in same.values())
    _write_frames(tmp_path / "long.h5", np.array([0.5, 1.5]), np.array([R(0.5), R(1.0)]), np.array([dR(0.5)] * 2))
    d = study.distances(str(tmp_path / "long.h5"), str(tmp_path / "ref.h5"), 1.0)
    assert np.isnan(d["node_final"]) and d["node_max"] == pytest.approx(0.0, abs=1e-12)
    fd = study.final_distances(str(tmp_path / "run.h5"), str(tmp_path / "ref.h5"), 2.0)
    assert all(np.isnan(v) for v in fd.values())          # different end times: no final comparison


def test_reference_run_and_stretch_rate(tmp_path, petsc):
    """Through run_case: a run at dt is close to (but not at) its dt/4 reference, and
    stretch_rate of a results file is the largest |d stretch/dt| between frames,
    checked against energy.py's stretches of the same frames."""
    case = study.Case("t", "test", steps=20)
    run_out, ref_out = str(tmp_path / "run.h5"), str(tmp_path / "ref.h5")
    study.run_one(petsc, case.tokens() + ["-output_every", "1"], run_out, "semi-implicit", False, case.dt)
    import dataclasses
    ref = dataclasses.replace(case, dt=case.dt / 4, steps=case.steps * 4)
    _, status = study.run_one(petsc, ref.tokens() + ["-output_every", "4"], ref_out, "semi-implicit", False, ref.dt)
    assert status == "ok"
    d = study.distances(run_out, ref_out, case.size)
    assert 0 < d["cen_final"] <= d["rms_final"] * (1 + 1e-12) and d["rms_final"] <= d["node_final"] < 0.01
    assert d["node_max"] >= d["node_final"]
    rate, when = study.stretch_rate(ref_out)
    t, P, _ = study.read_frames(ref_out)                  # (T, N, M, 3), rest edge length h
    l1 = np.linalg.norm(np.diff(P, axis=2), axis=-1) / case.h
    l2 = np.linalg.norm(np.diff(P, axis=1), axis=-1) / case.h
    per = [max(np.abs(l1[k] - l1[k - 1]).max(), np.abs(l2[k] - l2[k - 1]).max()) / (t[k] - t[k - 1])
           for k in range(1, len(t))]
    assert rate == pytest.approx(max(per), rel=1e-12) and when == pytest.approx(t[1 + int(np.argmax(per))])
    # the largest edge's stretch is one edge: its change bounds the per-edge rate from below
    e = energy.file_energies(ref_out)
    assert rate >= np.max(np.abs(np.diff(e["stretch"])) / np.diff(e["time"])) * (1 - 1e-9) > 0
