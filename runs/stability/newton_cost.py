"""What a fully implicit (Newton) step costs against the paper's semi-implicit one
(issue 5, item 6).

    .venv/bin/python runs/stability/newton_cost.py [--steps K] [--repeat R] [--no-fine]
                                                   [--grid M] [-- extra petscdeform options]

Runs in this process through petscdeform.app.run_case (collective:
`mpiexec -n 2` works too) and prints, per integrator, the accepted steps, the Newton iterations and
linear solves per step (newtonls does one KSP solve per Newton iteration), the Krylov
iterations per step, and the time loop's wall time per step (RunStats.wall_loop: no
set-up, output or diagnostics), the best of --repeat runs, side by side in one process.

Cases:
  paper  the hanging sheet at the paper's parameters: options/fig1_two_pins.opts
         (21 x 21, h = 10, mass 2e-4, eta 0.3, dt 0.03, S = mu h^2/(eta dt^2) = 74), 600 steps;
  fine   the same scene at h = 1/20 (-sheet_size 1,1 -mass 0.01 -damping 0.005, S = 0.093),
         where the semi-implicit scheme blows up (docs/model.md section 9).
For the implicit integrator both initial guesses are measured: R_t + dt V_t (the
default, Implicit.predictor = 'velocity') and R_t ('position').  There is no option
for the guess, so it is set on each run's own integrator (sim.integrator.predictor)
between build and run, not on the class.
"""
import argparse
import os
import sys
import tempfile

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])

from petscdeform.app import run_case  # noqa: E402

SCENE = os.path.join(ROOT, "options", "fig1_two_pins.opts")
CASES = {
    "paper": [],
    "fine": ["-sheet_size", "1,1", "-mass", "0.01", "-damping", "0.005"],
}


def say(text):
    if PETSc.COMM_WORLD.getRank() == 0:
        print(text, flush=True)


def run_once(tokens, out, predictor=None):
    """One run in this process (collective), as petscdeform.app.run_case makes it (the
    options set on top of the database and removed afterwards), with the implicit
    integrator's initial guess `predictor` ('velocity' or 'position') set on this run's
    integrator.  Returns the RunStats (status 'ok' or 'failed: ...')."""
    def set_predictor(sim):
        if predictor is not None:
            sim.integrator.predictor = predictor
    return run_case(PETSc, tokens + ["-quiet"], output=out, prepare=set_predictor)


def measure(tokens, repeat, out, predictor=None):
    best = None
    for _ in range(repeat):
        stats = run_once(tokens, out, predictor)
        if best is None or stats.wall_loop < best.wall_loop:
            best = stats
    return best


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=600)
    ap.add_argument("--repeat", type=int, default=2)
    ap.add_argument("--grid", type=int, default=None, help="M = N nodes (default: the scene's 21)")
    ap.add_argument("--no-fine", action="store_true", help="only the paper's parameters")
    ap.add_argument("extra", nargs="*", help="more petscdeform/PETSc options (after --)")
    args = ap.parse_args()
    comm = PETSc.COMM_WORLD.tompi4py()
    tmp = comm.bcast(tempfile.mkdtemp(prefix="newton_cost_") if comm.rank == 0 else None)
    out = os.path.join(tmp, "run.h5")
    base = ["-options_file", SCENE, "-steps", str(args.steps), "-output_every", str(args.steps)]
    if args.grid:
        base += ["-da_grid_x", str(args.grid), "-da_grid_y", str(args.grid)]
    base += args.extra
    say(f"newton_cost: {PETSc.COMM_WORLD.getSize()} rank(s), {args.steps} steps, best of {args.repeat}; "
        f"options {' '.join(base[2:])}")
    header = (f"{'case':<6} {'integrator':<26} {'status':<10} {'steps':>5} {'newton/step':>11} "
              f"{'solves/step':>11} {'ksp_its/step':>12} {'ms/step':>8} {'x semi':>7}")
    say(header)
    say("-" * len(header))
    for case, extra in CASES.items():
        if case == "fine" and args.no_fine:
            continue
        semi_ms = None
        runs = [("semi-implicit", None), ("implicit", "velocity"), ("implicit", "position")]
        for integ, pred in runs:
            tokens = base + extra + ["-integrator", integ]
            st = measure(tokens, args.repeat, out, pred)
            n = max(st.steps, 1)
            ms = 1e3 * st.wall_loop / n
            ok = st.status == "ok"
            if integ == "semi-implicit":
                semi_ms = ms if ok else None
            label = integ if pred is None else f"implicit (guess {'R+dt V' if pred == 'velocity' else 'R'})"
            newton_per = st.newton_its / n if integ == "implicit" else 0.0
            solves = newton_per if integ == "implicit" else 3.0     # x, y, z solves of A_t
            ratio = f"{ms / semi_ms:7.2f}" if (semi_ms and ok) else "      -"
            say(f"{case:<6} {label:<26} {('ok' if ok else 'FAILED'):<10} {st.steps:>5} {newton_per:>11.3f} "
                f"{solves:>11.3f} {st.linear_its / n:>12.2f} {ms:>8.3f} {ratio}")
            if not ok:
                say(f"       ({st.status[:150]})")
    say("solves/step: KSP solves per step (semi-implicit: one per coordinate, sharing one matrix;"
        " implicit: one 3N x 3N solve per Newton iteration)")


if __name__ == "__main__":
    main()
