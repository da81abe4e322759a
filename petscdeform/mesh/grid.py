"""The DMDA that carries the nodes (docs/model.md section 1).

`da` has dof 3 (positions, velocities); `da1` is its scalar twin with the same
decomposition, which carries the scalar stiffness matrix K and the three
coordinate right-hand sides.  The stencil width is what the scene needs: 1
(box, membrane) or 2 (bending).
"""
from dataclasses import dataclass

import numpy as np

from ..errors import GridError


@dataclass
class Patch:
    """Index ranges of this rank's owned and ghosted nodes (global m, n)."""
    xs: int
    xe: int
    ys: int
    ye: int
    gxs: int
    gxe: int
    gys: int
    gye: int

    @property
    def owned(self):
        """Slice of a ghosted (n, m) array that selects the owned nodes."""
        return (slice(self.ys - self.gys, self.ye - self.gys),
                slice(self.xs - self.gxs, self.xe - self.gxs))

    @property
    def ghost_shape(self):
        return (self.gye - self.gys, self.gxe - self.gxs)

    @property
    def owned_shape(self):
        return (self.ye - self.ys, self.xe - self.xs)

    def global_m(self):
        """Global a1 index of each ghosted column (may be <0 or >=M when periodic)."""
        return np.arange(self.gxs, self.gxe)

    def global_n(self):
        return np.arange(self.gys, self.gye)


class Grid:
    def __init__(self, PETSc, M, N, width, periodic=(False, False), comm=None):
        self.PETSc = PETSc
        comm = comm or PETSc.COMM_WORLD
        bt = tuple(PETSc.DM.BoundaryType.PERIODIC if p else PETSc.DM.BoundaryType.NONE
                   for p in periodic)
        da = PETSc.DMDA().create(dim=2, dof=3, sizes=(M, N), boundary_type=bt,
                                 stencil_type=PETSc.DMDA.StencilType.BOX,
                                 stencil_width=width, setup=False, comm=comm)
        da.setFromOptions()
        self._check_decomposition(da, width, periodic, comm.getSize())
        try:
            da.setUp()
        except PETSc.Error as exc:
            raise GridError(f"cannot decompose the {M} x {N} grid with stencil width {width} "
                            f"on {comm.getSize()} ranks (PETSc error {exc.ierr}); every rank must own "
                            f"at least {width} nodes in each direction: use fewer ranks, a larger "
                            "grid, or -da_processors_x/-da_processors_y") from None
        da.setFieldName(0, "x")
        da.setFieldName(1, "y")
        da.setFieldName(2, "z")
        self.da = da
        self.M, self.N = da.getSizes()
        self.width = width
        self.periodic = tuple(periodic)
        self.da1 = da.duplicate(dof=1)
        (xs, xe), (ys, ye) = da.getRanges()
        (gxs, gxe), (gys, gye) = da.getGhostRanges()
        self.patch = Patch(xs, xe, ys, ye, gxs, gxe, gys, gye)
        self.comm = comm
        self.rank = comm.getRank()
        self.size = comm.getSize()
        self._local = da.createLocalVec()

    @staticmethod
    def _check_decomposition(da, width, periodic, size):
        """PETSc's DMDA checks the local widths rank by rank, so a decomposition it
        rejects would stop some ranks and hang the others.  Predict its process
        grid (DMSetUp_DA_2D's squarish rule, or -da_processors_x/y) and refuse
        up front, on every rank alike."""
        import math
        M, N = da.getSizes()[:2]
        try:
            m, n = da.getProcSizes()[:2]
        except Exception:
            m, n = -1, -1
        m = m if m and m > 0 else None
        n = n if n and n > 0 else None
        if m is None and n is None:
            m = max(1, int(0.5 + math.sqrt(M * size / N)))
            while m > 0:
                n = size // m
                if m * n == size:
                    break
                m -= 1
            if M > N and m < n:
                m, n = n, m
        elif m is None:
            m = size // n
        elif n is None:
            n = size // m
        if m * n != size:
            return              # let PETSc report its own error for impossible -da_processors_*
        for name, length, parts, per in (("x", M, m, periodic[0]), ("y", N, n, periodic[1])):
            if (parts > 1 or per) and length // parts < width:
                raise GridError(
                    f"cannot decompose the {M} x {N} grid over {size} ranks ({m} x {n}): in {name} "
                    f"a rank would own {length // parts} node(s), fewer than the stencil width "
                    f"{width}{' of a periodic direction' if per else ''}; accepted: at least {width} "
                    f"nodes per rank in each direction (use fewer ranks, a larger grid, or "
                    f"-da_processors_x/-da_processors_y)")

    # ---- data movement -------------------------------------------------
    def ghosted(self, gvec, out=None):
        """Ghosted local copy (n, m, 3) of a dof-3 global Vec: a new array (or `out`, a
        C-contiguous array of that shape), which the ghost exchange fills directly
        (placed under the local Vec: no second copy)."""
        if out is None:
            out = np.empty(self.patch.ghost_shape + (3,))
        self._local.placeArray(out.reshape(-1))
        try:
            self.da.globalToLocal(gvec, self._local)
        finally:
            self._local.resetArray()
        return out

    def owned_view(self, gvec):
        """Writable (n, m, 3) view of the owned part of a dof-3 global Vec."""
        return gvec.getArray().reshape(self.patch.owned_shape + (3,))

    def gather_natural(self, gvec):
        """The whole (N, M, 3) array on every rank: small diagnostics and tests only."""
        p = self.patch
        owned = gvec.getArray(readonly=True).reshape(p.owned_shape + (3,))
        pieces = self.comm.tompi4py().allgather((p.ys, p.ye, p.xs, p.xe, owned.copy()))
        out = np.empty((self.N, self.M, 3))
        for ys, ye, xs, xe, a in pieces:
            out[ys:ye, xs:xe] = a
        return out

    def global_index_map(self):
        """PETSc global index of each ghosted node of the scalar DMDA, (n, m)."""
        lg = self.da1.getLGMap()
        return np.asarray(lg.getIndices()).reshape(self.patch.ghost_shape)
