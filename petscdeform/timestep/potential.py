"""Newton's method on the step's incremental potential (docs/implicit.md).

The implicit step  K(R) R + c R - G_t = 0  is the stationarity condition of

    Phi(R) = E(R) + c/2 |R|^2 - G_t . R        (+ a contact barrier, when there is one)

where E is the elastic energy whose gradient is K(R) R (the membrane's
1/4 eta (G - G0)^2 and constant beta's 1/2 beta |D_ij r|^2, summed over the
nodes; docs/model.md section 4).  Under compression E is not convex, so the
Jacobian (Phi's Hessian) can be indefinite: a plain Newton step need not go
downhill and a line search on |F| can stall.  Minimising Phi instead makes every
accepted iterate lower Phi, so each step makes progress, and a local minimum is
a physical state (a buckled sheet), never a saddle.

Two globalisations (`-implicit_globalization`):
  trust       a Levenberg-Marquardt trust region: solve (H + lambda I) p = -g,
              accept R + p when Phi drops by at least 1e-4 of what the quadratic
              model m(p) = g.p + 1/2 p.H p predicts; lambda shrinks (x 1/3) after a
              good step (rho > 0.75) and grows (x 4, from lambda_0 = c) after a
              rejected one or when m(p) >= 0 (H + lambda I indefinite there).  A
              large lambda turns the step into a short gradient step, so some
              lambda always gives descent.
  linesearch  the exact Newton direction (lambda = 0, increased as above only
              when p is not a descent direction or the solve fails), then an
              Armijo backtracking line search on Phi.
Convergence is tested on the residual as before: |g| < atol, |g| < rtol |g_0|,
or an update below stol |R|.
"""
import math

import numpy as np


TRUST_REGION_KSPS = ("stcg", "nash", "gltr")      # CG variants that honour a trust-region radius


class _PetscC:
    """The few PETSc C calls petsc4py 3.18 does not wrap (trust-region CG)."""

    def __init__(self, PETSc):
        import ctypes
        lib = ctypes.CDLL(PETSc.__file__)
        self.set_radius = lib.KSPCGSetRadius
        self.set_radius.argtypes = [ctypes.c_void_p, ctypes.c_double]
        self.get_normd = lib.KSPCGGetNormD
        self.get_normd.argtypes = [ctypes.c_void_p, ctypes.POINTER(ctypes.c_double)]
        self.use_abs = lib.PCJacobiSetUseAbs
        self.use_abs.argtypes = [ctypes.c_void_p, ctypes.c_int]
        self._d = ctypes.c_double()
        self._byref = ctypes.byref

    def radius(self, ksp, r):
        if self.set_radius(ksp.handle, float(r)) != 0:
            raise RuntimeError("KSPCGSetRadius failed")

    def normd(self, ksp):
        if self.get_normd(ksp.handle, self._byref(self._d)) != 0:
            raise RuntimeError("KSPCGGetNormD failed")
        return self._d.value


class Minimizer:
    """Minimise Phi with a Newton-type method.  The caller gives, all collective:
    residual(x, g)   g = grad Phi at the global Vec x
    assemble(x)      H = the Hessian at x, into the Mat `H` (operator of `ksp`)
    potential(x)     Phi(x) (a float, the same on every rank)
    evaluate(x, g)   optional: residual(x, g) and return potential(x), in one pass (where
                     that costs about one residual: the trial points, whose gradient is
                     the next iterate's once accepted)
    max_step(x, p)   the largest t in (0, 1] that keeps x + s p admissible for s <= t
                     (a contact barrier's bound), or None.
    refresh(x)       optional (attribute): bring H's cheaply changing part to x, keeping
                     the rest from the last assembly (the floor barrier's blocks; True when
                     done): H is then stale, as a kept H is (below)."""

    def __init__(self, PETSc, H, ksp, residual, assemble, potential, max_step=None,
                 method="trust", rtol=1e-9, atol=0.0, stol=1e-10, max_it=100, lambda0=1.0,
                 evaluate=None):
        self.PETSc = PETSc
        self.H, self.ksp = H, ksp
        self.residual, self.assemble, self.potential = residual, assemble, potential
        self.evaluate = evaluate
        self.max_step = max_step
        self.method = method
        self.rtol, self.atol, self.stol, self.max_it = rtol, atol, stol, max_it
        self.lambda0 = lambda0          # the shift's scale (c, the inertia's diagonal)
        self.lam = 0.0                  # carried over to the next step, shrunk
        # with a trust-region CG (stcg, nash, gltr) 'trust' is Steihaug-Toint: the
        # CG step stops on the trust region's boundary, following a direction of
        # negative curvature there, so H need not be shifted to be positive
        self.tr = method == "trust" and ksp.getType() in TRUST_REGION_KSPS
        self.delta = None               # the radius (the KSP's preconditioner norm), carried over
        self.delta_scale = 1.0          # the initial radius: sqrt(sum |H_ii|) * delta_scale
        self.gnorm = self.gnorm0 = 0.0  # |g| at the iterate being assembled and at the start of the solve
        self.cut_radius = False         # True: a max_step cut t < 1 shrinks the radius to t |p| (self-contact)
        self.c_api = _PetscC(PETSc) if self.tr else None
        self.its = self.linear_its = self.rejected = self.model_estimated = self.model_recomputed = 0
        # -implicit_jacobian reuse: True when the caller lets the first iteration of the
        # next solve use the H (and PC matrix) of the last assembly instead of assembling
        # at the start point; a step taken with it that is not accepted is tried again
        # with a fresh H (the lagged H changes only which steps are proposed: acceptance
        # is still judged on Phi and convergence on the true residual)
        self.reuse_first = False
        self.refresh = None
        self.refreshed = 0              # the last solve's iterations on a refreshed H
        # the Krylov solve's absolute stop (None: the KSP's own); a solve it stops at 0
        # iterations (|g| already below it: a forced iteration) is made again without it,
        # and after an iteration that was refused or cut |g| by less than half, the rest of
        # the solve goes without it (an inexact direction on an indefinite H can stall
        # Newton: a compressed sheet with the line search did, at 30x atol)
        self.ksp_atol = None
        self._loose = False
        self.reuse_tried = False        # the last solve's first iteration tried the kept H
        self.reused = False             # ... and its step was accepted
        self.fresh_its = 0              # the last solve's iterations taken with a fresh H
        self.reason = ""
        self.history = []               # linear iterations per Newton iteration
        self.potentials = []            # Phi after each accepted iteration
        self.trace = []                 # (|g|, lambda, accepted) per iteration of the last solve

    def _vecs(self, x):
        if getattr(self, "_g", None) is None or self._g.getSize() != x.getSize():
            # (gt, a trial point's gradient, is read only after H p has served the model:
            # one Vec for both)
            self._g, self._p, self._t, self._Hp = (x.duplicate() for _ in range(4))
            # with evaluate, a trial point's gradient is formed with its Phi, before the
            # model may need H p again (_same_verdict): a Vec of its own
            self._gt = self._Hp if self.evaluate is None else x.duplicate()
        return self._g, self._p, self._t, self._Hp, self._gt

    def _trial(self, xt, gt, fuse):
        """Phi(xt); with fuse, also gt = grad Phi(xt) in the same pass (evaluate)."""
        if fuse:
            return self.evaluate(xt, gt)
        return self.potential(xt)

    def _solve(self, lam, g, p):
        """p = -(H + lam I)^{-1} g; False if the solve failed."""
        PETSc = self.PETSc
        if lam > 0.0:
            self.H.shift(lam)
        A, Pmat = self.ksp.getOperators()
        self.ksp.setOperators(self.H, Pmat if Pmat.handle != A.handle else self.H)
        if self.tr:
            if self.delta is None:
                d = self.H.getDiagonal()
                d.abs()
                self.delta = math.sqrt(d.sum()) * self.delta_scale
                d.destroy()
            self.c_api.radius(self.ksp, self.delta)
        ok = True
        if self.ksp_atol is not None:
            rtol, _, dtol, max_it = self.ksp.getTolerances()
            self.ksp.setTolerances(rtol=rtol, atol=self.ksp_atol if self._loose else 1e-50, divtol=dtol,
                                   max_it=max_it)
        # H p' = g solved and p = -p' (the same p bitwise as H p = -g: every operation of
        # the solve is odd in its right-hand side, so its iterates and norms only change
        # sign), one pass over p instead of two over g; with a nonzero initial guess (p,
        # the last direction) -g itself
        negate_g = self.ksp.getInitialGuessNonzero()
        try:
            if negate_g:
                g.scale(-1.0)
            self.ksp.solve(g, p)
            if (self.ksp_atol and self._loose and self.ksp.getIterationNumber() == 0
                    and self.ksp.getConvergedReason() == PETSc.KSP.ConvergedReason.CONVERGED_ATOL):
                self.ksp.setTolerances(rtol=rtol, atol=0.0, divtol=dtol, max_it=max_it)
                self.ksp.solve(g, p)
            if not negate_g:
                p.scale(-1.0)
        except PETSc.Error as exc:
            # (a factorisation of an indefinite H can fail: more shift, or a smaller
            # radius, is the remedy; not for an error no shift changes)
            from ..errors import PETSC_FATAL
            if exc.ierr in PETSC_FATAL:
                raise                                # (g and H restored below)
            ok = False
        finally:
            if negate_g:
                g.scale(-1.0)
            if lam > 0.0:
                self.H.shift(-lam)
        its = self.ksp.getIterationNumber()
        self.linear_its += its
        self.history.append(its)
        # an iterative solve that ran out of iterations still gives a usable
        # (inexact) direction: the model and potential tests below judge it
        if ok and self.ksp.getConvergedReason() < 0 and \
                self.ksp.getConvergedReason() != self.PETSc.KSP.ConvergedReason.DIVERGED_MAX_IT:
            ok = False
        self.normd = self.c_api.normd(self.ksp) if (self.tr and ok) else None
        self.pnorm = p.norm() if ok else math.nan        # |p|, for _model and the step length
        return ok and math.isfinite(self.pnorm)

    # an iteration on a kept or refreshed H must cut |g| by this factor, else the next
    # H is assembled afresh
    LAGGED_CUT = 0.01

    def _model(self, g, p, gp, Hp, exact=False):
        """(m, e): the model m(p) = g.p + p.H p / 2 and a bound e on its error.
        Richardson's iteration with the unpreconditioned norm stops on the true residual
        r = -g - H p of its last iterate, whose norm it reports; then m = (g.p - p.r) / 2
        with |p.r| <= |p| |r|, so m is taken as g.p / 2 with e = |p| |r| / 2, and the
        MatMult H p is not made (at 1M nodes the step's costliest operation after the
        solve: J has 81 entries per node).  The caller forms H p after all (exact=True)
        wherever the decisions taken on m could differ anywhere in m +- e (_same_verdict),
        so that every decision, and every iterate, is the one H p gives.  Otherwise (another
        KSP, a preconditioned norm, a solve stopped on its iteration limit, a trust
        region's boundary step) H p is formed: e = 0."""
        ksp, PETSc = self.ksp, self.PETSc
        if (not exact and not self.tr and gp < 0.0 and ksp.getConvergedReason() > 0
                and ksp.getType() == PETSc.KSP.Type.RICHARDSON
                and ksp.getNormType() == PETSc.KSP.NormType.UNPRECONDITIONED):
            e = 0.5 * self.pnorm * ksp.getResidualNorm()
            if 0.5 * gp + e < 0.0:                  # m < 0 for certain (the descent test below)
                self.model_estimated += 1
                return 0.5 * gp, e
        self.H.mult(p, Hp)
        return gp + 0.5 * p.dot(Hp), 0.0

    @staticmethod
    def _same_verdict(dphi, pred, e, phi):
        """True when every predicted reduction in [pred - e, pred + e] gives the
        acceptance test below (dphi = Phi(trial) - Phi) the same outcome: the roundoff
        test on |pred|, and rho = dphi / pred against 1e-4, 0.25 and 0.75 (rho is monotone
        in pred where pred keeps its sign)."""
        tiny = 1e-10 * max(1.0, abs(phi))

        def verdict(q):
            if abs(q) <= tiny:
                return "roundoff"
            rho = dphi / q
            return (rho > 1e-4, rho < 0.25, rho > 0.75)
        lo, hi = pred - e, pred + e
        v = verdict(lo)
        if v != verdict(hi):
            return False
        return v == "roundoff" or (lo > 0.0) == (hi > 0.0)

    def solve(self, x):
        """Minimise from x (updated in place).  True when converged; self.reason
        says why it stopped."""
        g, p, xt, Hp, gt = self._vecs(x)
        self.its = self.linear_its = self.rejected = 0
        self.model_estimated = 0         # iterations whose model came from the solve's residual (_model)
        self.model_recomputed = 0        # ... and was formed from H p after all (_same_verdict)
        self.history, self.potentials, self.trace = [], [], []
        if self.evaluate is not None:
            phi = self.evaluate(x, g)
        else:
            self.residual(x, g)
            phi = self.potential(x)
        gnorm0 = gnorm = g.norm()
        self.potentials.append(phi)
        # a trial point's Phi is formed with its gradient (evaluate) unless the last
        # proposal was refused (the gradient of a refused point is not used: after a
        # refusal, Phi alone); gt_fresh: gt holds the gradient at the trial point xt
        fuse = self.evaluate is not None
        gt_fresh = False
        lam = self.lam / 10.0 if self.lam > 1e-2 * self.lambda0 else 0.0
        if self.tr:
            lam = 0.0
        # stale: H is the last assembly's, not this iterate's (the first iteration under
        # reuse_first); a proposal made with it that fails is made again with a fresh H,
        # from the same lambda / radius
        assembled = stale = self.reuse_first
        self._loose = self.ksp_atol is not None
        self.reused = self.reuse_tried = self.reuse_first
        self.reuse_first = False
        # with `refresh`, an iterate after the first uses the last assembly refreshed
        # at it (stale, as the kept H): where a proposal made with it fails, or it cut |g|
        # by less than LAGGED_CUT, the next H is assembled afresh (fresh_next)
        self.refreshed = 0
        fresh_next = False
        lagged = 0
        kept = stale                             # an H is held (assembled in this solve, or kept)
        on_refreshed = False                     # the H in use is a refreshed one
        if stale and self.refresh is not None:
            on_refreshed = bool(self.refresh(x))
        while True:
            if not math.isfinite(gnorm) or not math.isfinite(phi):
                self.reason = "DIVERGED_NANORINF"
                return False
            if gnorm <= self.atol and (self.its > 0 or gnorm == 0.0):    # at least one iteration (newton.py)
                self.reason = "CONVERGED_FNORM_ABS"
                break
            if gnorm <= self.rtol * gnorm0:
                self.reason = "CONVERGED_FNORM_RELATIVE"
                break
            if self.its >= self.max_it:
                self.reason = f"DIVERGED_MAX_IT (|F| = {gnorm:.3g}, from {gnorm0:.3g})"
                return False
            self.its += 1
            if self.rejected:
                self._loose = False                  # (see ksp_atol)
            if not assembled:
                self.gnorm, self.gnorm0 = gnorm, gnorm0     # for an assemble that adapts to the progress
                on_refreshed = False
                if self.refresh is not None and kept and not fresh_next and self.refresh(x):
                    stale = on_refreshed = True
                else:
                    self.assemble(x)
                    kept = True
                fresh_next = False
                assembled = True
            ok = self._solve(lam, g, p)
            gp = g.dot(p) if ok else 0.0
            merr = 0.0
            if ok:
                model, merr = self._model(g, p, gp, Hp)
            if stale and (not ok or gp >= 0.0 or model >= 0.0):
                assembled = stale = self.reused = False        # again with this iterate's H
                fresh_next = True
                self.its -= 1
                continue
            if not ok or gp >= 0.0 or model >= 0.0:
                # H + lam I is indefinite along p, or the solve failed: more shift
                # (the trust region: a smaller radius)
                self.trace.append((gnorm, self.delta if self.tr else lam, False))
                if self.tr:
                    self.delta *= 0.25
                else:
                    lam = max(4.0 * lam, self.lambda0)
                self.rejected += 1
                continue
            t = 1.0
            boundary = False
            if self.max_step is not None:
                t = min(1.0, self.max_step(x, p))
            gt_fresh = False
            if self.method == "linesearch" and abs(gp) <= 1e-10 * max(1.0, abs(phi)):
                xt.waxpy(t, p, x)                # Phi's change is at roundoff: the residual decides
                self.residual(xt, gt)
                if not gt.norm() < gnorm:
                    fuse = False
                    if stale:
                        assembled = stale = self.reused = False
                        fresh_next = True
                        self.its -= 1
                        continue
                    lam = max(4.0 * lam, self.lambda0)
                    self.rejected += 1
                    continue
                phit = self.potential(xt)
                gt_fresh = True
            elif self.method == "linesearch":
                accepted = False
                while t > 1e-12:
                    xt.waxpy(t, p, x)
                    phit = self._trial(xt, gt, fuse)
                    gt_fresh = fuse
                    if phit <= phi + 1e-4 * t * gp:
                        accepted = True
                        break
                    fuse = False
                    t *= 0.5
                if not accepted:
                    if stale:
                        assembled = stale = self.reused = False
                        fresh_next = True
                        self.its -= 1
                        continue
                    lam = max(4.0 * lam, self.lambda0)
                    self.rejected += 1
                    continue
            else:
                xt.waxpy(t, p, x)
                phit = self._trial(xt, gt, fuse)
                gt_fresh = fuse
                pred = t * gp + t * t * (model - gp)          # m(t p)
                if merr and not self._same_verdict(phit - phi, pred, t * t * merr, phi):
                    model, merr = self._model(g, p, gp, Hp, exact=True)
                    self.model_recomputed += 1
                    pred = t * gp + t * t * (model - gp)
                if abs(pred) <= 1e-10 * max(1.0, abs(phi)):
                    # Phi's change is at roundoff: judge the step by the residual
                    if not gt_fresh:
                        self.residual(xt, gt)
                        gt_fresh = True
                    good = gt.norm() < gnorm
                    rho = 1.0 if good else -1.0
                else:
                    rho = (phit - phi) / pred
                    good = rho > 1e-4 and phit < phi
                if stale and not good:
                    assembled = stale = self.reused = False
                    fresh_next = True
                    self.its -= 1
                    continue
                if self.tr:
                    self.trace.append((gnorm, self.delta, good))
                    boundary = self.normd >= 0.99 * self.delta    # the radius cut the CG step
                    nd = self.normd
                    if self.cut_radius and t < 1.0:
                        # a barrier's bound cut the step: the region is the length taken, so
                        # that the next CG step is not again mostly beyond what is admissible
                        nd = t * self.normd
                        self.delta = min(self.delta, nd)
                    if rho < 0.25:
                        self.delta = 0.25 * min(self.delta, nd)
                    elif rho > 0.75 and nd >= 0.99 * self.delta:
                        self.delta *= 2.0
                    if not good:
                        self.rejected += 1
                        fuse = False
                        continue
                else:
                    if not good:
                        fuse = False
                        self.trace.append((gnorm, lam, False))
                        lam = max(4.0 * lam, self.lambda0)
                        self.rejected += 1
                        continue
                    self.trace.append((gnorm, lam, True))
                    if rho > 0.75:
                        lam = lam / 10.0 if lam > 1e-3 * self.lambda0 else 0.0
            xt.copy(x)
            if on_refreshed:
                self.refreshed += 1
            was_stale = stale
            lagged += 1 if stale else 0
            assembled = stale = False
            step = t * self.pnorm
            phi = phit
            self.potentials.append(phi)
            if gt_fresh and gt is not Hp:
                g, gt = gt, g                        # gt is grad Phi at xt, now x (not H p's Vec)
            else:
                self.residual(x, g)
            fuse = self.evaluate is not None
            gprev, gnorm = gnorm, g.norm()
            if gnorm > 0.5 * gprev:
                self._loose = False                  # (see ksp_atol)
            if was_stale and gnorm > self.LAGGED_CUT * gprev:
                fresh_next = True                    # a lagged H that converges slowly: assemble
            # a short step is evidence of convergence only when nothing but the
            # model cut it: a step shortened by the trust radius (one carried over
            # from a hard previous step can be tiny), by the barrier's step limit or
            # by the line search says nothing about the gradient
            # (|x| is formed only when the loop's top will not stop on |g| anyway: there
            # the absolute and relative tests come first, as in PETSc's SNESConvergedDefault)
            done = gnorm <= self.atol or gnorm <= self.rtol * gnorm0
            if not done and t == 1.0 and not boundary and step <= self.stol * x.norm():
                self.reason = "CONVERGED_SNORM_RELATIVE"
                break
        self.lam = lam
        # (accepted iterations on a kept or refreshed H: not fresh)
        self.fresh_its = self.its - lagged
        return True


def reads_diagonal_blocks_only(PETSc, ksp):
    """True when ksp's preconditioner reads nothing of its matrix but the 3x3 diagonal
    blocks: PC jacobi with its default diagonal (not -pc_jacobi_type rowmax/rowsum, which
    read whole rows), pbjacobi, or none."""
    pc = ksp.getPC()
    kind = pc.getType()
    if kind in ("pbjacobi", "none"):
        return True
    if kind != "jacobi":
        return False
    prefix = (pc.getOptionsPrefix() or "")
    jt = PETSc.Options().getString(prefix + "pc_jacobi_type", "diagonal")
    return jt.lower() == "diagonal"


# ---------------------------------------------------------------------------
# the implicit integrator's potential path (Implicit with -implicit_globalization
# trust or linesearch): the callables above, over its residual and Jacobian
def configure_ksp(PETSc, ksp, cfg):
    """The potential path's solver on ksp: the defaults, then setFromOptions; True when
    it is the trust path's default (the preconditioner on the Hessian's positive part)."""
    from ..solvers.linear import apply_default_solver
    positive = cfg.implicit_globalization == "trust" and cfg.solver is None
    if positive:
        # Steihaug-Toint CG on the exact Hessian H, which may be indefinite
        # (compression), preconditioned by a factorisation of its positive part P:
        # H with each node's membrane stress projected to tension only
        # (elastic.positive_stress; the rest of H is positive semidefinite already)
        ksp.setType("stcg")
        ksp.getPC().setType("cholesky")
        ksp.getPC().setFactorSolverType("mumps")
    else:
        apply_default_solver(ksp, cfg)
    # the potential test decides acceptance, so the linear tolerance only sets the cost
    ksp.setTolerances(rtol=1e-6, atol=1e-50, max_it=1000)
    ksp.setFromOptions()
    return positive


def setup(integ, PETSc, cfg):
    """Make integ's Minimizer (a KSP of its own on integ.J, the configured solver
    defaults, then setFromOptions)."""
    from ..solvers.jacobian import BlockDiagonal
    ksp = PETSc.KSP().create(comm=integ.grid.comm)
    P = None
    # (configured before it is given J: a factorisation's options would query a BAIJ J,
    # which MUMPS's Cholesky refuses, though the factorisation is of P)
    positive = configure_ksp(PETSc, ksp, cfg)
    ksp.setOperators(integ.J)
    if positive:
        # P as the PC reads it: where that is only P's diagonal blocks (point or block
        # Jacobi, or no preconditioner), those blocks alone (BlockDiagonal: 9 values per
        # node instead of 81; the same values, so the same PC); else J's pattern, map
        # and column indices with values of its own (BlockStructure.twin)
        if reads_diagonal_blocks_only(PETSc, ksp) and integ.structure.banded:
            P = BlockDiagonal.of(PETSc, integ.J, integ.structure.center)
        if P is None:
            P = integ.structure.twin(PETSc, integ.grid, integ.pins)
        P.A.setOption(PETSc.Mat.Option.SYMMETRIC, True)
        integ.system.positive = P          # written with H (ImplicitSystem.assemble)
        ksp.setOperators(integ.J, P.A)
    grid = integ.grid
    comm = grid.comm.tompi4py()
    timers = integ.stages

    contact = getattr(integ, "contact", None)          # the barrier (model/contact.py), or None
    selfc = getattr(integ, "self_contact", None)       # the self-collision barrier (model/selfcontact.py)
    pinned = integ.pinned                             # (n,) bool, all False without pins
    free = ~pinned
    free_rows = free[:, None]
    blocks = []                                        # the BlockDiagonal for P's PSD correction, made when first needed
    # with self-contact the Hessian's pattern changes with the contact set: the operator
    # and the PC matrix are copies of J and P.A plus the contact blocks, exact for the
    # operator and projected per pair onto the PSD cone for the PC (MatAXPY with
    # DIFFERENT_NONZERO_PATTERN: PETSc merges the patterns) when the contact blocks'
    # pattern changes, else the same matrices with the new values (add_self_contact)
    sums = {"H": None, "P": None}
    held = {}                                          # refresh(): the barrier blocks in H

    def owned_of(x):
        return x.getArray(readonly=True).reshape(-1, 3)

    def gradient(x, g, acc=None):
        """g = grad Phi at x, written in g's own array; acc (a one-element list): Phi's
        rank-local part added to it in the same passes (the residual's energy, the
        barrier's energy with its gradient)."""
        with g as ga:
            with timers["assembly"]:
                r = integ.system.residual(grid.ghosted(x), integ.c, integ.G, integ.Rt, energy=acc,
                                          out=ga.reshape(-1, 3))
            if contact is not None:
                with timers["collision"]:
                    if acc is None:
                        gb = contact.gradient(owned_of(x))
                    else:
                        eb, gb = contact.energy_gradient(owned_of(x), skip=pinned)
                        acc[0] += eb
                    # r += gb on the free rows (the pinned rows' barrier force is not
                    # applied: r as with gb's pinned rows set to 0, without a copy of gb)
                    np.add(r, gb, out=r, where=free_rows)
            if selfc is not None:
                r += selfc.gradient(x)                   # pinned rows are 0
                if acc is not None:
                    acc[0] += selfc.energy(x)

    def residual(x, g):
        gradient(x, g)

    def assemble(x):
        integ.reuse.assembled(integ.c)                   # the c the assembled H belongs to
        Hc = Hd = None
        if contact is not None:
            # the barrier's per-node Hessian blocks go into the Jacobian's own write (its
            # `diagonal`), and the PC matrix's PSD projection of them only where it
            # differs from them (model/contact.psd_blocks: nowhere on a plane)
            from mpi4py import MPI
            with timers["collision"]:
                # (the barrier's own read-only blocks, not a copy: the pinned rows of J
                # and P are the pins' rows, whatever the blocks hold there)
                Hc = contact.hessian(owned_of(x))
                if P is not None and not contact.hessian_is_psd:
                    Hd = np.array(contact.hessian_psd(owned_of(x)))
                    Hd -= Hc
                    Hd[pinned] = 0.0
                    if not comm.allreduce(bool(np.any(Hd != 0.0)), op=MPI.LOR):
                        Hd = None
        with timers["assembly"]:
            Rg = grid.ghosted(x)
            integ.system.assemble(Rg, integ.c, diagonal=Hc)   # H, and P (system.positive) if set
        held["Hc"] = Hc                                  # the barrier blocks H now holds (refresh)
        if held.get("sum") is not None and held.get("sum_used"):
            op = held["sum"]                             # J holds them now: the sum's B is 0 again
            op.B.values[:] = 0.0
            op.B.A.assemble()
            held["sum_used"] = False
        if held.get("sum") is not None:
            mz.H = integ.J
        if Hd is not None:
            with timers["collision"]:
                if not blocks:
                    blocks.append(BlockDiagonal(PETSc, integ.J))
                blocks[0].add_to(P.A, Hd)
        if selfc is not None:
            # the operator's contact blocks: projected onto the PSD cone far from the
            # minimum (the exact ones are indefinite: Steihaug's CG would follow their
            # negative curvature to the radius, far beyond what the CCD admits), exact
            # near it (Newton's quadratic convergence)
            selfc.project = mz.gnorm > selfc.PROJECT_UNTIL * mz.gnorm0
            selfc.refresh(x)                             # the candidates, again if x moved far
            if csum is not None:
                # one rank: J + C and P + C_psd summed in numpy into matrices of our own
                # (ContactSum: the same entries and numbers as the MatAXPYs below)
                csr, vals, same = selfc.hessian_matrix(x, values=True)
                with timers["self_contact"]:
                    H, Pm = csum.matrices(csr, vals, same)
                mz.H = H
                ksp.setOperators(H, Pm)
                return
            C, Cp, same = selfc.hessian_matrix(x)        # the operator's blocks (as above), PSD-projected (the PC)
            with timers["self_contact"]:
                add_self_contact(C, Cp, same)

    def refresh(x):
        """-implicit_jacobian reuse on a plane barrier: H and P keep the membrane part of
        their last assembly and take the barrier's blocks at x (the part that changes
        fast as the sheet meets the floor), added in place to the diagonal blocks."""
        Hc_old = held.get("Hc")
        if Hc_old is None:
            return False
        pins = integ.system.pin_nodes
        with timers["collision"]:
            Hc = contact.hessian(owned_of(x))        # (read-only, the barrier's own)
            if P is None:
                # the PC reads H itself: the change added to J's own diagonal blocks
                D = np.subtract(Hc, Hc_old)
                D[pins] = 0.0
                integ.structure.add_diagonal(D)
                held["Hc"] = Hc
                return True
            # the operator J + B with B (block diagonal, 9 values per node) the barrier
            # blocks' change since J's assembly, Hc - Hc_old with Hc_old the assembly's
            # (BlockSum): J's own values are not touched (their diagonal blocks lie 3 rows
            # per node apart in J's arrays: the in-place add cost 42 ms per refresh at 1M
            # nodes on 2 ranks, the sum's product 3 ms per MatMult); the PC matrix P takes
            # the change since the last refresh, d = (Hc - Hc_old) - B, in place, a chunk
            # of nodes at a time where P is a BlockDiagonal (no full-size D)
            op = held.get("sum")
            if op is None:
                B = P.twin() if isinstance(P, BlockDiagonal) else BlockDiagonal(PETSc, integ.J)
                op = held["sum"] = integ.block_sum = BlockSum(PETSc, integ.J, B)
            n = Hc.shape[0]
            Bv = op.B.values.reshape(n, 3, 3)
            if isinstance(P, BlockDiagonal):
                Pv = P.values.reshape(n, 3, 3)
                step = BARRIER_CHUNK
                buf = held.get("chunk")
                if buf is None:
                    buf = held["chunk"] = np.empty((step, 3, 3))
                for j in range(0, n, step):
                    sl = slice(j, min(j + step, n))
                    d = np.subtract(Hc[sl], Hc_old[sl], out=buf[:sl.stop - j])
                    d -= Bv[sl]
                    lo, hi = np.searchsorted(pins, (j, sl.stop))
                    if hi > lo:
                        d[pins[lo:hi] - j] = 0.0
                    Bv[sl] += d
                    Pv[sl] += d
                P.A.assemble()
            else:
                D = np.subtract(Hc, Hc_old)
                D -= Bv
                D[pins] = 0.0
                Bv += D
                P.add_diagonal(D)
            op.B.A.assemble()
            held["sum_used"] = True
            mz.H = op.mat
        return True

    csum = None
    if selfc is not None and P is not None and grid.comm.getSize() == 1 and \
            getattr(integ.structure, "layout", "aij") == "aij" and \
            getattr(integ.structure, "in_place", False) and not integ.structure.duplicates and \
            getattr(P, "in_place", False) and not P.duplicates:
        csum = ContactSum(PETSc, integ.structure, P)

    def add_self_contact(C, Cp, same):
        if C is not None and same and sums["H"] is not None:
            # the contact blocks' pattern is the last one's: J + C and P + C_psd in place
            # (the same matrices, the same nonzero pattern: a factorisation keeps its
            # symbolic part)
            subset = PETSc.Mat.Structure.SUBSET_NONZERO_PATTERN
            for S, A, B in ((sums["H"], integ.J, C), (sums["P"], P.A if P is not None else None, Cp)):
                if S is not None and A is not None:
                    S.zeroEntries()
                    S.axpy(1.0, A, structure=subset)
                    S.axpy(1.0, B, structure=subset)
            C.destroy()
            if Cp is not C:
                Cp.destroy()
            H = sums["H"]
            Pm = sums["P"] if sums["P"] is not None else H
            mz.H = H
            ksp.setOperators(H, Pm)
            return
        for k in ("H", "P"):
            if sums[k] is not None:
                sums[k].destroy()
                sums[k] = None
        if C is None:                                    # no pair within d anywhere
            H, Pm = integ.J, (P.A if P is not None else integ.J)
        else:
            different = PETSc.Mat.Structure.DIFFERENT_NONZERO_PATTERN
            H = sums["H"] = integ.J.duplicate(copy=True)
            H.axpy(1.0, C, structure=different)
            if P is not None:
                Pm = sums["P"] = P.A.duplicate(copy=True)
                Pm.axpy(1.0, Cp, structure=different)
                Pm.setOption(PETSc.Mat.Option.SYMMETRIC, True)
            else:
                Pm = H
            C.destroy()
            if Cp is not C:
                Cp.destroy()
        mz.H = H
        ksp.setOperators(H, Pm)

    def contact_step(x, p):
        from mpi4py import MPI
        with timers["collision"]:
            X, P = owned_of(x), owned_of(p)
            if contact.kind == "points" and pinned.any():
                t = contact.max_step(X[free], P[free])
            else:
                # (per node: the pins' bounds set aside rather than the free rows copied)
                t = contact.max_step(X, P) if X.shape[0] else np.ones(0)
                t[pinned] = 1.0
            t = float(t.min()) if t.size else 1.0
        return comm.allreduce(t, op=MPI.MIN)

    def max_step(x, p):
        t = contact_step(x, p) if contact is not None else 1.0
        if selfc is not None:
            t = min(t, selfc.max_step(x, p))
        return t

    def potential(x):
        from mpi4py import MPI
        with timers["assembly"]:
            Rg = grid.ghosted(x)
            R = owned_of(x)                              # (the owned rows of Rg)
            # E(R) + c/2 |R - G/c|^2 (pinned rows c/2 |R - R_t|^2) over the owned nodes,
            # summed as evaluate's residual sums it (the same number at the same x)
            local = integ.system.potential(Rg, integ.c, integ.G, integ.Rt)
        if contact is not None:
            with timers["collision"]:
                local += contact.energy_gradient(R, skip=pinned)[0]     # (as evaluate sums it)
        if selfc is not None:
            local += selfc.energy(x)
        return comm.allreduce(local, op=MPI.SUM)

    def evaluate(x, g):
        """residual(x, g) and potential(x) in one pass: one ghost exchange, and Phi's
        elastic and inertial parts summed from the residual's own bands and chunks
        (ImplicitSystem.residual's energy) instead of passes of their own.  Phi is
        potential()'s bitwise (the same sums in the same order); g is residual()'s to
        roundoff (the inertia added as r += (c R - G))."""
        from mpi4py import MPI
        acc = [0.0]
        gradient(x, g, acc)
        return comm.allreduce(acc[0], op=MPI.SUM)

    integ.potential = potential
    from .reuse import JacobianReuse
    integ.reuse = JacobianReuse(getattr(cfg, "implicit_jacobian", None) or "fresh")
    integ.contact_step = contact_step if contact is not None else None
    integ.min_ksp = ksp
    integ.min_pc_matrix = P.A if P is not None else None
    integ.minimizer = mz = Minimizer(PETSc, integ.J, ksp, residual, assemble, potential, evaluate=evaluate,
                                max_step=max_step if (contact is not None or selfc is not None) else None,
                                method=cfg.implicit_globalization,
                                rtol=cfg.snes_rtol if cfg.snes_rtol is not None else 1e-9,
                                stol=cfg.snes_stol if cfg.snes_stol is not None else 1e-10,
                                max_it=cfg.snes_max_it if cfg.snes_max_it is not None else 100)
    if (contact is not None and contact.hessian_is_psd and selfc is None and integ.structure.banded
            and (getattr(cfg, "implicit_jacobian", None) or "fresh") == "reuse"
            and (P is None or hasattr(P, "add_diagonal"))):
        mz.refresh = refresh
    mz.delta_scale = integ.h_min                       # the first radius: every node moves ~ h
    mz.cut_radius = selfc is not None


def step(integ, Rg, R, V, F, dt, t=None):
    """One implicit step by minimising the potential; returns StepResult or
    raises SolveFailure."""
    from ..errors import SolveFailure
    from .base import StepResult
    integ.prepare(R, V, F, dt, t)                     # integ.Rt's pinned rows: the pins at t
    mz = integ.minimizer
    mz.lambda0 = integ.c
    mz.atol = integ.cfg.snes_atol if integ.cfg.snes_atol is not None else integ._atol(integ.c)
    if not integ.user_ksp_atol and mz.method == "trust":
        # the SNES path's Krylov stop (newton.KSP_ATOL_FRACTION): a direction solved further
        # than the new iterate's |g| can show saves no Newton iteration.  Not for the line
        # search: on a compressed sheet (tests/test_contact_integration.py) its inexact
        # directions were refused near the minimum and lambda, which that method only
        # raises, grew to 3e11 c: the next step could not move
        from .newton import KSP_ATOL_FRACTION
        katol = KSP_ATOL_FRACTION * mz.atol
        if integ.min_ksp.getNormType() == integ.PETSc.KSP.NormType.PRECONDITIONED:
            katol /= integ.c
        mz.ksp_atol = katol
    guess = integ.displacement(R, V, dt, t)           # the prediction (Implicit.predictor)
    if integ.pins:
        p = integ.system.pin_nodes
        guess[p] = integ.Rt[p] - R[p]
    selfc = getattr(integ, "self_contact", None)
    # -implicit_jacobian reuse (the SNES path's policy): the first iteration keeps the last
    # H (and its PC matrix and set-up) while c is unchanged and the last step converged
    # in one iteration of a fresh H; not with self-contact (its operator is rebuilt per
    # iteration from the contact set)
    integ.reuse.enabled = integ.jacobian_policy == "reuse" and selfc is None
    mz.reuse_first = integ.reuse.allowed(integ.c)
    if mz.max_step is not None:
        # with a barrier the prediction must be reachable from R_t without crossing
        # the obstacle: where the straight path would reach h = 0 first (exact for
        # plane and sphere, conservative for a cloud), cut it to the barrier's safe
        # fraction of that, so that it can neither start inside nor jump across a
        # thin obstacle
        integ.x.setArray(R.reshape(-1))
        if getattr(integ, "_guess", None) is None:
            integ._guess = integ.x.duplicate()
        integ._guess.setArray(guess.reshape(-1))
        if integ.contact_step is not None:
            frac = integ.contact_step(integ.x, integ._guess)   # min(1, safety x the first time h = 0)
            from ..model.contact import CCD_SAFETY
            if frac <= CCD_SAFETY * (1.0 + 1e-12):      # the path reaches h = 0 before R_t + dt V_t
                guess *= frac                           # (else the prediction itself is admissible)
                integ._guess.setArray(guess.reshape(-1))
        if selfc is not None:
            # self-contact: the candidates around R_t with room for the predicted
            # motion, and the prediction cut where it would cross the surface itself
            from mpi4py import MPI
            # the motion relative to the mean (a common motion does not bring pairs closer)
            comm = integ.grid.comm.tompi4py()
            tot = comm.allreduce(np.append(guess.sum(axis=0), guess.shape[0]), op=MPI.SUM)
            rel = guess - tot[:3] / max(tot[3], 1.0)
            move = float(np.sqrt(np.einsum("ij,ij->i", rel, rel).max())) if guess.size else 0.0
            selfc.begin_step(integ.x, integ.grid.comm.tompi4py().allreduce(move, op=MPI.MAX))
            frac = selfc.max_step(integ.x, integ._guess)
            if frac < 1.0:
                guess *= frac
    with integ.x as xa:                               # R_t + guess, straight into x
        np.add(R, guess, out=xa.reshape(-1, 3))
    try:
        with integ.stages["solve"]:
            ok = mz.solve(integ.x)
    except integ.PETSc.Error as exc:
        from ..errors import petsc_error
        integ.reuse.forget()
        raise SolveFailure(f"{petsc_error(exc)} in the linear solve of Newton on the step's potential "
                           f"({integ.describe()})", linear_its=mz.linear_its, newton_its=mz.its) from None
    integ.reuse.finished(ok, mz.rejected == 0, mz.fresh_its if ok else mz.its, mz.reuse_tried)
    integ.jacobian_builds, integ.jacobian_reuses = integ.reuse.builds, integ.reuse.reuses
    integ.newton_iterations, integ.linear_iterations = mz.its, mz.linear_its
    integ.history = list(mz.history)
    if not ok:
        raise SolveFailure(f"Newton on the step's potential did not converge: {mz.reason} after {mz.its} "
                           f"iteration(s), {mz.rejected} rejected ({integ.describe()})",
                           linear_its=mz.linear_its, newton_its=mz.its)
    Rn = integ.x.getArray(readonly=True).reshape(-1, 3).copy()
    # (the solve ends on the gradient of the accepted point: its residual's stretch is Rn's)
    stretch = integ.pin_result(Rn, integ.system.last_stretch)
    Vn = np.subtract(Rn, R)
    Vn /= dt
    return StepResult(Rn, Vn, linear_its=mz.linear_its, newton_its=mz.its, solves=list(mz.history),
                      stretch=stretch)


# owned nodes per chunk of the refreshed barrier blocks' update (potential.setup's refresh)
BARRIER_CHUNK = 8192


class BlockSum:
    """The operator J + B as a MatPython (B a BlockDiagonal on J's rows): its product
    J x + B x, its diagonal, and a shift kept as a number (the Minimizer's H + lambda I).
    For the refreshed Hessian of a plane or sphere barrier (potential.setup's refresh),
    whose preconditioner reads a matrix of its own."""

    def __init__(self, PETSc, J, B):
        self.J, self.B, self.s = J, B, 0.0
        self.mat = PETSc.Mat().createPython(J.getSizes(), context=self, comm=J.getComm())
        self.mat.setUp()

    def mult(self, mat, x, y):
        self.J.mult(x, y)
        self.B.A.multAdd(x, y, y)
        if self.s:
            y.axpy(self.s, x)

    def getDiagonal(self, mat, d):
        self.J.getDiagonal(d)
        t = d.duplicate()
        self.B.A.getDiagonal(t)
        d.axpy(1.0, t)
        t.destroy()
        if self.s:
            d.shift(self.s)

    def shift(self, mat, a):
        self.s += a


class ContactSum:
    """-self_collision on one rank: the operator J + C and the PC matrix P + C_psd (C the
    contact blocks, on the kept contact pattern of SelfContact.hessian_matrix) as AIJ
    matrices on CSR arrays of our own: their pattern the union of J's (the structure's
    in-place CSR, shared by P) and the contact pattern's, made when the contact pattern
    is new, and their values 0 + J + C entry by entry, summed in numpy with the entries'
    places in the union (the pattern and the numbers MatAXPY gives, without its
    row-by-row insertion for SUBSET_NONZERO_PATTERN nor the contact matrices).  A new
    pattern gives new matrices (a factorisation makes its symbolic part anew); the same
    one, the same matrices with new values (it keeps it)."""

    def __init__(self, PETSc, structure, positive):
        self.PETSc = PETSc
        self.J, self.P = structure, positive
        ip, dj, _ = structure._csr_keep
        self.nrows = len(ip) - 1
        self.ncols = self.nrows                     # one rank: square
        rows = np.repeat(np.arange(self.nrows, dtype=np.int64), np.diff(ip))
        self.kJ = rows * self.ncols + np.asarray(dj, np.int64)
        self.mats = None                            # (H, P, vH, vP, posJ, posC)

    def matrices(self, csr, vals, same):
        """(H, Pm) for the contact pattern's CSR csr = (indptr, indices) and the values
        vals = (v, v_psd) in it (None: no pair within d anywhere: J and P themselves)."""
        PETSc = self.PETSc
        if csr is None:
            self.destroy()
            return self.J.A, self.P.A
        if not same or self.mats is None:
            self.destroy()
            ipc, jc = csr
            rows = np.repeat(np.arange(self.nrows, dtype=np.int64), np.diff(ipc))
            kc = rows * self.ncols + np.asarray(jc, np.int64)
            u = np.union1d(self.kJ, kc)
            posJ, posC = np.searchsorted(u, self.kJ), np.searchsorted(u, kc)
            IT = PETSc.IntType
            ip = np.concatenate([[0], np.cumsum(np.bincount(u // self.ncols, minlength=self.nrows))]).astype(IT)
            ind = (u % self.ncols).astype(IT)
            del u, rows, kc
            sizes = ((self.nrows, self.ncols), (self.nrows, self.ncols))
            held = []
            for sym in (False, True):
                M = PETSc.Mat().createAIJWithArrays(sizes, (ip, ind, np.zeros(ind.size)), bsize=3,
                                                    comm=PETSc.COMM_SELF)
                M.assemble()
                M.setOption(PETSc.Mat.Option.NEW_NONZERO_ALLOCATION_ERR, True)
                if sym:
                    M.setOption(PETSc.Mat.Option.SYMMETRIC, True)
                held.append((M, M.getAttr("__csr__")[2]))      # the value array PETSc reads
            self.mats = (held[0][0], held[1][0], held[0][1], held[1][1], posJ, posC)
        H, Pm, vH, vP, posJ, posC = self.mats
        for v, base, c in ((vH, self.J.dv, vals[0]), (vP, self.P.dv, vals[1])):
            v[:] = 0.0
            v[posJ] += base
            v[posC] += c
        H.assemble()
        Pm.assemble()
        return H, Pm

    def destroy(self):
        if self.mats is not None:
            self.mats[0].destroy()
            self.mats[1].destroy()
            self.mats = None
