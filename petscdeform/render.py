"""Draw one frame of a petscdeform results file as a shaded 3-D surface.

Usage::

    python -m petscdeform.render F.h5 [-frame k] -o F.png [-title TEXT]
                                      [-elev E -azim A] [-dpi D]

``-frame k`` picks the frame (default -1, the last; negative counts from the
end).  ``-title TEXT`` replaces the file-name stem in the title; the frame
index and time are always shown below it.  ``-elev``/``-azim`` set the view
(degrees, defaults 20 and -60) and ``-dpi`` the resolution (default 120).

The scenes use y as the vertical axis (gravity is (0,-9.8,0)), so data
(x, y, z) are plotted on the axes (x, z, y): y points up in the picture.
Pinned nodes (root attribute ``pins``, (i, j) = (m, n) grid indices) are
marked with red dots drawn on top of the surface.  Facets are lit from the
true surface normals (matplotlib LightSource) over a colormap of the height;
large grids are drawn with strides so that at most about 100 x 100 facets
appear.

From Python: ``render(path, out, frame=-1, title=None, elev=20, azim=-60,
dpi=120)`` writes the PNG and returns ``out``.  Bad input (missing file, no
``position`` dataset, frame out of range) raises ``RenderError``; the command
line turns that into one message on standard error and exit status 2.
"""

import argparse
import math
import os
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.colors import LightSource, Normalize  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402
import numpy as np  # noqa: E402

PROG = "petscdeform.render"
MAX_FACETS = 100  # per grid direction


class RenderError(ValueError):
    """Bad input for render(): message is meant for the user."""


def load_frame(path, frame=-1):
    """Return (P, t, k, T, pins): P (N, M, 3) positions of frame k of T,
    t its time (or None) and pins an int array (P, 2) of (m, n) indices."""
    from .io.results import ResultsError, load
    try:
        T = load(path, frames=slice(0, 0)).frames_total
        if T == 0:
            raise RenderError(f"{path}: the file has no frames")
        k = frame + T if frame < 0 else frame
        if not 0 <= k < T:
            raise RenderError(f"-frame: {frame} is out of range; the file has "
                              f"{T} frames (0..{T - 1}, or negative from the end)")
        r = load(path, frames=[k])
    except ResultsError as exc:
        raise RenderError(str(exc)) from None
    P = np.asarray(r.position[0], dtype=float)
    t = float(r.time[0]) if r.time is not None and len(r.time) else None
    pins = np.asarray(r.attrs.get("pins", np.zeros((0, 2))), dtype=np.int64)
    return P, t, k, T, pins.reshape(-1, 2)


def facet_colors(P, elev, azim, cmap="viridis"):
    """RGBA per node: colormap of the height y, lit from the surface normals.

    Normals are turned towards the viewer so both sides of the sheet light
    alike.  Everything is in plot coordinates (x, z, y)."""
    Q = P[..., [0, 2, 1]]
    du = np.gradient(Q, axis=1) if Q.shape[1] > 1 else np.zeros_like(Q)
    dv = np.gradient(Q, axis=0) if Q.shape[0] > 1 else np.zeros_like(Q)
    nrm = np.cross(du, dv)
    length = np.linalg.norm(nrm, axis=-1, keepdims=True)
    nrm = np.where(length > 0, nrm / np.where(length > 0, length, 1), [0, 0, 1])
    e, a = np.radians(elev), np.radians(azim)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    nrm *= np.where(nrm @ eye < 0, -1.0, 1.0)[..., None]
    ls = LightSource(azdeg=315, altdeg=45)
    intensity = ls.shade_normals(nrm, fraction=1.0)
    height = P[..., 1]
    rgb = plt.get_cmap(cmap)(Normalize(height.min(), height.max())(height))[..., :3]
    rgb = ls.blend_soft_light(rgb, intensity[..., None])
    return np.concatenate([rgb, np.ones(height.shape + (1,))], axis=-1)


def set_equal_aspect(ax, X, Y, Z):
    """Equal scale on all axes; a zero range gets a small share of the others."""
    lo = np.array([X.min(), Y.min(), Z.min()])
    hi = np.array([X.max(), Y.max(), Z.max()])
    span = hi - lo
    floor = 0.1 * span.max() if span.max() > 0 else 1.0
    span = np.maximum(span, floor)
    mid = 0.5 * (lo + hi)
    for axis, setlim, c, s in zip((ax.xaxis, ax.yaxis, ax.zaxis),
                                  (ax.set_xlim, ax.set_ylim, ax.set_zlim), mid, span):
        setlim(c - s / 2, c + s / 2)
        # fewer ticks on short axes so their labels do not pile up
        axis.set_major_locator(MaxNLocator(max(2, round(6 * s / span.max()))))
    ax.set_box_aspect(tuple(span))


def render(path, out, frame=-1, title=None, elev=20, azim=-60, dpi=120):
    """Draw frame `frame` of results file `path` into PNG `out`; return `out`."""
    P, t, k, T, pins = load_frame(path, frame)
    N, M = P.shape[:2]
    X, Y, Z = P[..., 0], P[..., 2], P[..., 1]  # plot y upward
    rstride = max(1, math.ceil((N - 1) / MAX_FACETS))
    cstride = max(1, math.ceil((M - 1) / MAX_FACETS))

    fig = plt.figure(figsize=(7, 6))
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    ax.plot_surface(X, Y, Z, facecolors=facet_colors(P, elev, azim),
                    rstride=rstride, cstride=cstride, shade=False,
                    linewidth=0.3, edgecolor=(0, 0, 0, 0.5),
                    antialiased=True, zorder=1)
    if len(pins):
        m = np.where(pins[:, 0] < 0, pins[:, 0] + M, pins[:, 0])
        n = np.where(pins[:, 1] < 0, pins[:, 1] + N, pins[:, 1])
        ok = (m >= 0) & (m < M) & (n >= 0) & (n < N)
        pp = P[n[ok], m[ok]]
        ax.scatter(pp[:, 0], pp[:, 2], pp[:, 1], s=40, c="red",
                   edgecolors="darkred", depthshade=False, zorder=10)
    set_equal_aspect(ax, X, Y, Z)
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_zlabel("y (up)")
    heading = title if title is not None else os.path.splitext(os.path.basename(path))[0]
    when = f", t = {t:.4g}" if t is not None else ""
    ax.set_title(f"{heading}\nframe {k} of 0..{T - 1}{when}")
    try:
        fig.savefig(out, dpi=dpi, bbox_inches="tight")
    except OSError as exc:
        raise RenderError(f"{out}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog=PROG, description="Draw one frame of a petscdeform results file.")
    parser.add_argument("file", help="results file F.h5")
    parser.add_argument("-frame", type=int, default=-1,
                        help="frame index; negative counts from the end (default -1)")
    parser.add_argument("-o", dest="out", required=True, help="output PNG")
    parser.add_argument("-title", default=None, help="title (default: file stem)")
    parser.add_argument("-elev", type=float, default=20.0, help="view elevation (deg)")
    parser.add_argument("-azim", type=float, default=-60.0, help="view azimuth (deg)")
    parser.add_argument("-dpi", type=int, default=120, help="resolution")
    args = parser.parse_args(argv)
    try:
        render(args.file, args.out, frame=args.frame, title=args.title,
               elev=args.elev, azim=args.azim, dpi=args.dpi)
    except RenderError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
