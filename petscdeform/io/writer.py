"""Results: HDF5 through PETSc's viewer with timestepping, plus an XDMF sidecar.

Layout (docs/interface.md 'Output'):
  /position  (T, N, M, 3)  natural grid order, written by the DMDA's HDF5 VecView
  /velocity  (T, N, M, 3)
  /time      (T,)
  /dt        (T,)  the step size in use when the frame was written (restart reads it)
  /self_contact/held (T,) variable-length int64  with -self_collision: the keys of the
             open seam's pairs still held at the frame (docs/selfcontact.md; restart reads it)
  /min_clearance, /nodes_inside (T,)  with an obstacle: closest approach and
             the number of nodes with h < 0 (docs/model.md section 8)
  /stretch, /energy_density, /clearance  (T, N, M)  per-node point data
             (-output_fields), dof-1 DMDA Vecs through the same viewer; each
             frame's XDMF Grid declares them (and /velocity) as node Attributes
  /xdmf/frame<k>/<name>  (N*M[, 3])  HDF5 virtual datasets: frame k of /<name>
             without a copy, which the XDMF Attributes name (ParaView and
             meshio read a plain dataset path; meshio cannot read a hyperslab)
  /restart_history/{position, velocity} (m, N, M, 3), {time, step} (m,)  with
             -integrator ts runs whose restart replays m steps: the states of the
             (up to) m accepted steps before the last written frame, oldest first,
             overwritten with every frame; attributes `frame` and `step` name the
             frame it belongs to (-1 while it is being written)
  /mesh/points (N*M, 3), /mesh/quadrilaterals (K, 4)  frame-0 geometry and
             connectivity for the XDMF file (meshio reads the mesh from there)
  root attribute `frames`: the number of complete frames, written after each
             frame's data (a run killed mid-frame leaves its earlier frames intact)
  root attributes: program, version, petsc_version, mpi_ranks, options (every
             option in the database), option:<name> (each petscdeform option in
             effect, defaults included), solver, grid, h, pins, status.

Each frame is written by opening the file, writing and closing it again, so a
frame is on disk (flushed) as soon as write_frame returns and a killed run
leaves every earlier frame readable.  The XDMF file gets each frame appended
as it is written.  `status` is 'running' until the run ends,
then 'completed' or 'failed: <reason>'.
"""
import os

import numpy as np

from ..errors import OutputError


def quad_connectivity(M, N, periodic=(False, False)):
    """Quadrilaterals of the (N, M) node grid in natural order (node n*M + m)."""
    mx = M if periodic[0] else M - 1
    ny = N if periodic[1] else N - 1
    m, n = np.meshgrid(np.arange(mx), np.arange(ny))
    m1 = (m + 1) % M
    n1 = (n + 1) % N
    q = np.stack([n * M + m, n * M + m1, n1 * M + m1, n1 * M + m], axis=-1)
    return q.reshape(-1, 4).astype(np.int64)


class Writer:
    def __init__(self, PETSc, grid, path, attrs, periodic=(False, False), append=False, fields=()):
        """fields: the -output_fields names; 'velocity' is only declared in the
        XDMF file (/velocity is always written: restart needs it), the others are
        (T, N, M) datasets written by write_frame(fields=...)."""
        self.PETSc = PETSc
        self.grid = grid
        self.path = path
        self.comm = grid.comm
        self.rank = grid.rank
        self.frames = 0
        self.times = []
        self._xmf_frames = 0
        self._xmf_offset = 0
        self.xmf_path = os.path.splitext(path)[0] + ".xmf"
        self.quads = quad_connectivity(grid.M, grid.N, periodic)
        self.fields = tuple(fields)
        self._frame_fields = []     # per frame: the point-data names its XDMF Grid declares
        error = None
        if self.rank == 0:
            try:
                import h5py
                d = os.path.dirname(os.path.abspath(path))
                if not os.path.isdir(d):
                    raise OSError(f"directory '{d}' does not exist")
                if append:
                    with h5py.File(path, "r+") as f:
                        n = int(f.attrs.get("frames", f["time"].shape[0]))
                        self.times = [float(x) for x in f["time"][:n]]
                        self.frames = len(self.times)
                        n_restarts = int(f.attrs.get("restarts", 0)) + 1
                        f.attrs["restarts"] = n_restarts
                        f.attrs[f"restart{n_restarts}:frame"] = self.frames
                        f.attrs[f"restart{n_restarts}:options"] = attrs.get("options", "")
                        if "restart_exact" in attrs:     # -integrator ts (docs/ts.md "Restart")
                            f.attrs[f"restart{n_restarts}:exact"] = attrs["restart_exact"]
                        f.attrs["status"] = "running"
                        self._frame_fields = [self._fields_in(f, k) for k in range(self.frames)]
                        for k, names in enumerate(self._frame_fields):
                            self._views(f, k, names)
                else:
                    with h5py.File(path, "w") as f:
                        for k, v in attrs.items():
                            f.attrs[k] = v
                        f.attrs["status"] = "running"
                        f.create_dataset("time", shape=(0,), maxshape=(None,), dtype="f8", chunks=(1024,))
                        f.create_dataset("mesh/quadrilaterals", data=self.quads)
            except (OSError, ValueError, KeyError) as exc:
                error = str(exc)
        error = self.comm.tompi4py().bcast(error, root=0)
        self.frames = self.comm.tompi4py().bcast(self.frames, root=0)
        if error is not None:
            raise OutputError(f"-output: cannot write '{path}': {error}; accepted: a writable file path")

    SCALAR_FILL = {"nodes_inside": -1, "step": -1}

    @staticmethod
    def _fields_in(f, k):
        """The point data frame k of an existing file has: velocity, and each
        field dataset written from its `first_frame` on."""
        names = ["velocity"] if "velocity" in f and f["velocity"].shape[0] > k else []
        for name in ("stretch", "energy_density", "clearance"):
            if name in f and int(f[name].attrs.get("first_frame", 0)) <= k < f[name].shape[0]:
                names.append(name)
        return names

    @staticmethod
    def _views(f, k, names):
        """/xdmf/frame<k>/<name>: a virtual dataset of frame k of /<name>,
        flattened to (N*M[, 3]) (one per declared field, made once)."""
        import h5py
        for name in names:
            path = f"xdmf/frame{k}/{name}"
            if path in f:
                continue
            src = f[name]
            layout = h5py.VirtualLayout(shape=(int(np.prod(src.shape[1:3])),) + src.shape[3:], dtype=src.dtype)
            layout[...] = h5py.VirtualSource(".", "/" + name, shape=src.shape)[k]
            f.create_virtual_dataset(path, layout)

    def write_frame(self, t, position, velocity, scalars=None, fields=None, lists=None, history=None):
        """Append one frame: position and velocity are dof-3 DMDA global Vecs;
        fields {name: dof-1 global Vec on grid.da1, named `name`} go to (T, N, M)
        datasets through the same viewer; scalars {name: number} go to (T,)
        datasets (created on first use; frames before it are filled with NaN,
        or -1 for counts); lists {path: int64 array, given on rank 0} go to (T,)
        variable-length int64 datasets (e.g. /self_contact/held; frames before
        the first are empty).  history [(R, V, t, k), ...] (owned (n, 3) arrays, oldest
        first; collective): the steps before this frame, to /restart_history."""
        PETSc = self.PETSc
        fields = fields or {}
        viewer = PETSc.ViewerHDF5().create(self.path, mode=PETSc.Viewer.Mode.APPEND, comm=self.comm)
        viewer.pushTimestepping()
        viewer.setTimestep(self.frames)
        position.view(viewer)
        velocity.view(viewer)
        for vec in fields.values():
            vec.view(viewer)
        viewer.destroy()
        first = self.frames == 0
        natural0 = self.grid.gather_natural(position) if first else None
        if history is not None and getattr(self, "_patches", None) is None:
            p = self.grid.patch       # every rank's owned block, for the history's pieces
            self._patches = self.comm.tompi4py().allgather((p.ys, p.ye, p.xs, p.xe))
        if self.rank == 0:
            import h5py
            with h5py.File(self.path, "r+") as f:
                ds = f["time"]
                ds.resize((self.frames + 1,))
                ds[self.frames] = t
                for name, value in (scalars or {}).items():
                    if name not in f:
                        count = name in self.SCALAR_FILL
                        f.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(1024,),
                                         dtype="i8" if count else "f8",
                                         fillvalue=self.SCALAR_FILL.get(name, np.nan))
                    d = f[name]
                    d.resize((self.frames + 1,))
                    d[self.frames] = value
                for name, value in (lists or {}).items():
                    if name not in f:
                        f.create_dataset(name, shape=(0,), maxshape=(None,), chunks=(64,),
                                         dtype=h5py.vlen_dtype(np.int64))
                    d = f[name]
                    d.resize((self.frames + 1,))
                    d[self.frames] = np.asarray(value, np.int64)
                if first and "mesh/points" not in f:
                    f.create_dataset("mesh/points", data=natural0.reshape(-1, 3))
                for name in fields:
                    if "first_frame" not in f[name].attrs:     # a restart may add a field
                        f[name].attrs["first_frame"] = self.frames
                if history is not None:
                    self._write_history(f, history, (scalars or {}).get("step", -1))
                declared = [n for n in self.fields if n == "velocity" or n in fields]
                self._views(f, self.frames, declared)
                f.attrs["frames"] = self.frames + 1   # written last: this frame is complete
            self.times.append(t)
            self._frame_fields.append(declared)
            self._write_xmf()
        elif history is not None:
            self._send_history(history)
        self.frames += 1
        self.comm.tompi4py().Barrier()

    # the history's pieces: tag 2 k + (0 position, 1 velocity) for its k-th state
    def _send_history(self, history):
        """Ranks > 0: this rank's owned block of each state of the history (its owned
        (n, 3) arrays, as they are: no copy) to rank 0, in the order _write_history
        receives them."""
        comm = self.comm.tompi4py()
        for k, (R, V, _, _) in enumerate(history):
            for j, a in enumerate((R, V)):
                comm.Send(np.ascontiguousarray(a, dtype=float), dest=0, tag=2 * k + j)

    def _write_history(self, f, history, step):
        """/restart_history (rank 0): overwritten in place (datasets of at most m states,
        made once); `frame` is -1 while the data is written and the frame's index after,
        so a run killed in between leaves a history that read_restart does not take for
        this frame's (or the previous one's).  [(R, V, t, k), ...]: this rank's owned
        arrays; the other ranks' blocks arrive one state and field at a time
        (_send_history) and each natural (N, M, 3) state goes to its dataset before the
        next is received: one natural array and one block in memory, where gathering the
        whole history to rank 0 held it several times over (at 1M nodes, bdf2's two
        states cost 0.28 GB on rank 0)."""
        comm = self.comm.tompi4py()
        N, M = self.grid.N, self.grid.M
        m = len(history)
        times = np.array([h[2] for h in history], float)
        steps = np.array([h[3] for h in history], np.int64)
        g = f.require_group("restart_history")
        g.attrs["frame"] = -1
        g.attrs["step"] = -1
        cap = max(m, 1)
        for name, shape, dtype in (("position", (N, M, 3), "f8"), ("velocity", (N, M, 3), "f8"),
                                   ("time", (), "f8"), ("step", (), "i8")):
            if name in g and g[name].maxshape[0] is not None and g[name].maxshape[0] < cap:
                del g[name]             # a restart that replays more steps than the stored run
            if name not in g:
                g.create_dataset(name, shape=(0,) + shape, maxshape=(max(cap, 8),) + shape,
                                 dtype=dtype, chunks=(1,) + shape)
            g[name].resize((m,) + shape)
        if m:
            g["time"][...] = times
            g["step"][...] = steps
        nat = np.empty((N, M, 3)) if m else None
        piece = None
        for k, (R, V, _, _) in enumerate(history):
            for j, (name, a) in enumerate((("position", R), ("velocity", V))):
                for r, (ys, ye, xs, xe) in enumerate(self._patches):
                    if r == 0:
                        nat[ys:ye, xs:xe] = np.asarray(a).reshape(ye - ys, xe - xs, 3)
                        continue
                    size = (ye - ys) * (xe - xs) * 3
                    if piece is None or piece.size < size:
                        piece = np.empty(size)
                    comm.Recv(piece[:size], source=r, tag=2 * k + j)
                    nat[ys:ye, xs:xe] = piece[:size].reshape(ye - ys, xe - xs, 3)
                g[name][k] = nat
        g.attrs["step"] = int(step)
        g.attrs["frame"] = self.frames

    def finish(self, status, attrs=None):
        """The final `status` and any other root attributes `attrs` (e.g. the TS's
        rejected_steps)."""
        if self.rank == 0:
            import h5py
            with h5py.File(self.path, "r+") as f:
                f.attrs["status"] = status
                for k, v in (attrs or {}).items():
                    f.attrs[k] = v
        self.comm.tompi4py().Barrier()

    XMF_FOOTER = "</Grid>\n</Domain>\n</Xdmf>\n"

    def _xmf_grid(self, k, t):
        """One frame of the temporal collection.  Frame 0's geometry is the plain
        dataset /mesh/points (meshio reads the mesh from the first grid); later
        frames select frame k of /position with the Xdmf3 hyperslab syntax
        'file:/dataset|start:stride:count:dims' that ParaView's Xdmf3 reader reads.
        The frame's point data (velocity, stretch, ...) are node Attributes that
        read the virtual datasets /xdmf/frame<k>/<name> (frame k of /<name>):
        meshio's TimeSeriesReader reads every frame's Attributes and only takes
        a plain 'file:/dataset' path."""
        M, N = self.grid.M, self.grid.N
        h5 = os.path.basename(self.path)
        K = len(self.quads)
        topo = (f'<Topology TopologyType="Quadrilateral" NumberOfElements="{K}" NodesPerElement="4">'
                f'<DataItem Dimensions="{K} 4" NumberType="Int" Precision="8" Format="HDF">'
                f'{h5}:/mesh/quadrilaterals</DataItem></Topology>')
        if k == 0:
            src = f"{h5}:/mesh/points"
        else:
            src = f"{h5}:/position|{k} 0 0 0:1 1 1 1:1 {N} {M} 3:{k + 1} {N} {M} 3"
        geo = (f'<Geometry GeometryType="XYZ"><DataItem Dimensions="{M * N} 3" NumberType="Float" '
               f'Precision="8" Format="HDF">{src}</DataItem></Geometry>')
        attrs = ""
        for name in self._frame_fields[k]:
            kind, dims = ("Vector", f"{M * N} 3") if name == "velocity" else ("Scalar", f"{M * N}")
            attrs += (f'<Attribute Name="{name}" AttributeType="{kind}" Center="Node">'
                      f'<DataItem Dimensions="{dims}" NumberType="Float" Precision="8" Format="HDF">'
                      f'{h5}:/xdmf/frame{k}/{name}</DataItem></Attribute>')
        return f'<Grid Name="frame{k}" GridType="Uniform"><Time Value="{t!r}"/>{topo}{geo}{attrs}</Grid>\n'

    def _write_xmf(self):
        """Append the new frame(s) in place: O(1) per frame, and the file is a
        complete XDMF document after every frame."""
        if self._xmf_frames == 0:
            with open(self.xmf_path, "w") as f:
                f.write('<?xml version="1.0" ?>\n<Xdmf Version="3.0">\n<Domain>\n'
                        '<Grid Name="petscdeform" GridType="Collection" CollectionType="Temporal">\n')
                self._xmf_offset = f.tell()
        new = "".join(self._xmf_grid(k, self.times[k]) for k in range(self._xmf_frames, len(self.times)))
        with open(self.xmf_path, "r+") as f:
            f.seek(self._xmf_offset)
            f.write(new)
            self._xmf_offset = f.tell()
            f.write(self.XMF_FOOTER)
            f.truncate()
            f.flush()
        self._xmf_frames = len(self.times)
