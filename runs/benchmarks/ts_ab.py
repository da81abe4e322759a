"""The TS step (alpha2, bdf2 at fixed dt) against the semi-implicit one at 1M nodes on
2 ranks, before (another tree) and after (this one), in rounds on a shared machine.

    python runs/benchmarks/ts_ab.py -before TREE [-rounds 3] [-steps 6]

bench_implicit.py -compare runs each case once with TREE's code and once with this
tree's, so a load spike from other jobs during one of the two runs moves the ratio (on
this 2-core machine it doubled a step).  Here every round runs the semi-implicit step,
TS alpha2 and TS bdf2 with both codes (bench_1m.py's worker, the same options as
bench_implicit.py: options/bench_1m.opts, -ts_adapt_type none), the two codes' order
alternating from round to round, and prints the load average before each run.  External
load only adds time, so the summary gives, per case and code, the best (minimum) and the
median step over the rounds and the ratios to the same code's semi-implicit step: best
over best (the load-robust figure) and the median of the per-round ratios; peak memory
(ru_maxrss summed over the ranks) does not depend on the load.
"""
import os
import statistics
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import bench_implicit as bi  # noqa: E402

CASES = (("semi-implicit", []),
         ("TS alpha2, fixed dt", ["-integrator", "ts", "-ts_type", "alpha2", "-ts_adapt_type", "none"]),
         ("TS bdf2, fixed dt", ["-integrator", "ts", "-ts_type", "bdf", "-ts_bdf_order", "2",
                                "-ts_adapt_type", "none"]))


def main(argv):
    def take(name, default, conv=str):
        if name in argv:
            k = argv.index(name)
            v = conv(argv[k + 1])
            del argv[k:k + 2]
            return v
        return default
    before = take("-before", None)
    rounds = take("-rounds", 3, int)
    steps = take("-steps", 6, int)
    if before is None:
        raise SystemExit("ts_ab.py: -before TREE is required")
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1", OMP_NUM_THREADS="1")
    base = ["-options_file", bi.OPTS, "-steps", str(steps)] + argv
    codes = (("before", before), ("after", None))
    res = {}                    # (case, code) -> [run result per round]
    loads = {}
    print(f"ts_ab: 1025^2, 2 ranks, {steps} steps, {rounds} rounds; before: {before}, after: {bi.ROOT}; "
          f"load average at start: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(rounds):
            order = codes if r % 2 == 0 else codes[::-1]
            for name, extra in CASES:
                for label, tree in order:
                    la = os.getloadavg()
                    out = bi.run(2, base + extra, env, tmp, f"r{r}{label}{len(extra)}", tree=tree)
                    res.setdefault((name, label), []).append(out)
                    loads.setdefault((name, label), []).append(la[0])
                    print(f"### round {r + 1}, {name}, {label}: step {out['step_s'] * 1e3:.1f} ms, peak "
                          f"{out['maxrss_kb_sum'] / 1024:.0f} MiB, load before {la[0]:.2f} {la[1]:.2f} {la[2]:.2f}")
                    sys.stdout.flush()
    print("\n=== summary (step: median of steps 2..6 of a run; best / median over the rounds; ratios to the same "
          "code's semi-implicit step: best over best, and the median of the rounds' ratios)")
    print(f"load average at the end: " + " ".join(f"{x:.2f}" for x in os.getloadavg()))
    print(f"{'run':22s} {'code':6s} {'best ms':>8s} {'median':>8s} {'best/best':>9s} {'med ratio':>9s} "
          f"{'peak MiB':>8s} {'/semi':>6s} {'loads (1 min) before the runs':s}")
    for name, _ in CASES:
        for label, _ in codes:
            runs, semi = res[(name, label)], res[("semi-implicit", label)]
            t = [x["step_s"] * 1e3 for x in runs]
            ts = [x["step_s"] * 1e3 for x in semi]
            ratios = [a / b for a, b in zip(t, ts)]
            mem = runs[0]["maxrss_kb_sum"] / 1024
            msemi = semi[0]["maxrss_kb_sum"] / 1024
            print(f"{name:22s} {label:6s} {min(t):8.1f} {statistics.median(t):8.1f} {min(t) / min(ts):9.2f} "
                  f"{statistics.median(ratios):9.2f} {mem:8.0f} {mem / msemi:6.2f} "
                  + " ".join(f"{x:.2f}" for x in loads[(name, label)]))


if __name__ == "__main__":
    main(sys.argv[1:])
