"""What -adapt costs when nothing fails: the paper's Figure 1 scene as committed
(options/fig1_two_pins.opts: 21 x 21, h = 10, dt 0.03, 600 steps), each integrator with
and without -adapt, in one process, the four variants interleaved REPEATS times so that
they see the same machine load.

    .venv/bin/python runs/stability/adapt_overhead.py          # about a minute, 1 rank
    .venv/bin/python runs/stability/adapt_overhead.py -quick   # 1 repeat, 21^2 only, prints only

With -adapt and no failure the step does the same solves; the extra work is the
per-step stretch-change check (petscdeform/timestep/checks.py, the Simulation's
StepCheck `sim.check`): the edge stretches of R_t (StepCheck.stretch_fields) and the
largest change against the trial state's (StepCheck.stretch(R, before)), one more
array in the allreduce.  The script prints

* per variant: reductions (must be 0), the final state's largest difference to the
  run without -adapt (must be 0: the same steps), and the median / min of RunStats.wall_loop
  per step over the repeats;
* the ratio -adapt / fixed of the median and of the minimum per-step time;
* the check itself, timed in isolation on the same grid: stretch_fields(R_t) +
  stretch(R, before) against the plain stretch(R) every step does anyway, and the
  pieces of the difference;

and the same on a 129 x 129 sheet (h = 200/128, dt = 0.03/6.4 so that S = 74 as in the
paper's scene, 100 steps) to show how the share scales with the grid.  Writes
adapt_overhead.txt beside itself (not with -quick, which only checks the code path).
"""
import os
import statistics
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

SCENE = os.path.join(ROOT, "options", "fig1_two_pins.opts")
REPEATS = 9
QUICK = "-quick" in sys.argv[1:]
SCENES = [
    ("paper 21^2, 600 steps", ["-options_file", SCENE, "-output_every", "600"]),
    ("129^2, S = 74, 100 steps", ["-options_file", SCENE, "-da_grid_x", "129", "-da_grid_y", "129",
                                  "-dt", "0.0046875", "-steps", "100", "-output_every", "100"]),
]
INTEGRATORS = ("semi-implicit", "implicit")


def final_position(path):
    import h5py
    with h5py.File(path, "r") as f:
        n = int(f.attrs.get("frames", f["time"].shape[0]))
        return f["position"][n - 1], float(f["time"][n - 1])


def time_check(PETSc, tokens, number=500):
    """The parts of the check, timed alone on the scene's grid (best of 15 batches of
    `number` calls, in microseconds): the blow-up check every step does anyway
    (stretch(R)), and what -adapt adds: stretch_fields(R_t) and stretch(R, before) in
    place of stretch(R); with the pieces of the latter (the two abs-diff maxima, an
    allreduce of an array instead of a float)."""
    import timeit
    from mpi4py import MPI
    from petscdeform.app import build, option_pairs
    opts = PETSc.Options()
    before_opts = dict(opts.getAll())
    for k, v in option_pairs(tokens + ["-adapt", "-quiet", "-output", os.path.join(tempfile.gettempdir(),
                                                                                    "adapt_overhead_check.h5")]):
        opts.setValue(k, v)
    try:
        sim = build(PETSc, "petscdeform.h5")
        check = sim.check                   # the StepCheck the time loop calls every step
        Rg = sim.grid.ghosted(sim.R)
        before = check.stretch_fields(Rg)
        comm = sim.grid.comm.tompi4py()

        def best(f):
            return 1e6 * min(timeit.repeat(f, number=number, repeat=15)) / number
        out = {
            "plain": best(lambda: check.stretch(Rg)),
            "fields": best(lambda: check.stretch_fields(Rg)),
            "with_change": best(lambda: check.stretch(Rg, before)),
            "absdiff": best(lambda: (float(np.abs(before[0] - before[0]).max(initial=0.0)),
                                     float(np.abs(before[1] - before[1]).max(initial=0.0)))),
            "allreduce_float": best(lambda: comm.allreduce(1.0, op=MPI.MAX)),
            "allreduce_array": best(lambda: comm.allreduce(np.array([1.0, 2.0]), op=MPI.MAX)),
        }
        sim.destroy()
        return out
    finally:
        for k in list(opts.getAll()):
            if k not in before_opts:
                opts.delValue(k)


def main():
    from petscdeform import _petsc
    from petscdeform.app import run_case
    PETSc = _petsc.init([sys.argv[0]])
    if PETSc.COMM_WORLD.getSize() != 1:
        print("adapt_overhead.py: run it on 1 rank")
        return 2
    repeats = 1 if QUICK else REPEATS
    lines = [f"adapt_overhead.py{' -quick' if QUICK else ''}: {repeats} interleaved repeats per variant, "
             "RunStats.wall_loop per step (time loop without output and diagnostics), 1 rank", ""]
    tmp = tempfile.mkdtemp(prefix="adapt_overhead_")
    for label, toks in (SCENES[:1] if QUICK else SCENES):
        walls = {(i, a): [] for i in INTEGRATORS for a in (0, 1)}
        info = {}
        for rep in range(repeats):
            order = [(i, a) for i in INTEGRATORS for a in ((0, 1) if rep % 2 == 0 else (1, 0))]
            for integ, adapt in order:
                out = os.path.join(tmp, f"{integ}_{adapt}.h5")
                extra = ["-integrator", integ, "-quiet"] + (["-adapt"] if adapt else [])
                st = run_case(PETSc, toks + extra, output=out)
                assert st.status == "ok", st.status
                walls[integ, adapt].append(st.wall_loop / st.steps)
                if rep == 0:
                    info[integ, adapt] = (st.reductions, st.steps, final_position(out))
        lines.append(f"{label}")
        lines.append(f"  {'integrator':13s} {'-adapt':6s} {'steps':>5s} {'red':>4s} {'|dR| vs fixed':>13s} "
                     f"{'median ms/step':>14s} {'min ms/step':>11s}")
        for integ in INTEGRATORS:
            P0, _ = info[integ, 0][2][0], None
            for adapt in (0, 1):
                red, steps, (P, t) = info[integ, adapt]
                diff = float(np.abs(P - P0).max())
                w = walls[integ, adapt]
                lines.append(f"  {integ:13s} {'yes' if adapt else 'no':6s} {steps:5d} {red:4d} {diff:13.3g} "
                             f"{1e3 * statistics.median(w):14.4f} {1e3 * min(w):11.4f}")
            med = statistics.median(walls[integ, 1]) / statistics.median(walls[integ, 0])
            mn = min(walls[integ, 1]) / min(walls[integ, 0])
            lines.append(f"  {integ:13s} -adapt / fixed: median {med:.3f}, min {mn:.3f}")
        c = time_check(PETSc, toks, number=50 if QUICK or "21^2" not in label else 500)
        extra = c["fields"] + c["with_change"] - c["plain"]
        fixed_min = {i: min(walls[i, 0]) for i in INTEGRATORS}
        lines.append(f"  the check alone (best of 15 batches): the blow-up check every step does, stretch(R): "
                     f"{c['plain']:.1f} us; -adapt adds stretch_fields(R_t) {c['fields']:.1f} us and "
                     f"stretch(R, before) {c['with_change']:.1f} us in its place (abs-diff maxima {c['absdiff']:.1f} us, "
                     f"allreduce of an array {c['allreduce_array']:.1f} us against {c['allreduce_float']:.1f} us "
                     f"for a float)")
        lines.append(f"  -adapt's extra work: {extra:.1f} us per step = "
                     + ", ".join(f"{100e-6 * extra / fixed_min[i]:.1f}% of a {i} step (min above)"
                                 for i in INTEGRATORS))
        lines.append("")
    text = "\n".join(lines)
    print(text)
    if not QUICK:
        with open(os.path.join(HERE, "adapt_overhead.txt"), "w") as f:
            f.write(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
