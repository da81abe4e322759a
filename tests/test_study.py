"""The solver-study tool, `python -m petscdeform.study`, on a tiny scene (seconds):
results.csv with its columns, errors that fall with dt at first order (the
semi-implicit scheme, docs/model.md section 5), the same errors for every solver, the
work-precision PNG and the report; a serial preset on 2 ranks is a row, not a
crash; bad input is one line and exit 2.
"""
import csv
import subprocess
import sys

import numpy as np
import pytest

from conftest import FIG1
from runner import ROOT, child_env

DTS = ["0.03", "0.015", "0.0075"]
STEPS = 10            # T = 0.3 at the scene's dt = 0.03
REQUIRED = ["solver", "integrator", "dt", "steps", "wall_s", "error_max", "error_rms", "linear_its",
            "status"]


def scene(tmp_path):
    """Figure 1's two-pin sheet, 9 x 9 nodes, shortened to STEPS steps of 0.03."""
    path = tmp_path / "tiny.opts"
    path.write_text(f"# tiny two-pin sheet for the study tool's tests\n"
                    f"-options_file {FIG1}\n"
                    f"-da_grid_x 9\n-da_grid_y 9\n-mass 1e-3\n-steps {STEPS}\n")
    return str(path)


def study(args, nranks=1, cwd=None, timeout=240):
    cmd = [sys.executable, "-m", "petscdeform.study"] + [str(a) for a in args]
    if nranks > 1:
        cmd = ["mpiexec", "-n", str(nranks)] + cmd
    return subprocess.run(cmd, cwd=cwd or ROOT, env=child_env(), stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, timeout=timeout)


def read_csv(path):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return rows[0], [dict(zip(rows[0], r)) for r in rows[1:]]


@pytest.fixture(scope="module")
def serial_study(tmp_path_factory):
    d = tmp_path_factory.mktemp("study")
    out = d / "out"
    proc = study(["-options_file", scene(d), "-study_dt", ",".join(DTS),
                  "-study_solvers", "mumps,gmres_ilu,petsc_lu", "-study_output", out])
    assert proc.returncode == 0, proc.stderr
    return out, proc


def test_csv_columns_and_rows(serial_study):
    out, proc = serial_study
    header, rows = read_csv(out / "results.csv")
    assert header[:len(REQUIRED)] == REQUIRED
    assert "newton_its" in header
    assert len(rows) == 3 * len(DTS)
    for r in rows:
        assert r["status"] == "ok" and r["integrator"] == "semi-implicit"
        dt = float(r["dt"])
        assert int(r["steps"]) == round(STEPS * 0.03 / dt)
        assert float(r["wall_s"]) > 0
        if r["solver"] in ("mumps", "petsc_lu"):     # preonly: one application per coordinate
            assert int(r["linear_its"]) == 3 * int(r["steps"])
        else:       # started from R_t + dt V_t, a solve may take 0 iterations, but not all of them
            assert int(r["linear_its"]) > 0
        assert 0 < float(r["error_rms"]) <= float(r["error_max"])
    assert "never used" not in proc.stderr       # the study options never reach a case


def test_errors_fall_with_dt_at_first_order(serial_study):
    out, _ = serial_study
    _, rows = read_csv(out / "results.csv")
    by = {}
    for r in rows:
        by.setdefault(r["solver"], []).append((float(r["dt"]), float(r["error_max"]), float(r["error_rms"])))
    for solver, pts in by.items():
        pts.sort(reverse=True)
        for key in (1, 2):
            e = [p[key] for p in pts]
            assert all(a > b for a, b in zip(e, e[1:])), (solver, e)
            # halving dt halves the error of a first-order scheme (the reference
            # at min dt / 8 biases the observed ratio up by at most 8/7)
            for a, b in zip(e, e[1:]):
                assert 1.7 < a / b < 2.5, (solver, e)
    # all solvers solve the same systems to rtol 1e-10: the same errors
    for i in range(len(DTS)):
        ref = by["mumps"][i][1]
        for solver in by:
            assert abs(by[solver][i][1] - ref) <= 1e-4 * ref


def test_errors_at_every_common_time(serial_study):
    out, _ = serial_study
    header, rows = read_csv(out / "errors_by_time.csv")
    assert header == ["solver", "integrator", "dt", "t", "error_max", "error_rms"]
    times = sorted({float(r["t"]) for r in rows})
    # the coarsest dt's step times (0.03, 0.06, ..., 0.3): every run wrote frames there
    assert np.allclose(times, 0.03 * np.arange(1, STEPS + 1), rtol=0, atol=1e-12)
    assert len(rows) == 3 * len(DTS) * STEPS
    _, res = read_csv(out / "results.csv")
    for r in res:
        mine = [float(e["error_max"]) for e in rows if e["solver"] == r["solver"] and e["dt"] == r["dt"]]
        assert max(mine) == pytest.approx(float(r["error_max"]), rel=1e-6)
        assert float(r["error_max_final"]) == pytest.approx(mine[-1], rel=1e-6)


def test_png_and_report(serial_study):
    out, _ = serial_study
    png = (out / "work_precision.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10000
    report = (out / "report.md").read_text()
    assert "## Observed order of convergence in dt" in report
    orders = [ln for ln in report.splitlines() if ln.startswith("| mumps | semi-implicit | ")
              and ln.count("|") == 7]
    assert len(orders) == 1
    p = float(orders[0].split("|")[3])
    assert 0.9 < p < 1.25
    assert (out / "runs" / ".gitignore").exists()


def test_serial_preset_on_two_ranks_is_a_row(tmp_path):
    out = tmp_path / "out2"
    proc = study(["-options_file", scene(tmp_path), "-study_dt", "0.03,0.015",
                  "-study_solvers", "umfpack,mumps", "-study_output", out], nranks=2)
    assert proc.returncode == 0, proc.stderr
    _, rows = read_csv(out / "results.csv")
    assert len(rows) == 4
    for r in rows:
        if r["solver"] == "umfpack":
            assert r["status"].startswith("error: -solver: 'umfpack'") and "1 rank only" in r["status"]
            assert r["error_max"] == "nan"
        else:
            assert r["status"] == "ok" and float(r["error_max"]) > 0
    assert "umfpack" in (out / "report.md").read_text().split("## Failed runs")[1]


@pytest.mark.parametrize("args,option,words", [
    (["-study_dt", "0.03", "-study_solvers", "mumps,fastest_lu"], "-study_solvers", "'fastest_lu'"),
    (["-study_dt", "", "-study_solvers", "mumps"], "-study_dt", "empty"),
    (["-study_dt", "-study_solvers", "mumps"], "-study_dt", "empty"),
    (["-study_dt", "0.03,-0.01", "-study_solvers", "mumps"], "-study_dt", "'-0.01'"),
    (["-study_dt", "0.03,0", "-study_solvers", "mumps"], "-study_dt", "'0'"),
    (["-study_dt", "0.07", "-study_solvers", "mumps"], "-study_dt", "does not divide"),
    (["-study_dt", "0.03", "-study_solvers", "mumps", "-study_integrators", "rk4"],
     "-study_integrators", "'rk4'"),
    (["-study_dt", "0.03", "-study_solvers", "mumps", "-ksp_type", "cg"], "-ksp_type", "override"),
    (["-study_dt", "0.03", "-study_solvers", "mumps", "-study_output", None], "-study_output", "missing"),
    # -study_tolerances (issue 13): TS integrators only, tolerances in (0, 1)
    (["-study_dt", "0.03", "-study_solvers", "mumps", "-study_tolerances", "1e-4"], "-study_tolerances",
     "take no tolerance"),
    (["-study_solvers", "mumps", "-study_integrators", "implicit", "-study_tolerances", "1e-4"],
     "-study_tolerances", "implicit"),
    (["-study_solvers", "mumps", "-study_integrators", "ts-bdf2", "-study_tolerances", "1e-3,0"],
     "-study_tolerances", "'0'"),
    (["-study_solvers", "mumps", "-study_integrators", "ts-bdf2", "-study_tolerances", "1e-3,2"],
     "-study_tolerances", "'2'"),
    (["-study_solvers", "mumps", "-study_integrators", "ts-bdf2", "-study_tolerances", "tight"],
     "-study_tolerances", "'tight'"),
    (["-study_solvers", "mumps", "-study_integrators", "ts-bdf2", "-study_tolerances", ""],
     "-study_tolerances", "empty"),
    (["-study_solvers", "mumps", "-study_integrators", "ts-bdf2,semi-implicit", "-study_tolerances", "1e-3"],
     "-study_dt", "semi-implicit"),
    (["-study_dt", "0.03", "-study_solvers", "mumps", "-study_integrators", "ts-bdf2", "-ts_type", "rk"],
     "-ts_type", "override"),
    (["-study_dt", "0.03", "-study_solvers", "mumps", "-study_reference", "exact"], "-study_reference",
     "'exact'"),
    (["-study_dt", "0.03", "-study_solvers", "mumps", "-study_reference", "ode", "-obstacle", "sphere"],
     "-study_reference", "-obstacle sphere"),
])
def test_bad_input(tmp_path, capsys, args, option, words):
    """Bad study input: exit status 2 and one line naming the option, the value
    and what is accepted; nothing is made.  In-process: petscdeform.study.main
    returns the status and writes the line to this process's stderr (the study
    options reach it through argv; the exit status of the real process:
    test_bad_input_end_to_end)."""
    from petscdeform import study as study_tool
    out = tmp_path / "out"
    if args[-1] is None:
        args = args[:-2]            # no -study_output at all
    else:
        args = args + ["-study_output", str(out)]
    capsys.readouterr()
    code = study_tool.main(["petscdeform.study", "-options_file", scene(tmp_path)] + args)
    err = capsys.readouterr().err
    assert code == 2, err
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith(f"petscdeform.study: error: {option}") and words in lines[0], lines[0]
    assert "accepted" in lines[0]
    assert not out.exists()


def test_bad_input_end_to_end(tmp_path):
    """The real process: exit status 2, the one line on stderr, no traceback."""
    out = tmp_path / "out"
    proc = study(["-options_file", scene(tmp_path), "-study_dt", "0.03,-0.01", "-study_solvers", "mumps",
                  "-study_output", out])
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in proc.stderr, proc.stderr
    assert lines[0].startswith("petscdeform.study: error: -study_dt") and "'-0.01'" in lines[0], lines[0]
    assert not out.exists()


def test_ode_reference(tmp_path):
    """-study_reference ode: one converged reference (petscdeform/reference.py)
    for both integrators; against it both are first order, and they agree with each
    other to first order too (the same semi-discrete model)."""
    out = tmp_path / "ode"
    proc = study(["-options_file", scene(tmp_path), "-study_dt", "0.03,0.015", "-study_solvers", "mumps",
                  "-study_integrators", "semi-implicit,implicit", "-study_reference", "ode",
                  "-study_output", out])
    assert proc.returncode == 0, proc.stderr
    _, rows = read_csv(out / "results.csv")
    assert len(rows) == 4 and all(r["status"] == "ok" for r in rows)
    for integ in ("semi-implicit", "implicit"):
        e = {r["dt"]: float(r["error_max"]) for r in rows if r["integrator"] == integ}
        assert 1.8 < e["0.03"] / e["0.015"] < 2.2, e
    report = (out / "report.md").read_text()
    assert "DOP853" in report and "reference_" not in " ".join(p.name for p in (out / "runs").iterdir())


def test_tolerances_with_a_ts_integrator(tmp_path):
    """-study_tolerances: the TS integrator at fixed dt (second order against the ode
    reference) and with error control at each tolerance (rows with the tolerance, the
    error at T falling with it); the report's tolerance table and the plot."""
    out = tmp_path / "tol"
    proc = study(["-options_file", scene(tmp_path), "-study_dt", "0.03,0.015", "-study_solvers", "petsc_lu",
                  "-study_integrators", "ts-theta", "-study_tolerances", "1e-5,1e-3",
                  "-study_reference", "ode", "-study_output", out])
    assert proc.returncode == 0, proc.stderr
    header, rows = read_csv(out / "results.csv")
    assert "tolerance" in header and "rejected" in header
    fixed = {r["dt"]: float(r["error_max_final"]) for r in rows if not r["tolerance"]}
    tol = {r["tolerance"]: r for r in rows if r["tolerance"]}
    assert set(fixed) == {"0.03", "0.015"} and set(tol) == {"1e-3", "1e-5"}
    assert all(r["status"] == "ok" and r["integrator"] == "ts-theta" for r in rows)
    assert np.log2(fixed["0.03"] / fixed["0.015"]) > 1.8
    e3, e5 = float(tol["1e-3"]["error_max_final"]), float(tol["1e-5"]["error_max_final"])
    assert 0 < e5 < e3 / 10 and e3 < 1e-3
    assert int(tol["1e-5"]["steps"]) > int(tol["1e-3"]["steps"])
    report = (out / "report.md").read_text()
    assert "## Error against the requested tolerance" in report
    assert (out / "work_precision.png").stat().st_size > 10000
