"""-ts_error_estimate (petscdeform/timestep/ts_estimate.py, docs/ts.md "Global error
estimate") through the real program, on the small TS scene of tests/test_ts.py (a 7 x 6
sheet pinned at its far corners falling for 0.6 s) against its DOP853 reference (no TS,
no Newton).  The estimate and the true error are the largest node distance over the rest
shape's bounding-box diagonal L = sqrt 2."""
import math

import numpy as np
import pytest

from conftest import check_exit_2, input_error, read_h5, run, run_inprocess
from test_ts import SCENE, T, reference

L = math.sqrt(2.0)
TS = SCENE + ["-integrator", "ts", "-t_final", str(T), "-dt", "0.01"]


@pytest.fixture(scope="module")
def ref():
    return reference(SCENE, T)


def tol_options(tol):
    return ["-ts_rtol", str(tol), "-ts_atol", str(tol)]


@pytest.mark.parametrize("tol", [1e-2, 1e-3])
def test_estimate_is_close_to_the_true_error(ref, tmp_path, tol, capsys):
    """alpha2 at tol 1e-2 and 1e-3 with the default tighter companion (ratio 0.1): the
    estimate is within a factor 3 of the true error (measured ESTIMATE_MEASURED; at
    1e-4 and 1e-5: 1.00 and 1.00; a looser companion, ratio 10: 0.94-1.08), the run completes below -ts_global_tol (10 x
    tol), /error_estimate has every frame (0 at t = 0, the last one the root attribute),
    the companion took more steps than the run, and the closing line gives the estimate."""
    out = tmp_path / "e.h5"
    stats = run_inprocess(TS + tol_options(tol) + ["-ts_error_estimate", "-output_every", "20"], output=out,
                          quiet=False, check=True)
    d = read_h5(out)
    true = float(np.linalg.norm(d["position"][-1] - ref, axis=-1).max()) / L
    est = stats.error_estimate
    assert 1 / 3 <= est / true <= 3, f"estimate {est:.3g}, true error {true:.3g}"
    assert est <= 10 * tol
    e = d["error_estimate"]
    assert len(e) == len(d["time"]) == d["attrs"]["frames"] and e[0] == 0.0 and np.all(np.isfinite(e))
    assert e[-1] == d["attrs"]["error_estimate"] == est and d["attrs"]["error_estimate_max"] == e.max()
    assert d["attrs"]["ts_global_tol"] == pytest.approx(10 * tol)
    assert d["attrs"]["error_estimate_companion_steps"] > 2 * stats.steps
    line = [ln for ln in capsys.readouterr().out.splitlines() if "done:" in ln]
    assert len(line) == 1 and f"estimated global error {est:.3g}" in line[0], line


def test_without_it_the_closing_line_says_so(tmp_path, capsys):
    run_inprocess(TS + tol_options(1e-2), output=tmp_path / "n.h5", quiet=False, check=True)
    out = capsys.readouterr().out
    assert "global error not estimated (-ts_error_estimate)" in out, out
    assert "error_estimate" not in read_h5(tmp_path / "n.h5")


def test_a_run_that_completes_wrong_stops_instead(ref, tmp_path):
    """bdf2 at tol 1e-4 under PETSc's per-step control (-ts_error_per step): TSAdapt's local control passes (the run completes, exit 0) but
    the global error is 2.5e-3 of the size at T, 25 x tol (bdf2's error goes as
    tol^(2/3)): with -ts_error_estimate the run stops at the first output time where the
    estimate exceeds -ts_global_tol (10 x tol; step 20, t = 0.354, estimate 2.05e-3),
    with exit 3 and a one-line message naming the estimate, the time, -ts_global_tol and
    what to do; its frames stay readable and finite, the last one is the plain run's at
    that step and records the estimate that stopped it."""
    bdf = TS + ["-ts_type", "bdf", "-ts_error_per", "step"] + tol_options(1e-4) + ["-output_every", "20"]
    stats = run_inprocess(bdf, output=tmp_path / "plain.h5", check=True)
    wrong = float(np.linalg.norm(read_h5(tmp_path / "plain.h5")["position"][-1] - ref, axis=-1).max()) / L
    assert wrong > 10 * 1e-4 * 2, wrong                                   # measured 2.5e-3
    proc = run(bdf + ["-ts_error_estimate", "-output", "est.h5"], cwd=tmp_path, check=False)
    assert proc.returncode == 3, proc.stderr
    err = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(err) == 1 and err[0].startswith("petscdeform: error: "), proc.stderr
    d = read_h5(tmp_path / "est.h5")
    t = d["time"][-1]
    for text in ("estimated global error", f"at t = {t:.6g}", "-ts_global_tol 0.001", "-ts_rtol", "-ts_type",
                 "stay readable"):
        assert text in err[0], err[0]
    assert d["attrs"]["status"].startswith("failed: ") and d["attrs"]["frames"] == len(d["time"])
    assert np.all(np.isfinite(d["position"])) and 0 < t < T and d["error_estimate"][-1] > 1e-3
    plain = read_h5(tmp_path / "plain.h5")
    k = len(d["time"]) - 1
    assert plain["time"][k] == t and np.abs(d["position"] - plain["position"][:k + 1]).max() < 1e-12
    assert stats.steps > d["step"][-1]


def test_a_failing_companion_is_a_failed_estimate(tmp_path):
    """A companion that cannot meet its tolerance (1e-3 x 1e-4 = 1e-7) above
    -ts_adapt_dt_min 2e-3, which the run itself can (at 1e-3): the run stops (exit 3 in
    the program) saying the estimate failed, before writing a frame without one."""
    stats = run_inprocess(TS + tol_options(1e-3) + ["-ts_adapt_dt_min", "2e-3", "-ts_error_estimate",
                                                    "-ts_error_estimate_ratio", "1e-4", "-output_every", "10"],
                          output=tmp_path / "f.h5")
    assert stats.status.startswith("failed: ") and "the global error estimate failed" in stats.status
    assert "companion" in stats.status and "-ts_adapt_dt_min" in stats.status
    d = read_h5(tmp_path / "f.h5")
    assert np.all(np.isfinite(d["error_estimate"])) and len(d["error_estimate"]) == len(d["time"])
    assert np.all(d["error_estimate"] == 0.0)      # only the initial frame: nothing to estimate yet
    # the same run without the estimate completes
    run_inprocess(TS + tol_options(1e-3) + ["-ts_adapt_dt_min", "2e-3"], output=tmp_path / "g.h5", check=True)


def test_bad_input(tmp_path):
    """One line, exit 2, naming the option."""
    proc = run(TS + ["-ts_error_estimate", "-ts_error_estimate_ratio", "1"], cwd=tmp_path, check=False)
    check_exit_2(proc, names=["-ts_error_estimate_ratio"], contains=["other than 1"], cwd=tmp_path)
    input_error(TS + ["-ts_error_estimate", "-ts_error_estimate_ratio", "-0.1"], names=["-ts_error_estimate_ratio"])
    input_error(TS + ["-ts_error_estimate", "-ts_global_tol", "0"], names=["-ts_global_tol"], contains=["> 0"])
    input_error(TS + ["-ts_error_estimate", "-ts_adapt_type", "none"], names=["-ts_error_estimate"],
                contains=["-ts_adapt_type basic"])
    input_error(TS + ["-ts_global_tol", "1e-3"], names=["-ts_global_tol", "-ts_error_estimate"])
    input_error(SCENE + ["-ts_error_estimate"], names=["-ts_error_estimate"])
    input_error(TS + ["-ts_error_estimate", "-restart", str(tmp_path / "x.h5")], names=["-ts_error_estimate",
                                                                                       "-restart"])
