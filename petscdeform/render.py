"""Draw a petscdeform results file as a shaded 3-D surface: one frame as a
picture, or every written frame as an animation.

Usage::

    python -m petscdeform.render F.h5 [-frame k] -o F.png [-title TEXT]
                                      [-elev E -azim A] [-dpi D] [-color C]
    python -m petscdeform.render F.h5 -animate -o F.gif|F.mp4 [-fps R]
                                      [-title TEXT] [-elev E -azim A] [-dpi D]
                                      [-color C]

``-frame k`` picks the frame (default -1, the last; negative counts from the
end).  ``-title TEXT`` replaces the file-name stem in the title; the frame
index and time are always shown below it.  ``-elev``/``-azim`` set the view
(degrees, defaults 20 and -60) and ``-dpi`` the resolution (default 120 for a
picture, 100 for an animation).

``-animate`` draws one picture per written frame into a GIF (matplotlib's
PillowWriter: needs Pillow) or an MP4 (FFMpegWriter: needs ffmpeg), ``-fps``
pictures per second (default 10).  The axes are fixed over the whole run (the
bounding box of all frames), and so is the colour range; frames are read one
at a time, so the memory does not grow with the length of the run.

``-color C`` colours the surface by a per-node field, with a colour bar:
``height`` (y, the default), ``velocity`` (|V| from /velocity), ``stretch``
(the largest length / rest length of the node's grid edges, against frame 0's
edge lengths; a /stretch dataset in the file is used instead when present), or
the name of any dataset of shape (T, N, M) in the file.  Without ``-color`` a
picture is coloured by the frame's height range and has no colour bar (as
before); with it, or in an animation, the range covers every frame.

The scenes use y as the vertical axis (gravity is (0,-9.8,0)), so data
(x, y, z) are plotted on the axes (x, z, y): y points up in the picture.
A direction in which the surface is closed (a welded seam of a cylinder or a
sphere, both directions of a torus: the file's /mesh/quadrilaterals join the
last column or row to the first) is drawn with its closing quads: the grid is
extended by its first column (row) again, so a welded seam shows no gap; an
open seam (``-seam open``: the duplicated column) and a sheet are drawn as
they are.  Pinned nodes (root attribute ``pins``, (i, j) = (m, n) grid indices) are
marked with red dots drawn on top of the surface.  Facets are lit from the
true surface normals (matplotlib LightSource) over the colormap of the field;
large grids are drawn with strides so that at most about 100 x 100 facets
appear.

From Python: ``render(path, out, frame=-1, title=None, elev=20, azim=-60,
dpi=120, color=None)`` writes the picture and returns ``out``;
``animate(path, out, title=None, elev=20, azim=-60, dpi=100, color="height",
fps=10)`` writes the animation and returns a dict (frames, limits, the
per-frame axis limits, the colour range).  Bad input (missing file, no
``position`` dataset, frame out of range, unknown field, missing writer)
raises ``RenderError``; the command line turns that into one message on
standard error and exit status 2.
"""

import argparse
import math
import os
import shutil
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.cm import ScalarMappable  # noqa: E402
from matplotlib.colors import LightSource, Normalize  # noqa: E402
from matplotlib.ticker import MaxNLocator  # noqa: E402
import numpy as np  # noqa: E402

PROG = "petscdeform.render"
MAX_FACETS = 100  # per grid direction
BUILTIN_COLORS = ("height", "stretch", "velocity")
LABELS = {"height": "height y", "velocity": "|V|",
          "stretch": "stretch (length / rest length)"}
ANIMATION_FORMATS = (".gif", ".mp4")


class RenderError(ValueError):
    """Bad input for render(): message is meant for the user."""


def _load(path, frames):
    from .io.results import ResultsError, load
    try:
        return load(path, frames=frames)
    except ResultsError as exc:
        raise RenderError(str(exc)) from None


def frame_count(path):
    """The number of complete frames in `path` (RenderError if none)."""
    T = _load(path, slice(0, 0)).frames_total
    if T == 0:
        raise RenderError(f"{path}: the file has no frames")
    return T


def load_frame(path, frame=-1):
    """Return (P, t, k, T, pins): P (N, M, 3) positions of frame k of T,
    t its time (or None) and pins an int array (P, 2) of (m, n) indices."""
    P, t, k, T, pins, _ = _read_frame(path, frame)
    return P, t, k, T, pins


def _read_frame(path, frame):
    """load_frame plus the one-frame Results (velocity, fields)."""
    T = frame_count(path)
    k = frame + T if frame < 0 else frame
    if not 0 <= k < T:
        raise RenderError(f"-frame: {frame} is out of range; the file has "
                          f"{T} frames (0..{T - 1}, or negative from the end)")
    r = _load(path, [k])
    P = np.asarray(r.position[0], dtype=float)
    t = float(r.time[0]) if r.time is not None and len(r.time) else None
    pins = np.asarray(r.attrs.get("pins", np.zeros((0, 2))), dtype=np.int64)
    return P, t, k, T, pins.reshape(-1, 2), r


def color_choices(path):
    """The -color values `path` offers: height, stretch, velocity (if the file
    has /velocity) and every dataset of shape (T, N, M)."""
    r = _load(path, slice(0, 0))
    N, M = r.position.shape[1:3]
    names = ["height", "stretch"]
    if r.velocity is not None:
        names.append("velocity")
    names += sorted(n for n, a in r.fields.items()
                    if a is not None and a.ndim == 3 and a.shape[1:] == (N, M)
                    and n not in names)
    return names


def check_color(path, color):
    """RenderError unless `path` offers the field `color`."""
    offered = color_choices(path)
    if color not in offered:
        raise RenderError(f"-color: {color!r} is not a per-node field of {path}; "
                          f"it offers: {', '.join(offered)}")


def edge_lengths(P):
    """Lengths of the grid edges of P (N, M, 3): along m (N, M-1), along n (N-1, M)."""
    return (np.linalg.norm(P[:, 1:] - P[:, :-1], axis=-1),
            np.linalg.norm(P[1:] - P[:-1], axis=-1))


def node_stretch(P, rest):
    """Per node (N, M): the largest length / rest length of its grid edges;
    `rest` is edge_lengths of the rest shape.  Edges of zero rest length are
    left out (a node with none is NaN)."""
    s = np.full(P.shape[:2], -np.inf)
    for d, d0, axis in zip(edge_lengths(P), rest, (1, 0)):
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(d0 > 0, d / np.where(d0 > 0, d0, 1), -np.inf)
        if axis == 1:
            s[:, :-1] = np.maximum(s[:, :-1], ratio)
            s[:, 1:] = np.maximum(s[:, 1:], ratio)
        else:
            s[:-1] = np.maximum(s[:-1], ratio)
            s[1:] = np.maximum(s[1:], ratio)
    return np.where(np.isfinite(s), s, np.nan)


def node_values(color, P, r, rest=None):
    """The field `color` (N, M) of one frame: P its positions, r its one-frame
    Results, rest frame 0's edge lengths (for a computed stretch)."""
    if color == "height":
        return P[..., 1]
    if color == "velocity":
        return np.linalg.norm(np.asarray(r.velocity[0], dtype=float), axis=-1)
    a = r.fields.get(color)
    if a is not None and a.ndim == 3:
        return np.asarray(a[0], dtype=float)
    if color == "stretch":
        return node_stretch(P, rest)
    raise RenderError(f"-color: {color!r} is not a per-node field")


def periodic_directions(quads, M, N):
    """(along m, along n): whether the quadrilaterals `quads` (K, 4) of natural node
    ids n M + m (the results' /mesh/quadrilaterals) close the (N, M) grid, joining
    column M-1 to column 0 (a welded seam, a torus) or row N-1 to row 0 (a torus).
    No quads (None): (False, False)."""
    if quads is None or len(quads) == 0:
        return False, False
    q = np.asarray(quads, dtype=np.int64)
    m, n = q % M, q // M
    along_m = M > 2 and bool(np.any((m == 0).any(axis=1) & (m == M - 1).any(axis=1)))
    along_n = N > 2 and bool(np.any((n == 0).any(axis=1) & (n == N - 1).any(axis=1)))
    return along_m, along_n


def closed_grid(A, periodic):
    """A (N, M, ...) extended by its first column after the last (periodic[0]) and its
    first row after the last (periodic[1]): the grid whose quads include the closing
    ones, (N + periodic[1], M + periodic[0], ...)."""
    if periodic[0]:
        A = np.concatenate([A, A[:, :1]], axis=1)
    if periodic[1]:
        A = np.concatenate([A, A[:1]], axis=0)
    return A


def _tangent(Q, axis, periodic):
    if Q.shape[axis] < 2:
        return np.zeros_like(Q)
    if periodic:
        return 0.5 * (np.roll(Q, -1, axis=axis) - np.roll(Q, 1, axis=axis))
    return np.gradient(Q, axis=axis)


def color_range(lo, hi):
    """A Normalize over [lo, hi], widened when the range is empty or unknown."""
    if not (np.isfinite(lo) and np.isfinite(hi)):
        lo, hi = 0.0, 1.0
    if hi <= lo:
        pad = 0.5 * abs(lo) * 1e-3 or 0.5
        lo, hi = lo - pad, hi + pad
    return Normalize(lo, hi)


def facet_colors(P, elev, azim, cmap="viridis", values=None, norm=None, periodic=(False, False)):
    """RGBA per node: colormap of `values` (default the height y) over `norm`
    (default the values' range), lit from the surface normals.

    Normals are turned towards the viewer so both sides of the sheet light
    alike; along a periodic direction (`periodic`: along m, along n) the
    tangents wrap.  Everything is in plot coordinates (x, z, y)."""
    Q = P[..., [0, 2, 1]]
    du = _tangent(Q, 1, periodic[0])
    dv = _tangent(Q, 0, periodic[1])
    nrm = np.cross(du, dv)
    length = np.linalg.norm(nrm, axis=-1, keepdims=True)
    nrm = np.where(length > 0, nrm / np.where(length > 0, length, 1), [0, 0, 1])
    e, a = np.radians(elev), np.radians(azim)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    nrm *= np.where(nrm @ eye < 0, -1.0, 1.0)[..., None]
    ls = LightSource(azdeg=315, altdeg=45)
    intensity = ls.shade_normals(nrm, fraction=1.0)
    values = P[..., 1] if values is None else values
    if norm is None:  # as always: a flat field maps to the bottom of the colormap
        norm = Normalize(np.nanmin(values), np.nanmax(values))
    rgb = plt.get_cmap(cmap)(norm(values))[..., :3]
    rgb = ls.blend_soft_light(rgb, intensity[..., None])
    return np.concatenate([rgb, np.ones(values.shape + (1,))], axis=-1)


def set_equal_aspect(ax, X, Y, Z):
    """Equal scale on all axes; a zero range gets a small share of the others."""
    set_limits(ax, np.array([X.min(), Y.min(), Z.min()]),
               np.array([X.max(), Y.max(), Z.max()]))


def set_limits(ax, lo, hi):
    """Axis limits over the box [lo, hi] (plot coordinates), equal scale."""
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


def run_extent(path, color="height"):
    """One pass over the frames (one at a time): the bounding box (lo, hi) of
    all positions in plot coordinates (x, z, y), and the range (vmin, vmax) of
    the field `color` over all frames."""
    T = frame_count(path)
    lo = np.full(3, np.inf)
    hi = np.full(3, -np.inf)
    vmin, vmax = np.inf, -np.inf
    rest = None
    for k in range(T):
        r = _load(path, slice(k, k + 1))
        P = np.asarray(r.position[0], dtype=float)
        if rest is None:
            rest = edge_lengths(P)
        Q = P.reshape(-1, 3)[:, [0, 2, 1]]
        lo = np.minimum(lo, Q.min(axis=0))
        hi = np.maximum(hi, Q.max(axis=0))
        v = node_values(color, P, r, rest)
        if np.isfinite(v).any():
            vmin = min(vmin, float(np.nanmin(v)))
            vmax = max(vmax, float(np.nanmax(v)))
    return (lo, hi), (vmin, vmax)


def _pin_points(P, pins):
    N, M = P.shape[:2]
    m = np.where(pins[:, 0] < 0, pins[:, 0] + M, pins[:, 0])
    n = np.where(pins[:, 1] < 0, pins[:, 1] + N, pins[:, 1])
    ok = (m >= 0) & (m < M) & (n >= 0) & (n < N)
    return P[n[ok], m[ok]]


def _draw(ax, P, pins, elev, azim, values=None, norm=None, periodic=(False, False)):
    """The shaded surface and the red pins of one frame; returns the artists.
    A periodic direction (`periodic`: along m, along n) gets its closing quads."""
    colors = closed_grid(facet_colors(P, elev, azim, values=values, norm=norm, periodic=periodic),
                         periodic)
    C = closed_grid(P, periodic)
    N, M = C.shape[:2]
    X, Y, Z = C[..., 0], C[..., 2], C[..., 1]  # plot y upward
    rstride = max(1, math.ceil((N - 1) / MAX_FACETS))
    cstride = max(1, math.ceil((M - 1) / MAX_FACETS))
    artists = [ax.plot_surface(X, Y, Z, facecolors=colors,
                               rstride=rstride, cstride=cstride, shade=False,
                               linewidth=0.3, edgecolor=(0, 0, 0, 0.5),
                               antialiased=True, zorder=1)]
    if len(pins):
        pp = _pin_points(P, pins)
        artists.append(ax.scatter(pp[:, 0], pp[:, 2], pp[:, 1], s=40, c="red",
                                  edgecolors="darkred", depthshade=False, zorder=10))
    return artists


def _axes(fig, elev, azim):
    ax = fig.add_subplot(projection="3d", computed_zorder=False)
    ax.view_init(elev=elev, azim=azim)
    ax.set_xlabel("x")
    ax.set_ylabel("z")
    ax.set_zlabel("y (up)")
    return ax


def _colorbar(fig, ax, norm, color):
    fig.colorbar(ScalarMappable(norm=norm, cmap="viridis"), ax=ax, shrink=0.6, pad=0.15,
                 label=LABELS.get(color, color))


def _heading(path, title, k, T, t):
    heading = title if title is not None else os.path.splitext(os.path.basename(path))[0]
    when = f", t = {t:.4g}" if t is not None else ""
    return f"{heading}\nframe {k} of 0..{T - 1}{when}"


def render(path, out, frame=-1, title=None, elev=20, azim=-60, dpi=120, color=None):
    """Draw frame `frame` of results file `path` into picture `out`; return `out`.
    `color` None: height over this frame's range, no colour bar; otherwise the
    field `color` over its range in the whole run, with a colour bar."""
    P, t, k, T, pins, r = _read_frame(path, frame)
    values = norm = None
    if color is not None:
        check_color(path, color)
        _, (vmin, vmax) = run_extent(path, color)
        norm = color_range(vmin, vmax)
        rest = edge_lengths(np.asarray(_load(path, [0]).position[0], dtype=float)) \
            if color == "stretch" else None
        values = node_values(color, P, r, rest)

    fig = plt.figure(figsize=(7, 6))
    ax = _axes(fig, elev, azim)
    _draw(ax, P, pins, elev, azim, values, norm, periodic_directions(r.mesh_quads, P.shape[1], P.shape[0]))
    set_equal_aspect(ax, P[..., 0], P[..., 2], P[..., 1])
    ax.view_init(elev=elev, azim=azim)
    if color is not None:
        _colorbar(fig, ax, norm, color)
    ax.set_title(_heading(path, title, k, T, t))
    try:
        fig.savefig(out, dpi=dpi, bbox_inches="tight")
    except OSError as exc:
        raise RenderError(f"{out}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
    return out


def movie_writer(out, fps):
    """The matplotlib writer for `out` (.gif: PillowWriter, .mp4: FFMpegWriter);
    RenderError when the format is unknown or its tool is not installed."""
    from matplotlib import animation
    ext = os.path.splitext(out)[1].lower()
    if ext == ".gif":
        try:
            import PIL  # noqa: F401
        except ImportError:
            raise RenderError(f"-o {out}: a GIF needs Pillow, which is not installed "
                              "(apt-get install python3-pil, or pip install pillow)") from None
        return animation.PillowWriter(fps=fps)
    if ext == ".mp4":
        if shutil.which("ffmpeg") is None:
            raise RenderError(f"-o {out}: an mp4 needs ffmpeg, which is not installed "
                              "(apt-get install ffmpeg), or write a .gif")
        return animation.FFMpegWriter(fps=fps, codec="h264")
    raise RenderError(f"-o {out}: an animation is written as .gif or .mp4, not "
                      f"{ext or 'a name without extension'!r}")


def animate(path, out, title=None, elev=20, azim=-60, dpi=100, color="height", fps=10):
    """Write every frame of `path` into the animation `out` (.gif or .mp4).

    Two passes over the file, one frame in memory at a time: the first finds
    the bounding box of all frames and the field's range, the second draws.
    Returns a dict: frames (pictures written), limits ((lo, hi) of the run in
    plot coordinates), frame_limits (the axes' (xlim, ylim, zlim) after each
    picture was drawn), color_range (vmin, vmax), out."""
    if fps <= 0:
        raise RenderError(f"-fps: {fps} must be positive")
    writer = movie_writer(out, fps)
    T = frame_count(path)
    check_color(path, color)
    (lo, hi), (vmin, vmax) = run_extent(path, color)
    norm = color_range(vmin, vmax)
    P0, _, _, _, pins, r0 = _read_frame(path, 0)
    periodic = periodic_directions(r0.mesh_quads, P0.shape[1], P0.shape[0])

    fig = plt.figure(figsize=(7, 6))
    ax = _axes(fig, elev, azim)
    set_limits(ax, lo, hi)
    _colorbar(fig, ax, norm, color)
    frame_limits = []
    rest = None
    try:
        with writer.saving(fig, out, dpi):
            for k in range(T):
                r = _load(path, slice(k, k + 1))
                P = np.asarray(r.position[0], dtype=float)
                if rest is None:
                    rest = edge_lengths(P)
                t = float(r.time[0]) if r.time is not None and len(r.time) else None
                artists = _draw(ax, P, pins, elev, azim, node_values(color, P, r, rest), norm, periodic)
                ax.set_title(_heading(path, title, k, T, t))
                writer.grab_frame()
                frame_limits.append((ax.get_xlim(), ax.get_ylim(), ax.get_zlim()))
                for a in artists:
                    a.remove()
    except OSError as exc:
        raise RenderError(f"{out}: cannot write ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
    return {"out": out, "frames": T, "limits": (lo, hi), "frame_limits": frame_limits,
            "color_range": (vmin, vmax)}


def main(argv=None):
    parser = argparse.ArgumentParser(
        prog=PROG, description="Draw a frame, or animate all frames, of a petscdeform results file.")
    parser.add_argument("file", help="results file F.h5")
    parser.add_argument("-frame", type=int, default=-1,
                        help="frame index; negative counts from the end (default -1)")
    parser.add_argument("-o", dest="out", required=True,
                        help="output picture (PNG), or with -animate F.gif / F.mp4")
    parser.add_argument("-animate", action="store_true",
                        help="every frame into an animation (.gif, or .mp4 with ffmpeg)")
    parser.add_argument("-fps", type=float, default=10.0,
                        help="animation pictures per second (default 10)")
    parser.add_argument("-color", default=None,
                        help="colour by height (default), stretch, velocity or a (T, N, M) "
                             "dataset of the file, with a colour bar")
    parser.add_argument("-title", default=None, help="title (default: file stem)")
    parser.add_argument("-elev", type=float, default=20.0, help="view elevation (deg)")
    parser.add_argument("-azim", type=float, default=-60.0, help="view azimuth (deg)")
    parser.add_argument("-dpi", type=int, default=None,
                        help="resolution (default 120; 100 with -animate)")
    args = parser.parse_args(argv)
    try:
        if args.animate:
            animate(args.file, args.out, title=args.title, elev=args.elev, azim=args.azim,
                    dpi=args.dpi or 100, color=args.color or "height", fps=args.fps)
        else:
            if os.path.splitext(args.out)[1].lower() in ANIMATION_FORMATS:
                raise RenderError(f"-o {args.out}: an animation needs -animate "
                                  "(a single picture is written as .png)")
            render(args.file, args.out, frame=args.frame, title=args.title,
                   elev=args.elev, azim=args.azim, dpi=args.dpi or 120, color=args.color)
    except RenderError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
