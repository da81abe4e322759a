"""The stability study's own machinery (runs/stability/): its numpy energies against the
program's -monitor, one study run of each outcome through run_case, and the outcome
categories.  A few seconds."""
import os
import re
import sys

import numpy as np
import pytest

from conftest import OPTIONS_DIR, ROOT, run

STABILITY = os.path.join(ROOT, "runs", "stability")
if STABILITY not in sys.path:
    sys.path.insert(0, STABILITY)

import energy  # noqa: E402
import report  # noqa: E402
import study  # noqa: E402

SCENE = ["-options_file", os.path.join(OPTIONS_DIR, "fig1_two_pins.opts")]
MONITOR = re.compile(r"step (\d+) t=(\S+) dt=\S+ stretch_max=(\S+) E_kin=(\S+) E_el=(\S+)")


@pytest.mark.parametrize("extra", [[], ["-beta", "1e4"], ["-xi", "1e3"],
                                   ["-eta", "0.3,0.2,0.5", "-initial_scale", "1.2", "-sheet_size", "150,200"]],
                         ids=["membrane", "beta", "xi", "anisotropic"])
def test_energy_matches_monitor(tmp_path, extra):
    """energy.py (MODEL.md's energy, written independently) gives -monitor's kinetic and
    elastic energies and max stretch for the last frame, to its 6 printed digits (%.6g:
    half a unit in the 6th digit is at most 5e-6 relative)."""
    proc = run(SCENE + ["-steps", "20", "-output_every", "20", "-monitor", "-output", "e.h5"] + extra,
               cwd=tmp_path)
    last = [m for m in map(MONITOR.match, proc.stdout.splitlines()) if m][-1]
    assert int(last.group(1)) == 20
    t, st, ke, el = (float(last.group(i)) for i in (2, 3, 4, 5))
    assert ke > 0 and el > 0
    e = energy.file_energies(str(tmp_path / "e.h5"))
    assert e["finite"] and abs(e["time"][-1] - t) < 1e-9
    assert e["E_kin"][-1] == pytest.approx(ke, rel=5e-6)
    assert e["E_el"][-1] == pytest.approx(el, rel=5e-6)
    assert e["stretch"][-1] == pytest.approx(st, rel=5e-6)
    assert e["E_el"][0] == 0.0 or "-initial_scale" in extra      # the rest shape is force-free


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
