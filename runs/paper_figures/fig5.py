"""Paper Figure 5: a sheet with one fixed point draped over a rigid sphere, with the
sphere given analytically (options/fig5_sphere_drape.opts) and as a point cloud
(options/fig5_sphere_drape_points.opts); run by make_figures.py, or alone:

    python runs/paper_figures/fig5.py [-np 2] [-no-run]

Runs both scenes on -np ranks into out/ (unless -no-run), draws the pictures
fig5_sphere_drape_t6.png, fig5_sphere_drape.png and fig5_sphere_drape_points.png
here (the sheet and the obstacle in one depth-sorted collection, so the sphere
hides what is behind it), and prints how far apart the two runs are: the largest
nodal distance per frame, relative to the sheet size, and the clearances.
"""
import argparse
import os
import subprocess
import sys

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
OUT = os.path.join(HERE, "out")
SCENES = ("fig5_sphere_drape", "fig5_sphere_drape_points")
SHEET_SIZE = 200.0          # -sheet_size of both options files


def run(name, nranks, extra=(), tag=""):
    env = dict(os.environ, OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1",
               OMPI_MCA_rmaps_base_oversubscribe="1")
    h5 = os.path.join(OUT, name + tag + ".h5")
    cmd = ["mpiexec", "-n", str(nranks), sys.executable, "-m", "petscdeform", "-options_file",
           os.path.join("options", name + ".opts"), "-output", h5, "-quiet"] + list(extra)
    print(" ".join(cmd), flush=True)
    subprocess.run(cmd, cwd=ROOT, env=env, check=True)      # cwd: the .opts name the mesh from the root
    return h5


def load(h5):
    import h5py
    with h5py.File(h5, "r") as f:
        out = {k: f[k][()] for k in ("position", "time", "min_clearance", "nodes_inside", "dt")}
        out["quads"] = f["mesh/quadrilaterals"][()] if "mesh/quadrilaterals" in f else None
        out["pins"] = np.asarray(f.attrs["pins"]).reshape(-1, 2)
        out["options"] = {k[len("option:"):]: (v.decode() if isinstance(v, bytes) else v)
                          for k, v in f.attrs.items() if k.startswith("option:")}
    return out


SUB = 3              # sheet facets drawn per grid facet and direction
COVERED = 6.0        # an obstacle facet this close to the sheet is under it
SPLAT = 1.6          # side of the square drawn at each cloud point


def refine(A, k):
    """Bilinear refinement of a grid array (N, M, c) to ((N-1)k+1, (M-1)k+1, c)."""
    N, M = A.shape[:2]
    u = np.linspace(0, N - 1, (N - 1) * k + 1)
    v = np.linspace(0, M - 1, (M - 1) * k + 1)
    i = np.minimum(u.astype(int), N - 2)
    j = np.minimum(v.astype(int), M - 2)
    a, b = (u - i)[:, None, None], (v - j)[None, :, None]
    I, J = i[:, None], j[None, :]
    return ((1 - a) * (1 - b) * A[I, J] + (1 - a) * b * A[I, J + 1]
            + a * (1 - b) * A[I + 1, J] + a * b * A[I + 1, J + 1])


def splats(points, size):
    """A square of side `size` at each point, facing away from the cloud's centroid."""
    nrm = points - points.mean(axis=0)
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1), 1e-300)[:, None]
    a = np.cross(nrm, np.where(np.abs(nrm[:, :1]) < 0.9, [[1.0, 0, 0]], [[0, 1.0, 0]]))
    a /= np.linalg.norm(a, axis=1)[:, None]
    b = np.cross(nrm, a)
    h = 0.5 * size
    corners = [(-1, -1), (1, -1), (1, 1), (-1, 1)]
    q = np.stack([points + h * (i * a + j * b) for i, j in corners], 1)
    return q, nrm


def sphere_quads(center, radius, nu=48, nv=24):
    """Latitude-longitude quads of a sphere, (K, 4, 3), and their outward normals."""
    t = np.linspace(0, 2 * np.pi, nu + 1)
    s = np.linspace(-np.pi / 2, np.pi / 2, nv + 1)
    T, S = np.meshgrid(t, s)
    P = np.stack([np.cos(S) * np.cos(T), np.sin(S), np.cos(S) * np.sin(T)], -1)
    q = np.stack([P[:-1, :-1], P[:-1, 1:], P[1:, 1:], P[1:, :-1]], 2).reshape(-1, 4, 3)
    nrm = q.mean(axis=1)
    nrm /= np.linalg.norm(nrm, axis=1)[:, None]
    return center + radius * q, nrm


def draw(path, frame, out, title, sphere=None, cloud=None, delta=0.0, elev=15, azim=-135):
    """The sheet of one frame and the obstacle, in plot axes (x, z, y): y up."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import LightSource
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection
    from scipy.spatial import cKDTree
    from petscdeform.render import closed_grid, facet_colors, periodic_directions, set_equal_aspect

    d = load(path)
    P = d["position"][frame]
    t = d["time"][frame]
    swap = [0, 2, 1]
    Q = P[..., swap]
    # the sheet refined SUB x SUB by bilinear interpolation, so that its facets are
    # as small as the sphere's and the painter's depth sort between them holds
    # a welded seam or a torus: with its closing quads (petscdeform.render.closed_grid)
    periodic = periodic_directions(d["quads"], P.shape[1], P.shape[0])
    Qf = refine(closed_grid(Q, periodic), SUB)
    rgba = refine(closed_grid(facet_colors(P, elev, azim, periodic=periodic), periodic), SUB)
    quads = np.stack([Qf[:-1, :-1], Qf[:-1, 1:], Qf[1:, 1:], Qf[1:, :-1]], 2).reshape(-1, 4, 3)
    rgba = 0.25 * (rgba[:-1, :-1] + rgba[:-1, 1:] + rgba[1:, 1:] + rgba[1:, :-1])
    polys, colors = [quads], [np.clip(rgba.reshape(-1, 4), 0, 1)]
    ls = LightSource(azdeg=315, altdeg=45)
    if sphere is not None:                   # the analytic sphere: shaded quads
        c, R = sphere
        oq, on = sphere_quads(np.asarray(c)[swap], R, 96, 48)
        base, cover = np.array([0.55, 0.45, 0.40]), COVERED
    if cloud is not None:                    # the cloud: a small square at every point
        oq, on = splats(cloud[:, swap], SPLAT)
        base, cover = np.array([0.45, 0.25, 0.12]), COVERED + delta
    if sphere is not None or cloud is not None:
        # obstacle facets right under the resting sheet are hidden by it anyway;
        # dropping them avoids depth-sort ties between two surfaces a clearance apart
        near, _ = cKDTree(Qf.reshape(-1, 3)).query(oq.mean(axis=1))
        keep = near > cover
        shade = ls.shade_normals(on[keep], fraction=1.0)
        col = np.column_stack([base[None, :] + 0.4 * shade[:, None], np.ones(keep.sum())])
        polys.append(oq[keep])
        colors.append(np.clip(col, 0, 1))
    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d")
    coll = Poly3DCollection(np.concatenate(polys), facecolors=np.concatenate(colors), linewidths=0)
    ax.add_collection3d(coll)
    pins = d["pins"]
    if len(pins):
        pp = Q[pins[:, 1], pins[:, 0]]
        ax.scatter(pp[:, 0], pp[:, 1], pp[:, 2], s=40, c="red", edgecolors="darkred", depthshade=False)
    allp = np.concatenate([p.reshape(-1, 3) for p in polys])
    set_equal_aspect(ax, allp[:, 0], allp[:, 1], allp[:, 2])
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_zlabel("y (up)")
    ax.set_title(f"{title}\nframe {frame % len(d['time'])} of 0..{len(d['time']) - 1}, t = {t:.4g}")
    fig.savefig(out, dpi=120, bbox_inches="tight")
    plt.close(fig)
    print("wrote", out, flush=True)


def compare(a, b):
    """Largest nodal distance between two runs per frame, relative to the sheet size."""
    A, B = load(a), load(b)
    if A["position"].shape != B["position"].shape or not np.allclose(A["time"], B["time"]):
        raise SystemExit("the two runs have different frames; rerun both")
    d = np.linalg.norm(A["position"] - B["position"], axis=-1).reshape(len(A["time"]), -1)
    return A, B, d


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-np", type=int, default=2)
    ap.add_argument("-no-run", dest="run", action="store_false")
    args = ap.parse_args(argv)
    os.makedirs(OUT, exist_ok=True)
    sys.path.insert(0, ROOT)
    h5 = {name: (run(name, args.np) if args.run else os.path.join(OUT, name + ".h5")) for name in SCENES}
    A = load(h5[SCENES[0]])
    opt = A["options"]
    center = tuple(float(v) for v in opt["-obstacle_center"].split(","))
    radius = float(opt["-obstacle_radius"])
    k6 = int(np.argmin(np.abs(A["time"] - 6.0)))
    draw(h5[SCENES[0]], k6, os.path.join(HERE, "fig5_sphere_drape_t6.png"),
         "Figure 5: one fixed point, rigid sphere, t = 6", sphere=(center, radius),
         elev=30, azim=-60)
    draw(h5[SCENES[0]], -1, os.path.join(HERE, "fig5_sphere_drape.png"),
         "Figure 5: one fixed point, rigid sphere (implicit h)", sphere=(center, radius))
    from petscdeform.model.obstacles import read_points
    B = load(h5[SCENES[1]])
    cloud = read_points(os.path.join(ROOT, B["options"]["-obstacle_file"]))
    delta = float(B["options"]["-obstacle_delta"])
    draw(h5[SCENES[1]], -1, os.path.join(HERE, "fig5_sphere_drape_points.png"),
         f"Figure 5, the sphere as {len(cloud)} points with delta = {delta:g}", cloud=cloud, delta=delta)
    A, B, d = compare(h5[SCENES[0]], h5[SCENES[1]])
    c = np.asarray(center)
    rms = np.sqrt((d ** 2).mean(axis=1))
    print(f"analytic vs point cloud, {len(A['time'])} frames to t = {A['time'][-1]:g}:")
    for k in sorted(set(range(0, len(d), max(1, len(d) // 6))) | {len(d) - 1}):
        print(f"  t = {A['time'][k]:6.3g}: max nodal distance {d[k].max():7.3g} "
              f"({d[k].max() / SHEET_SIZE:.2%} of the sheet size {SHEET_SIZE:g}), rms {rms[k]:.3g}")
    hA = np.linalg.norm(A["position"][-1] - c, axis=-1) - radius
    hB = np.linalg.norm(B["position"][-1] - c, axis=-1) - radius
    print(f"  final min clearance: analytic {A['min_clearance'][-1]:.4g}, points {B['min_clearance'][-1]:.4g} "
          f"(to the delta-spheres); to the radius-{radius:g} sphere: {hA.min():.4g} and {hB.min():.4g}")
    print(f"  nodes inside, any frame: analytic {int(A['nodes_inside'].max())}, points {int(B['nodes_inside'].max())}")
    # how sensitive the scene itself is: the analytic sphere moved out and in by
    # the cloud's envelope offset (0.3: the equilibrium gap shifts by eps ln C)
    for dr in (0.3, -0.3):
        tag = f"_R{radius + dr:g}"
        path = (run(SCENES[0], args.np, ["-obstacle_radius", f"{radius + dr:g}"], tag) if args.run
                else os.path.join(OUT, SCENES[0] + tag + ".h5"))
        dd = compare(h5[SCENES[0]], path)[2]
        print(f"  analytic with radius {radius + dr:g} instead of {radius:g}: final max nodal distance "
              f"{dd[-1].max():.3g} ({dd[-1].max() / SHEET_SIZE:.2%}), rms {np.sqrt((dd[-1] ** 2).mean()):.3g}")


if __name__ == "__main__":
    main()
