"""Issue 14 item 3: the membrane step before and after, side by side in one invocation.

    python runs/benchmarks/membrane_step.py [-before COMMIT] [-after COMMIT] [-rounds 2] [-steps 8]

exports COMMIT (default 7ddb80c, this work's base) with `git archive` into a
temporary directory, puts this tree's bench_1m.py and petscdeform/timing.py (the
timers, which also keep each interval's CPU time; no numerical code) into it, so
both sides are measured by the same worker and timers (the program's own timers and
PETSc's event log, read after the run), and runs, alternating, `bench_1m.py -repeats 1` of the old tree and
of this tree (each: 2 ranks, then 1 rank, on options/bench_1m.opts).  Each run
prints its step in units of a reference MatMult measured in the same process, the
step's parts by log event, and peak memory; the summary lists them side by side.
The program's own events (timing.EVENTS) are begun and ended only by the new tree's
code; PETSc's (KSPSolve, MatMult, VecNorm, ...) by both.  Under heavy load the CPU
time ratio (process_time of the step over that of a MatMult) moves much less than the
wall-clock one.
"""
import json
import os
import shutil
import subprocess
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PY = os.path.join(ROOT, ".venv", "bin", "python")


def export(commit, dest):
    tar = subprocess.run(["git", "-C", ROOT, "archive", commit], check=True, capture_output=True).stdout
    subprocess.run(["tar", "-x", "-C", dest], input=tar, check=True)
    shutil.copy(os.path.join(HERE, "bench_1m.py"), os.path.join(dest, "runs", "benchmarks", "bench_1m.py"))
    # and this tree's timers (the CPU time per phase interval; no numerical code)
    shutil.copy(os.path.join(ROOT, "petscdeform", "timing.py"), os.path.join(dest, "petscdeform", "timing.py"))
    os.symlink(os.path.join(ROOT, ".venv"), os.path.join(dest, ".venv"))


def run_worker(tree, ranks, extra, env, tmp, tag):
    out = os.path.join(tmp, f"{tag}_{ranks}.json")
    opts = os.path.join(tree, "options", "bench_1m.opts")
    cmd = ["mpiexec", "-n", str(ranks), PY, os.path.join(tree, "runs", "benchmarks", "bench_1m.py"),
           "-worker", "-json", out, "-options_file", opts] + extra
    subprocess.run(cmd, check=True, env=env, cwd=tree)
    sys.stdout.flush()
    with open(out) as f:
        return json.load(f)


def cpu_ratio(res):
    """The step's CPU time over the reference MatMult's (bench_1m.py; '-' for a tree
    whose timers keep no CPU time: the before tree runs the program's old timing.py)."""
    if res.get("step_cpu_s") is None:
        return "-"
    return f"{res['step_cpu_s'] / res['matmult_ref_cpu_s']:.1f}"


def main(argv):
    before, after, rounds, extra = "7ddb80c", None, 2, []
    while argv:
        a = argv.pop(0)
        if a == "-before":
            before = argv.pop(0)
        elif a == "-after":
            after = argv.pop(0)
        elif a == "-rounds":
            rounds = int(argv.pop(0))
        else:
            extra.append(a)
    head = subprocess.run(["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True,
                          text=True).stdout.strip()
    dirty = subprocess.run(["git", "-C", ROOT, "status", "--porcelain", "petscdeform"], capture_output=True,
                           text=True).stdout.strip()
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1")
    this = f"this tree ({head}{', modified' if dirty else ''})" if after is None else after
    print(f"membrane step: before = {before}, after = {this}; "
          f"{rounds} round(s) of (before 2 ranks, before 1 rank, after 2 ranks, after 1 rank); "
          f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("uptime: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    sys.stdout.flush()
    rows = []
    with tempfile.TemporaryDirectory(prefix="membrane_step_") as tmp:
        old = os.path.join(tmp, "before")
        os.mkdir(old)
        export(before, old)
        new = ROOT
        if after is not None:
            new = os.path.join(tmp, "after")
            os.mkdir(new)
            export(after, new)
        for r in range(rounds):
            for tag, tree in (("before", old), ("after", new)):
                for ranks in (2, 1):
                    print(f"##### round {r + 1}: {tag}, {ranks} rank(s)")
                    sys.stdout.flush()
                    rows.append((r + 1, tag, ranks, run_worker(tree, ranks, extra, env, tmp, f"{tag}{r}")))
    print("\n=== summary: step in reference MatMults of the same run (median of steps 2..8) ===")
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    print("uptime after: " + subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip())
    print(f"{'round':>5s} {'tree':>7s} {'ranks':>5s} {'step ms':>8s} {'MatMult ms':>10s} {'step/MatMult':>12s} "
          f"{'CPU ratio':>9s} {'MatMults':>8s} {'exchanges':>9s} {'reductions':>10s} {'B/node':>7s} "
          f"{'vs rtol 1e-14':>13s}")
    for r, tag, ranks, res in rows:
        c = res["counts"]
        print(f"{r:5d} {tag:>7s} {ranks:5d} {res['step_s'] * 1e3:8.1f} {res['matmult_ref_s'] * 1e3:10.2f} "
              f"{res['ratio']:12.1f} {cpu_ratio(res):>9s} {c['matmult']:8.1f} {c['scatters']:9.1f} "
              f"{c['reductions']:10.1f} "
              f"{res['bytes_per_node']:7.0f} {res['tight_diff'] / res['box']:13.2g}")
    names = []
    for *_, res in rows:
        for k, (calls, _) in res["events"].items():
            if calls and k not in names:
                names.append(k)
    print("\nper step by log event, in reference MatMults of the same run (mean of all steps; - : no such event)")
    print(f"{'event':16s} " + " ".join(f"{f'{t[:3]}{r}/{n}':>8s}" for r, t, n, _ in rows))
    for k in names:
        cells = []
        for *_, res in rows:
            calls, t = res["events"].get(k, (0, 0.0))      # the before tree lacks the program's events
            cells.append(f"{t / res['matmult_ref_s']:8.2f}" if calls else f"{'-':>8s}")
        print(f"{k:16s} " + " ".join(cells))


if __name__ == "__main__":
    main(sys.argv[1:])
