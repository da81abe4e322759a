"""Cost of the self-contact geometry kernels (petscdeform/model/proximity.py).

    .venv/bin/python runs/contact/proximity_kernels.py [m]

Prints, for m random pairs (default 100000), the seconds and microseconds per pair of the
point-triangle and edge-edge distances at each `want` level, the mollifier, pair_barrier
with PSD projection, and additive CCD; then the crossing counter on 65^2 to 257^2 sheets
(wavy, and folded through itself).  The machine is shared: compare the figures of one run.
"""
import sys
import time

import numpy as np

from petscdeform.io.writer import quad_connectivity
from petscdeform.model import proximity as px


def timed(f, *a, **k):
    t = time.perf_counter()
    out = f(*a, **k)
    return time.perf_counter() - t, out


def main(m):
    rng = np.random.default_rng(0)
    V = [rng.normal(size=(m, 3)) for _ in range(4)]
    V1 = [v + 0.3 * rng.normal(size=(m, 3)) for v in V]
    print(f"{m} random pairs            seconds   us/pair")
    for name, f in (("point_triangle", px.point_triangle_distance), ("edge_edge", px.edge_edge_distance)):
        for want in ("d2", "grad", "hess"):
            t, _ = timed(f, *V, want=want)
            print(f"  {name:15s} {want:5s}   {t:8.3f}  {1e6 * t / m:8.2f}")
    eps = px.edge_edge_mollifier_threshold(*V)
    t, mo = timed(px.edge_edge_mollifier, *V, eps)
    print(f"  {'mollifier':15s} hess    {t:8.3f}  {1e6 * t / m:8.2f}")
    d2, g, H = px.edge_edge_distance(*V)
    t, _ = timed(px.pair_barrier, d2, g, H, float(np.quantile(d2, 0.5)), 1.0, mollifier=mo, psd=True)
    print(f"  {'pair_barrier':15s} psd     {t:8.3f}  {1e6 * t / m:8.2f}   (half the pairs active)")
    t, toi = timed(px.ccd_point_triangle, *V, *V1)
    print(f"  {'ccd_pt':15s}         {t:8.3f}  {1e6 * t / m:8.2f}   (toi < 1 on {np.mean(toi < 1):.1%})")
    t, toi = timed(px.ccd_edge_edge, *V, *V1)
    print(f"  {'ccd_ee':15s}         {t:8.3f}  {1e6 * t / m:8.2f}   (toi < 1 on {np.mean(toi < 1):.1%})")
    print("crossing counter       triangles  segments  seconds  crossings  degenerate")
    for M in (65, 129, 257):
        u, v = np.meshgrid(np.linspace(0, 1, M), np.linspace(0, 1, M))
        Q = quad_connectivity(M, M)
        wavy = np.stack([u, v, 0.05 * np.sin(6 * u) * np.cos(5 * v)], -1).reshape(-1, 3)
        x = np.where(u < 0.5, u, 1 - u)
        z = np.where(u < 0.5, -0.05, 0.05 - 0.5 * (u - 0.5))
        fold = np.stack([x, v, z], -1).reshape(-1, 3) + 1e-5 * rng.normal(size=(M * M, 3))
        tris, segs = px.quad_surface(Q)
        for name, X in (("wavy", wavy), ("folded", fold)):
            t, r = timed(px.surface_crossings, X, Q)
            print(f"  {M:3d}^2 {name:8s}      {len(tris):9d} {len(segs):9d} {t:8.2f} {r.count:10d} {r.degenerate:11d}")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 100000)
