"""Export the frames of a petscdeform results file as one mesh file per frame.

Usage::

    python -m petscdeform.export F.h5 -format obj|ply|stl|vtu -o DIR [-frames a:b:k]

Writes ``DIR/<stem>_<frame>.<ext>`` for each selected frame (``<frame>`` is
the frame's index in the file, zero-padded to six digits, so that Blender's
and ParaView's sequence importers take the files in order), and for ``vtu``
also ``DIR/<stem>.pvd``, a ParaView collection listing each file with its
time.  ``DIR`` is created if it does not exist.

``-frames a:b:k`` selects frames like the Python slice ``[a:b:k]`` over the
file's complete frames (default: all; negative indices count from the end;
a single integer selects one frame; k must be positive).

What each format carries (all through meshio):

* ``obj``  positions (printed with Python's shortest round-trip repr, so they
  read back exactly) and the quadrilaterals of ``/mesh/quadrilaterals``;
* ``ply``  binary, float64 positions, ``vx vy vz`` vertex properties (meshio
  writes scalar vertex properties only) and the quadrilaterals;
* ``stl``  ASCII (binary STL is float32 only), each quadrilateral split into
  two triangles (0,1,2) and (0,2,3); no point data (STL has none);
* ``vtu``  binary (zlib), float64 positions, quadrilaterals, point data
  ``velocity`` and every per-node dataset of the file of shape (T, N, M) or
  (T, N, M, 3) (e.g. stretch, energy_density, clearance when present).

From Python: ``export(path, fmt, outdir, frames=None)`` writes the files and
returns their paths (the .pvd last for vtu).  Bad input raises ExportError; the
command line turns that into one line on standard error and exit status 2.
"""

import argparse
import os
import sys
import tempfile
import warnings
from xml.sax.saxutils import quoteattr

import numpy as np

PROG = "petscdeform.export"
FORMATS = ("obj", "ply", "stl", "vtu")
FRAME_DATASETS = ("position", "velocity", "time", "dt", "step")


class ExportError(ValueError):
    """Bad input for export(): the message (one line) is meant for the user."""


def parse_frames(text):
    """'-frames' text -> slice: 'a:b:k', 'a:b', ':', or a single index 'a'."""
    accepted = ("accepted: a:b:k like a Python slice (each part an integer or empty, "
                "k > 0), or one frame index")
    parts = text.split(":")
    if len(parts) > 3:
        raise ExportError(f"-frames: '{text}' is not a slice; {accepted}")
    try:
        vals = [int(p) if p.strip() else None for p in parts]
    except ValueError:
        raise ExportError(f"-frames: '{text}' is not a slice; {accepted}") from None
    if len(vals) == 1:
        if vals[0] is None:
            raise ExportError(f"-frames: empty value; {accepted}")
        k = vals[0]
        return slice(k, k + 1 if k != -1 else None)  # one frame, negative from the end
    if len(vals) == 3 and vals[2] is not None and vals[2] <= 0:
        raise ExportError(f"-frames: step {vals[2]} in '{text}' must be positive; {accepted}")
    return slice(*vals)


def _select(text, T):
    sl = parse_frames(text) if isinstance(text, str) else text
    if sl is None:
        sl = slice(None)
    if isinstance(sl, slice) and sl.stop is not None and sl.start is not None \
            and sl.stop == sl.start + 1 and not -T <= sl.start < T:
        raise ExportError(f"-frames: frame {sl.start} is out of range; the file has {T} frames "
                          f"(0..{T - 1}, or negative from the end)")
    sel = np.arange(T)[sl]
    if sel.size == 0:
        raise ExportError(f"-frames: selects no frames of the file's {T} (0..{T - 1}); "
                          "accepted: a:b:k like a Python slice over the frames")
    return sel


def _outdir(outdir):
    """Make sure `outdir` is a writable directory (created if missing)."""
    try:
        os.makedirs(outdir, exist_ok=True)
        if not os.path.isdir(outdir):
            raise OSError("not a directory")
        with tempfile.TemporaryFile(dir=outdir):
            pass
    except OSError as exc:
        why = exc.strerror or str(exc)
        if isinstance(exc, FileExistsError):
            why = "exists and is not a directory"
        raise ExportError(f"-o: cannot write to '{outdir}' ({why}); "
                          "accepted: a writable directory (created if missing)") from None


def node_fields(r, N, M):
    """Per-node datasets {name: (T, N*M) or (T, N*M, 3)}: velocity, then the
    file's other datasets of shape (T, N, M) or (T, N, M, 3), by name."""
    out = {}
    if r.velocity is not None and r.velocity.shape[1:] == (N, M, 3):
        out["velocity"] = r.velocity
    for name in sorted(r.fields):
        a = r.fields[name]
        if name in FRAME_DATASETS or a is None:
            continue
        if a.shape[1:] in ((N, M), (N, M, 3)) and np.issubdtype(a.dtype, np.number):
            out[name] = a
    return {k: v.reshape(v.shape[0], N * M, *v.shape[3:]) for k, v in out.items()}


def triangles(quads):
    """Each quad (a, b, c, d) as the two triangles (a, b, c), (a, c, d)."""
    q = np.asarray(quads)
    return np.stack([q[:, [0, 1, 2]], q[:, [0, 2, 3]]], axis=1).reshape(-1, 3)


def _write_pvd(path, entries):
    lines = ['<?xml version="1.0"?>',
             '<VTKFile type="Collection" version="0.1" byte_order="LittleEndian">',
             "  <Collection>"]
    for t, name in entries:
        lines.append(f'    <DataSet timestep="{t!r}" group="" part="0" file={quoteattr(name)}/>')
    lines += ["  </Collection>", "</VTKFile>", ""]
    with open(path, "w") as f:
        f.write("\n".join(lines))


def export(path, fmt, outdir, frames=None):
    """Write frames `frames` (None, a slice, or '-frames' text) of results file
    `path` in format `fmt` into `outdir`; return the paths written."""
    import meshio
    from .io.results import ResultsError, load
    from .io.writer import quad_connectivity
    if fmt not in FORMATS:
        raise ExportError(f"-format: unknown format '{fmt}'; accepted: {', '.join(FORMATS)}")
    accepted = "accepted: a petscdeform results file (HDF5 with /position (T, N, M, 3) and /time)"
    try:
        T = load(path, frames=slice(0, 0)).frames_total
    except ResultsError as exc:
        raise ExportError(f"F.h5: {exc}; {accepted}") from None
    if T == 0:
        raise ExportError(f"F.h5: {path}: the file has no complete frames; {accepted}")
    sel = _select(frames, T)
    _outdir(outdir)
    try:
        r = load(path, frames=sel)
    except ResultsError as exc:
        raise ExportError(f"F.h5: {exc}; {accepted}") from None
    N, M = r.position.shape[1:3]
    quads = r.mesh_quads if r.mesh_quads is not None else quad_connectivity(M, N)
    quads = np.asarray(quads, dtype=np.int64)
    if quads.ndim != 2 or quads.shape[1] != 4 or (quads.size and not 0 <= quads.min() <= quads.max() < N * M):
        raise ExportError(f"F.h5: {path}: /mesh/quadrilaterals has shape {quads.shape} or indices "
                          f"outside the {N}x{M} grid; {accepted}")
    fields = node_fields(r, N, M) if fmt in ("vtu", "ply") else {}
    if fmt == "ply":
        fields = {"velocity": fields["velocity"]} if "velocity" in fields else {}
    stem = os.path.splitext(os.path.basename(path))[0]
    written, pvd = [], []
    for j, k in enumerate(sel):
        pts = np.ascontiguousarray(r.position[j].reshape(-1, 3), dtype=np.float64)
        name = f"{stem}_{int(k):06d}.{fmt}"
        out = os.path.join(outdir, name)
        if fmt == "stl":
            mesh = meshio.Mesh(pts, [("triangle", triangles(quads))])
            kw = {"binary": False}
        elif fmt == "ply":
            pd = {}
            if "velocity" in fields:
                v = np.asarray(fields["velocity"][j], dtype=np.float64)
                pd = {"vx": v[:, 0].copy(), "vy": v[:, 1].copy(), "vz": v[:, 2].copy()}
            mesh = meshio.Mesh(pts, [("quad", quads.astype(np.int32))], point_data=pd)
            kw = {"binary": True}
        elif fmt == "vtu":
            pd = {n: np.ascontiguousarray(a[j]) for n, a in fields.items()}
            mesh = meshio.Mesh(pts, [("quad", quads)], point_data=pd)
            kw = {"binary": True}
        else:
            mesh = meshio.Mesh(pts, [("quad", quads)])
            kw = {}
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                meshio.write(out, mesh, file_format=fmt, **kw)
        except OSError as exc:
            raise ExportError(f"-o: cannot write '{out}' ({exc.strerror or exc}); "
                              "accepted: a writable directory") from None
        written.append(out)
        pvd.append((float(r.time[j]), name))
    if fmt == "vtu":
        out = os.path.join(outdir, stem + ".pvd")
        try:
            _write_pvd(out, pvd)
        except OSError as exc:
            raise ExportError(f"-o: cannot write '{out}' ({exc.strerror or exc})") from None
        written.append(out)
    return written


class _Parser(argparse.ArgumentParser):
    def error(self, message):
        print(f"{PROG}: error: {message}; usage: python -m {PROG} F.h5 -format "
              f"{'|'.join(FORMATS)} -o DIR [-frames a:b:k]", file=sys.stderr)
        sys.exit(2)


def main(argv=None):
    parser = _Parser(prog=PROG, description="Export the frames of a petscdeform results file, "
                     "one mesh file per frame (OBJ, PLY, STL or VTU + PVD).")
    parser.add_argument("file", help="results file F.h5")
    parser.add_argument("-format", required=True, metavar="|".join(FORMATS), help="output format")
    parser.add_argument("-o", dest="out", required=True, help="output directory (created if missing)")
    parser.add_argument("-frames", default=None,
                        help="a:b:k, a Python slice over the complete frames (default: all)")
    argv = list(sys.argv[1:] if argv is None else argv)
    # '-frames -3:' would look like an option to argparse: glue the value on
    for i, tok in enumerate(argv[:-1]):
        if tok == "-frames":
            argv[i:i + 2] = [f"-frames={argv[i + 1]}"]
            break
    args = parser.parse_args(argv)
    try:
        files = export(args.file, args.format, args.out, frames=args.frames)
    except ExportError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2
    meshes = len(files) - (args.format == "vtu")
    extra = f" and {os.path.basename(files[-1])}" if args.format == "vtu" else ""
    print(f"wrote {meshes} {args.format} file{'s' if meshes != 1 else ''}{extra} to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
