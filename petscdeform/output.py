"""Results: HDF5 through PETSc's viewer with timestepping, plus an XDMF sidecar.

Layout (INTERFACE.md 'Output'):
  /position  (T, N, M, 3)  natural grid order, written by the DMDA's HDF5 VecView
  /velocity  (T, N, M, 3)
  /time      (T,)
  /mesh/points (N*M, 3), /mesh/quadrilaterals (K, 4)  frame-0 geometry and
             connectivity for the XDMF file (meshio reads the mesh from there)
  root attributes: program, version, petsc_version, mpi_ranks, options (every
             option in the database), option:<name> (each petscdeform option in
             effect, defaults included), solver, grid, h, pins, status.

Each frame is written by opening the file, writing and closing it again, so a
frame is on disk (flushed) as soon as write_frame returns and a killed run
leaves every earlier frame readable.  The XDMF file is rewritten after each of
the first 50 frames, then at most once a second, and at the end.  `status` is 'running' until the run ends,
then 'completed' or 'failed: <reason>'.
"""
import os
import time

import numpy as np


class OutputError(Exception):
    pass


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
    def __init__(self, PETSc, grid, path, attrs, periodic=(False, False)):
        self.PETSc = PETSc
        self.grid = grid
        self.path = path
        self.comm = grid.comm
        self.rank = grid.rank
        self.frames = 0
        self.times = []
        self._xmf_written = 0.0
        self.xmf_path = os.path.splitext(path)[0] + ".xmf"
        self.quads = quad_connectivity(grid.M, grid.N, periodic)
        error = None
        if self.rank == 0:
            try:
                import h5py
                d = os.path.dirname(os.path.abspath(path))
                if not os.path.isdir(d):
                    raise OSError(f"directory '{d}' does not exist")
                with h5py.File(path, "w") as f:
                    for k, v in attrs.items():
                        f.attrs[k] = v
                    f.attrs["status"] = "running"
                    f.create_dataset("time", shape=(0,), maxshape=(None,), dtype="f8", chunks=(1024,))
                    f.create_dataset("mesh/quadrilaterals", data=self.quads)
            except (OSError, ValueError) as exc:
                error = str(exc)
        error = self.comm.tompi4py().bcast(error, root=0)
        if error is not None:
            raise OutputError(f"-output: cannot write '{path}': {error}; accepted: a writable file path")

    def write_frame(self, t, position, velocity):
        """Append one frame: position and velocity are dof-3 DMDA global Vecs."""
        PETSc = self.PETSc
        viewer = PETSc.ViewerHDF5().create(self.path, mode=PETSc.Viewer.Mode.APPEND, comm=self.comm)
        viewer.pushTimestepping()
        viewer.setTimestep(self.frames)
        position.view(viewer)
        velocity.view(viewer)
        viewer.destroy()
        first = self.frames == 0
        natural0 = self.grid.gather_natural(position) if first else None
        if self.rank == 0:
            import h5py
            with h5py.File(self.path, "r+") as f:
                ds = f["time"]
                ds.resize((self.frames + 1,))
                ds[self.frames] = t
                if first:
                    f.create_dataset("mesh/points", data=natural0.reshape(-1, 3))
            self.times.append(t)
            now = time.monotonic()
            if self.frames < 50 or now - self._xmf_written > 1.0:
                self._write_xmf()
                self._xmf_written = now
        self.frames += 1
        self.comm.tompi4py().Barrier()

    def finish(self, status):
        if self.rank == 0:
            if self.times:
                self._write_xmf()
            import h5py
            with h5py.File(self.path, "r+") as f:
                f.attrs["status"] = status
        self.comm.tompi4py().Barrier()

    def _write_xmf(self):
        M, N = self.grid.M, self.grid.N
        h5 = os.path.basename(self.path)
        T = len(self.times)
        K = len(self.quads)
        topo = (f'<Topology TopologyType="Quadrilateral" NumberOfElements="{K}" NodesPerElement="4">'
                f'<DataItem Dimensions="{K} 4" NumberType="Int" Precision="8" Format="HDF">'
                f'{h5}:/mesh/quadrilaterals</DataItem></Topology>')
        out = ['<?xml version="1.0" ?>',
               '<Xdmf Version="3.0">',
               '<Domain>',
               '<Grid Name="petscdeform" GridType="Collection" CollectionType="Temporal">']
        for k, t in enumerate(self.times):
            if k == 0:
                geo = (f'<DataItem Dimensions="{M * N} 3" NumberType="Float" Precision="8" '
                       f'Format="HDF">{h5}:/mesh/points</DataItem>')
            else:
                geo = (f'<DataItem ItemType="HyperSlab" Dimensions="{M * N} 3" Type="HyperSlab">'
                       f'<DataItem Dimensions="3 4" NumberType="Int" Format="XML">'
                       f'{k} 0 0 0 1 1 1 1 1 {N} {M} 3</DataItem>'
                       f'<DataItem Dimensions="{T} {N} {M} 3" NumberType="Float" Precision="8" '
                       f'Format="HDF">{h5}:/position</DataItem></DataItem>')
            out.append(f'<Grid Name="frame{k}" GridType="Uniform"><Time Value="{t!r}"/>'
                       f'{topo}<Geometry GeometryType="XYZ">{geo}</Geometry></Grid>')
        out += ['</Grid>', '</Domain>', '</Xdmf>', '']
        tmp = self.xmf_path + ".tmp"
        with open(tmp, "w") as f:
            f.write("\n".join(out))
        os.replace(tmp, self.xmf_path)
