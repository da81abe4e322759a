"""The fully implicit step: Newton's method (PETSc SNES) on (MODEL.md section 5)

    F(R) = K(R) R + c R - G_t = 0,      c = mu/dt^2 + gamma/(2 dt),
    G_t  = F_t + c R_t + (mu/dt - gamma/2) V_t,      V_{t+dt} = (R - R_t)/dt,

with the pinned rows replaced by c (R_i - R_t,i) (MODEL.md section 6).  The
unknown is a dof-3 DMDA global Vec (grid.da), so the Jacobian is 3N x 3N, stored
as AIJ with block size 3 (one 3x3 block per pair of neighbouring nodes).

The Jacobian is exact.  Writing K(R) R = sum_t m_t A_t^T diag(w_t(R)) B_t R over
the terms t of MODEL.md section 4 (A_t, B_t difference operators, w_t = alpha_ij
or beta_ij, m_t = 2 for the beta_12 term), its block (q, p) is

    dF_q/dR_p = K(R)_qp I3 + c delta_qp I3
                + sum_t m_t sum_k A_t[k, q] (B_t R)_k (x) dw_t[k]/dR_p,

an outer product of 3-vectors per node k and term t:
  membrane   w = eta_ij (G_ij - G0_ij), G_ij = D_i+ r . D_j+ r:
             dw[k]/dR_p = eta_ij (D_i+[k,p] (D_j+ r)_k + D_j+[k,p] (D_i+ r)_k)
  constant beta: w is constant, so that term is K_beta (x) I3 only;
  xi         w = xi_ij (B_ij - B0_ij), B_ij = n . D_ij+ r, n = t1 x t2 / |t1 x t2|:
             dw[k]/dR_p = xi_ij (D_ij+[k,p] n_k + s1[k,p] (t2 x w_k) + s2[k,p] (w_k x t1)),
             w_k = (I - n n^T) (D_ij+ r)_k / |t1 x t2|, s_i the (central, forward or
             backward) tangent stencil of MODEL.md section 3;
each term only where it is defined (the masks of mesh.stencil.Operators; 0 at a
collapsed pole, where n = 0).  All of it is vectorised numpy over the local
patch: per node 3x3 outer products (component-major), shifted and added into
the column offsets J reaches (7 of the 3x3 box for membranes, 13 with constant
beta, 15 with xi), then written per Newton iteration straight into the value
arrays PETSc uses for a CSR structure computed once (BlockStructure).
tests/mpi/test_jacobian.py checks it against central finite differences of the
residual.

Pins (constraint_method):
  row        pinned rows of J are c I, residual c (R_i - R_t,i) (the paper's rows);
  symmetric  also zero the pinned columns of the free rows: exact, because the
             initial guess satisfies the pins so every Newton update is 0 there;
             J stays symmetric for the membrane and constant beta;
  celniker   MODEL.md section 6's elimination without moving known values: the
             free rows see K(R) R~ with R~ = R with the pinned entries set to 0
             (K's coefficients still come from the true R), the implicit
             counterpart of the semi-implicit step's dropped rows and columns.

Solvers: SNES newtonls with the bt line search; the linear solver default is
solver.default_solver's (GMRES + block Jacobi ILU(0) for membranes, MUMPS LU
with bending), KSP rtol 1e-6; Newton stops at ||F|| < ATOL_H c h_min sqrt(3N),
||F|| < 1e-9 ||F_0|| or an update below 1e-10 ||R||; every -snes_*, -ksp_*,
-pc_* option overrides these (snes.setFromOptions()).  Initial guess R_t + dt V_t.
"""
import numpy as np

from ..errors import SolveFailure
from ..mesh.stencil import window
from ..solvers.jacobian import BlockStructure
from ..solvers.linear import apply_default_solver

# Newton's absolute tolerance: ||F|| < ATOL_H * c * h_min * sqrt(3N), i.e. an RMS position
# correction F/c below ATOL_H grid spacings where c dominates J.  1e-8 takes one Newton
# iteration per step on the paper's sheet (1e-10 took two) and moves its state after 600
# steps by 4e-8 of its size
ATOL_H = 1e-8

def _reason_name(enum, reason):
    for k, v in vars(enum).items():
        if not k.startswith("_") and k.isupper() and v == reason:
            return k
    return str(reason)


class Implicit:
    name = "implicit"
    # Newton's initial guess: R_t + dt V_t ('velocity') or R_t ('position'); see
    # runs/stability/newton_cost.py for the measurement behind the default
    predictor = "velocity"

    def __init__(self, PETSc, grid, model, pins, cfg):
        from ..errors import InputError
        self.PETSc = PETSc
        self.grid = grid
        self.model = model
        self.pins = pins
        self.cfg = cfg
        self.mu = cfg.mass
        self.gamma = cfg.damping
        self.method = cfg.constraint_method
        if self.method not in ("row", "symmetric", "celniker"):
            raise InputError(f"-constraint_method: unknown value '{self.method}'; accepted: row, symmetric, celniker")
        if model.width > grid.width:
            raise ValueError("the grid's stencil width is smaller than the model's")
        p = grid.patch
        self.owned = p.owned
        ops = model.ops
        h1, h2 = ops.h1, ops.h2
        self.D = ops.D
        self.tangent_stencil = ops.tangents
        self.masks = ops.defined
        self.structure = BlockStructure(PETSc, grid, self._reachable_offsets(), pins)
        self.slot = {o: s for s, o in enumerate(self.structure.offsets)}
        self.J = self.structure.A
        self.symmetric = (not model.use_xi) and ((not pins) or self.method == "symmetric")
        if self.symmetric:
            self.J.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            self.J.setOption(PETSc.Mat.Option.SYMMETRY_ETERNAL, True)
        self.pinned = pins.owned_mask.reshape(-1)
        self.ghost_pinned = pins.ghost_mask
        self.c = self.coefficient(cfg.dt)
        self.G = None
        self.Rt = None
        self.x = grid.da.createGlobalVec()
        self.f = grid.da.createGlobalVec()
        self.h_min = min(h1, h2)
        self.n_dofs = 3 * grid.M * grid.N
        self._setup_snes(PETSc, cfg)
        self.linear_iterations = 0
        self.newton_iterations = 0
        self.history = []
        self.stages = {k: PETSc.Log.Stage(k) for k in ("assembly", "solve")}

    @property
    def iterations(self):
        """Krylov iterations of each Newton iteration of the last step (-monitor)."""
        return list(self.history)

    # ---- set-up ----------------------------------------------------------
    def _setup_snes(self, PETSc, cfg):
        opts = PETSc.Options()
        snes = PETSc.SNES().create(comm=self.grid.comm)
        snes.setDM(self.grid.da)
        snes.setType("newtonls")
        # newtonls defaults to the bt line search (petsc4py 3.18 has no SNESLineSearch API)
        snes.setFunction(self._residual_cb, self.f)
        snes.setJacobian(self._jacobian_cb, self.J, self.J)
        # defaults; -snes_rtol/-snes_atol/-snes_stol/-snes_max_it override them.  atol is
        # set per step (it scales with c, see ATOL_H) unless -snes_atol is given
        self.user_atol = opts.hasName("snes_atol")
        snes.setTolerances(rtol=1e-9, atol=self._atol(self.c), stol=1e-10, max_it=50)
        ksp = snes.getKSP()
        apply_default_solver(ksp, cfg, self.grid.size)
        # the SNES tests the true nonlinear residual, so the linear tolerance only sets the
        # cost: 1e-6 needs the same Newton iterations as 1e-10 on the hanging sheet at
        # h = 10 and h = 1/20 (runs/stability/newton_cost.py) with ~40% fewer Krylov ones
        ksp.setTolerances(rtol=1e-6, atol=1e-50, max_it=1000)
        snes.setConvergenceHistory(length=1000, reset=True)
        snes.setFromOptions()
        self.snes = snes
        self.ksp = snes.getKSP()
        self._check_symmetry_needs(cfg)

    def _atol(self, c):
        return ATOL_H * c * self.h_min * np.sqrt(self.n_dofs)

    def _check_symmetry_needs(self, cfg):
        """CG, MINRES and Cholesky/ICC need a symmetric Jacobian: refuse them where it is not."""
        from ..errors import InputError
        needs = self.ksp.getType() in ("cg", "minres", "symmlq", "cr") or \
            self.ksp.getPC().getType() in ("cholesky", "icc")
        if needs and not self.symmetric:
            why = ("xi (eq. 17) makes the implicit Jacobian non-symmetric" if self.model.use_xi else
                   f"-constraint_method '{self.method}' with pins makes the implicit Jacobian non-symmetric")
            accepted = ("a non-symmetric solver (LU, GMRES)" if self.model.use_xi else
                        "-constraint_method symmetric (same solution) or a non-symmetric solver (LU, GMRES)")
            raise InputError(f"-integrator implicit: {why}, but the solver {self.describe()} needs "
                             f"a symmetric matrix; accepted: {accepted}")

    def coefficient(self, dt):
        return self.mu / dt ** 2 + self.gamma / (2.0 * dt)

    def _reachable_offsets(self):
        """The column offsets (dm, dn) a row of J reaches: op - oa over the (A, B) stencil
        pairs of K's terms and the (A, dw) pairs of the derivative terms.  The membrane
        reaches 7 of the 3x3 box (never (1,1) and (-1,-1)), constant beta 13 of the 5x5
        box, xi (whose dn/dR adds the tangent stencils) 15."""
        pairs = [("1", "1"), ("1", "2"), ("2", "1"), ("2", "2")]
        if self.model.bending:
            pairs += [("11", "11"), ("12", "12"), ("22", "22")]
        stencils = dict(self.D)
        if self.model.use_xi:
            stencils["t1"] = self.tangent_stencil[1]
            stencils["t2"] = self.tangent_stencil[2]
            pairs += [(ij, t) for ij in ("11", "12", "22") for t in ("t1", "t2")]
        offs = {(ob[0] - oa[0], ob[1] - oa[1]) for a, b in pairs
                for (oa, _) in self.D[a] for (ob, _) in stencils[b]}
        return sorted(offs, key=lambda o: (o[1], o[0]))

    def describe(self):
        ls = ""
        if self.snes.getType() == "newtonls":
            ls = self.PETSc.Options().getString("snes_linesearch_type", "bt")
        from ..solvers.linear import describe_ksp
        return f"{self.snes.getType()}{'(' + ls + ')' if ls else ''}+{describe_ksp(self.ksp)}"

    # ---- the residual ----------------------------------------------------
    def _applied(self, Rg):
        """The vector K(R) multiplies: R, or R~ (pinned entries 0) for 'celniker'."""
        if self.method == "celniker" and self.pins:
            return np.where(self.ghost_pinned[..., None], 0.0, Rg)
        return Rg

    def _differences(self, X):
        """D_1+ X, D_2+ X (and, with bending, D_11+ X, D_12+ X, D_22+ X) on the ghosted patch."""
        return self.model.ops.differences(X, second=self.model.bending)

    def _terms(self, Rg, dR):
        """(weight w_t, multiplier m_t, A-stencil name, B-stencil name) over the ghosted
        patch: K(R) = sum_t m_t A_t^T diag(w_t) B_t (MODEL.md section 4).  alpha_ij =
        eta_ij (G_ij - G0_ij) as ElasticModel.alpha, from the differences dR of R."""
        m = self.model
        eta = m.eta[:, 0, 0]
        d1, d2 = dR["1"], dR["2"]
        G0 = m.G0
        a11 = eta[0] * (np.einsum("...k,...k->...", d1, d1) * self.masks["1"] - G0[0])
        a12 = eta[1] * (np.einsum("...k,...k->...", d1, d2) * self.masks["12"] - G0[1])
        a22 = eta[2] * (np.einsum("...k,...k->...", d2, d2) * self.masks["2"] - G0[2])
        terms = [(a11, 1.0, "1", "1"), (a12, 1.0, "1", "2"), (a12, 1.0, "2", "1"), (a22, 1.0, "2", "2")]
        if m.bending:
            beta = m.beta_coeffs(Rg)
            terms += [(beta[0], 1.0, "11", "11"), (2.0 * beta[1], 1.0, "12", "12"), (beta[2], 1.0, "22", "22")]
        return terms

    def elastic_force(self, Rg):
        """K(R) X for the owned nodes (n_own, 3), X = _applied(R)."""
        Xg = self._applied(Rg)
        dX = self._differences(Xg)
        dR = dX if Xg is Rg else self._differences(Rg)
        e = np.zeros(self.grid.patch.owned_shape + (3,))
        for w, mult, a, b in self._terms(Rg, dR):
            P = (mult * w)[..., None] * dX[b]
            for (oa, ca) in self.D[a]:
                e += ca * window(P, -oa[0], -oa[1], self.owned)
        return e.reshape(-1, 3)

    def prepare(self, R, V, F, dt):
        """Set the step's constants from the owned (n_own, 3) R_t, V_t, F_t."""
        self.c = c = self.coefficient(dt)
        self.Rt = np.array(R, float)
        self.G = F + c * R + (self.mu / dt - 0.5 * self.gamma) * V          # eq. 24
        if not self.user_atol:
            rtol, _, stol, max_it = self.snes.getTolerances()
            self.snes.setTolerances(rtol=rtol, atol=self._atol(c), stol=stol, max_it=max_it)

    def residual(self, Rg):
        """F(R) for the owned nodes (n_own, 3) from the ghosted iterate Rg."""
        R = Rg[self.owned].reshape(-1, 3)
        r = self.elastic_force(Rg) + self.c * R - self.G
        if self.pins:
            p = self.pinned
            r[p] = self.c * (R[p] - self.Rt[p])
        return r

    # ---- the Jacobian ----------------------------------------------------
    def _derivative_blocks(self, Rg, dR, dX):
        """The d w_t / dR part of J as {(A-stencil name, dw-stencil key): Mk}, meaning
        block (k + oa, k + op) += ca * cp * Mk[k] for (oa, ca) in A and (op, cp) in the
        dw stencil (cp a number, or per node for the tangent stencils 't1', 't2'); Mk
        is the sum over the terms t of m_t weight_t u_k (x) g_k, u = B_t X.  Arrays are
        component-major: vectors (3, gny, gnx), Mk (3, 3, gny, gnx)."""
        m = self.model
        eta = m.eta[:, 0, 0]
        out = {}

        def cm(a):
            return np.ascontiguousarray(np.moveaxis(a, -1, 0))

        def add(key, coef, u, g):
            Mk = (coef * u)[:, None] * g[None, :]
            if key in out:
                out[key] += Mk
            else:
                out[key] = Mk

        d1, d2 = cm(dR["1"]), cm(dR["2"])
        x1, x2 = (d1, d2) if dX is dR else (cm(dX["1"]), cm(dX["2"]))
        e11 = eta[0] * self.masks["1"]
        e12 = eta[1] * self.masks["12"]
        e22 = eta[2] * self.masks["2"]
        # alpha_ij = eta_ij (D_i r . D_j r - G0): dalpha_ij = eta_ij (D_i^T D_j r + D_j^T D_i r)
        add(("1", "1"), 2.0 * e11, x1, d1)           # 11
        add(("1", "1"), e12, x2, d2)                 # 12: A = D1, u = D2 X
        add(("1", "2"), e12, x2, d1)
        add(("2", "2"), e12, x1, d1)                 # 21: A = D2, u = D1 X
        add(("2", "1"), e12, x1, d2)
        add(("2", "2"), 2.0 * e22, x2, d2)           # 22
        if m.use_xi:
            ops = m.ops
            xi = m.xi[:, 0, 0]
            n, inv, t1, t2 = ops.normal_frame(Rg)
            for k, (ij, mult) in enumerate((("11", 1.0), ("12", 2.0), ("22", 1.0))):
                v = dR[ij]                                  # B_ij = n . D_ij r (true r)
                wv = (v - n * np.einsum("...k,...k->...", n, v)[..., None]) * inv[..., None]
                coef = mult * xi[k] * self.masks[ij]
                u = cm(dX[ij])
                add((ij, ij), coef, u, cm(n))                      # n . D_ij dr
                add((ij, "t1"), coef, u, cm(np.cross(t2, wv)))     # (D_ij r) . dn, dn from dt1
                add((ij, "t2"), coef, u, cm(np.cross(wv, t1)))     # ... and from dt2
        return out

    def jacobian_values(self, Rg):
        """The block values vals[slot, a, b, j, i] of J at the ghosted iterate Rg (a
        buffer reused by the next call).  Component-major, so that every product and
        sum runs over contiguous node arrays (3x faster than (..., 3, 3) layouts)."""
        st = self.structure
        owned = self.owned
        ny, nx = self.grid.patch.owned_shape
        nslots = len(st.offsets)
        slot = self.slot
        Xg = self._applied(Rg)
        dX = self._differences(Xg)
        dR = dX if Xg is Rg else self._differences(Rg)
        # K(R) (x) I3 (alpha and beta parts, as ElasticModel.stencil) + c I
        scal = np.zeros((nslots, ny, nx))
        for w, mult, a, b in self._terms(Rg, dR):
            for (oa, ca) in self.D[a]:
                wk = (mult * ca) * window(w, -oa[0], -oa[1], owned)
                for (ob, cb) in self.D[b]:
                    scal[slot[(ob[0] - oa[0], ob[1] - oa[1])]] += cb * wk
        scal[st.center] += self.c
        if getattr(self, "_vals", None) is None:
            self._vals = np.empty(st.vshape)
            self._tmp = np.empty(st.vshape[1:])
        vals, tmp = self._vals, self._tmp
        vals.fill(0.0)
        for a in range(3):
            vals[:, a, a] = scal
        for (a_name, key), Mk in self._derivative_blocks(Rg, dR, dX).items():
            stencil = self.tangent_stencil[int(key[1])] if key[0] == "t" else self.D[key]
            for (op, cp) in stencil:
                if isinstance(cp, np.ndarray):
                    Mp, cpf = Mk * cp, 1.0
                else:
                    Mp, cpf = Mk, cp
                for (oa, ca) in self.D[a_name]:
                    np.multiply(window(Mp, -oa[0], -oa[1], owned, lead=2), ca * cpf, out=tmp)
                    vals[slot[(op[0] - oa[0], op[1] - oa[1])]] += tmp
        if self.pins:
            rp = st.rowpin
            vals[:, :, :, rp] = 0.0
            vals[st.center][:, :, rp] = (self.c * np.eye(3))[:, :, None]
            if self.method in ("symmetric", "celniker"):
                for k in range(nslots):
                    vals[k][:, :, st.colpin[k] & ~rp] = 0.0
        return vals

    def assemble_jacobian(self, Rg):
        self.structure.write(self.jacobian_values(Rg))

    # ---- SNES callbacks --------------------------------------------------
    def _residual_cb(self, snes, x, f):
        self.stages["assembly"].push()
        try:
            f.setArray(self.residual(self.grid.ghosted(x)).reshape(-1))
        finally:
            self.stages["assembly"].pop()

    def _jacobian_cb(self, snes, x, J, P):
        self.stages["assembly"].push()
        try:
            self.assemble_jacobian(self.grid.ghosted(x))
            if J.handle != P.handle:
                J.assemble()               # e.g. -snes_mf_operator: J is matrix-free
        finally:
            self.stages["assembly"].pop()

    # ---- one step ----------------------------------------------------------
    def step(self, Rg, R, V, F, dt):
        """One fully implicit step from (R_t, V_t); returns (R_{t+dt}, V_{t+dt})."""
        PETSc = self.PETSc
        self.newton_iterations = self.linear_iterations = 0
        self.history = []
        self.prepare(R, V, F, dt)
        x0 = R + dt * V if self.predictor == "velocity" else np.array(R)   # initial guess
        if self.pins:
            x0[self.pinned] = R[self.pinned]     # the pins hold: the updates are 0 there
        self.x.setArray(x0.reshape(-1))
        self.stages["solve"].push()
        try:
            self.snes.solve(None, self.x)
        except PETSc.Error as exc:
            raise SolveFailure(f"PETSc error {exc.ierr} in the Newton solve ({self.describe()})") from None
        finally:
            self.stages["solve"].pop()
        reason = self.snes.getConvergedReason()
        self.newton_iterations = its = self.snes.getIterationNumber()
        self.linear_iterations = self.snes.getLinearSolveIterations()
        fn, lits = self.snes.getConvergenceHistory()
        self.history = [int(v) for v in lits[1:its + 1]] if len(lits) > its else [int(v) for v in lits]
        self.fnorms = [float(v) for v in fn]
        if reason < 0:
            kr = self.ksp.getConvergedReason()
            raise SolveFailure(
                f"Newton did not converge: {_reason_name(PETSc.SNES.ConvergedReason, reason)} after "
                f"{its} iteration(s) (last linear solve: {_reason_name(PETSc.KSP.ConvergedReason, kr)} "
                f"after {self.ksp.getIterationNumber()} iterations; {self.describe()})")
        Rn = self.x.getArray(readonly=True).reshape(-1, 3).copy()
        from mpi4py import MPI
        finite = bool(np.all(np.isfinite(Rn)))
        if not self.grid.comm.tompi4py().allreduce(finite, op=MPI.LAND):
            raise SolveFailure(f"the Newton solve returned non-finite positions ({self.describe()})")
        if self.pins:
            Rn[self.pinned] = R[self.pinned]     # exact to roundoff already; keep it exact
        Vn = (Rn - R) / dt                                                  # eq. 25
        return Rn, Vn
