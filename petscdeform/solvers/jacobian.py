"""The implicit step's nonlinear system and its exact Jacobian (docs/implicit.md).

ImplicitSystem is the math of the fully implicit step on one rank's patch (docs/model.md
sections 5-6):

    F(R) = K(R) X + c R - G_t,  pinned rows c (R_i - R_t,i),

with X = R, or R~ (R with the pinned entries 0) for the 'celniker' elimination,
and its exact Jacobian.  Writing K(R) X = sum_t m_t A_t^T diag(w_t(R)) B_t X over
K's terms (model.elastic.ALPHA_TERMS, BETA_TERMS: A_t, B_t difference stencils of
mesh/stencil.py, w_t = alpha_ij or beta_ij), the 3x3 block (q, p) of J is

    dF_q/dR_p = K(R)_qp I3 + c delta_qp I3
                + sum_t m_t sum_k A_t[k, q] (B_t X)_k (x) dw_t[k]/dR_p,

an outer product of 3-vectors per node k and term t:
  membrane   w = eta_ij (G_ij - G0_ij), G_ij = D_i+ r . D_j+ r:
             dw[k]/dR_p = eta_ij (D_i+[k,p] (D_j+ r)_k + D_j+[k,p] (D_i+ r)_k)
  constant beta: w is constant, so that term is K_beta (x) I3 only;
  xi         w = xi_ij (B_ij - B0_ij), B_ij = n . D_ij+ r, n = t1 x t2 / |t1 x t2|:
             dw[k]/dR_p = xi_ij (D_ij+[k,p] n_k + s1[k,p] (t2 x w_k) + s2[k,p] (w_k x t1)),
             w_k = (I - n n^T) (D_ij+ r)_k / |t1 x t2|, s_i the (central, forward or
             backward) tangent stencil of docs/model.md section 3 (Operators.tangents);
each term only where it is defined (the masks of mesh.stencil.Operators; 0 at a
collapsed pole, where n = 0).  All of it is vectorised numpy over the local
patch, or (assemble) over one band of its owned rows and their halo at a time:
per node 3x3 outer products (component-major), shifted and added into the column
offsets J reaches (7 of the 3x3 box for membranes, 13 with constant beta, 15 with
xi), then written per Newton iteration (band by band) straight into the value
arrays PETSc uses for a CSR structure computed once (BlockStructure: a 3x3-block
CSR pattern and a block-size-3 AIJ matrix whose value arrays PETSc uses in place).
tests/mpi/test_jacobian.py checks it against central finite differences of the
residual.
"""
import copy
import math
from collections.abc import Mapping

import numpy as np

from ..mesh.stencil import METRIC, add_product, column_valid, reach, window, windows
from ..model.elastic import ALPHA_TERMS, BETA_TERMS, positive_stress


class BlockStructure:
    """The 3x3-block CSR pattern of the owned rows and the 3N x 3N AIJ matrix.

    Block values are produced as an array vals[slot, a, b, j, i] (slot = one of the
    column offsets (dm, dn) J can reach, within the box of width w); `scatter` turns it into the
    CSR data of the AIJ rows 3 q + a, columns 3 p + b, merging duplicate columns
    (tiny periodic grids, where two offsets reach the same node)."""

    def __init__(self, PETSc, grid, offsets, pins, layout="aij"):
        p = grid.patch
        self.offsets = list(offsets)
        if max(max(abs(dm), abs(dn)) for dm, dn in self.offsets) > grid.width:
            raise ValueError("the Jacobian's stencil is wider than the grid's ghost width")
        self.center = self.offsets.index((0, 0))
        nslots = len(self.offsets)
        ny, nx = p.owned_shape
        self.nown = nown = ny * nx
        gidx = np.asarray(grid.global_index_map(), np.int64)
        valid = column_valid(p, grid.M, grid.N, grid.periodic, self.offsets, p.owned)
        colnode = windows(gidx, self.offsets, p.owned)
        colpin = windows(pins.ghost_mask, self.offsets, p.owned)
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

        # set-up temporaries are freed as soon as they are used, and the full-size
        # int64 position arrays are made a chunk of blocks at a time: at 1M nodes each
        # would be 0.5 GB, and the run's peak memory is the set-up's
        self.duplicates = len(blk_q) < len(src_s)
        del cn, colnode, qs, cs, order
        self.owned_first = (p.ys - p.gys, p.xs - p.gxs)
        # 'baij' (block size 3): its blocks' values column-major, 9 per block, in the
        # blocks' order (BlockStructure's maps are the same); made where every source is
        # a block of its own (not tiny periodic grids), else, and where PETSc does not
        # see the values written in place (_baij_matrix), the AIJ layout
        self.layout = "baij" if (layout == "baij" and not self.duplicates) else "aij"
        if self.layout == "baij":
            lo_node = int(gidx[self.owned_first]) if nown else 0
            local = None if grid.comm.getSize() == 1 else (blk_c >= lo_node) & (blk_c < lo_node + nown)
            self._block_map(src_s, src_q, blk_q, nslots, nown, local)
            del src_s, src_q, bid
            self.vshape = (nslots, 3, 3, ny, nx)
            A = self._baij_matrix(PETSc, grid, nown, bptr, blk_c, nb_q)
            del blk_q, nb_q, bptr, blk_c
            if A is not None:
                self.A = A
                return
            self.layout = "aij"                 # (PETSc does not see our writes: AIJ below)
            return self.__init__(PETSc, grid, offsets, pins, layout="aij")
        indices = np.empty(nnz, PETSc.IntType)
        chunk = 1 << 16
        for j0 in range(0, len(blk_q), chunk):
            jb = np.arange(j0, min(j0 + chunk, len(blk_q)))
            indices[position(jb).reshape(-1)] = (3 * blk_c[jb][:, None, None] + b + 0 * a).reshape(-1)
        self.indices = indices
        if self.duplicates:                 # tiny periodic grids only
            self.pos = position(bid).reshape(-1)
            self.flat = ((src_s[:, None, None] * 9 + a * 3 + b) * nown + src_q[:, None, None]).reshape(-1)
        else:
            # without duplicates every source is its own block; the write is a block-level
            # map (_block_map), not an entry-level permutation (8 bytes per value of J)
            lo_node = int(gidx[self.owned_first]) if nown else 0
            local = None if grid.comm.getSize() == 1 else (blk_c >= lo_node) & (blk_c < lo_node + nown)
            self._block_map(src_s, src_q, blk_q, nslots, nown, local)
        del src_s, src_q, bid, blk_q, nb_q, bptr, blk_c
        self.vshape = (nslots, 3, 3, ny, nx)
        self.A = self._matrix(PETSc, grid, nown)
        if self.in_place:                   # write() needs only the block map
            del self.indices
            self.local = None               # (the fallback's scatter on > 1 rank needs it)

    def _block_map(self, src_s, src_q, blk_q, nslots, nown, local):
        """Where each block's values go: for the diagonal part (local columns; the whole
        matrix on one rank) and the off-diagonal part of the rows as PETSc stores them
        (MatCreateMPIAIJWithSplitArrays), and for the unsplit CSR (the fallback), a
        compact map (ptr9, stride, rank, full): the AIJ entry (row 3 q + a, column b of
        the block of slot s at node q) is at ptr9[q] + 3 rank[s, q] + a stride[q] + b,
        with ptr9[q] = 9 ptr[q] (row 3 q + a starts at 9 ptr[q] + 3 a n_q, ptr[q]: the
        part's blocks before row q, n_q: row q's), stride[q] = 3 n_q and rank[s, q] the
        block's place among row q's blocks in the part (columns in order), -1 where slot
        s has no block of this part at q; full[s]: slot s has one at every node.  About
        2 bytes per block (rank, int8) and 16 per node, against 20 per block for a
        (nodes, base, stride) map per slot and 72 for an entry-level permutation."""
        def part(sel):
            bq = blk_q if sel is None else blk_q[sel]
            n_q = np.bincount(bq, minlength=nown)
            ptr = np.concatenate([[0], np.cumsum(n_q)])
            rk = np.arange(len(bq), dtype=np.int64)
            rk -= ptr[bq]
            rank = np.full((nslots, nown), -1, np.int8)
            if sel is None:
                rank[src_s, src_q] = rk
            else:
                rank[src_s[sel], src_q[sel]] = rk
            del rk, bq
            return (9 * ptr[:-1], 3 * n_q.astype(np.int64), rank, (rank >= 0).all(axis=1))
        if local is None:
            self.map_d, self.map_o = part(None), None
        else:
            self.map_d, self.map_o = part(local), part(~local)
        self.map_full = self.map_d if local is None else None

    def _fill(self, vals, bmap, out, q0=0):
        """out[ptr9 + 3 rank + a stride + b] = vals[slot, a, b] over the map's blocks of
        the nodes q0, q1 = q0 + 1, ... that vals (nslots, 3, 3, rows, columns) covers.
        Runs of consecutive nodes whose rows hold every slot's block in the same order
        (the interior of each grid row: _fill_plan) are written as a block of their own
        rows at a time, one strided copy per slot; the other nodes block by block."""
        if bmap is None:
            return
        ptr9, stride, rank, full = bmap
        ns = len(rank)
        nq = vals.shape[3] * vals.shape[4]
        runs, rest, order = self._fill_plan(bmap, q0, q0 + nq)
        V = vals.reshape(ns, 3, 3, nq)
        baij = self.layout == "baij"
        for qa, qb in runs:
            if baij:                    # the run's blocks in column order, each (b, a)
                seg = out[ptr9[qa]:ptr9[qa] + 9 * ns * (qb - qa)].reshape(qb - qa, ns, 3, 3)
            else:                       # rows 3 q + a: (a, the blocks in column order, b)
                seg = out[ptr9[qa]:ptr9[qa] + 9 * ns * (qb - qa)].reshape(qb - qa, 3, ns, 3)
            for r, sl in enumerate(order):
                for a in range(3):
                    for b in range(3):
                        if baij:
                            seg[:, r, b, a] = V[sl, a, b, qa - q0:qb - q0]
                        else:
                            seg[:, a, r, b] = V[sl, a, b, qa - q0:qb - q0]
        if rest is not None and len(rest) == 0:
            return
        p9, st = ptr9[q0:q0 + nq], stride[q0:q0 + nq]
        for sl in range(ns):
            rk = rank[sl, q0:q0 + nq]
            if rest is None and full[sl]:
                nodes = None
                base = rk.astype(np.int64)
                sv = st
            else:
                nodes = np.flatnonzero(rk >= 0) if rest is None else rest[rk[rest] >= 0]
                if len(nodes) == 0:
                    continue
                base = rk[nodes].astype(np.int64)
                sv = st[nodes]
            base *= 9 if baij else 3
            base += p9 if nodes is None else p9[nodes]
            for a in range(3):
                for b in range(3):
                    plane = V[sl, a, b]
                    v = plane if nodes is None else plane[nodes]
                    out[self._offset(base, sv, a, b)] = v

    def _offset(self, base, stride, a, b):
        """base + the place of entry (a, b) in its block: AIJ a stride + b (row 3 q + a of
        stride entries), BAIJ 3 b + a (a block's 9 values column-major)."""
        k = 3 * b + a if self.layout == "baij" else None
        if k is not None:
            return base + k if k else base
        where = base + a * stride if a else base
        return where + b if b else where

    # runs shorter than this many nodes are written block by block
    RUN_MIN = 8

    def _fill_plan(self, bmap, q0, q1):
        """(runs, rest, order) for the nodes [q0, q1) of a block map (kept per map and
        range): runs, the (qa, qb) ranges of at least RUN_MIN consecutive nodes whose
        rows hold a block of every slot, in one order (`order`, the slots by column);
        rest, the other nodes (relative to q0; None: no run, every node)."""
        plans = self.__dict__.setdefault("_fill_plans", {})
        key = (id(bmap[2]), q0, q1)
        plan = plans.get(key)
        if plan is not None:
            return plan
        ptr9, stride, rank, full = bmap
        ns = len(rank)
        rk = rank[:, q0:q1]
        every = (stride[q0:q1] == 3 * ns) & (rk >= 0).all(axis=0)
        plan = ([], None, None)
        if every.any():
            first = rk[:, int(np.argmax(every))]
            uniform = every & (rk == first[:, None]).all(axis=0)
            edges = np.flatnonzero(np.diff(np.concatenate([[0], uniform.astype(np.int8), [0]])))
            runs = [(q0 + int(a), q0 + int(b)) for a, b in zip(edges[0::2], edges[1::2]) if b - a >= self.RUN_MIN]
            if runs:
                inrun = np.zeros(q1 - q0, bool)
                for a, b in runs:
                    inrun[a - q0:b - q0] = True
                plan = (runs, np.flatnonzero(~inrun), np.argsort(first, kind="stable"))
        plans[key] = plan
        return plan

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
        # which entries have local columns (the diagonal block): a mask, None on one rank
        # (all of them); index arrays (d_sel, o_sel) only where write() or the full
        # probe needs them (duplicates, small matrices)
        if comm.getSize() == 1:
            self.local = None
            nd = np.diff(self.indptr)
            dj = self.indices                           # lo = 0: the same array
            self.dv = np.zeros(len(dj))
            self.ov = np.zeros(0)
            csr = (self.indptr, dj, self.dv)
        else:
            local = self.local = (self.indices >= lo) & (self.indices < lo + 3 * nown)
            starts = self.indptr[:-1]                   # every row has >= 3 entries (its diagonal block)
            nd = np.add.reduceat(local, starts, dtype=I) if nown else np.zeros(0, I)
            di = np.concatenate([[0], np.cumsum(nd)]).astype(I)
            dj = self.indices[local]
            dj -= I(lo)
            self.dv = np.zeros(len(dj))
            oi = np.concatenate([[0], np.cumsum(np.diff(self.indptr) - nd)]).astype(I)
            oj = self.indices[~local]
            self.ov = np.zeros(len(oj))
            csr = ((di, dj, self.dv), (oi, oj, self.ov))
            # the off-diagonal part's global columns, for twin(): PETSc compacts them to
            # local ones in place at assembly (a few rows: those next to another rank's)
            self._oj_global = oj.copy()
        if self.duplicates or comm.tompi4py().allreduce(self.nnz) <= self.PROBE_FULL:
            allc = np.ones(self.nnz, bool) if self.local is None else self.local
            self.d_sel = np.nonzero(allc)[0]
            self.o_sel = np.nonzero(~allc)[0]
        del nd, dj
        self._csr_keep = csr
        self.in_place = True
        try:
            A = PETSc.Mat().createAIJWithArrays(sizes, csr, bsize=3, comm=comm)
            A.assemble()
            ok = self._probe(PETSc, A, comm)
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

    def _baij_matrix(self, PETSc, grid, nown, bptr, blk_c, nb_q):
        """The BAIJ matrix (block size 3) of the pattern (block rows bptr, global block
        columns blk_c, sorted in each row), with dv and ov numpy views of PETSc's own
        value arrays of its diagonal and off-diagonal parts (MatSeqBAIJGetArray, through
        MatMPIBAIJGetSeqBAIJ on > 1 rank: PETSc keeps the blocks of each row in column
        order, the off-diagonal part's by global column, as the block maps have them), so
        that the values are written in place as into the AIJ's arrays.  A probe then
        writes a pattern that tells each block's (a, b) apart through _fill and checks
        two products; None where any of this fails on any rank (then AIJ)."""
        import ctypes
        from mpi4py import MPI
        comm = grid.comm
        I = PETSc.IntType
        n_glob = grid.M * grid.N
        sizes = ((3 * nown, 3 * n_glob), (3 * nown, 3 * n_glob))
        self.in_place, self.local = True, None
        A = None
        ok = True
        try:
            lib = ctypes.CDLL(PETSc.__file__)
            get_array = lib.MatSeqBAIJGetArray
            get_array.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.POINTER(ctypes.c_double))]
            A = PETSc.Mat().createBAIJ(sizes, 3, csr=(bptr.astype(I), blk_c.astype(I)), comm=comm)
            A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
            A.assemble()
            if comm.getSize() == 1:
                parts = [(A.handle, len(blk_c))]
            else:
                split = lib.MatMPIBAIJGetSeqBAIJ
                split.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_void_p),
                                  ctypes.POINTER(ctypes.c_void_p), ctypes.c_void_p]
                Ad, Ao = ctypes.c_void_p(), ctypes.c_void_p()
                if split(A.handle, ctypes.byref(Ad), ctypes.byref(Ao), None) != 0:
                    raise RuntimeError("MatMPIBAIJGetSeqBAIJ")
                nd = int(sum(int(np.count_nonzero(r >= 0)) for r in self.map_d[2]))
                parts = [(Ad.value, nd), (Ao.value, len(blk_c) - nd)]
            views = []
            for handle, nblocks in parts:
                ptr = ctypes.POINTER(ctypes.c_double)()
                if nblocks and (handle is None or get_array(handle, ctypes.byref(ptr)) != 0 or not ptr):
                    raise RuntimeError("MatSeqBAIJGetArray")
                views.append(np.ctypeslib.as_array(ptr, shape=(9 * nblocks,)) if nblocks else np.zeros(0))
            self.dv = views[0]
            self.ov = views[1] if len(views) > 1 else np.zeros(0)
            self.nnz = 9 * len(blk_c)
            ok = self._layout_probe(PETSc, A, grid, bptr, blk_c, nb_q)
        except (OSError, AttributeError, RuntimeError, PETSc.Error):
            ok = False
        if not comm.tompi4py().allreduce(bool(ok), op=MPI.LAND):
            if A is not None:
                A.destroy()
            self.dv = self.ov = None
            return None
        return A

    def _layout_probe(self, PETSc, A, grid, bptr, blk_c, nb_q):
        """Block values v(a, b) = 1 + 3 a + b written by _fill (band by band): A x for
        x = 1 must give row 3 q + a the sum nb_q (6 + 9 a), and for x = the global index
        the sum over the row's block columns c of (1 + 3 a)(9 c + 3) + 9 c + 5 (a
        transposed block gives other sums); the values are left 0."""
        ns, _, _, ny, nx = self.vshape
        rows = max(1, 8192 // max(nx, 1))
        pattern = (1.0 + 3.0 * np.arange(3)[:, None] + np.arange(3)[None, :])
        for r0 in range(0, ny, rows):
            r1 = min(ny, r0 + rows)
            vals = np.broadcast_to(pattern[None, :, :, None, None], (ns, 3, 3, r1 - r0, nx))
            self._fill(vals, self.map_d, self.dv, r0 * nx)
            self._fill(vals, self.map_o, self.ov, r0 * nx)
        A.assemble()
        a = np.arange(3)[None, :]
        c = blk_c.astype(float)

        def row_sums(v):                         # sum of v over each block row's blocks
            s = np.add.reduceat(v, bptr[:-1]) if len(v) else np.zeros(len(nb_q))
            return np.where(nb_q > 0, s, 0.0)
        ones = (nb_q[:, None] * (6.0 + 9.0 * a)).reshape(-1)
        index = ((1.0 + 3.0 * a) * row_sums(9.0 * c + 3.0)[:, None] + row_sums(9.0 * c + 5.0)[:, None]).reshape(-1)
        return self._products_agree(A, [ones, index])

    def twin(self, PETSc, grid, pins):
        """A BlockStructure of the same pattern with value arrays of its own (the trust
        path's positive part, potential.py): its matrix shares this one's block map and
        CSR row pointers and column indices (the diagonal part's; PETSc reads them in
        place and never writes them), so that it costs its values only (8 bytes per
        entry, against 12 plus the map and the set-up's temporaries for a structure of
        its own: at 1M nodes on 2 ranks about 250 MB per rank less).  Its values are
        written as this one's (write, write_rows).  Where this one is not written in
        place, or the probe finds PETSc does not see values written into the new arrays,
        a structure of its own."""
        comm = grid.comm
        if self.layout == "baij":
            # (a preconditioner that reads whole rows may not take BAIJ: an AIJ of its own)
            return BlockStructure(PETSc, grid, self.offsets, pins)
        ok = self.in_place and not self.duplicates
        if comm.tompi4py().allreduce(bool(ok), op=_mpi_land()):
            tw = copy.copy(self)
            tw.dv = np.zeros_like(self.dv)
            tw.ov = np.zeros_like(self.ov)
            if comm.getSize() == 1:
                ip, dj, _ = self._csr_keep
                csr = (ip, dj, tw.dv)
            else:
                (di, dj, _), (oi, _, _) = self._csr_keep
                csr = ((di, dj, tw.dv), (oi, self._oj_global.copy(), tw.ov))
            tw._csr_keep = csr
            n = 3 * self.nown
            N = 3 * grid.M * grid.N
            try:
                A = PETSc.Mat().createAIJWithArrays(((n, N), (n, N)), csr, bsize=3, comm=comm)
                ok = tw._probe_rows(A)
            except PETSc.Error:
                ok = False
            if comm.tompi4py().allreduce(bool(ok), op=_mpi_land()):
                A.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
                tw.A = A
                return tw
            A.destroy()
        return BlockStructure(PETSc, grid, self.offsets, pins)

    def _probe_rows(self, A):
        """twin()'s probe: with every value 1, A x for x = 1 gives each row's length
        (the full probe, _probe, needs the column indices, which are not kept)."""
        return self._products_probe(A, column_sums=False)

    def _products_probe(self, A, column_sums):
        """With every value 1: A x for x = 1 gives each row's length, and (column_sums)
        x = the global index gives each row's sum of its column indices; the values are
        left 0."""
        self.dv[:] = 1.0
        self.ov[:] = 1.0
        A.assemble()
        wants = [np.diff(self.indptr)]
        if column_sums:
            wants.append(self._column_sums())
        return self._products_agree(A, wants)

    def _products_agree(self, A, wants):
        """A x = wants[0] for x = 1 and (if given) A x = wants[1] for x = the global
        index; then every value of the structure is set to 0 and A assembled."""
        x, y = A.createVecs()
        lo, hi = x.getOwnershipRange()
        ok = True
        for k, want in enumerate(wants):
            if k == 0:
                x.set(1.0)
            else:
                x.setArray(np.arange(lo, hi, dtype=float))
            A.mult(x, y)
            ok = ok and bool(np.array_equal(y.getArray(readonly=True), want))
        x.destroy()
        y.destroy()
        self.dv[:] = 0.0
        self.ov[:] = 0.0
        A.assemble()
        return ok

    # matrices up to this many entries are probed entry by entry (getValuesCSR copies
    # all of it), larger ones by two products (tests run the full probe)
    PROBE_FULL = 4_000_000

    def _probe(self, PETSc, A, comm):
        """Does PETSc see values written into our arrays, in our CSR layout?  Small
        matrices: every entry read back; large ones: A x for x = 1 and x = the global
        index with all values 1 must give each row's length and column sum."""
        if comm.tompi4py().allreduce(self.nnz) <= self.PROBE_FULL:
            probe = 1.0 + np.arange(self.nnz, dtype=float)
            self.dv[:] = probe[self.d_sel]
            self.ov[:] = probe[self.o_sel]
            A.assemble()
            ip, ix, data = A.getValuesCSR()
            return bool(np.array_equal(ip, self.indptr) and np.array_equal(ix, self.indices)
                        and np.array_equal(data, probe))
        return self._products_probe(A, column_sums=True)

    def _column_sums(self):
        """Each row's sum of its column indices, exactly (int64), as floats: a chunk of
        rows at a time (a cast of all the indices would be a full-size temporary)."""
        ip, ix = self.indptr, self.indices
        nrow = len(ip) - 1
        out = np.empty(nrow)
        chunk = 1 << 16
        for r0 in range(0, nrow, chunk):
            r1 = min(r0 + chunk, nrow)
            seg = ix[ip[r0]:ip[r1]].astype(np.int64)
            out[r0:r1] = np.add.reduceat(seg, ip[r0:r1] - ip[r0])
        return out

    def scatter(self, vals):
        """The CSR data (global column order per row) of the block values."""
        v = vals.reshape(-1)
        if self.duplicates:
            return np.bincount(self.pos, weights=v[self.flat], minlength=self.nnz)
        data = np.empty(self.nnz)
        if self.map_full is not None:
            self._fill(vals, self.map_full, data)
        else:                               # the fallback on > 1 rank: the split parts
            d = np.empty(int(np.count_nonzero(self.local)))
            o = np.empty(self.nnz - len(d))
            self._fill(vals, self.map_d, d)
            self._fill(vals, self.map_o, o)
            data[self.local] = d
            data[~self.local] = o
        return data

    def write(self, vals):
        if not self.in_place:
            self.A.setValuesCSR(self.indptr, self.indices, self.scatter(vals))
        elif self.duplicates:
            data = self.scatter(vals)
            self.dv[:] = data[self.d_sel]
            self.ov[:] = data[self.o_sel]
        else:
            self._fill(vals, self.map_d, self.dv)
            self._fill(vals, self.map_o, self.ov)
        self.A.assemble()

    @property
    def banded(self):
        """Can the values be written a band of rows at a time (write_rows)?  Where PETSc
        uses our value arrays and no two offsets reach the same node (all but tiny
        periodic grids)."""
        return self.in_place and not self.duplicates

    def add_diagonal(self, D):
        """Add D (n_own, 3, 3) to the owned nodes' own (diagonal) blocks in place, and
        assemble (requires `banded`: the diagonal block of node q is in the diagonal part
        at ptr9[q] + 3 rank[center, q], its row a at + a stride[q])."""
        ptr9, stride, rank, _ = self.map_d
        ns = len(rank)
        runs, rest, order = self._fill_plan(self.map_d, 0, self.nown)
        baij = self.layout == "baij"
        if runs:
            # runs of nodes whose rows hold every slot in one order (_fill_plan): the
            # diagonal blocks are one strided view of the run's rows
            rc = int(np.flatnonzero(order == self.center)[0])
            for qa, qb in runs:
                if baij:
                    seg = self.dv[ptr9[qa]:ptr9[qa] + 9 * ns * (qb - qa)].reshape(qb - qa, ns, 3, 3)
                    seg[:, rc] += np.swapaxes(D[qa:qb], 1, 2)
                else:
                    seg = self.dv[ptr9[qa]:ptr9[qa] + 9 * ns * (qb - qa)].reshape(qb - qa, 3, ns, 3)
                    seg[:, :, rc, :] += D[qa:qb]
        nodes = np.arange(self.nown) if rest is None else rest
        if len(nodes):
            base = ptr9[nodes] + (9 if baij else 3) * rank[self.center, nodes].astype(np.int64)
            st = stride[nodes]
            for a in range(3):
                for b in range(3):
                    self.dv[self._offset(base, st, a, b)] += D[nodes, a, b]
        self.A.assemble()

    def write_rows(self, vals, q0):
        """Write the block values vals (nslots, 3, 3, rows, columns) of the owned nodes
        q0, q0 + 1, ... (whole rows of the owned block) into the matrix's value arrays;
        the caller calls A.assemble() once all rows are written (requires `banded`)."""
        self._fill(vals, self.map_d, self.dv, q0)
        self._fill(vals, self.map_o, self.ov, q0)


def _mpi_land():
    from mpi4py import MPI
    return MPI.LAND


class _Blocks(Mapping):
    """{key: Mk} computed one key at a time when read (Mk = sum of coef u (x) g over
    the key's terms, in their order), so that a caller iterating it holds one (3, 3)
    node array at a time, not all of them."""

    def __init__(self, terms):
        self._terms = terms

    def __getitem__(self, key):
        Mk = None
        for coef, u, g in self._terms[key]:
            t = (coef * u)[:, None] * g[None, :]
            if Mk is None:
                Mk = t
            else:
                Mk += t
        return Mk

    def __iter__(self):
        return iter(self._terms)

    def __len__(self):
        return len(self._terms)


class ImplicitSystem:
    """F(R) and its exact Jacobian for one patch, material, pin set and constraint
    method ('row', 'symmetric' or 'celniker'; see timestep/newton.py).  J is written
    into `structure` (a BlockStructure over `offsets`); `J` is its matrix, `symmetric`
    whether J is symmetric (and PETSc is told so)."""

    def __init__(self, grid, model, pins, method, wind=None, layout="aij"):
        if model.width > grid.width:
            raise ValueError("the grid's stencil width is smaller than the model's")
        self.grid = grid
        self.model = model
        self.pins = pins
        self.method = method
        self.owned = grid.patch.owned
        ops = model.ops
        # the stencils J's blocks are made of: the differences and the tangents
        self.stencils = dict(ops.D, t1=ops.tangents[1], t2=ops.tangents[2])
        self.offsets = self._reachable_offsets()
        PETSc = grid.PETSc
        # J's layout: 'aij', or 'baij' (block size 3: its MatMult reads 9 column indices
        # per node instead of 81, 1.25x faster at 1M nodes, runs/benchmarks/baij_matmult.py;
        # for a caller whose preconditioner takes it: Implicit.block_layout)
        self.structure = BlockStructure(PETSc, grid, self.offsets, pins, layout=layout)
        self.layout = self.structure.layout
        self.slot = {o: s for s, o in enumerate(self.structure.offsets)}
        self.k_slots = [self.slot[o] for o in model.offsets]         # K's slots among J's
        self.J = self.structure.A
        self.symmetric = (not model.use_xi) and wind is None and ((not pins) or method == "symmetric")
        if self.symmetric:
            self.J.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            self.J.setOption(PETSc.Mat.Option.SYMMETRY_ETERNAL, True)
        self.pinned = pins.owned_mask.reshape(-1)
        # the same as indices (a few entries): a boolean mask would scan every owned row
        self.pin_nodes = np.flatnonzero(self.pinned) if self.pins else np.zeros(0, int)
        self._vals = None
        self._last = None               # (Rg, c, project_stress) of the values in _vals
        # the wind (model.forces.Wind), implicit: f(R) = c_w ((w - (R - R_t)/dt) . n(R)) n(R),
        # with (R_t owned, dt) of the step in wind_step; it makes J non-symmetric
        self.wind = wind
        self.wind_step = None
        # the trust path's positive part (a BlockStructure, set by timestep/potential.py):
        # assemble() writes it too, from the same values (_restress)
        self.positive = None
        # what the Jacobian's code sees: the patch (residual, jacobian_values), or during
        # assemble() one band of owned rows with its halo (_bands)
        self._whole = self._view = _View(model, self.stencils, self.owned, pins.ghost_mask,
                                         slice(0, grid.patch.owned_shape[0]), 0, grid.patch.ghost_shape[0])
        # halo rows of a band: the rows beyond it that its rows' values read, through the
        # differences, the metric and the Mk products (membrane, constant beta: 1; xi's
        # second differences and normals of the band's neighbour rows: 2)
        self.halo = 2 if model.use_xi else 1
        self._band_bufs = None

    def _reachable_offsets(self):
        """The column offsets (dm, dn) a row of J reaches: op - oa over the (A, B) stencil
        pairs of K's terms and the (A, dw) pairs of the derivative terms.  The membrane
        reaches 7 of the 3x3 box (never (1,1) and (-1,-1)), constant beta 13 of the 5x5
        box, xi (whose dn/dR adds the tangent stencils) 15."""
        pairs = [(a, b) for _, _, a, b in self.model.terms]
        if self.model.use_xi:
            pairs += [(a, t) for _, _, a, _ in BETA_TERMS for t in ("t1", "t2")]
        st = self.stencils
        return reach([(st[a], st[b]) for a, b in pairs])

    # ---- the residual ----------------------------------------------------
    def _applied(self, Rg):
        """The vector K(R) multiplies: R, or R~ (pinned entries 0) for 'celniker'."""
        if self.method == "celniker" and self.pins:
            return np.where(self._view.ghost[..., None], 0.0, Rg)
        return Rg

    def _differences(self, Rg, of_r=False):
        """(dX, dR): the differences (Operators.differences) of X = _applied(Rg) and of
        R itself; dR is dX where X is R, else computed only if of_r (else None)."""
        m = self._view.model
        Xg = self._applied(Rg)
        dX = m.ops.differences(Xg, second=m.bending)
        if Xg is Rg:
            return dX, dX
        return dX, (m.ops.differences(Rg, second=m.bending) if of_r else None)

    def elastic_force(self, Rg, energy=None, out=None):
        """K(R) X for the owned nodes (n_own, 3), X = _applied(R), term by term (the
        membrane: its closed form one coordinate plane at a time, _membrane_force).
        energy: a one-element list, to which the elastic energy of the owned nodes
        (ElasticModel.energy) is added: the membrane's from the bands' own metric, with
        bending ElasticModel.energy's separate pass.  out: an (n_own, 3) array to write
        it into (a Vec's own array: no copy into the Vec afterwards)."""
        m = self.model
        if not m.bending:
            return self._membrane_force(Rg, energy, out=out)
        if energy is not None:
            energy[0] += m.energy(Rg, self.owned)
        dX, dR = self._differences(Rg)
        D = m.ops.D
        if out is None:
            e = np.zeros(self.grid.patch.owned_shape + (3,))
        else:
            e = out.reshape(self.grid.patch.owned_shape + (3,))
            e.fill(0.0)
        for w, mult, a, b in m.term_weights(Rg, dR):
            P = (mult * w)[..., None] * dX[b]
            for (oa, ca) in D[a]:
                e += ca * window(P, -oa[0], -oa[1], self.owned)
        return e.reshape(-1, 3)

    # rows of the patch per band of _membrane_force: its 14 band planes (34 x 1025 nodes:
    # 280 kB each) stay in cache, where whole-patch planes went through memory at every
    # numpy pass (2x faster at 1M nodes; runs/benchmarks/README.md section 5; 32 rows
    # measured a little faster than 16 and 64 once the passes were fused, section 5.4)
    BAND = 32

    def _metric_weights(self):
        """(W, C), each (3, n, m) over the ghosted patch, such that W S - C is what the
        membrane force needs from S = (sum_k (d1 x_k)^2, sum_k d1 x_k d2 x_k,
        sum_k (d2 x_k)^2), the raw differences d1 x = x(+e1) - x and d2 x = x(+e2) - x
        of R: alpha_ij = eta_ij (G_ij - G0_ij) where defined, 0 elsewhere (G = S over
        h_i h_j), and, without the stress projection, alpha_ij / (h_i h_j) directly, the
        coefficients of the raw differences in K X = D1+^T p + D2+^T q.  Kept per
        model and projection setting (two (3, n, m) arrays)."""
        m = self.model
        key = (id(m), bool(m.project_stress))
        cached = self.__dict__.get("_weights")
        if cached is not None and cached[0] == key:
            return cached[1]
        ops = m.ops
        hh = (ops.h1 * ops.h1, ops.h1 * ops.h2, ops.h2 * ops.h2)
        W = np.empty((3,) + m.G0.shape[1:])
        C = np.empty_like(W)
        for k, (mask, s) in enumerate(zip(ops.metric_masks, hh)):
            e = float(m.eta[k, 0, 0])
            f = 1.0 if m.project_stress else s
            np.multiply(mask, e / (s * f), out=W[k])
            np.multiply(m.G0[k], e / f, out=C[k])
        self._weights = (key, (W, C))
        return W, C

    def _membrane_force(self, Rg, energy=None, force=True, out=None):
        """The membrane's K(R) X = D1+^T p + D2+^T q with p = a11 D1+ x + a12 D2+ x and
        q = a12 D1+ x + a22 D2+ x (ALPHA_TERMS; a = alpha of R, 0 where undefined), one
        band of BAND owned rows at a time, and in it one coordinate plane x of X at a
        time.  On the band's rows and the row before it (q at r - e2) it sums the raw
        differences' products S of R (the rows after: D2+), turns them into
        b_ij = alpha_ij / (h_i h_j) with two precomputed weights (_metric_weights: the
        masks, eta, G0 and the spacings folded in), and applies b to the raw
        differences of X, so that no pass scales by a spacing; where X is R (no
        'celniker' pins) the differences of R are kept from the metric's pass.  The
        same K X as alpha's metric and the D_i+ stencils, to roundoff.  No (n, m, 3) or
        whole-patch temporaries (the residual is evaluated twice per Newton iteration).
        energy (a one-element list): the owned nodes' membrane energy added to it, from
        the band's b while it is in cache: b_ij = eta_ij (G_ij - G0_ij) / (h_i h_j), so
        1/4 eta (G - G0)^2 = 1/4 (h_i h_j)^2 b^2 / eta (ElasticModel.energy to
        roundoff; the step's potential without a pass of its own).  force=False: only
        that energy (the passes that apply b skipped; returns None).  out: the (n_own, 3)
        array to write the force into."""
        m = self.model
        ops = m.ops
        W, C = self._metric_weights()
        sw = self.stretch_weights if (force and not m.project_stress) else None
        tops = [] if sw is not None else None
        if energy is not None and m.project_stress:
            energy[0] += m.energy(Rg, self.owned)       # (b is the projected stress there)
            energy = None
        if energy is not None:
            hh = (ops.h1 * ops.h1, ops.h1 * ops.h2, ops.h2 * ops.h2)
            ecoef = [(k, 0.25 * mult * s * s / float(m.eta[k, 0, 0]))
                     for k, (mult, s) in enumerate(zip((1.0, 2.0, 1.0), hh)) if float(m.eta[k, 0, 0]) != 0.0]
            etotal = 0.0
        if m.project_stress:
            scale = (1.0 / (ops.h1 * ops.h1), 1.0 / (ops.h1 * ops.h2), 1.0 / (ops.h2 * ops.h2))
        Xg = self._applied(Rg)
        same = Xg is Rg
        rows, cols = self.owned
        ny, nx = Rg.shape[:2]
        if not force:
            e = None
        elif out is None:
            e = np.empty(self.grid.patch.owned_shape + (3,))
        else:
            e = out.reshape(self.grid.patch.owned_shape + (3,))
        band = self.BAND
        nb_max = min(band + 2, ny)
        bufs = self.__dict__.get("_force_bufs")
        if bufs is None or bufs.shape != (14, nb_max, nx):
            bufs = self._force_bufs = np.empty((14, nb_max, nx))
        for r0 in range(rows.start, rows.stop, band):
            r1 = min(r0 + band, rows.stop)
            a0, b1 = max(r0 - 1, 0), min(r1 + 1, ny)    # the band's rows, with r0 - 1 and r1
            nb = b1 - a0
            S = bufs[0:3, :nb]
            D1, D2 = bufs[3:6, :nb], bufs[6:9, :nb]     # raw differences of R, per coordinate
            t = bufs[9, :nb]
            for k in range(3):
                X = Rg[a0:b1, :, k]
                d1, d2 = D1[k], D2[k]
                np.subtract(X[:, 1:], X[:, :-1], out=d1[:, :-1])
                d1[:, -1] = 0.0                         # no +1 neighbour in the band: alpha is
                np.subtract(X[1:], X[:-1], out=d2[:-1])
                d2[-1] = 0.0                            # 0 there, the difference must be finite
                if k == 0:
                    np.multiply(d1, d1, out=S[0])
                    np.multiply(d1, d2, out=S[1])
                    np.multiply(d2, d2, out=S[2])
                else:
                    S[0] += np.multiply(d1, d1, out=t)
                    S[1] += np.multiply(d1, d2, out=t)
                    S[2] += np.multiply(d2, d2, out=t)
            blk = (slice(r0 - a0, r1 - a0), cols)        # the band's owned nodes
            if tops is not None:
                # the band's largest G_dd w_d (edge stretch squared) over its owned nodes,
                # from S_dd = h_d^2 G_dd unmasked (the weights hold the masks and 1/h_d^2):
                # the step check's stretch without a pass of its own (track_stretch); a NaN
                # propagates
                wb = (slice(r0, r1), cols)
                for k, w in ((0, sw[0]), (2, sw[1])):
                    v = np.multiply(S[k][blk], w[wb], out=bufs[12, :r1 - r0, :cols.stop - cols.start])
                    tops.append(float(v.max(initial=0.0)))
            S *= W[:, a0:b1]                            # b (or alpha) = W S - C
            S -= C[:, a0:b1]
            if m.project_stress:
                S[:] = positive_stress(S)
                for Sk, s in zip(S, scale):
                    Sk *= s
            b11, b12, b22 = S
            if energy is not None:
                for k, f in ecoef:
                    v = S[k][blk]
                    etotal += f * float(np.einsum("ij,ij->", v, v))
            if not force:
                continue
            p, q = bufs[10, :nb], bufs[11, :nb]
            ek, fq = bufs[12, :nb], bufs[13, :nb]
            ek, fq = ek[blk], fq[blk]
            for k in range(3):
                if same:
                    d1, d2 = D1[k], D2[k]
                else:
                    x = Xg[a0:b1, :, k]
                    d1, d2 = D1[0], D2[0]               # R's are no longer needed
                    np.subtract(x[:, 1:], x[:, :-1], out=d1[:, :-1])
                    d1[:, -1] = 0.0
                    np.subtract(x[1:], x[:-1], out=d2[:-1])
                    d2[-1] = 0.0
                np.multiply(b11, d1, out=p)
                p += np.multiply(b12, d2, out=t)
                np.multiply(b12, d1, out=q)
                q += np.multiply(b22, d2, out=t)
                # row r reads p at r and r - e1, q at r and r - e2
                np.subtract(window(p, -1, 0, blk), p[blk], out=ek)
                np.subtract(window(q, 0, -1, blk), q[blk], out=fq)
                np.add(ek, fq, out=e[r0 - rows.start:r1 - rows.start, :, k])
        if energy is not None:
            energy[0] += etotal
        if tops is not None:
            self.last_stretch = float(np.sqrt(max(tops, default=0.0))) if not any(map(math.isnan, tops)) \
                else math.nan
        return e.reshape(-1, 3) if force else None

    # the step check's stretch from the residual's bands (track_stretch): the weights
    # (w1 / h1^2, w2 / h2^2) over the patch, and the largest edge stretch over this rank's
    # owned nodes of the state of the last residual() call (None: not computed there)
    stretch_weights = None
    last_stretch = None

    def track_stretch(self, weights):
        """Have each residual() of the membrane take the largest edge stretch of its state
        (last_stretch) from its own bands: weights = ElasticModel.stretch_weights."""
        ops = self.model.ops
        w1, w2 = weights
        self.stretch_weights = (w1 / (ops.h1 * ops.h1), w2 / (ops.h2 * ops.h2))

    def residual(self, Rg, c, G, Rt, energy=None, out=None):
        """F(R) for the owned nodes (n_own, 3) from the ghosted iterate Rg, with the
        step's c, G_t and R_t (owned (n_own, 3)).  energy (a one-element list): the owned
        nodes' part of the step's potential Phi(R) = E(R) + c/2 |R - G/c|^2 (pinned
        rows: c/2 |R - R_t|^2; docs/implicit.md) added to it, in the same passes; the
        residual is the same either way.  out: the (n_own, 3) array to write F into (and
        return)."""
        self.last_stretch = None
        r = self.elastic_force(Rg, energy, out)    # (K X + c R) - G, in place
        self._add_inertia(r, Rg, c, G, energy, Rt)
        if self.wind is not None:
            Rt_w, dt = self.wind_step
            n = self.model.ops.normal(Rg)[self.owned].reshape(-1, 3)
            r -= self.wind.force(n, (Rg[self.owned].reshape(-1, 3) - Rt_w) / dt)
        if self.pins:
            p = self.pin_nodes              # (the pinned rows read from Rg's owned block, no copy of it)
            iy, ix = np.divmod(p, self.grid.patch.owned_shape[1])
            r[p] = c * (Rg[self.owned][iy, ix] - Rt[p])
        return r

    def potential(self, Rg, c, G, Rt):
        """The owned nodes' part of the step's potential (residual's energy) without the
        residual: the same sums in the same order, so the same number as residual's energy
        (bitwise), which the trust path compares it with."""
        acc = [0.0]
        m = self.model
        if m.bending:
            acc[0] += m.energy(Rg, self.owned)
        else:
            self._membrane_force(Rg, acc, force=False)
        self._add_inertia(None, Rg, c, G, acc, Rt)
        return acc[0]

    # owned nodes per chunk of _add_inertia (its (chunk, 3) buffer stays in cache)
    CHUNK = 8192

    def _add_inertia(self, r, Rg, c, G, energy=None, Rt=None):
        """r += c R; r -= G over the owned nodes, grid rows at a time from Rg's owned
        block (no copy of the owned positions; the same operations as r += c * R, r -= G
        on the whole: bitwise the same).  energy (a one-element list): c/2 |R - G/c|^2 =
        |c R - G|^2 / (2c) over the free owned nodes and c/2 |R - R_t|^2 over the
        pinned ones added to it, the free part from the chunk while it is in cache, and
        r += (c R - G) then (one pass fewer; r the same to roundoff, not bitwise).
        r None: only the energy (potential)."""
        ny, nx = self.grid.patch.owned_shape
        Ro = Rg[self.owned]
        r3, G3 = (r.reshape(ny, nx, 3) if r is not None else None), G.reshape(ny, nx, 3)
        rows = max(1, self.CHUNK // max(nx, 1))
        buf = self.__dict__.get("_inertia_buf")
        if buf is None or buf.shape != (rows, nx, 3):
            buf = self._inertia_buf = np.empty((rows, nx, 3))
        if energy is not None:
            total = 0.0
            pins = self.pin_nodes
        for j in range(0, ny, rows):
            sl = slice(j, min(j + rows, ny))
            b = buf[:sl.stop - sl.start]
            np.multiply(Ro[sl], c, out=b)
            if energy is None:
                r3[sl] += b
                r3[sl] -= G3[sl]
            else:
                b -= G3[sl]                         # c R - G (r += (c R - G): the same to roundoff)
                if r is not None:
                    r3[sl] += b
                lo, hi = np.searchsorted(pins, (sl.start * nx, sl.stop * nx))
                if hi > lo:
                    b.reshape(-1, 3)[pins[lo:hi] - sl.start * nx] = 0.0
                v = b.reshape(-1)
                total += float(np.dot(v, v))
        if energy is not None:
            energy[0] += total / (2.0 * c)
            if pins.size:
                d = Ro[pins // nx, pins % nx] - Rt[pins]
                energy[0] += 0.5 * c * float(np.einsum("ij,ij->", d, d))

    # ---- the Jacobian ----------------------------------------------------
    def _derivative_blocks(self, Rg, dR, dX):
        """The d w_t / dR part of J as {(A-stencil name, dw-stencil key): Mk}, meaning
        block (k + oa, k + op) += ca * cp * Mk[k] for (oa, ca) in A and (op, cp) in the
        dw stencil (cp a number, or per node for the tangent stencils 't1', 't2'); Mk
        is the sum over the terms t of m_t weight_t u_k (x) g_k, u = B_t X.  Arrays are
        component-major: vectors (3, gny, gnx), Mk (3, 3, gny, gnx)."""
        m = self._view.model
        ops = m.ops
        terms = {}                  # key -> [(coef, u, g)], summed only when asked for

        def cm(a):
            return np.ascontiguousarray(np.moveaxis(a, -1, 0))

        def add(key, coef, u, g):
            terms.setdefault(key, []).append((coef, u, g))

        r1 = {d: cm(dR[d]) for d in ("1", "2")}
        x1 = r1 if dX is dR else {d: cm(dX[d]) for d in ("1", "2")}
        eta = m.eta[:, 0, 0]
        # alpha_k = eta_k (D_i r . D_j r - G0_k), (i, j) = METRIC[k]:
        # dalpha_k = eta_k (D_i^T D_j r + D_j^T D_i r)
        for k, mult, a, b in ALPHA_TERMS:
            i, j = METRIC[k]
            coef = mult * eta[k] * ops.metric_masks[k]
            if i == j:
                add((a, i), 2.0 * coef, x1[b], r1[i])
            else:
                for d, other in ((i, j), (j, i)) if a == i else ((j, i), (i, j)):
                    add((a, d), coef, x1[b], r1[other])     # the dw stencil D_a first
        if m.use_xi:
            xi = m.xi[:, 0, 0]
            n, inv, t1, t2 = ops.normal_frame(Rg)
            ncm = cm(n)
            for k, mult, a, b in BETA_TERMS:
                v = dR[b]                                   # B_k = n . D_b r (true r)
                wv = (v - n * np.einsum("...k,...k->...", n, v)[..., None]) * inv[..., None]
                coef = mult * xi[k] * ops.curvature_masks[k]
                u = cm(dX[b])
                add((a, b), coef, u, ncm)                          # n . D_b dr
                add((a, "t1"), coef, u, cm(np.cross(t2, wv)))     # (D_b r) . dn, dn from dt1
                add((a, "t2"), coef, u, cm(np.cross(wv, t1)))     # ... and from dt2
        return _Blocks(terms)

    def jacobian_values(self, Rg, c, pin_scale=None, diagonal=None):
        """The block values vals[slot, a, b, j, i] of J at the ghosted iterate Rg with
        the step's c (a buffer reused by the next call), over the whole patch.
        Component-major, so that every product and sum runs over contiguous node arrays
        (3x faster than (..., 3, 3) layouts).  The pinned rows are pin_scale I (default
        c I: the residual's c (R_i - R_t,i); the TS integrator's pinned rows are
        R_i - R_pin,i).  `diagonal` (owned (n, 3, 3), optional) is added to each node's
        own block (the TS integrator's obstacle force).  (assemble() computes the same
        values one band of rows at a time, without this full-size buffer.)"""
        st = self.structure
        m = self.model
        if self._vals is None:
            self._vals = np.empty(st.vshape)
            self._tmp = np.empty(st.vshape[1:])
            self._kvals = np.empty((len(m.offsets),) + st.vshape[3:])
        last, self._last = self._last, (Rg, c, m.project_stress)
        if last is not None and last[0] is Rg and last[1] == c and last[2] != m.project_stress:
            return self._restressed(Rg, c)
        return self._values(Rg, c, pin_scale, diagonal, self._vals, self._tmp, self._kvals)

    def _values(self, Rg, c, pin_scale, diagonal, vals, tmp, kvals):
        """The block values over the current view's owned rows (the patch, or a band:
        then Rg is the band's rows with their halo) into vals; tmp, kvals: scratch of
        the view's (3, 3, rows, columns) and K's (len(model.offsets), rows, columns)."""
        v = self._view
        st = self.structure
        m = v.model
        owned, rows = v.owned, v.rows
        dX, dR = self._differences(Rg, of_r=True)
        # K(R) (x) I3 (ElasticModel.stencil_slots: K's coefficients come from R) + c I
        K = m.stencil_slots(Rg, owned, out=kvals)
        K[m.slot[(0, 0)]] += c
        vals.fill(0.0)
        for a in range(3):
            vals[self.k_slots, a, a] = K
        # the d w/dR blocks: A^T diag(Mk) (dw stencil), per node a 3x3 block
        for (a_name, key), Mk in self._derivative_blocks(Rg, dR, dX).items():
            add_product(vals, self.slot, Mk, v.stencils[a_name], v.stencils[key], owned, lead=2, tmp=tmp)
            del Mk
        if self.wind is not None:
            self._wind_blocks(Rg, vals, tmp)
        if diagonal is not None:
            ny, nx = self.grid.patch.owned_shape
            d = np.asarray(diagonal).reshape(ny, nx, 3, 3)[rows]
            vals[st.center] += np.moveaxis(d, (2, 3), (0, 1))
        if self.pins:
            rp = st.rowpin[rows]
            vals[:, :, :, rp] = 0.0
            vals[st.center][:, :, rp] = ((c if pin_scale is None else pin_scale) * np.eye(3))[:, :, None]
            if self.method in ("symmetric", "celniker"):
                for k in range(len(st.offsets)):
                    vals[k][:, :, st.colpin[k][rows] & ~rp] = 0.0
        return vals

    # owned nodes per band of assemble() (whole rows: at 1025 columns 31 rows, a 16 MB
    # value buffer for the membrane's 7 slots, against 529 MB for the whole patch)
    BAND_NODES = 1 << 15

    def _bands(self):
        """The views of assemble()'s bands: (view, first owned node), BAND_NODES owned
        nodes (whole rows, at least one) each, with `halo` rows on each side (fewer at
        the patch's edges); the model and its operators sliced to those rows
        (_band_model).  One band over the whole patch is the patch itself."""
        js, is_ = self.owned
        gny = self.grid.patch.ghost_shape[0]
        nxo = is_.stop - is_.start
        nb = max(1, self.BAND_NODES // max(nxo, 1))
        H = self.halo
        for r0 in range(js.start, js.stop, nb):
            r1 = min(r0 + nb, js.stop)
            a0, b1 = max(r0 - H, 0), min(r1 + H, gny)
            q0 = (r0 - js.start) * nxo
            if a0 == 0 and b1 == gny and r0 == js.start and r1 == js.stop:
                yield self._whole, q0
                continue
            m = self._band_model(a0, b1)
            ops = m.ops
            st = dict(ops.D, t1=ops.tangents[1], t2=ops.tangents[2])
            yield _View(m, st, (slice(r0 - a0, r1 - a0), is_), self.pins.ghost_mask[a0:b1],
                        slice(r0 - js.start, r1 - js.start), a0, b1), q0

    def _band_model(self, a0, b1):
        """The model (and its Operators) on the patch's rows a0:b1: shallow copies with
        every per-node array sliced to those rows (views), the metric cache empty."""
        m = self.model
        rows = slice(a0, b1)
        ops = copy.copy(m.ops)
        ops.defined = {k: x[rows] for k, x in m.ops.defined.items()}
        ops.metric_masks = tuple(x[rows] for x in m.ops.metric_masks)
        ops.curvature_masks = tuple(x[rows] for x in m.ops.curvature_masks)
        ops.tangents = {d: [(o, x[rows]) for o, x in st] for d, st in m.ops.tangents.items()}
        mv = copy.copy(m)
        mv.ops = ops
        mv.G0 = m.G0[:, rows]
        if m.B0 is not None:
            mv.B0 = m.B0[:, rows]
        mv._metric_cache = None
        return mv

    def _band_buffers(self, rows, nxo):
        """(vals, tmp, kvals) for a band of `rows` owned rows, in flat buffers sized for
        the largest band and reused from band to band and call to call."""
        st = self.structure
        nk = len(self.model.offsets)
        nb = max(1, self.BAND_NODES // max(nxo, 1))
        if self._band_bufs is None or self._band_bufs[0] != nb:
            n = nb * nxo
            self._band_bufs = (nb, np.empty(len(st.offsets) * 9 * n), np.empty(9 * n), np.empty(nk * n))
        _, fv, ft, fk = self._band_bufs
        n = rows * nxo
        return (fv[:len(st.offsets) * 9 * n].reshape(len(st.offsets), 3, 3, rows, nxo),
                ft[:9 * n].reshape(3, 3, rows, nxo), fk[:nk * n].reshape(nk, rows, nxo))

    def _restress(self, Rg, c, vals, kvals):
        """The current view's values vals, computed with K's coefficients kvals, made
        the model's with project_stress flipped (the trust path's positive part from
        its Hessian's values): K (x) I3 changed in place by the change of K, the pins'
        rows and columns left as they are (_restressed, on the view)."""
        v, st = self._view, self.structure
        m = v.model
        flag = m.project_stress
        m.project_stress = not flag
        try:
            Knew = m.stencil_slots(Rg, v.owned)
        finally:
            m.project_stress = flag
        Knew[m.slot[(0, 0)]] += c
        dK = np.subtract(Knew, kvals, out=Knew)
        if self.pins:
            dK[:, st.rowpin[v.rows]] = 0.0
            if self.method in ("symmetric", "celniker"):
                for j, k in enumerate(self.k_slots):
                    dK[j][st.colpin[k][v.rows]] = 0.0
        for a in range(3):
            vals[self.k_slots, a, a] += dK

    def _restressed(self, Rg, c):
        """The values at the same Rg and c as the last call, with the model's
        project_stress flipped (the potential path's Hessian, then its positive part):
        only K (x) I3 depends on it (alpha, projected or not; the d w/dR blocks use eta
        and the differences), so the last values are corrected in place by the change
        of K on the diagonal blocks, with the pins' rows and columns left as they are.
        (A sum in another order than a fresh evaluation: equal to roundoff.)"""
        st, m = self.structure, self.model
        Knew = m.stencil_slots(Rg, self.owned)
        Knew[m.slot[(0, 0)]] += c
        dK = np.subtract(Knew, self._kvals, out=Knew)
        if self.pins:
            dK[:, st.rowpin] = 0.0
            if self.method in ("symmetric", "celniker"):
                for j, k in enumerate(self.k_slots):
                    dK[j][st.colpin[k]] = 0.0
        for a in range(3):
            self._vals[self.k_slots, a, a] += dK
        self._kvals += dK                          # K of the values now held
        return self._vals

    def _wind_blocks(self, Rg, vals, tmp):
        """-df/dR of the wind into vals: the velocity's -c_w/dt n n^T on the diagonal
        and the normal's dependence through the tangent stencils (Wind.jacobian_blocks)."""
        v = self._view
        ops = v.model.ops
        Rt_w, dt = self.wind_step
        n, inv, t1, t2 = ops.normal_frame(Rg)
        Rt_g = np.zeros_like(Rg)
        Rt_g[v.owned] = Rt_w.reshape(self.grid.patch.owned_shape + (3,))[v.rows]
        vel = (Rg - Rt_g) / dt                     # used on the owned block only
        M0, M1, M2 = self.wind.jacobian_blocks(n, inv, t1, t2, vel, dt)
        cm = lambda M: -np.ascontiguousarray(np.moveaxis(M, (-2, -1), (0, 1)))   # noqa: E731
        ident = [((0, 0), 1.0)]
        add_product(vals, self.slot, cm(M0), ident, ident, v.owned, lead=2, tmp=tmp)
        add_product(vals, self.slot, cm(M1), ident, ops.tangents[1], v.owned, lead=2, tmp=tmp)
        add_product(vals, self.slot, cm(M2), ident, ops.tangents[2], v.owned, lead=2, tmp=tmp)

    def assemble(self, Rg, c, pin_scale=None, diagonal=None):
        """Write J at Rg (step coefficient c; pinned rows pin_scale I, default c I;
        `diagonal` added to the nodes' own blocks) into `structure` (and so into `J`),
        and, if `positive` is set, the values with the model's project_stress flipped
        into it.  One band of owned rows at a time (_bands): each band's values are
        computed into a band-sized buffer and written into the matrices' value arrays,
        the same operations on the same numbers as jacobian_values over the patch
        (bitwise the same J: tests/mpi/test_jacobian_bands.py).  Where the structure
        cannot be written by rows (BlockStructure.banded), through jacobian_values."""
        st, P = self.structure, self.positive
        if not (st.banded and (P is None or P.banded)):
            st.write(self.jacobian_values(Rg, c, pin_scale, diagonal))
            if P is not None:
                m = self.model
                flag = m.project_stress
                m.project_stress = not flag
                try:
                    P.write(self.jacobian_values(Rg, c, pin_scale, diagonal))
                finally:
                    m.project_stress = flag
            return
        self._last = None                          # _vals do not hold these values
        self.model._metric_cache = None            # as metric(Rg) would leave it
        nxo = self.grid.patch.owned_shape[1]
        try:
            for view, q0 in self._bands():
                self._view = view
                rows = view.rows.stop - view.rows.start
                vals, tmp, kvals = self._band_buffers(rows, nxo)
                Rb = Rg[view.a0:view.b1]
                self._values(Rb, c, pin_scale, diagonal, vals, tmp, kvals)
                st.write_rows(vals, q0)
                if P is not None:
                    self._restress(Rb, c, vals, kvals)
                    P.write_rows(vals, q0)
        finally:
            self._view = self._whole
        st.A.assemble()
        if P is not None:
            P.A.assemble()


class BlockDiagonal:
    """A block-diagonal 3x3 AIJ matrix on J's rows whose values are written in place:
    the barrier's per-node Hessian blocks (add_to: added to J with MatAXPY on a subset
    of J's pattern), and the trust path's positive part where its PC reads only the
    diagonal blocks (BlockDiagonal.of, made only where J's structure is `banded`: written
    with J band by band, write_rows, from the values' diagonal slot `center`)."""

    banded = True

    def __init__(self, PETSc, J, center=None):
        lo, hi = J.getOwnershipRange()
        self.n = n = (hi - lo) // 3
        self.center = center
        IT = PETSc.IntType
        self.PETSc = PETSc
        self.indptr = np.arange(0, 9 * n + 1, 3, dtype=IT)
        rows = np.arange(3 * n)
        self.indices = (lo + 3 * (rows // 3)[:, None] + np.arange(3)[None, :]).reshape(-1).astype(IT)
        self.values = np.zeros(9 * n)
        size = J.getSizes()
        if J.getComm().getSize() > 1:
            local = (self.indptr, (self.indices - lo).astype(IT), self.values)
            empty = (np.zeros(3 * n + 1, IT), np.zeros(0, IT), np.zeros(0))
            csr = (local, empty)
        else:
            csr = (self.indptr, self.indices, self.values)
        self.M = self.A = PETSc.Mat().createAIJWithArrays(size, csr, bsize=3, comm=J.getComm())
        held = self.M.getAttr("__csr__")
        self.values = held[0][2] if J.getComm().getSize() > 1 else held[2]
        self.M.assemble()

    @classmethod
    def of(cls, PETSc, J, center):
        """The matrix of J's diagonal blocks (vals[center]) if PETSc reads values written
        into its arrays (checked: a probe with the blocks 1, 2, 3 on the diagonal), else
        None (on every rank alike)."""
        B = cls(PETSc, J, center)
        v = B.values.reshape(-1, 3, 3)
        v[:] = 0.0
        for a in range(3):
            v[:, a, a] = a + 1.0
        B.A.assemble()
        d = B.A.getDiagonal()
        ok = bool(np.array_equal(d.getArray(readonly=True), np.tile([1.0, 2.0, 3.0], B.n)))
        d.destroy()
        B.values[:] = 0.0
        B.A.assemble()
        if not J.getComm().tompi4py().allreduce(ok, op=_mpi_land()):
            B.A.destroy()
            return None
        return B

    def twin(self):
        """A BlockDiagonal on the same rows with values of its own (zero), its matrix on
        this one's row pointers and column indices (PETSc reads them in place and never
        writes them): 9 values per node, no index arrays or set-up temporaries of its own."""
        tw = copy.copy(self)
        held = self.M.getAttr("__csr__")
        values = np.zeros(9 * self.n)
        if self.M.getComm().getSize() > 1:
            (ip, ix, _), empty = held
            csr = ((ip, ix, values), empty)
        else:
            ip, ix, _ = held
            csr = (ip, ix, values)
        tw.M = tw.A = self.PETSc.Mat().createAIJWithArrays(self.M.getSizes(), csr, bsize=3,
                                                           comm=self.M.getComm())
        got = tw.M.getAttr("__csr__")
        tw.values = got[0][2] if self.M.getComm().getSize() > 1 else got[2]
        tw.M.assemble()
        return tw

    def add_to(self, J, blocks):
        """J += diag(blocks), blocks (n, 3, 3) for the owned nodes."""
        self.values[:] = np.asarray(blocks, float).reshape(-1)
        self.M.assemble()
        J.axpy(1.0, self.M, structure=self.PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN)

    def add_diagonal(self, D):
        """Add D (n, 3, 3) to the blocks in place, and assemble."""
        v = self.values.reshape(self.n, 3, 3)
        v += D
        self.A.assemble()

    def write_rows(self, vals, q0):
        """The diagonal blocks of vals (nslots, 3, 3, rows, columns) of the owned nodes
        q0, q0 + 1, ...; the caller assembles (as BlockStructure.write_rows)."""
        D = vals[self.center]
        k = int(np.prod(D.shape[2:]))
        out = self.values.reshape(self.n, 3, 3)[q0:q0 + k]
        out[:] = np.moveaxis(D.reshape(3, 3, k), 2, 0)


class _View:
    """The rows of the patch the Jacobian's code works on: the model and the stencils
    there, the owned block (the rows J's values are for) within them, the pins' ghost
    mask, those rows among the owned rows (`rows`) and the patch rows a0:b1 held."""
    __slots__ = ("model", "stencils", "owned", "ghost", "rows", "a0", "b1")

    def __init__(self, model, stencils, owned, ghost, rows, a0, b1):
        self.model, self.stencils, self.owned, self.ghost = model, stencils, owned, ghost
        self.rows, self.a0, self.b1 = rows, a0, b1
