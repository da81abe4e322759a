"""Newton's initial guess on the implicit step: R_t + dt V_t ('velocity', the default
before) against R_t + dt V_t + dt^2 (V_t - V_{t-dt'})/dt' ('acceleration', the last
accepted step's change of velocity; Implicit.predictor), side by side in one process.

    .venv/bin/python runs/stability/predictor.py [--quick] [--cases a,b,...]
    mpiexec -n 2 .venv/bin/python runs/stability/predictor.py ...

Each case runs once per predictor through petscdeform.app.run_case (the program's own
path; the predictor set on the run's integrator between build and run, as
newton_cost.py does) and prints: status, steps, Newton and linear iterations per step,
Jacobian assemblies, the time loop's ms per step (RunStats.wall_loop) and the largest
difference of the last frame's positions between the two predictors over the surface's
size (what the change of guess does to the result: the Newton tolerance's share).
"""
import argparse
import os
import sys
import tempfile

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
if ROOT not in sys.path:
    sys.path.insert(0, ROOT)

from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])

from petscdeform.app import run_case  # noqa: E402


def opts(name):
    return ["-options_file", os.path.join(ROOT, "options", name + ".opts")]


FIG1 = opts("fig1_two_pins") + ["-integrator", "implicit", "-steps", "300", "-output_every", "300"]
BENCH = opts("bench_1m") + ["-integrator", "implicit", "-output_every", "1000000"]
CASES = {
    "paper": FIG1,
    "paper-snes": FIG1 + ["-implicit_globalization", "snes"],
    "fine": FIG1 + ["-sheet_size", "1,1", "-mass", "0.01", "-damping", "0.005"],
    "peer33": opts("peer_sheet") + ["-da_grid_x", "33", "-da_grid_y", "33", "-output_every", "100"],
    "compressed": ["-da_grid_x", "9", "-da_grid_y", "9", "-sheet_plane", "xz", "-mass", "0.01", "-eta", "30",
                   "-damping", "0.01", "-dt", "0.03", "-initial_scale", "0.7", "-integrator", "implicit",
                   "-steps", "8", "-snes_max_it", "300"],
    "floor": opts("contact_floor") + ["-output_every", "150"],
    "drape": opts("contact_drape") + ["-output_every", "120"],
    "drag": opts("drag_over_sphere") + ["-steps", "200", "-output_every", "200"],
    "folds-self": opts("self_folds_floor") + ["-output_every", "40"],
    "bench-floor-257": BENCH + ["-da_grid_x", "257", "-da_grid_y", "257", "-sheet_size", "2560,2560",
                                "-obstacle", "plane", "-obstacle_point", "0,-3,0", "-obstacle_normal", "0,1,0",
                                "-steps", "12"],
    "bench-257": BENCH + ["-da_grid_x", "257", "-da_grid_y", "257", "-sheet_size", "2560,2560", "-steps", "12"],
}
QUICK = ["paper", "compressed", "floor", "bench-floor-257"]


def say(text):
    if PETSc.COMM_WORLD.getRank() == 0:
        print(text, flush=True)


def run(tokens, out, predictor):
    seen = {}

    def prepare(sim):
        sim.integrator.predictor = predictor
        seen["integ"] = sim.integrator
    stats = run_case(PETSc, tokens + ["-quiet"], output=out, prepare=prepare)
    integ = seen["integ"]
    builds = getattr(getattr(integ, "reuse", None), "builds", None)
    if builds is None:
        builds = getattr(integ, "jacobian_builds", 0)
    return stats, builds


def last_positions(path):
    import h5py
    with h5py.File(path, "r") as f:
        steps = sorted(f["position"].keys(), key=lambda k: int(k.split("_")[-1]) if "_" in k else int(k)) \
            if isinstance(f["position"], h5py.Group) else None
        P = np.array(f["position"][steps[-1]]) if steps else np.array(f["position"][-1])
    return P


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="only " + ",".join(QUICK))
    ap.add_argument("--cases", default=None)
    args = ap.parse_args()
    names = args.cases.split(",") if args.cases else (QUICK if args.quick else list(CASES))
    comm = PETSc.COMM_WORLD.tompi4py()
    tmp = comm.bcast(tempfile.mkdtemp(prefix="predictor_") if comm.rank == 0 else None)
    import petscdeform
    say(f"predictor: {PETSc.COMM_WORLD.getSize()} rank(s); load average {os.getloadavg()}")
    header = (f"{'case':<16} {'predictor':<13} {'status':<8} {'steps':>5} {'newton/step':>11} {'linear/step':>11} "
              f"{'J built':>7} {'ms/step':>8} {'last frame: max |diff| / size':>30}")
    say(header)
    say("-" * len(header))
    for name in names:
        got = {}
        for pred in ("velocity", "acceleration"):
            out = os.path.join(tmp, f"{name}_{pred}.h5")
            st, builds = run(CASES[name], out, pred)
            n = max(st.steps, 1)
            got[pred] = (st, out)
            diff = ""
            if pred == "acceleration" and st.status == "ok" and got["velocity"][0].status == "ok":
                comm.barrier()
                if comm.rank == 0:
                    a, b = petscdeform.load(got["velocity"][1]), petscdeform.load(out)
                    pa, pb = a.position[-1], b.position[-1]
                    size = float(np.ptp(pa.reshape(-1, 3), axis=0).max())
                    diff = f"{np.abs(pa - pb).max() / size:.2e}"
            say(f"{name:<16} {pred:<13} {('ok' if st.status == 'ok' else 'FAILED'):<8} {st.steps:>5} "
                f"{st.newton_its / n:>11.3f} {st.linear_its / n:>11.2f} {builds:>7} {1e3 * st.wall_loop / n:>8.2f} "
                f"{diff:>30}")
            if st.status != "ok":
                say(f"    ({st.status[:200]})")


if __name__ == "__main__":
    main()
