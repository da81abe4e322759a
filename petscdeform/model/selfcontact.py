"""Self-collision: IPC's barrier between the surface's own points, triangles and
edges, in the implicit step's potential (docs/selfcontact.md).

The surface.  Each grid quad (m, n), (m+1, n), (m+1, n+1), (m, n+1) is split along
its diagonal (m, n)-(m+1, n+1) into the triangles T0 = (m, n), (m+1, n), (m+1, n+1)
and T1 = (m, n), (m+1, n+1), (m, n+1) (export.py's and the writer's split); the
edges are the grid edges along a1 and a2, that diagonal and the quad's other
diagonal (m+1, n)-(m, n+1) (not an edge of the triangles, but a quad folded along it
would otherwise let a neighbour pass through its other half); the points are the
nodes.  Periodic directions wrap (welded seams, the torus).  A sphere's collapsed
pole rows keep their triangles and edges (degenerate at rest, but the pole's nodes
may separate); the pole's coincident nodes count as one node for rule 1.

The barrier.  For each pair (point, triangle) and (edge, edge) with squared distance
d2 below dhat2 = d^2 (d = -self_collision_distance):

    E = kappa2 b(d2),   b(d2) = -(d2 - dhat2)^2 ln(d2 / dhat2)      (proximity.barrier)

times IPC's mollifier for edge pairs (it vanishes for parallel edges, eps_x =
1e-3 |e_a|^2 |e_b|^2 at rest), with the exact gradient and the per-pair 12 x 12
Hessian (proximity.pair_barrier), exact or projected onto the PSD cone (self.project:
the implicit step projects it while far from the minimum) for the operator, projected
for the preconditioner.  kappa2 follows the
node-obstacle barrier's rule (contact.auto_stiffness, proximity.squared_stiffness):
at mid-gap d/2 a pair's force balances a node's weight or the inertia that stops
it within d.

What counts (the exclusion rule, docs/selfcontact.md): a pair is left out if
  1. it shares a node (the pole's coincident nodes are one node);
  2. it is a grid neighbour (some node of one primitive within w = ceil(d/h_min) + 1
     grid rings of some node of the other, counted across periodic directions, an open
     seam and a sphere's poles) AND closer than d in the rest shape: such pairs are
     close by construction, not in contact.  They never get the barrier, but they are
     in the continuous collision check (they may not cross), except the pairs that
     touch at rest (the two diagonals of one quad cross at its centre), which are left
     out entirely, and:
  3. across an open seam (the duplicated column M-1 and column 0 start coincident):
     the pairs of rule 2 whose nearest grid path crosses the seam are left out
     entirely until they have been d apart at the start of a step; from then on they
     count like any other pair (they are free to separate, but not to pass through
     each other once apart).
Any other pair closer than d in the start state is an input error (the barrier would
be infinite or the surface already intersects itself there).

Parallel.  Each rank computes every pair that involves one of its owned nodes (a pair
that spans two ranks is computed on both; its energy is counted on the rank that owns
the pair's node with the smallest PETSc index, its gradient and Hessian rows on each
rank for the nodes it owns).  A rank's node table is its ghosted patch plus the nodes
other ranks send it: the ranks' bounding boxes are exchanged with an allgather; rank s
sends rank r the nodes of its ghosted patch inside r's box inflated by d + delta +
the largest primitive (delta: the motion allowance below), point to point.  After
that, positions and updates are fetched with a PETSc VecScatter from the global Vec
to the table (point to point as well).  The exchange runs in its own log stage
('self_exchange' in -log_view).

Motion allowance.  The candidate pairs are those closer than d + delta at the
positions X0 where they were found (a binning of their bounding boxes,
proximity.box_overlap_pairs, then box and ball gaps, then the exact distance);
max_step keeps every node's motion from X0, relative to the mean motion of the whole
surface, within delta/2 (so no other pair can come within d), on top of the continuous
collision check of every candidate along the trial step: two one-shot bounds first
(each pair's distance at X0 minus its motion relative to the surface's mean, per node,
then relative to its own mean, proximity.motion_clear), the iterative additive CCD on
the pairs they cannot clear.  The candidates are rebuilt at the start of a step, where
delta is set from the step's predicted motion, and at a Newton iterate (each Hessian
assembly) whose relative motion from X0 exceeds delta/4.
"""
import math

import numpy as np

from ..errors import InputError
from . import proximity as px

CCD_SAFETY = 0.8            # as the node-obstacle barrier: a step closes at most 80% of a gap
CCD_ITERATIONS = 30         # additive CCD's advances per call (measured: ~240 per call on a folded sheet)
PROJECT_UNTIL = 1e-3        # the implicit step projects the operator's blocks while |g| > this |g_0|
DELTA_MIN = 1.0              # the motion allowance delta >= DELTA_MIN d (smaller: more searches, more iterations)
RING_EXTRA = 1              # w = ceil(d / h_min) + RING_EXTRA grid rings count as neighbours
LOCAL_MOVED = 0.125         # a refresh searches again the pairs of the nodes moved more than this x delta
LOCAL_MAX_FRACTION = 0.3    # ... unless more than this fraction of the nodes moved (then all of them)
PATTERN_STALE = 2.0         # the Hessian's block pattern is made anew when this x the blocks in use


class Topology:
    """The surface's grid topology and rest shape on every rank (analytic: no
    communication): natural node id n M + m."""

    def __init__(self, shape, M, N):
        self.M, self.N = M, N
        self.scene = shape.name
        self.per_x, self.per_y = shape.periodic
        self.seam = shape.name in ("cylinder", "sphere") and not self.per_x
        self.poles = shape.name == "sphere"
        self.h_min = min(shape.h1, shape.h2)
        self.rest = np.ascontiguousarray(shape.positions(np.arange(M), np.arange(N)).reshape(-1, 3))
        nat = np.arange(M * N)
        cid = nat.copy()
        if self.poles:
            n = nat // M
            pole = (n == 0) | (n == N - 1)
            cid[pole] = n[pole] * M
        self.cid = cid

    def ring(self, a, b):
        """(k,) grid ring distance between natural nodes a and b (k,), and whether the
        shortest way crosses an open seam: (ring, via_seam)."""
        M, N = self.M, self.N
        m1, n1, m2, n2 = a % M, a // M, b % M, b // M
        dm = np.abs(m1 - m2)
        dn = np.abs(n1 - n2)
        if self.per_x:
            dm = np.minimum(dm, M - dm)
        if self.per_y:
            dn = np.minimum(dn, N - dn)
        direct = np.maximum(dm, dn)
        if self.poles:
            direct = np.minimum(direct, np.minimum(n1 + n2, 2 * (N - 1) - n1 - n2))
        if not self.seam:
            return direct, np.zeros(direct.shape, bool)
        dms = np.minimum(dm, (M - 1) - dm)
        seam = np.maximum(dms, dn)
        if self.poles:
            seam = np.minimum(seam, np.minimum(n1 + n2, 2 * (N - 1) - n1 - n2))
        return np.minimum(direct, seam), seam < direct

    def primitives(self, nat):
        """The triangles, edges and points whose nodes are all among the natural ids
        `nat` (sorted, unique): (tri (t, 3), tri_id (t,), edge (e, 2), edge_id (e,),
        point (p,)) as indices into nat; ids: 2 anchor + type, 4 anchor + type (the
        edges along a1, a2, the diagonal and the other diagonal)."""
        M, N = self.M, self.N
        m, n = nat % M, nat // M

        def find(mm, nn, ok):
            mm = mm % M if self.per_x else mm
            nn = nn % N if self.per_y else nn
            ok = ok & (mm >= 0) & (mm < M) & (nn >= 0) & (nn < N)
            key = np.where(ok, nn * M + mm, -1)
            pos = np.searchsorted(nat, key)
            pos = np.minimum(pos, nat.size - 1)
            ok &= nat[pos] == key
            return pos, ok

        yes = np.ones(nat.size, bool)
        i0 = np.arange(nat.size)
        i1, ok1 = find(m + 1, n, yes)
        i2, ok2 = find(m + 1, n + 1, yes)
        i3, ok3 = find(m, n + 1, yes)
        tris, tids = [], []
        for typ, (b, c, okb, okc) in enumerate(((i1, i2, ok1, ok2), (i2, i3, ok2, ok3))):
            ok = okb & okc
            t = np.stack([i0[ok], b[ok], c[ok]], axis=1)
            good = (t[:, 0] != t[:, 1]) & (t[:, 1] != t[:, 2]) & (t[:, 2] != t[:, 0])
            tris.append(t[good])
            tids.append(2 * nat[t[good, 0]] + typ)
        edges, eids = [], []
        for typ, (a, b, ok) in enumerate(((i0, i1, ok1), (i0, i3, ok3), (i0, i2, ok2), (i1, i3, ok1 & ok3))):
            e = np.stack([a[ok], b[ok]], axis=1)
            good = e[:, 0] != e[:, 1]
            edges.append(e[good])
            eids.append(4 * nat[i0[ok][good]] + typ)
        return (np.concatenate(tris), np.concatenate(tids), np.concatenate(edges), np.concatenate(eids),
                np.arange(nat.size))

    def describe_node(self, k):
        return f"({int(k) % self.M},{int(k) // self.M})"


class SelfContact:
    """The self-contact barrier of one run: SelfContact(PETSc, grid, shape, d, kappa2,
    pinned_natural (M N,) bool, timers).  Collective calls (every rank, in the same
    order): build, begin_step, energy, gradient, hessian_matrix, max_step, check_start,
    min_distance."""

    def __init__(self, PETSc, grid, shape, distance, kappa2, pinned_natural, timers=None, auto=False):
        self.PETSc = PETSc
        self.grid = grid
        self.comm = grid.comm.tompi4py()
        self.topo = Topology(shape, grid.M, grid.N)
        self.d = float(distance)
        self.dhat2 = self.d * self.d
        self.kappa = float(kappa2)
        self.auto = auto
        self.w = int(math.ceil(self.d / self.topo.h_min)) + RING_EXTRA
        self.pinned_nat = np.asarray(pinned_natural, bool).reshape(-1)
        if timers is None:
            from ..timing import Timers
            timers = Timers(PETSc)
        self.timers = timers
        p = grid.patch
        gm, gn = np.meshgrid(np.arange(p.gxs, p.gxe), np.arange(p.gys, p.gye))
        M, N = grid.M, grid.N
        self.ghost_nat = ((gn % N) * M + (gm % M)).reshape(-1)
        self.ghost_pid = np.asarray(grid.global_index_map(), np.int64).reshape(-1)
        v = grid.da1.createGlobalVec()
        self.lo, self.hi = v.getOwnershipRange()
        v.destroy()
        self.n_own = self.hi - self.lo
        self.delta = self.d
        self.held = None                           # keys of the seam's pairs not yet released (rule 3)
        self._scatter = None
        self._key = None
        self.X0 = None
        self.pairs_last = (0, 0)                   # active (point-triangle, edge-edge) pairs
        self.candidates_last = (0, 0)
        self.builds = 0
        self.local_builds = 0                       # refreshes that searched the moved nodes' pairs only
        self.ccd_pairs = 0                         # pairs given to the iterative CCD, summed over max_step calls
        self._cache = None
        self._pattern = None                       # (keys, CSR structure) of the contact Hessian's blocks
        self._bars = {}                            # (kind, which): (rec, its pairs), _bar_pairs
        self.project = False                       # True: the operator's pair Hessians projected too
        self.PROJECT_UNTIL = PROJECT_UNTIL

    # ------------------------------------------------------------------ the table
    def _exchange(self, Xg):
        """(nat, pid, X) of the node table: the ghosted patch (positions Xg) plus the
        nodes other ranks send (collective)."""
        comm = self.comm
        nat, pid, X = self.ghost_nat, self.ghost_pid, Xg
        if comm.size == 1:
            return nat, pid, X
        lo, hi = X.min(axis=0), X.max(axis=0)
        boxes = comm.allgather((lo, hi))
        # the box of a rank's nodes grows by the reach and by the largest primitive (a
        # primitive that comes within reach of the box has all its nodes in there)
        grow = comm.allreduce(self.d + self.delta + self._prim_size(Xg), op=_mpi().MAX)
        reqs, sends = [], []
        me = comm.rank
        for r, (rlo, rhi) in enumerate(boxes):
            if r == me:
                continue
            blo, bhi = rlo - grow, rhi + grow
            if np.any(hi < blo) or np.any(lo > bhi):
                continue                               # no overlap: nothing to send
            inside = np.all((X >= blo) & (X <= bhi), axis=1)
            sel = np.flatnonzero(inside)
            sends.append((r, (nat[sel], pid[sel], X[sel])))
        for r, data in sends:
            reqs.append(comm.isend(data, dest=r, tag=77))
        # who sends to me: the same test with the roles exchanged (all boxes are known)
        got = [(nat, pid, X)]
        mlo, mhi = boxes[me][0] - grow, boxes[me][1] + grow
        for s, (slo, shi) in enumerate(boxes):
            if s == me:
                continue
            if np.any(shi < mlo) or np.any(slo > mhi):
                continue
            got.append(comm.recv(source=s, tag=77))
        for q in reqs:
            q.wait()
        nat = np.concatenate([g[0] for g in got])
        pid = np.concatenate([g[1] for g in got])
        X = np.concatenate([g[2] for g in got])
        return nat, pid, X

    def _prim_size(self, Xg):
        """The longest edge or quad diagonal of the ghosted patch (positions Xg)."""
        p = self.grid.patch
        A = Xg.reshape(p.ghost_shape + (3,))
        L = 0.0
        for D in (A[1:, 1:] - A[:-1, :-1], A[1:, :-1] - A[:-1, 1:], A[1:] - A[:-1], A[:, 1:] - A[:, :-1]):
            if D.size:
                L = max(L, float(np.sqrt(np.einsum("...i,...i->...", D, D).max())))
        return L

    def _scatter_to_table(self, x):
        """Positions (L, 3) of the table's nodes from the global Vec x (collective)."""
        self._scatter.scatter(x, self._tab, addv=self.PETSc.InsertMode.INSERT,
                              mode=self.PETSc.ScatterMode.FORWARD)
        return self._tab.getArray(readonly=True).reshape(-1, 3).copy()

    def build(self, x, Xg=None):
        """Find the candidate pairs around the global Vec x (collective)."""
        with self.timers["self_exchange"]:
            if Xg is None:
                Xg = self.grid.ghosted(x)
            Xg = np.ascontiguousarray(Xg).reshape(-1, 3)
            nat, pid, X = self._exchange(Xg)
            nat, first = np.unique(nat, return_index=True)
            pid, X = pid[first], X[first]
            key = pid.tobytes()
            # a new VecScatter is collective: make it on every rank if any rank's table changed
            if self.comm.allreduce(self._key != key, op=_mpi().LOR):
                PETSc = self.PETSc
                if self._scatter is not None:
                    self._scatter.destroy()
                    self._tab.destroy()
                idx = (3 * pid[:, None] + np.arange(3)[None, :]).reshape(-1).astype(PETSc.IntType)
                isx = PETSc.IS().createGeneral(idx, comm=PETSc.COMM_SELF)
                self._tab = PETSc.Vec().createSeq(idx.size, comm=PETSc.COMM_SELF)
                self._scatter = PETSc.Scatter().create(x, isx, self._tab, None)
                isx.destroy()
                self._key = key
        with self.timers["self_contact"]:
            self.nat, self.pid, self.X0 = nat, pid, X
            self.owned = (pid >= self.lo) & (pid < self.hi)
            self.pinned = self.pinned_nat[nat]
            tri, tid, edge, eid, point = self.topo.primitives(nat)
            self.tri, self.tid, self.edge, self.eid = tri, tid, edge, eid
            self._find_pairs(point, X)
            self._cache = None
            self.builds += 1

    def _find_pairs(self, point, X):
        """The candidate pairs: primitives whose axis-aligned boxes, grown by half the
        reach d + delta each, overlap (uniform binning of the boxes,
        proximity.box_overlap_pairs: a necessary condition for a distance below the
        reach, and much tighter than bounding balls on a grid); _classify then keeps
        those whose distance is below the reach."""
        nat, cid = self.nat, self.topo.cid[self.nat]
        g = 0.5 * (self.d + self.delta)
        reach = self.d + self.delta
        T, E = self.tri, self.edge
        pt = np.zeros((0, 4), np.int64)
        if T.shape[0] and point.size:
            XT = X[T]
            P = X[point]
            tlo, thi = XT.min(axis=1), XT.max(axis=1)
            parts = []
            for i, j in px.box_overlap_pairs(P - g, P + g, tlo - g, thi + g):
                # the boxes' distance below the reach first (_within_reach's test, on the
                # primitives' boxes: the same pairs, before they are gathered)
                k = _box_gap_keep(P, P, tlo, thi, i, j, reach)
                parts.append(np.concatenate([point[i[k]][:, None], T[j[k]]], axis=1))
            if parts:
                pt = np.concatenate(parts)
        ee = np.zeros((0, 4), np.int64)
        if E.shape[0] > 1:
            XE = X[E]
            elo, ehi = XE.min(axis=1), XE.max(axis=1)
            parts = []
            for i, j in px.box_overlap_pairs(elo - g, ehi + g, elo - g, ehi + g, upper=True):
                k = _box_gap_keep(elo, ehi, elo, ehi, i, j, reach)
                parts.append(np.concatenate([E[i[k]], E[j[k]]], axis=1))
            if parts:
                ee = np.concatenate(parts)
        self.pt, self.ee = self._classify(pt, ee, cid, nat, X, boxed=True)
        self.candidates_last = (self.pt["idx"].shape[0], self.ee["idx"].shape[0])

    def _classify(self, pt, ee, cid, nat, X, boxed=False):
        """The candidate pairs that involve an owned node and share no node, with their
        class: 'bar' (barrier and CCD), 'ccd' (CCD only: rule 2), excluded (rule 3).
        boxed: the pairs' box gap is below the reach already (_box_gap_keep)."""
        out = []
        for kind, P in (("pt", pt), ("ee", ee)):
            if P.shape[0]:
                C = cid[P]
                share = np.zeros(P.shape[0], bool)
                split = 1 if kind == "pt" else 2
                for a in range(split):
                    for b in range(split, 4):
                        share |= C[:, a] == C[:, b]
                P = P[~share & np.any(self.owned[P], axis=1)]
            P, dist0 = self._within_reach(kind, P, X, boxed)
            n = P.shape[0]
            nn = nat[P]
            split = 1 if kind == "pt" else 2
            ring = np.full(n, np.iinfo(np.int64).max)
            via = np.zeros(n, bool)
            for a in range(split):
                for b in range(split, 4):
                    r, s = self.topo.ring(nn[:, a], nn[:, b])
                    closer = r < ring
                    via = np.where(closer, s, via | ((r == ring) & s))
                    ring = np.minimum(ring, r)
            near = np.flatnonzero(ring <= self.w)
            rest_close = np.zeros(n, bool)
            touching = np.zeros(n, bool)
            if near.size:
                near = near[~(_ball_gap(kind, self.topo.rest[nn[near]]) >= self.d)]
                R = self.topo.rest[nn[near]]
                d2 = _dist2(kind, R)
                rest_close[near] = d2 < self.dhat2
                # touching at rest: the two diagonals of one quad (they cross at its centre)
                touching[near] = d2 <= (1e-9 * self.topo.h_min) ** 2
            seam = rest_close & via
            key = _pair_key(kind, nn, self.topo.M * self.topo.N)
            if seam.any():
                # the first search (at the start, where they are close) holds them all;
                # a pair once released is not held again
                held = np.isin(key, self.held) if self.held is not None else seam
                rest_close &= ~(seam & ~held)
                seam &= held
            bar = ~rest_close
            ccd = ~seam & ~(touching & rest_close)
            # the energy is counted where the pair's smallest PETSc index is owned
            pmin = self.pid[P].min(axis=1) if n else np.zeros(0, np.int64)
            counted = (pmin >= self.lo) & (pmin < self.hi)
            rec = {"idx": P, "bar": bar, "ccd": ccd, "seam": seam, "counted": counted, "key": key,
                   "dist0": dist0}                     # a lower bound of the distance at X0
            if kind == "ee":
                # IPC's eps_x from the rest edges, their lengths floored at h_min/10 (a pole's
                # edges have rest length 0)
                R = self.topo.rest[nn]
                floor = (0.1 * self.topo.h_min) ** 2
                la = np.maximum(np.einsum("ij,ij->i", R[:, 1] - R[:, 0], R[:, 1] - R[:, 0]), floor)
                lb = np.maximum(np.einsum("ij,ij->i", R[:, 3] - R[:, 2], R[:, 3] - R[:, 2]), floor)
                rec["eps"] = 1e-3 * la * lb
            out.append(rec)
        return out

    def _within_reach(self, kind, P, X, boxed=False):
        """(P, dist0): the pairs P (k, 4) closer than the reach d + delta at X (the
        others cannot come within d, nor cross, while every node stays within delta/2
        of X: max_step), and a lower bound of their distance there.  Cheap box and ball
        gaps first (boxed: the box gap's test was made already), the exact distance on
        the rest."""
        reach = self.d + self.delta
        if P.shape[0] == 0:
            return P, np.zeros(0)
        V = X[P]
        # the box gap, then the ball gap on what it leaves (the same pairs as both at once)
        if not boxed:
            keep = ~(_box_gap(kind, V) >= reach)
            P, V = P[keep], V[keep]
        keep = ~(_ball_gap(kind, V) >= reach)
        P, V = P[keep], V[keep]
        d2 = _dist2(kind, V) if kind == "pt" else px.segment_distance2(V[:, 0], V[:, 1], V[:, 2], V[:, 3])
        if kind == "ee":
            # the distance of nearly parallel edges is exact to PARALLEL |e|^2 (proximity)
            la = np.einsum("ij,ij->i", V[:, 1] - V[:, 0], V[:, 1] - V[:, 0])
            lb = np.einsum("ij,ij->i", V[:, 3] - V[:, 2], V[:, 3] - V[:, 2])
            d2 = d2 - 10.0 * px.PARALLEL * np.maximum(la, lb)
        dist0 = np.sqrt(np.maximum(d2, 0.0))
        keep = ~(dist0 >= reach)
        return P[keep], dist0[keep]

    # ------------------------------------------------------------------ steps
    def begin_step(self, x, guess_norm_max):
        """At the start of a step (positions x, a global Vec): set the motion allowance
        from the predicted motion, release the open seam's pairs that are now d apart
        (rule 3) and find the candidates (collective)."""
        delta = max(DELTA_MIN * self.d, 2.5 * float(guess_norm_max))
        if self.X0 is not None and delta <= self.delta:
            # the candidates kept are those within d + the old delta >= d + delta of X0:
            # again for the nodes that moved only (refresh), else as they are
            self.delta = delta
            X = self.refresh(x)                 # the positions at x
            self._prune()
        else:
            self.delta = delta
            self.build(x)
            X = self.X0                         # a whole search: X0 is the positions at x
        self._hold()
        keep, before = [], self.held.size
        for kind, rec in (("pt", self.pt), ("ee", self.ee)):
            s = np.flatnonzero(rec["seam"])
            if s.size:
                d2 = _dist2(kind, X[rec["idx"][s]])
                keep.append(rec["key"][s[d2 < self.dhat2]])
        # held: the seam's pairs still within d (a pair no longer among the candidates
        # is farther than d + delta)
        self.held = np.unique(np.concatenate(keep)) if keep else np.zeros(0, np.int64)
        if self.comm.allreduce(int(before - self.held.size)):
            self.build(x)

    def _prune(self):
        """Drop the candidates farther than the reach d + delta at their X0 (kept from a
        larger delta): they cannot come within d while max_step holds every node within
        delta/2 of X0."""
        reach = self.d + self.delta
        out = []
        for rec in (self.pt, self.ee):
            keep = rec["dist0"] < reach
            out.append({k: v[keep] for k, v in rec.items()} if not keep.all() else rec)
        if out[0] is not self.pt or out[1] is not self.ee:
            self.pt, self.ee = out
            self.candidates_last = (self.pt["idx"].shape[0], self.ee["idx"].shape[0])
            self._cache = None

    def _hold(self):
        """After the first search: the seam's pairs it found are the held ones."""
        if self.held is None:
            keys = [rec["key"][rec["seam"]] for rec in (self.pt, self.ee)]
            self.held = np.unique(np.concatenate(keys))

    def held_keys(self):
        """The open seam's held pairs over all ranks (rule 3): their sorted int64 keys
        (rank-count independent: made of natural node ids) on rank 0, None on the
        others (collective: a gather of the held keys only)."""
        local = self.held if self.held is not None else np.zeros(0, np.int64)
        parts = self.comm.gather(np.asarray(local, np.int64), root=0)
        return np.unique(np.concatenate(parts)) if parts is not None else None

    def restore_held(self, keys):
        """-restart: hold exactly the pairs `keys` (held_keys of the frame restarted
        from) instead of the seam's pairs found at the restart state; call before
        check_start (the same keys on every rank)."""
        self.held = np.unique(np.asarray(keys, np.int64))

    def refresh(self, x):
        """Find the candidates again around x if some node has moved more than delta/4
        since they were found (else max_step would soon limit the steps); collective.
        Locally where it can (_refresh_local): only the pairs of the nodes that moved.
        Returns the table's positions at x."""
        Y = self._positions(x)
        D = Y - self.X0
        D = D - self._mean_motion(D)[0]         # relative to the mean motion (max_step)
        local = float(np.sqrt(np.einsum("ij,ij->i", D, D).max())) if D.size else 0.0
        if self.comm.allreduce(local, op=_mpi().MAX) > 0.25 * self.delta:
            if not self._refresh_local(x, Y):
                self.build(x)
        return Y

    def _refresh_local(self, x, Y):
        """The candidates again, for the nodes that moved only (collective; False, and
        nothing changed, where a whole search is needed instead: the node table would
        change, or too many nodes moved).

        X0 is each node's position when its pairs were last searched; it need not be
        one state of the surface: a pair's dist0 is its distance at its nodes' X0, and
        its distance at Y is at least dist0 minus its nodes' motions from X0 relative
        to any common motion, which is what the barrier's filter and max_step use.  The
        nodes whose motion from X0 relative to the mean motion c exceeds LOCAL_MOVED
        delta get X0 = Y - c (relative motion 0; repeated: the mean moves with them); every pair with one of
        them is dropped and searched again at the new X0, with the reach d + delta
        (the other pairs keep their X0: those farther than the reach there stay
        farther than d while max_step holds every node within delta/2 of X0)."""
        comm = self.comm
        if comm.size > 1:
            with self.timers["self_exchange"]:
                nat, pid, _ = self._exchange(np.ascontiguousarray(self.grid.ghosted(x)).reshape(-1, 3))
                pid = pid[np.unique(nat, return_index=True)[1]]
                same = pid.tobytes() == self._key
            if not comm.allreduce(same, op=_mpi().LAND):
                return False
        with self.timers["self_contact"]:
            X0 = self.X0.copy()
            moved = np.zeros(X0.shape[0], bool)
            limit2 = (LOCAL_MOVED * self.delta) ** 2
            for _ in range(8):
                D = Y - X0
                c = self._mean_motion(D)[0]
                D = D - c
                new = np.einsum("ij,ij->i", D, D) > limit2
                if not comm.allreduce(bool(new.any()), op=_mpi().LOR):
                    break
                moved |= new
                # where the node would be had it moved with the mean motion c: its motion
                # relative to c is then 0 (X0 = Y would give it -c: a surface that
                # falls as a whole would never get its moved nodes within the allowance)
                X0[new] = Y[new] - c
            else:
                return False
            tot = comm.allreduce(np.array([float(moved[self.owned].sum()), float(self.owned.sum())]),
                                 op=_mpi().SUM)
            if tot[0] > LOCAL_MAX_FRACTION * tot[1]:
                return False
            self.X0 = X0
            nat, cid = self.nat, self.topo.cid[self.nat]
            g = 0.5 * (self.d + self.delta)
            T, E = self.tri, self.edge
            pt = np.zeros((0, 4), np.int64)
            point = np.arange(nat.size)
            reach = self.d + self.delta
            if T.shape[0]:
                XT = X0[T]
                tlo, thi = XT.min(axis=1), XT.max(axis=1)
                lo_t, hi_t = tlo - g, thi + g
                mt = np.flatnonzero(moved[T].any(axis=1))
                pm, pu = point[moved], point[~moved]
                parts = []
                # the moved points against every triangle, the others against the moved triangles
                for pts, tris in ((pm, np.arange(T.shape[0])), (pu, mt)):
                    if pts.size and tris.size:
                        P = X0[pts]
                        for i, j in px.box_overlap_pairs(P - g, P + g, lo_t[tris], hi_t[tris]):
                            j = tris[j]
                            k = _box_gap_keep(P, P, tlo, thi, i, j, reach)     # (as _find_pairs)
                            parts.append(np.concatenate([pts[i[k]][:, None], T[j[k]]], axis=1))
                if parts:
                    pt = np.concatenate(parts)
            ee = np.zeros((0, 4), np.int64)
            if E.shape[0] > 1:
                XE = X0[E]
                elo, ehi = XE.min(axis=1), XE.max(axis=1)
                lo, hi = elo - g, ehi + g
                me = moved[E].any(axis=1)
                A = np.flatnonzero(me)
                parts = []
                if A.size:
                    for i, j in px.box_overlap_pairs(lo[A], hi[A], lo, hi):
                        a = A[i]
                        keep = ~me[j] | (a < j)            # a pair of two moved edges once
                        a, j = a[keep], j[keep]
                        keep = _box_gap_keep(elo, ehi, elo, ehi, a, j, reach)
                        parts.append(np.concatenate([E[a[keep]], E[j[keep]]], axis=1))
                if parts:
                    ee = np.concatenate(parts)
            new_pt, new_ee = self._classify(pt, ee, cid, nat, X0, boxed=True)
            merged = []
            for rec, add in ((self.pt, new_pt), (self.ee, new_ee)):
                # the pairs of the nodes that did not move, but those beyond the reach
                keep = ~moved[rec["idx"]].any(axis=1) & (rec["dist0"] < reach)
                merged.append({k: np.concatenate([v[keep], add[k]]) for k, v in rec.items()})
            self.pt, self.ee = merged
            self.candidates_last = (self.pt["idx"].shape[0], self.ee["idx"].shape[0])
            self._cache = None
            self.local_builds += 1
        return True

    def _mean_motion(self, *D):
        """The mean over all the surface's nodes of each motion D (L, 3) of the table's
        nodes (the owned rows summed over the ranks, so that the bounds that use it,
        and the steps, do not depend on the number of ranks; collective)."""
        own = self.owned
        local = np.array([np.asarray(x)[own].sum(axis=0) for x in D] + [[float(own.sum())] * 3])
        tot = self.comm.allreduce(local, op=_mpi().SUM)
        n = max(tot[-1, 0], 1.0)
        return [tot[k] / n for k in range(len(D))]

    def _positions(self, x):
        with self.timers["self_exchange"]:
            return self._scatter_to_table(x)

    def evaluate(self, x, hessian=False):
        """(energy on this rank, gradient rows (n_own, 3), Hessian COO or None) at the
        global Vec x (collective)."""
        Y = self._positions(x)
        c = self._cache
        if c is not None and np.array_equal(c[0], Y) and (c[3] is not None or not hessian) and \
                (not hessian or c[4] == self.project):
            return c[1], c[2], c[3]
        with self.timers["self_contact"]:
            E, G, H = self._evaluate(Y, hessian)
        self._cache = (Y, E, G, H, self.project)
        return E, G, H

    def _bar_pairs(self, kind, rec, which="bar"):
        """The pairs of `rec` with `which` ('bar': the barrier's, 'ccd': the continuous
        check's): idx, dist0, counted and eps, selected once per set of candidates."""
        got = self._bars.get((kind, which))
        if got is None or got[0] is not rec:
            b = rec[which]
            got = (rec, {k: rec[k][b] for k in ("idx", "dist0", "counted", "eps") if k in rec})
            self._bars[(kind, which)] = got
        return got[1]

    def _pair_hessians(self, dd, dg, dh, mol, fac, hrows=None, pairs=None):
        """(E, G, H, H_psd) of the pairs (pair_barrier's, and its per-pair PSD
        projection; H is H_psd when self.project).  The pairs the mollifier leaves
        alone (all point-triangle pairs; the edge pairs that are not nearly parallel)
        are projected from the distance's factors (proximity.project_barrier_pairs:
        an eigenproblem of size 5), the others by proximity.project_psd_pairs (9)."""
        dhat2, kappa = self.dhat2, self.kappa
        _, b1, b2 = px.barrier(dd, dhat2, kappa)
        w, r, D = fac
        fast = np.isfinite(b1) & np.isfinite(b2) & np.all(np.isfinite(D.reshape(D.shape[0], -1)), axis=1)
        if mol is not None:
            fast &= ~_mollified(mol)
        slow = np.flatnonzero(~fast)
        fast = np.flatnonzero(fast)
        if hrows is not None:
            # dh was formed for the rows hrows only: the others the factors cannot take
            # (degenerate) get it now (the same numbers)
            miss = slow[~hrows[slow]]
            if miss.size:
                V, kind, pv = pairs
                dh[miss] = px.pair_distance_from_parts(V[miss], kind, tuple(q[miss] for q in pv), "hess")[2]
        if self.project:
            # the operator's blocks are the projected ones: the exact H is not needed
            e, g, _ = px.pair_barrier(dd, dg, None, dhat2, kappa, mollifier=mol, psd=False)
            hp = np.empty((dd.size, 12, 12))
            if slow.size:
                ms = None if mol is None else tuple(x[slow] for x in mol)
                hp[slow] = px.project_psd_pairs(
                    px.pair_barrier(dd[slow], dg[slow], dh[slow], dhat2, kappa, mollifier=ms, psd=False)[2])
            h = hp
        else:
            e, g, h = px.pair_barrier(dd, dg, dh, dhat2, kappa, mollifier=mol, psd=False)
            hp = np.empty_like(h)
            if slow.size:
                hp[slow] = px.project_psd_pairs(h[slow])
        if fast.size:
            hp[fast] = px.project_barrier_pairs(b1[fast], b2[fast], (w[fast], r[fast], D[fast]))
        return e, g, h, hp

    def _evaluate(self, Y, hessian):
        E = 0.0
        G = np.zeros((self.n_own, 3))
        rows, cols, blocks, pblocks = [], [], [], []
        D = Y - self.X0                                      # each node's motion since X0
        Dc = D - D.mean(axis=0) if D.size else D            # relative to the table's mean motion
        nrm = np.sqrt(np.einsum("ij,ij->i", Dc, Dc))
        want = "hess" if hessian else "grad"
        npairs = []
        for kind, rec in (("pt", self.pt), ("ee", self.ee)):
            bar = self._bar_pairs(kind, rec)
            idx = bar["idx"]
            if idx.shape[0] == 0:
                npairs.append(0)
                continue
            # the pairs that may be within d: distance(Y) >= dist0 - their motion since X0
            # relative to the table's mean (per node, cheap), then relative to their own
            # mean (per pair, tighter) on those that the first bound does not clear
            split = 1 if kind == "pt" else 2
            dist0 = bar["dist0"]
            near = np.flatnonzero(~(dist0 - _pair_max(split, nrm[idx]) > self.d))
            Dn = D[idx[near]]
            near = near[~px.motion_clear(dist0[near], Dn, Dn, split, min_distance=self.d)]
            if near.size == 0:
                npairs.append(0)
                continue
            Vn = Y[idx[near]]
            # the closest features once: their distances select the pairs within d, and
            # the same features give those pairs' derivatives
            parts = px.pair_distance_parts(Vn, kind)
            d2 = parts[2]
            if np.any(~(d2 > 0.0)):
                return math.inf, G, None
            within = d2 < self.dhat2
            act = near[within]
            npairs.append(act.size)
            if act.size == 0:
                continue
            V = Vn[within]
            pv = tuple(q[within] for q in parts)
            mol = None
            if kind == "ee":
                eps = bar["eps"][act]
                mol = px.edge_edge_mollifier(V[:, 0], V[:, 1], V[:, 2], V[:, 3], eps, want=want)
            if hessian:
                fac, hrows = [], None
                if self.project:
                    # the distance's Hessians of the mollified pairs only (the others are
                    # projected from the factors, _pair_hessians)
                    hrows = np.zeros(V.shape[0], bool) if mol is None else _mollified(mol)
                dd, dg, dh = px.pair_distance_from_parts(V, kind, pv, want, factors=fac, hess_rows=hrows)
                e, g, h, hp = self._pair_hessians(dd, dg, dh, mol, fac, hrows, (V, kind, pv))
            else:
                dd, dg, dh = px.pair_distance_from_parts(V, kind, pv, want)
                e, g, h = px.pair_barrier(dd, dg, dh, self.dhat2, self.kappa, mollifier=mol, psd=False)
            counted = bar["counted"][act]
            E += float(e[counted].sum())
            nodes = idx[act]                                    # (k, 4) table indices
            lrow = np.where(self.owned[nodes] & ~self.pinned[nodes], self.pid[nodes] - self.lo, -1)
            g = g.reshape(-1, 4, 3)
            for a in range(4):
                r = lrow[:, a]
                ok = r >= 0
                if ok.any():
                    for comp in range(3):
                        G[:, comp] += np.bincount(r[ok], weights=g[ok, a, comp], minlength=self.n_own)
            if hessian:
                # the (row node a, column node b) blocks, pair-major, then a, then b: the
                # pairs' (k, 12, 12) Hessians as they are, with the rows and columns that
                # count (not pinned, rows owned; None: all of them)
                colpid = np.where(self.pinned[nodes], -1, self.pid[nodes])
                k = nodes.shape[0]
                r = np.broadcast_to(lrow[:, :, None], (k, 4, 4)).reshape(-1)
                c = np.broadcast_to(colpid[:, None, :], (k, 4, 4)).reshape(-1)
                ok = (r >= 0) & (c >= 0)
                sel = None if ok.all() else ok
                rows.append(r if sel is None else r[sel])
                cols.append(c if sel is None else c[sel])
                blocks.append((h, sel))
                # projected operator: its blocks are the preconditioner's (the same arrays)
                pblocks.append(blocks[-1] if hp is h else (hp, sel))
        self.pairs_last = tuple(npairs)
        coo = None
        if hessian:
            if rows:
                coo = (np.concatenate(rows), np.concatenate(cols), blocks, pblocks)
            else:
                coo = (np.zeros(0, np.int64), np.zeros(0, np.int64), [], [])
        return E, G, coo

    def energy(self, x):
        return self.evaluate(x)[0]

    def total_energy(self, x):
        """The barrier's energy summed over the ranks (collective)."""
        return self.comm.allreduce(self.energy(x), op=_mpi().SUM)

    def gradient(self, x):
        return self.evaluate(x)[1]

    def hessian_matrix(self, x, values=False):
        """(C, C_psd, same): the barrier's Hessian (the pairs' exact 12 x 12 blocks;
        projected too if self.project) and its per-pair PSD projection (for the
        preconditioner), AIJ matrices on J's layout, both on the block pattern kept
        from the previous calls (the union of the blocks of the pairs within d since
        it was made; explicit zeros where a pair is no longer within d), and whether
        that pattern is the previous call's (then a matrix that holds J + C can take
        the new values in place and a factorisation keeps its symbolic part); the
        pattern is made anew when it is more than PATTERN_STALE times the blocks in
        use.  (None, None, False) when no pair is within d on any rank (collective).
        values=True: instead of C and C_psd, the pattern's CSR (indptr, indices) and
        their value arrays in it: ((indptr, indices), (v, v_psd)), v_psd v itself when
        projected (for a caller that sums them into a matrix of its own)."""
        _, _, coo = self.evaluate(x, hessian=True)
        if coo is None:                       # an infinite energy: no Hessian (not assembled there)
            coo = (np.zeros(0, np.int64), np.zeros(0, np.int64), [], [])
        with self.timers["self_contact"]:
            n = self.comm.allreduce(int(coo[0].size))
            if n == 0:
                self._pattern = None
                return None, None, False
            n_glob = self.grid.M * self.grid.N
            key = coo[0].astype(np.int64) * n_glob + coo[1].astype(np.int64)
            old = self._pattern
            # the pattern is kept when it holds every block in use and at most PATTERN_STALE
            # times their number (the blocks in use counted from their places in it: no
            # sort of the keys unless the pattern is made anew)
            keep, pos = False, None
            if old is not None and key.size == 0:
                keep = old[0].size <= PATTERN_STALE
            elif old is not None and old[0].size > 0:
                pos = np.searchsorted(old[0], key)
                if np.all(old[0][np.minimum(pos, old[0].size - 1)] == key):
                    used = np.count_nonzero(np.bincount(pos, minlength=old[0].size))
                    keep = old[0].size <= PATTERN_STALE * max(used, 1)
            same = bool(self.comm.allreduce(bool(keep), op=_mpi().LAND))
            if not same:
                uk = np.unique(key)
                pk = uk if old is None or old[0].size > PATTERN_STALE * max(uk.size, 1) else np.union1d(old[0], uk)
                self._pattern = old = (pk, _block_csr(self.PETSc, self.n_own, n_glob, pk))
                pos = np.searchsorted(old[0], key)
            if values:
                v = _block_values(old, pos, coo[2])
                vp = v if self.project else _block_values(old, pos, coo[3])
                return old[1][:2], (v, vp), same
            C = _block_matrix(self.PETSc, self.grid.comm, self.n_own, n_glob, old, pos, coo[2])
            # projected operator blocks (self.project, the same on every rank: the matrices
            # are collective): the preconditioner's matrix is C itself
            Cp = C if self.project else _block_matrix(self.PETSc, self.grid.comm, self.n_own, n_glob,
                                                          old, pos, coo[3])
            return C, Cp, same

    def max_step(self, x, p):
        """The largest t in (0, 1] (the same on every rank) such that the trial points
        x + s p, s <= t, keep every node's motion from the candidates' positions, relative
        to the surface's mean motion, within delta/2 and
        cross no candidate pair (additive CCD along x -> x + p / CCD_SAFETY, so t
        closes at most CCD_SAFETY of any gap)."""
        Y = self._positions(x)
        P = Pabs = self._positions(p)
        with self.timers["self_contact"]:
            t = t_ball = 1.0
            # the motion allowance: |Y + t P - X0 - c(t)| <= delta/2 for every node, c(t)
            # the table's mean motion (any motion common to a pair leaves its distance as
            # it is, and c(t) is affine in t)
            A = Y - self.X0
            cA, cP = self._mean_motion(A, P)
            A, P = A - cA, P - cP
            a = np.einsum("ij,ij->i", P, P)
            b = np.einsum("ij,ij->i", A, P)
            c = np.einsum("ij,ij->i", A, A) - (0.5 * self.delta) ** 2
            m = a > 0.0
            if m.any():
                disc = np.maximum(b[m] * b[m] - a[m] * c[m], 0.0)
                root = (-b[m] + np.sqrt(disc)) / a[m]
                t = min(t, float(np.maximum(root, 0.0).min()))
            t_ball = t
            S = 1.0 / CCD_SAFETY
            E1 = A + S * P
            m_ends = np.sqrt(np.maximum(np.einsum("ij,ij->i", A, A), np.einsum("ij,ij->i", E1, E1)))
            ncc = [0, 0]
            for n_kind, (kind, rec) in enumerate((("pt", self.pt), ("ee", self.ee))):
                sel = self._bar_pairs(kind, rec, "ccd")
                idx = sel["idx"]
                if idx.shape[0] == 0:
                    continue
                # the one-shot bounds: the pairs whose distance at X0 exceeds their motion
                # from X0 all along the extended path Y -> Y + S P, relative to the table's
                # mean (per node: the larger of the path's two ends, each node's distance
                # to the mean motion being convex in t), then relative to the pair's own
                # mean (per pair) cannot meet on it
                split = 1 if kind == "pt" else 2
                dist0 = sel["dist0"]
                moving = np.flatnonzero(~(dist0 * (1.0 - 1e-9) - _pair_max(split, m_ends[idx]) > 0.0))
                D0 = A[idx[moving]]
                D1 = D0 + S * P[idx[moving]]
                moving = moving[~px.motion_clear(dist0[moving], D0, D1, split)]
                ncc[n_kind] = moving.size
                if moving.size == 0:
                    continue
                idx = idx[moving]
                V0 = Y[idx]
                V1 = V0 + S * Pabs[idx]
                # additive CCD, at most CCD_ITERATIONS advances (then the time reached, which
                # is safe): a pair sliding at a small gap would otherwise take
                # ~ |motion| / gap of them
                ccd = px.ccd_point_triangle if kind == "pt" else px.ccd_edge_edge
                toi = ccd(*(V0[:, k] for k in range(4)), *(V1[:, k] for k in range(4)),
                          max_iterations=CCD_ITERATIONS)
                if toi.size:
                    t = min(t, float(toi.min()))
        self.limits = (t_ball, t)                  # the motion allowance's and the CCD's (rank-local)
        self.ccd_last = tuple(ncc)                 # pairs the bounds left to the iterative CCD
        self.ccd_pairs += sum(ncc)
        return self.comm.allreduce(t, op=_mpi().MIN)

    # ------------------------------------------------------------------ checks
    def check_start(self, x, restart=False):
        """InputError (collective) if a pair that counts is closer than d at the start
        (or touches, with a restart)."""
        self.delta = 0.0
        self.build(x)
        self._hold()
        X = self.X0
        msgs = []
        limit = 0.0 if restart else self.dhat2
        for kind, rec in (("pt", self.pt), ("ee", self.ee)):
            idx = rec["idx"][rec["bar"]]
            if idx.shape[0] == 0:
                continue
            d2 = _dist2(kind, X[idx])
            bad = np.flatnonzero(~(d2 > limit) if restart else ~(d2 >= limit))
            for k in bad[:3]:
                nn = self.nat[idx[k]]
                if kind == "pt":
                    what = (f"node {self.topo.describe_node(nn[0])} and the triangle "
                            f"{'-'.join(self.topo.describe_node(v) for v in nn[1:])}")
                else:
                    what = (f"the edges {'-'.join(self.topo.describe_node(v) for v in nn[:2])} and "
                            f"{'-'.join(self.topo.describe_node(v) for v in nn[2:])}")
                msgs.append((float(np.sqrt(max(d2[k], 0.0))), what, int(bad.size) if k == bad[0] else 0))
        allm = [m for part in self.comm.allgather(msgs) for m in part]
        if allm:
            allm.sort()
            dist, what, _ = allm[0]
            count = sum(m[2] for m in allm)
            raise InputError(
                f"-self_collision_distance: {self.d:g}: the {'restart state' if restart else 'start shape'} "
                f"already has {count if count > 1 else 'a'} pair(s) closer than d that are not excluded "
                f"(docs/selfcontact.md), the closest: {what} at distance {dist:.4g}; accepted: a smaller "
                f"-self_collision_distance, or a shape whose parts that are not grid neighbours are at least "
                f"d apart")

    def min_distance(self, x):
        """The smallest distance between pairs that count (with the barrier), over the
        candidates found around x with the motion allowance delta >= d (collective; inf if
        none is within d + delta)."""
        keep = self.delta
        self.delta = max(self.delta, self.d)
        try:
            self.build(x)
        finally:
            self.delta = keep
        X = self.X0
        lo = math.inf
        for kind, rec in (("pt", self.pt), ("ee", self.ee)):
            idx = rec["idx"][rec["bar"]]
            if idx.shape[0]:
                lo = min(lo, float(np.sqrt(max(_dist2(kind, X[idx]).min(), 0.0))))
        return self.comm.allreduce(lo, op=_mpi().MIN)

    def describe(self):
        return f"self-collision barrier d={self.d:g}, kappa={self.kappa:g} ({'auto' if self.auto else 'given'})"

    def destroy(self):
        if self._scatter is not None:
            self._scatter.destroy()
            self._tab.destroy()
            self._scatter = None


# --------------------------------------------------------------------------
def _mpi():
    from mpi4py import MPI
    return MPI


def _distance(kind, V, want):
    if kind == "pt":
        return px.point_triangle_distance(V[:, 0], V[:, 1], V[:, 2], V[:, 3], want=want)
    return px.edge_edge_distance(V[:, 0], V[:, 1], V[:, 2], V[:, 3], want=want)


def _dist2(kind, V):
    if V.shape[0] == 0:
        return np.zeros(0)
    return _distance(kind, V, "d2")[0]


def _ball_gap(kind, V):
    """(k,) a lower bound of each pair's distance (V (k, 4, 3)): the distance between
    the balls about the primitives' centroids that hold them."""
    if V.shape[0] == 0:
        return np.zeros(0)

    def n2(u):
        return u[:, 0] * u[:, 0] + u[:, 1] * u[:, 1] + u[:, 2] * u[:, 2]

    v0, v1, v2, v3 = V[:, 0], V[:, 1], V[:, 2], V[:, 3]
    if kind == "pt":
        ca, ra = v0, 0.0
        cb = (v1 + v2 + v3) / 3.0
        rb = np.sqrt(np.maximum(np.maximum(n2(v1 - cb), n2(v2 - cb)), n2(v3 - cb)))
    else:
        ca, cb = 0.5 * (v0 + v1), 0.5 * (v2 + v3)
        ra, rb = 0.5 * np.sqrt(n2(v1 - v0)), 0.5 * np.sqrt(n2(v3 - v2))
    return np.sqrt(n2(ca - cb)) - ra - rb


def _box_gap(kind, V):
    """(k,) a lower bound of each pair's distance (V (k, 4, 3)): the distance between
    the primitives' axis-aligned bounding boxes."""
    v0, v1, v2, v3 = V[:, 0], V[:, 1], V[:, 2], V[:, 3]
    if kind == "pt":
        alo = ahi = v0
        blo = np.minimum(np.minimum(v1, v2), v3)
        bhi = np.maximum(np.maximum(v1, v2), v3)
    else:
        alo, ahi = np.minimum(v0, v1), np.maximum(v0, v1)
        blo, bhi = np.minimum(v2, v3), np.maximum(v2, v3)
    g = np.maximum(np.maximum(blo - ahi, alo - bhi), 0.0)
    return np.sqrt(g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1] + g[:, 2] * g[:, 2])


def _box_gap_keep(alo, ahi, blo, bhi, i, j, reach):
    """(k,) bool: the pairs (i, j) of primitives whose axis-aligned boxes (a's corners
    alo, ahi (n, 3), b's blo, bhi (m, 3)) are closer than reach (_box_gap's arithmetic on
    the primitives' own boxes: the same numbers, without gathering the pairs' nodes)."""
    g = np.maximum(np.maximum(blo[j] - ahi[i], alo[i] - bhi[j]), 0.0)
    return ~(np.sqrt(g[:, 0] * g[:, 0] + g[:, 1] * g[:, 1] + g[:, 2] * g[:, 2]) >= reach)


def _mollified(mol):
    """(k,) bool: the edge pairs whose mollifier (value, gradient, Hessian) is not 1."""
    return (mol[0] != 1.0) | np.any(mol[1] != 0.0, axis=1)


def _pair_max(split, v):
    """(k,) the largest of v (k, 4) over each primitive, summed."""
    if split == 1:
        return v[:, 0] + np.maximum(np.maximum(v[:, 1], v[:, 2]), v[:, 3])
    return np.maximum(v[:, 0], v[:, 1]) + np.maximum(v[:, 2], v[:, 3])


def _pair_key(kind, nn, nnodes):
    """A pair's int64 key from its natural node ids (k, 4) (the same on every rank)."""
    if nn.shape[0] == 0:
        return np.zeros(0, np.int64)
    a = np.sort(nn[:, :1 if kind == "pt" else 2], axis=1)
    b = np.sort(nn[:, 1 if kind == "pt" else 2:], axis=1)
    if kind == "ee":
        swap = (a[:, 0] > b[:, 0]) | ((a[:, 0] == b[:, 0]) & (a[:, 1] > b[:, 1]))
        a, b = np.where(swap[:, None], b, a), np.where(swap[:, None], a, b)
    h = np.zeros(nn.shape[0], np.int64)
    for col in np.concatenate([a, b], axis=1).T:
        h = h * np.int64(1000003) + col.astype(np.int64)
    return h * 2 + (1 if kind == "ee" else 0)


def _block_csr(PETSc, n_own, n_glob, keys):
    """The CSR structure of a block-size-3 AIJ matrix (3 n_own local rows of 3 n_glob)
    whose 3x3 blocks are at the sorted keys (owned row node) n_glob + (global column
    node): (indptr, indices, pos) with pos (len(keys), 3, 3) each block entry's place."""
    br, bc = keys // n_glob, keys % n_glob
    nb = np.bincount(br, minlength=n_own)
    bptr = np.concatenate([[0], np.cumsum(nb)])
    lens = np.repeat(3 * nb, 3)
    indptr = np.concatenate([[0], np.cumsum(lens)]).astype(PETSc.IntType)
    nnz = 9 * keys.size
    indices = np.empty(nnz, np.int64)
    jb = np.arange(keys.size) - bptr[br]
    a = np.arange(3)[None, :, None]
    b = np.arange(3)[None, None, :]
    pos = 9 * bptr[br][:, None, None] + a * 3 * nb[br][:, None, None] + 3 * jb[:, None, None] + b
    indices[pos.reshape(-1)] = (3 * bc[:, None, None] + b + 0 * a).reshape(-1)
    return indptr, indices.astype(PETSc.IntType), pos.reshape(-1)


def _block_matrix(PETSc, pcomm, n_own, n_glob, pattern, where, blocks):
    """The block-size-3 AIJ matrix on `pattern` (keys, _block_csr of them) of the pairs'
    3x3 blocks at the pattern's entries `where`, duplicates summed (_block_values)."""
    keys, (indptr, indices, pos) = pattern
    values = _block_values(pattern, where, blocks)
    sizes = ((3 * n_own, 3 * n_glob), (3 * n_own, 3 * n_glob))
    C = PETSc.Mat().createAIJ(sizes, bsize=3, csr=(indptr, indices, values), comm=pcomm)
    C.assemble()
    return C


def _block_values(pattern, where, blocks):
    """The CSR values (9 len(keys),) on `pattern` (keys, _block_csr of them) of the pairs'
    3x3 blocks at the pattern's entries `where`, duplicates summed: blocks a list of
    (H (k, 12, 12), sel), the (pair, row node, column node) blocks of H in that order,
    those of sel ((16 k,) bool) only unless sel is None; `where` has their entries, the
    list's in turn."""
    keys, (indptr, indices, pos) = pattern
    vals = np.zeros((keys.size, 9))
    start = 0
    for H, sel in blocks:
        H5 = H.reshape(-1, 4, 3, 4, 3)
        n = 16 * H5.shape[0] if sel is None else int(np.count_nonzero(sel))
        w = where[start:start + n]
        start += n
        for i in range(3):
            for j in range(3):
                x = H5[:, :, i, :, j].reshape(-1)
                vals[:, 3 * i + j] += np.bincount(w, weights=x if sel is None else x[sel], minlength=keys.size)
    values = np.empty(9 * keys.size)
    values[pos] = vals.reshape(-1)
    return values
