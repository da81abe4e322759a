"""Write a planar point-cloud floor (a triangulated square grid) as a mesh file, with
numpy and meshio only.

    python options/data/make_floor_points.py [-n 48] [-spacing 0.03] [-y -0.03] [-o FILE]

The floor is an n x n square grid of points of the given spacing in the xz plane at
height y (y up), centred on the origin, split into two triangles per cell; only the
vertices matter to -obstacle points (each carries a rigid sphere of radius
-obstacle_delta).  The defaults are those of options/contact_cloud_floor.opts:
48 x 48 = 2304 points of spacing 0.03 (0.6 of the sheet's grid spacing 0.05) over
1.41 x 1.41 (the unit sheet with a margin of 0.2), at y = -0.03 = -delta, so that the
tops of the delta-spheres touch the plane y = 0 of options/contact_floor.opts; between
four points the envelope dips to sqrt(delta^2 - spacing^2/2) - delta = -0.0088.  The
spacing is not commensurate with the sheet's (0.05 = 5/3 x 0.03, and the centre of
the sheet is over the middle of a cell), so the sheet's nodes land on the tops of the
spheres, in the dimples and in between.  The format follows the file's extension
(.ply, .stl, .obj, .vtu, ... anything meshio writes); the default output is
floor_points.ply beside this script.
"""
import argparse
import os

import numpy as np


def floor(n, spacing, y):
    """(vertices (n*n, 3), triangles (2 (n-1)^2, 3)) of the grid."""
    s = spacing * (np.arange(n) - (n - 1) / 2.0)
    X, Z = np.meshgrid(s, s, indexing="ij")
    v = np.column_stack([X.ravel(), np.full(X.size, y), Z.ravel()])
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[1:, :-1].ravel(), idx[1:, 1:].ravel(), idx[:-1, 1:].ravel()
    f = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    return v, f


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("-n", type=int, default=48)
    ap.add_argument("-spacing", type=float, default=0.03)
    ap.add_argument("-y", type=float, default=-0.03)
    ap.add_argument("-o", "--output", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                           "floor_points.ply"))
    args = ap.parse_args(argv)
    import meshio
    v, f = floor(args.n, args.spacing, args.y)
    meshio.write(args.output, meshio.Mesh(v, [("triangle", f.astype(np.int32))]))
    side = args.spacing * (args.n - 1)
    print(f"wrote {args.output}: {len(v)} vertices, {len(f)} triangles, spacing {args.spacing:g}, "
          f"{side:g} x {side:g} at y = {args.y:g}")


if __name__ == "__main__":
    main()
