"""Scalar matrix A_t = K(r_t) + c I in PETSc AIJ, with fixed points (eq. 23,
docs/model.md section 6).

The CSR structure of the owned rows is computed once from the DMDA patch: K's
structural nonzeros (the model's stencil offsets: 7 of the 3x3 box for a
membrane, 13 of the 5x5 box with bending), restricted to nodes that exist, each
row's columns sorted; periodic wrap-around duplicates are merged.  The matrix is
created on split diagonal/off-diagonal CSR arrays that PETSc uses in place
(MatCreateMPIAIJWithSplitArrays, MatCreateSeqAIJWithArrays), so each step
computes the stencil in numpy over the owned block and writes the values
straight into the matrix with one gather (np.take) per block; the pins touch
only their own few entries.  No per-step MatSetValues, bincount or sort.
"""
import numpy as np

from ..mesh.stencil import column_valid, window, windows
from ..timing import event


class StiffnessAssembler:
    def __init__(self, PETSc, grid, model, pins, method, c):
        self.grid = grid
        self.model = model
        self.method = method
        self.c = c
        self.pins = pins
        self._ev_stencil, self._ev_write = event(PETSc, "pdAsmStencil"), event(PETSc, "pdAsmWrite")
        p = grid.patch
        M, N = grid.M, grid.N
        js, is_ = p.owned
        ny, nx = p.owned_shape
        n = self.nown = ny * nx
        offs = model.offsets
        nslot = len(offs)
        self.center = model.slot[(0, 0)]
        gidx = np.asarray(grid.global_index_map(), dtype=np.int64)       # (gny, gnx) -> PETSc index
        rstart = int(gidx[js, is_].min()) if n else 0                     # owned rows: [rstart, rstart + n)
        # every (row, slot): its column, or BIG where the node does not exist
        BIG = np.iinfo(np.int64).max
        valid = column_valid(p, M, N, grid.periodic, offs, p.owned).reshape(nslot, n).T
        cols = np.ascontiguousarray(np.where(valid, windows(gidx, offs, p.owned).reshape(nslot, n).T, BIG))
        del valid
        order = np.argsort(cols, axis=1, kind="stable")
        cols = np.take_along_axis(cols, order, axis=1)            # each row's columns sorted
        exists = cols != BIG
        first = exists.copy()                                     # first (row, slot) of each column
        first[:, 1:] &= cols[:, 1:] != cols[:, :-1]
        src = order * n + np.arange(n)[:, None]                  # flat index into the (slot, row) stencil
        del order
        is_d = first & (cols >= rstart) & (cols < rstart + n)
        is_o = first & ~is_d
        IT = PETSc.IntType
        self.di = np.concatenate([[0], np.cumsum(is_d.sum(axis=1))]).astype(IT)
        self.dj = (cols[is_d] - rstart).astype(IT)
        self.oi = np.concatenate([[0], np.cumsum(is_o.sum(axis=1))]).astype(IT)
        self.oj = cols[is_o].astype(IT)
        self.oj_global = self.oj.astype(np.int64)         # (PETSc may renumber oj in place)
        self.rstart = rstart
        self.perm_d = src[is_d].astype(np.intp)
        self.perm_o = src[is_o].astype(np.intp)
        self.nnz = len(self.dj) + len(self.oj)
        # position of each (row, slot) entry in the diagonal (>= 0) or off-diagonal
        # (-1 - position) value array; a duplicate points at its column's first entry
        pos = np.full((n, nslot), np.iinfo(np.int64).min, np.int64)
        pos[is_d] = np.arange(len(self.dj))
        pos[is_o] = -1 - np.arange(len(self.oj))
        dup = exists & ~first
        for k in range(1, nslot):
            pos[:, k] = np.where(dup[:, k], pos[:, k - 1], pos[:, k])
        self._dup = None
        if dup.any():                                             # tiny periodic grids only
            self._dup = (src[dup].astype(np.intp), pos[dup])
        # fixed points (section 5.1): every entry of a pinned row; for the symmetric
        # and celniker variants, the entries of pinned columns in free rows
        row = np.broadcast_to(np.arange(n)[:, None], (n, nslot))
        diag = cols == (rstart + np.arange(n))[:, None]
        self.symmetric = (not pins) or method in ("symmetric", "celniker")
        rowpin = np.broadcast_to(pins.owned_mask.reshape(-1)[:, None], (n, nslot))
        sel = first & rowpin
        self._pin_diag = pos[sel & diag]
        self._pin_rows = np.flatnonzero((sel & diag).any(axis=1))
        self._pin_off = pos[sel & ~diag]
        self._drop = None
        if pins and method in ("symmetric", "celniker"):
            # each (row, slot): the flat ghosted-patch index of its column node (0 where
            # that node does not exist), and whether the column is pinned
            ghost_flat = np.arange(gidx.size).reshape(gidx.shape)
            ghost_flat = windows(ghost_flat, offs, p.owned).reshape(nslot, n).T
            colpin = windows(pins.ghost_mask, offs, p.owned).reshape(nslot, n).T
            # colpin/ghost_flat are in slot order; bring them to the sorted order of `cols`
            order = (src - np.arange(n)[:, None]) // max(n, 1)
            colpin = np.take_along_axis(colpin, order, axis=1)
            ghost_flat = np.take_along_axis(ghost_flat, order, axis=1)
            drop = exists & colpin & ~rowpin & ~diag
            self._drop = (pos[drop], src[drop].astype(np.intp), row[drop].copy(), ghost_flat[drop])
        del cols, exists, first, is_d, is_o, pos, dup, src, row, diag, rowpin, sel
        # the values live in these arrays; PETSc uses them in place
        self.dv = np.zeros(len(self.dj))
        self.ov = np.zeros(len(self.oj))
        self._slots = np.empty((nslot, ny, nx))
        n_glob = M * N
        sizes = ((n, n_glob), (n, n_glob))
        if grid.size > 1:
            csr = ((self.di, self.dj, self.dv), (self.oi, self.oj, self.ov))
        else:
            csr = (self.di, self.dj, self.dv)
        A = PETSc.Mat().createAIJWithArrays(sizes, csr, comm=grid.comm)
        held = A.getAttr("__csr__")
        if held is None:
            raise RuntimeError("PETSc copied the CSR arrays: the in-place value update needs "
                               "MatCreateMPIAIJWithSplitArrays")
        if grid.size > 1:
            (_, _, self.dv), (_, _, self.ov) = held
        else:
            _, _, self.dv = held
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        A.setOption(PETSc.Mat.Option.NO_OFF_PROC_ENTRIES, True)
        if self.symmetric:
            A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            A.setOption(PETSc.Mat.Option.SYMMETRY_ETERNAL, True)
        self.A = A

    # ---- per step -------------------------------------------------------
    def assemble(self, Rg, pinned_g=None):
        """Write A_t = K(Rg) + c I with the pins applied; return the symmetric-elimination
        right-hand-side correction (n_own, 3) (None for the other methods)."""
        with self._ev_stencil:
            S = self.model.stencil_slots(Rg, self.grid.patch.owned, out=self._slots)
        with self._ev_write:
            return self._write(S, Rg, pinned_g)

    def _write(self, S, Rg, pinned_g):
        flat = S.reshape(-1)
        corr = None
        if self._drop is not None:
            _, dsrc, drow, dcol = self._drop
            kv = flat[dsrc]                                       # K's entries (off-diagonal)
            if self.method == "symmetric":
                # the known values moved to the right-hand side: the pinned nodes' positions
                # at the end of the step (pinned_g: moving pins), else R_t's
                Rflat = (Rg if pinned_g is None else pinned_g).reshape(-1, 3)
                corr = np.zeros((self.nown, 3))
                for k in range(3):
                    corr[:, k] = np.bincount(drow, weights=kv * Rflat[dcol, k], minlength=self.nown)
        S[self.center] += self.c
        if self._pin_rows.size:         # (their CSR entries are set below; this is for diagonal())
            S[self.center].reshape(-1)[self._pin_rows] = self.c
        np.take(flat, self.perm_d, out=self.dv, mode="clip")
        if len(self.ov):
            np.take(flat, self.perm_o, out=self.ov, mode="clip")
        if self._dup is not None:
            dsrc, dpos = self._dup
            self._add(dpos, flat[dsrc])
        if self._pin_diag.size or self._pin_off.size:
            self._set(self._pin_off, 0.0)
            self._set(self._pin_diag, self.c)
        if self._drop is not None:
            self._set(self._drop[0], 0.0)
        self.A.assemble()                  # values changed: bumps the state the PC checks
        return corr

    def diagonal(self):
        """A_t's owned diagonal (n,), as MatGetDiagonal gives it: the stencil's centre
        slot as last written (K + c I, c in the pinned rows), a view to be read before
        the next assembly; MatGetDiagonal itself where periodic duplicates are merged
        (tiny grids)."""
        if self._dup is not None:
            return self.A.getDiagonal().getArray(readonly=True)
        return self._slots[self.center].reshape(-1)

    def split_blocks(self):
        """The owned rows' CSR blocks as PETSc holds them (in place): (di, dj, dv) of the
        on-rank columns (local numbering), (oi, oj_global, ov) of the off-rank ones
        (global numbering, each row's columns ascending)."""
        return (self.di, self.dj, self.dv), (self.oi, self.oj_global, self.ov)

    def _set(self, pos, value):
        d = pos >= 0
        self.dv[pos[d]] = value
        self.ov[-1 - pos[~d]] = value

    def _add(self, pos, values):
        d = pos >= 0
        np.add.at(self.dv, pos[d], values[d])
        np.add.at(self.ov, -1 - pos[~d], values[~d])

    def pinned_rows(self):
        """Global row indices of the owned pinned nodes."""
        lo = self.A.getOwnershipRange()[0]
        return lo + np.flatnonzero(self.pins.owned_mask.reshape(-1)) if self.pins else np.zeros(0, int)

    # ---- for tests and diagnostics ------------------------------------------
    def multiply_K(self, Rg):
        """K(Rg) Rg for the owned nodes (n_own, 3), without constraints (tests, diagnostics)."""
        p = self.grid.patch
        S = self.model.stencil_slots(Rg, p.owned)
        out = np.zeros(p.owned_shape + (3,))
        for s, (dm, dn) in enumerate(self.model.offsets):
            out += S[s][..., None] * window(Rg, dm, dn, p.owned)
        return out.reshape(-1, 3)
