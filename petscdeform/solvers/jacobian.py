"""The implicit Jacobian's storage: a 3x3-block CSR pattern built once from the DMDA patch,
and a block-size-3 AIJ matrix whose value arrays PETSc uses in place (docs/implicit.md)."""
import numpy as np

from ..mesh.stencil import column_valid, window


class BlockStructure:
    """The 3x3-block CSR pattern of the owned rows and the 3N x 3N AIJ matrix.

    Block values are produced as an array vals[slot, a, b, j, i] (slot = one of the
    column offsets (dm, dn) J can reach, within the box of width w); `scatter` turns it into the
    CSR data of the AIJ rows 3 q + a, columns 3 p + b, merging duplicate columns
    (tiny periodic grids, where two offsets reach the same node)."""

    def __init__(self, PETSc, grid, offsets, pins):
        p = grid.patch
        self.offsets = list(offsets)
        if max(max(abs(dm), abs(dn)) for dm, dn in self.offsets) > grid.width:
            raise ValueError("the Jacobian's stencil is wider than the grid's ghost width")
        self.center = self.offsets.index((0, 0))
        nslots = len(self.offsets)
        ny, nx = p.owned_shape
        self.nown = nown = ny * nx
        gidx = grid.global_index_map()
        valid = column_valid(p, grid.M, grid.N, grid.periodic, self.offsets, p.owned)
        colnode = np.zeros((nslots, ny, nx), np.int64)
        colpin = np.zeros((nslots, ny, nx), bool)
        for s, (dm, dn) in enumerate(self.offsets):
            colnode[s] = window(gidx, dm, dn, p.owned)
            colpin[s] = window(pins.ghost_mask, dm, dn, p.owned)
        self.colpin = colpin & valid
        self.rowpin = pins.owned_mask.copy()
        s_idx, q_idx = np.nonzero(valid.reshape(nslots, nown))
        cn = colnode.reshape(nslots, nown)[s_idx, q_idx]
        order = np.lexsort((cn, q_idx))
        qs, cs = q_idx[order], cn[order]
        src_s, src_q = s_idx[order], q_idx[order]         # (slot, node) of each source
        new = np.ones(len(qs), bool)
        new[1:] = (qs[1:] != qs[:-1]) | (cs[1:] != cs[:-1])
        bid = np.cumsum(new) - 1                          # block of each source
        blk_q, blk_c = qs[new], cs[new]
        nb_q = np.bincount(blk_q, minlength=nown)
        bptr = np.concatenate([[0], np.cumsum(nb_q)])
        self.nnz = nnz = 9 * len(blk_q)
        lens = np.repeat(3 * nb_q, 3)                     # AIJ row 3q + a has 3 nb_q entries
        self.indptr = np.concatenate([[0], np.cumsum(lens)]).astype(PETSc.IntType)
        a = np.arange(3)[None, :, None]
        b = np.arange(3)[None, None, :]

        def position(blocks):
            q = blk_q[blocks][:, None, None]
            return 9 * bptr[q] + a * 3 * nb_q[q] + 3 * (blocks[:, None, None] - bptr[q]) + b

        jb = np.arange(len(blk_q))
        indices = np.empty(nnz, np.int64)
        indices[position(jb).reshape(-1)] = np.broadcast_to(3 * blk_c[:, None, None] + b,
                                                            (len(jb), 3, 3)).reshape(-1)
        self.indices = indices.astype(PETSc.IntType)
        # value index of each source entry in vals[slot, a, b, j, i]
        flat = ((src_s[:, None, None] * 9 + a * 3 + b) * nown + src_q[:, None, None]).reshape(-1)
        pos = position(bid).reshape(-1)
        self.duplicates = len(blk_q) < len(src_s)
        self.owned_first = (p.ys - p.gys, p.xs - p.gxs)
        if self.duplicates:
            self.pos, self.flat = pos, flat
        else:
            self.perm = np.empty(nnz, np.int64)
            self.perm[pos] = flat
        self.vshape = (nslots, 3, 3, ny, nx)
        self.A = self._matrix(PETSc, grid, nown)
        if not self.duplicates:
            self.perm_d = self.perm[self.d_sel]
            self.perm_o = self.perm[self.o_sel]

    def _matrix(self, PETSc, grid, nown):
        """The AIJ matrix (block size 3).  Its value arrays are ours: the matrix is made
        with MatCreate{Seq,MPI}AIJWith{,Split}Arrays, which use the given CSR arrays
        without copying, so a Newton iteration writes the values straight into them
        (np.take) and only calls MatAssembly; on 2 ranks the rows are split into the
        diagonal block (local columns) and the rest (global columns) as PETSc stores
        them.  A check at set-up confirms PETSc sees values written this way; if it
        does not (another PETSc build), the matrix is rebuilt and filled with
        MatSetValuesCSR instead."""
        from mpi4py import MPI
        n_glob = grid.M * grid.N
        sizes = ((3 * nown, 3 * n_glob), (3 * nown, 3 * n_glob))
        I = PETSc.IntType
        comm = grid.comm
        lo = 3 * int(grid.global_index_map()[self.owned_first]) if nown else 0
        rows = np.repeat(np.arange(3 * nown), np.diff(self.indptr))
        local = (self.indices >= lo) & (self.indices < lo + 3 * nown)
        if comm.getSize() == 1:
            local[:] = True
        self.d_sel = np.nonzero(local)[0]
        self.o_sel = np.nonzero(~local)[0]
        self.dv = np.zeros(len(self.d_sel))
        self.ov = np.zeros(len(self.o_sel))
        di = np.concatenate([[0], np.cumsum(np.bincount(rows[self.d_sel], minlength=3 * nown))]).astype(I)
        dj = (self.indices[self.d_sel] - lo).astype(I)
        if comm.getSize() == 1:
            csr = (di, dj, self.dv)
        else:
            oi = np.concatenate([[0], np.cumsum(np.bincount(rows[self.o_sel], minlength=3 * nown))]).astype(I)
            oj = self.indices[self.o_sel].astype(I)
            csr = ((di, dj, self.dv), (oi, oj, self.ov))
        self._csr_keep = csr
        self.in_place = True
        try:
            A = PETSc.Mat().createAIJWithArrays(sizes, csr, bsize=3, comm=comm)
            A.assemble()
            probe = 1.0 + np.arange(self.nnz, dtype=float)
            self.dv[:] = probe[self.d_sel]
            self.ov[:] = probe[self.o_sel]
            A.assemble()
            ip, ix, data = A.getValuesCSR()
            ok = (np.array_equal(ip, self.indptr) and np.array_equal(ix, self.indices)
                  and np.array_equal(data, probe))
        except PETSc.Error:
            ok = False
        if not comm.tompi4py().allreduce(bool(ok), op=MPI.LAND):
            self.in_place = False
            A = PETSc.Mat().create(comm=comm)
            A.setSizes(sizes, bsize=3)
            A.setType(PETSc.Mat.Type.AIJ)
            A.setPreallocationCSR((self.indptr, self.indices))
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        return A

    def scatter(self, vals):
        """The CSR data (global column order per row) of the block values."""
        v = vals.reshape(-1)
        if self.duplicates:
            return np.bincount(self.pos, weights=v[self.flat], minlength=self.nnz)
        return v[self.perm]

    def write(self, vals):
        if not self.in_place:
            self.A.setValuesCSR(self.indptr, self.indices, self.scatter(vals))
        elif self.duplicates:
            data = self.scatter(vals)
            self.dv[:] = data[self.d_sel]
            self.ov[:] = data[self.o_sel]
        else:
            v = vals.reshape(-1)
            np.take(v, self.perm_d, out=self.dv)
            np.take(v, self.perm_o, out=self.ov)
        self.A.assemble()

