"""Collision cost at scale: a 257 x 257 sheet falling onto a point cloud of
163842 points (issue 4, item 7).

    python runs/collisions/benchmark.py [-np 1,2] [-steps 80] [-level 7] [-grid 257]
    python runs/collisions/benchmark.py -grid 33 -level 3 -floor 41 -steps 10   # a quick check

1. Writes the cloud: an icosphere of level 7 (10 * 4**7 + 2 = 163842 vertices,
   spacing 0.48) of radius 59 centred at (0,-80,0), as out/sphere_L7.ply (not
   committed; options/data/make_sphere_mesh.py).
2. Runs the real program on each rank count (`mpiexec -n N` of this file in
   worker mode: petscdeform.app.run_case, options as on the command line): a
   200 x 200 sheet (h = 0.78) 2 above the top of the delta-sphere envelope
   (delta = 1, so the union of the delta-spheres is the radius-60 sphere), thrown
   down at 5, for -steps steps; it lands after about 8 steps and the rest of the
   run is in contact.  Prints the time per step of the run's timed phases
   (RunStats.timers over the time loop, the slowest rank's): collision (the
   surface normals and force_and_clearance each step, and the clearance
   diagnostics of the last written frame), assembly, solve and step (the whole
   loop iteration, which holds the per-step collision, assembly and solve), and
   the near pairs per node.
3. In-process, on the final state of the 1-rank run: times force_and_clearance
   (the per-step force), clearance (exact h at every node), closest (the exact
   per-frame min_clearance / nodes_inside) and clearance(upto) (the bounded
   -adapt_contact check), and an all-pairs evaluation of the force on 256
   nodes, extrapolated to the sheet: what the cost would be without the kd-tree.

eps = 0.075 keeps about as many points within 30 eps of a node in contact as
in Figure 5's cloud (~60): the near-pair count per node grows like sigma eps delta
(sigma: points per unit area), and so does the collision time.
Timings are noisy on a shared machine; compare the ratios within one run.
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
OUT = os.path.join(HERE, "out")
sys.path.insert(0, ROOT)

CENTER, RADIUS, DELTA, EPS = (0.0, -80.0, 0.0), 60.0, 1.0, 0.075
FLOOR_Y = -20.0          # the floor's envelope (the points are delta below it)


def make_floor(path, n):
    """A flat n x n grid of points (spacing 200/(n-1) + a margin) at y = FLOOR_Y - delta,
    written as a quad mesh."""
    import meshio
    x = np.linspace(-101.0, 101.0, n)
    X, Z = np.meshgrid(x, x)
    pts = np.column_stack([X.ravel(), np.full(X.size, FLOOR_Y - DELTA), Z.ravel()])
    k = np.arange(n * n).reshape(n, n)
    quads = np.stack([k[:-1, :-1], k[:-1, 1:], k[1:, 1:], k[1:, :-1]], -1).reshape(-1, 4)
    meshio.write(path, meshio.Mesh(pts, [("quad", quads.astype(np.int32))]))
    print(f"wrote {path}: {n * n} points, spacing {x[1] - x[0]:.3g}", flush=True)


def scene(grid, steps, cloud, output, top):
    return ["-options_file", os.path.join(ROOT, "options", "base.opts"),
            "-da_grid_x", str(grid), "-da_grid_y", str(grid), "-sheet_size", "200,200",
            "-sheet_plane", "xz", "-origin", f"-100,{top + 2:g},-100", "-initial_velocity", "0,-5,0",
            "-mass", "0.02", "-damping", "0.02", "-pin", "0,0",
            "-obstacle", "points", "-obstacle_file", cloud, "-obstacle_delta", str(DELTA),
            "-obstacle_epsilon", str(EPS), "-obstacle_strength", "1",
            "-steps", str(steps), "-output_every", str(steps), "-output", output]


def worker(argv):
    """`mpiexec -n N python benchmark.py -worker -json F <options>` (collective): one
    run through petscdeform.app.run_case; rank 0 writes F with the status, the steps
    and RunStats.timers / timer_counts, each phase's seconds the largest over the
    ranks (as -log_view's stage Max column)."""
    k = argv.index("-json")
    path, tokens = argv[k + 1], argv[:k] + argv[k + 2:]
    from mpi4py import MPI
    from petscdeform import _petsc
    from petscdeform.app import run_case
    PETSc = _petsc.init([sys.argv[0]])
    comm = PETSc.COMM_WORLD.tompi4py()
    stats = run_case(PETSc, tokens)
    names = sorted(stats.timers)            # the same phases on every rank
    secs = np.empty(len(names))
    comm.Allreduce(np.array([stats.timers[n] for n in names], dtype=float), secs, op=MPI.MAX)
    if comm.rank == 0:
        with open(path, "w") as f:
            json.dump(dict(status=stats.status, steps=stats.steps, wall_loop=stats.wall_loop,
                           timers=dict(zip(names, map(float, secs))), counts=stats.timer_counts), f)


def timed(f, repeat=3):
    best = np.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        r = f()
        best = min(best, time.perf_counter() - t0)
    return best, r


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-np", default="1,2")
    ap.add_argument("-steps", type=int, default=80)
    ap.add_argument("-level", type=int, default=7)
    ap.add_argument("-grid", type=int, default=257)
    ap.add_argument("-floor", type=int, default=405, help="floor cloud: n x n points")
    ap.add_argument("-clouds", default="sphere,floor")
    args = ap.parse_args(argv)
    os.makedirs(OUT, exist_ok=True)
    clouds = {}
    sphere = os.path.join(OUT, f"sphere_L{args.level}.ply")
    if not os.path.exists(sphere):
        subprocess.run([sys.executable, os.path.join(ROOT, "options", "data", "make_sphere_mesh.py"),
                        "-radius", str(RADIUS - DELTA), "-center", ",".join(map(str, CENTER)),
                        "-level", str(args.level), "-o", sphere], check=True)
    clouds["sphere"] = (sphere, CENTER[1] + RADIUS)
    floor = os.path.join(OUT, f"floor_{args.floor}.vtu")
    if not os.path.exists(floor):
        make_floor(floor, args.floor)
    clouds["floor"] = (floor, FLOOR_Y)
    for name in args.clouds.split(","):
        bench(name, *clouds[name], args)


def bench(name, cloud, top, args):
    from petscdeform.model.obstacles import read_points
    P = read_points(cloud)
    n_nodes = args.grid ** 2
    print(f"\n=== {name}: {len(P)} points, sheet {args.grid} x {args.grid} = {n_nodes} nodes, "
          f"{args.steps} steps, eps {EPS:g}, delta {DELTA:g}", flush=True)
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1")
    final = None
    print(f"{'ranks':>5} {'collision':>10} {'assembly':>9} {'solve':>9} {'step':>9}  per step (s);"
          f" collision/solve   wall (s)")
    for nranks in [int(v) for v in args.np.split(",")]:
        h5 = os.path.join(OUT, f"bench_{name}_np{nranks}.h5")
        js = os.path.join(OUT, f"bench_{name}_np{nranks}.json")
        cmd = ["mpiexec", "-n", str(nranks), sys.executable, os.path.abspath(__file__), "-worker",
               "-json", js] + scene(args.grid, args.steps, cloud, h5, top) + ["-quiet"]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=OUT, env=env, capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(f"run failed ({proc.returncode}):\n{proc.stderr}")
        with open(js) as f:
            res = json.load(f)
        if res["status"] != "ok":
            raise SystemExit(f"run failed: {res['status']}")
        per = {k: res["timers"].get(k, 0.0) / res["steps"] for k in ("collision", "assembly", "solve", "step")}
        print(f"{nranks:>5} {per['collision']:>10.4f} {per['assembly']:>9.4f} {per['solve']:>9.4f} "
              f"{per['step']:>9.4f}  {per['collision'] / per['solve']:>15.2f}  {wall:>9.1f}", flush=True)
        if final is None:
            final = h5
    import h5py
    with h5py.File(final, "r") as f:
        X = f["position"][-1]
        print(f"final state (1st run): min_clearance {f['min_clearance'][-1]:.4g}, "
              f"nodes_inside {int(f['nodes_inside'][-1])}")
    # ---- in process, on the final state ----------------------------------
    from petscdeform import _petsc
    from petscdeform.io.options import Config
    from petscdeform.mesh.stencil import Operators
    from petscdeform.mesh.grid import Grid
    from petscdeform.model.obstacles import PointCloudObstacle
    from petscdeform.mesh.restshape import make_rest_shape
    PETSc = _petsc.init([sys.argv[0]])
    cfg = Config(grid=(args.grid, args.grid), sheet_size=(200.0, 200.0), sheet_plane="xz")
    shape = make_rest_shape(cfg, args.grid, args.grid)
    g = Grid(PETSc, args.grid, args.grid, 1, comm=PETSc.COMM_SELF)
    ops = Operators(g.patch, args.grid, args.grid, shape.periodic, shape.h1, shape.h2)
    t_normal, normal = timed(lambda: ops.normal(X).reshape(-1, 3))
    R = X.reshape(-1, 3)
    t_build, ob = timed(lambda: PointCloudObstacle(P, DELTA, EPS, 1.0, source=cloud), 1)
    t_force, (F, h) = timed(lambda: ob.force_and_clearance(R, normal))
    pairs = ob.pairs_last
    contact = int(np.isfinite(h).sum())
    t_exact, hx = timed(lambda: ob.clearance(R), 1)
    t_closest, (lo, inside) = timed(lambda: ob.closest(R))
    t_upto, hu = timed(lambda: ob.clearance(R, upto=0.0))
    assert lo == hx.min() and inside == int((hx < 0).sum())
    print("in process, one rank, the final state:")
    print(f"  kd-tree of the cloud (once, each rank)      {t_build:8.3f} s")
    print(f"  surface normals (every step)                {t_normal:8.3f} s")
    print(f"  force_and_clearance (every step)            {t_force:8.3f} s   {pairs} near pairs, "
          f"{pairs / max(contact, 1):.0f} per node within 30 eps ({contact} nodes)")
    print(f"  clearance(X), exact h at every node         {t_exact:8.3f} s")
    print(f"  closest(X), exact min h and count inside    {t_closest:8.3f} s")
    print(f"  clearance(X, upto=0), the contact check     {t_upto:8.3f} s")
    # all pairs, on a sample of the nodes, extrapolated to the sheet
    rng = np.random.default_rng(0)
    sample = rng.choice(n_nodes, 256, replace=False)

    def brute():
        out = []
        for i in sample:                       # one node against every point
            D = R[i] - P
            r = np.sqrt(np.einsum("jk,jk->j", D, D))
            w = (1.0 / EPS) * np.exp(np.minimum(-(r - DELTA) / EPS, 50.0)) * ((r - DELTA) < 30 * EPS)
            out.append(np.dot(w / r, D @ normal[i]))
        return np.array(out)
    t_brute, a = timed(brute, 1)
    np.testing.assert_allclose(a, np.einsum("ij,ij->i", F[sample], normal[sample]), rtol=1e-9,
                               atol=1e-12 * max(np.abs(a).max(), 1e-300))
    print(f"  all pairs (no spatial index), 256 nodes     {t_brute:8.3f} s  -> "
          f"{t_brute * n_nodes / 256:.0f} s for the sheet ({t_brute * n_nodes / 256 / t_force:.0f}x the kd-tree)",
          flush=True)


if __name__ == "__main__":
    if "-worker" in sys.argv[1:]:
        worker([a for a in sys.argv[1:] if a != "-worker"])
    else:
        main()
