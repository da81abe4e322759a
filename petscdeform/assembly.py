"""Scalar matrix A_t = K(r_t) + c I in PETSc AIJ, with fixed points (eq. 23,
MODEL.md section 6).

The CSR structure of the owned rows is computed once from the DMDA patch (the
box stencil of the scene's width, restricted to nodes that exist; periodic
wrap-around duplicates are merged).  Each step only recomputes values, in
numpy, and writes the whole CSR block with one MatSetValuesCSR call.
"""
import numpy as np


class PinSet:
    """Pinned nodes as boolean masks over the ghosted patch."""

    def __init__(self, patch, pins, M=None, N=None):
        self.pins = tuple(pins)
        mask = np.zeros(patch.ghost_shape, bool)
        gm = patch.global_m()
        gn = patch.global_n()
        # periodic ghosts carry indices outside [0, M): wrap them onto their node
        if M is not None:
            gm = gm % M
        if N is not None:
            gn = gn % N
        for (i, j) in self.pins:
            mask |= (gn[:, None] == j) & (gm[None, :] == i)
        self.ghost_mask = mask
        self.owned_mask = mask[patch.owned]

    def __bool__(self):
        return bool(self.pins)


class StiffnessAssembler:
    def __init__(self, PETSc, grid, model, pins, method, c):
        self.PETSc = PETSc
        self.grid = grid
        self.model = model
        self.method = method
        self.c = c
        p = grid.patch
        w = model.width
        M, N = grid.M, grid.N
        gidx = grid.global_index_map()                     # (gny, gnx) -> PETSc index
        ny, nx = p.owned_shape
        oj0, oi0 = p.ys - p.gys, p.xs - p.gxs
        jj, ii = np.meshgrid(np.arange(ny) + oj0, np.arange(nx) + oi0, indexing="ij")
        gm = p.global_m()[ii]
        gn = p.global_n()[jj]
        offs = [(dm, dn) for dn in range(-w, w + 1) for dm in range(-w, w + 1)]
        nst = len(offs)
        rows = np.repeat(gidx[jj, ii].reshape(-1), nst)             # (nown*nst,)
        dm = np.array([o[0] for o in offs])
        dn = np.array([o[1] for o in offs])
        cj = jj.reshape(-1, 1) + dn[None, :]
        ci = ii.reshape(-1, 1) + dm[None, :]
        cm = gm.reshape(-1, 1) + dm[None, :]
        cn = gn.reshape(-1, 1) + dn[None, :]
        valid = np.ones(cj.shape, bool)
        if not grid.periodic[0]:
            valid &= (cm >= 0) & (cm < M)
        if not grid.periodic[1]:
            valid &= (cn >= 0) & (cn < N)
        cj = np.clip(cj, 0, p.ghost_shape[0] - 1)
        ci = np.clip(ci, 0, p.ghost_shape[1] - 1)
        cols = gidx[cj, ci].reshape(-1)
        self.valid = valid.reshape(-1)
        rows, cols = rows[self.valid], cols[self.valid]
        ghost_flat = (cj * p.ghost_shape[1] + ci).reshape(-1)[self.valid]
        self.row_local = np.repeat(np.arange(ny * nx), nst)[self.valid]
        # merge duplicates (tiny periodic grids) and sort each row's columns
        order = np.lexsort((cols, rows))
        key = rows[order].astype(np.int64) * (M * N) + cols[order]
        uniq, first, inv_sorted = np.unique(key, return_index=True, return_inverse=True)
        self.inverse = np.empty_like(inv_sorted)
        self.inverse[order] = inv_sorted
        self.nnz = len(uniq)
        u_rows = rows[order][first]
        self.indices = cols[order][first].astype(PETSc.IntType)
        counts = np.bincount(u_rows - gidx[oj0, oi0], minlength=ny * nx) if len(u_rows) else np.zeros(0, int)
        self.indptr = np.concatenate([[0], np.cumsum(counts)]).astype(PETSc.IntType)
        # constraint bookkeeping, per (row, slot) entry
        self.is_diag = (rows == cols)
        pinmask = pins.ghost_mask.reshape(-1)
        self.row_pinned = pins.owned_mask.reshape(-1)[self.row_local]
        self.col_pinned = pinmask[ghost_flat]
        self.ghost_flat_col = ghost_flat
        self.pins = pins
        self.nown = ny * nx
        self.symmetric = (not pins) or method in ("symmetric", "celniker")
        n_glob = M * N
        A = PETSc.Mat().create(comm=grid.comm)
        A.setSizes(((self.nown, n_glob), (self.nown, n_glob)))
        A.setType(PETSc.Mat.Type.AIJ)
        A.setPreallocationCSR((self.indptr, self.indices))
        A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
        if self.symmetric:
            A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            A.setOption(PETSc.Mat.Option.SYMMETRY_ETERNAL, True)
        self.A = A

    def entry_values(self, Rg):
        """K(Rg)'s values for every valid (row, slot) entry, before constraints."""
        st = self.model.stencil(Rg, self.grid.patch.owned)         # (s, s, ny, nx)
        s = st.shape[0]
        vals = np.moveaxis(st.reshape(s * s, -1), 0, 1).reshape(-1)  # row-major (row, slot)
        return vals[self.valid]

    def assemble(self, Rg):
        """Write A_t = K(Rg) + c I with the pins applied; return the symmetric-elimination
        right-hand-side correction (n_own, 3) (zero for the other methods)."""
        kv = self.entry_values(Rg)
        v = kv + self.c * self.is_diag
        corr = None
        if self.pins:
            v = np.where(self.row_pinned, np.where(self.is_diag, self.c, 0.0), v)
            if self.method in ("symmetric", "celniker"):
                drop = self.col_pinned & ~self.row_pinned & ~self.is_diag
                if self.method == "symmetric":
                    sel = np.nonzero(drop)[0]
                    Rflat = Rg.reshape(-1, 3)
                    corr = np.zeros((self.nown, 3))
                    for k in range(3):
                        corr[:, k] = np.bincount(self.row_local[sel], weights=kv[sel] * Rflat[self.ghost_flat_col[sel], k],
                                                 minlength=self.nown)
                v = np.where(drop, 0.0, v)
        data = np.bincount(self.inverse, weights=v, minlength=self.nnz)
        self.A.setValuesCSR(self.indptr, self.indices, data)
        self.A.assemble()
        return corr

    def multiply_K(self, Rg):
        """K(Rg) Rg for the owned nodes (n_own, 3), without constraints (tests, diagnostics)."""
        kv = self.entry_values(Rg)
        Rflat = Rg.reshape(-1, 3)
        out = np.zeros((self.nown, 3))
        for k in range(3):
            out[:, k] = np.bincount(self.row_local, weights=kv * Rflat[self.ghost_flat_col, k], minlength=self.nown)
        return out
