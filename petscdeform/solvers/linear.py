"""The per-step linear solver: one KSP for the scalar matrix A_t, three
right-hand sides (x, y, z) that share one factorisation / preconditioner set-up.

Defaults are set in code and then overridden by -ksp_* / -pc_* options
(setFromOptions is called once).  The scene-aware default and the presets are in
presets.py.
"""
import numpy as np

from ..errors import InputError, SolveFailure
from .presets import apply_preset, default_preset


def apply_default_solver(ksp, cfg, nranks=None):
    """Set the configuration's solver types (the -solver preset, or the
    scene-aware default) on ksp; setFromOptions, called after this, lets every
    -ksp_*/-pc_* option override them."""
    apply_preset(ksp, cfg.solver_preset or default_preset(cfg.bending))


def reason_name(enum, reason):
    """The name of a converged reason (PETSc.KSP.ConvergedReason, SNES's, ...)."""
    for k, v in vars(enum).items():
        if not k.startswith("_") and k.isupper() and v == reason:
            return k
    return str(reason)


def needs_symmetric(ksp):
    """Whether the solver (CG, MINRES, SYMMLQ, CR; Cholesky, ICC) needs a symmetric matrix:
    on a non-symmetric one it silently gives wrong answers."""
    return ksp.getType() in ("cg", "minres", "symmlq", "cr") or ksp.getPC().getType() in ("cholesky", "icc")


def describe_ksp(ksp):
    """'ksp+pc' with the sub-PC of block Jacobi or the factor package, e.g.
    'gmres+bjacobi(ilu)', 'preonly+lu(mumps)'."""
    pc = ksp.getPC()
    desc = f"{ksp.getType()}+{pc.getType()}"
    if pc.getType() == "bjacobi":
        try:
            desc += f"({pc.getBJacobiSubKSP()[0].getPC().getType()})"
        except Exception:
            pass
    if pc.getType() in ("lu", "cholesky"):
        try:
            desc += f"({pc.getFactorSolverType()})"
        except Exception:
            pass
    return desc


class LinearSolver:
    def __init__(self, PETSc, grid, A, cfg, prefix=None):
        self.PETSc = PETSc
        self.grid = grid
        ksp = PETSc.KSP().create(comm=grid.comm)
        if prefix:
            ksp.setOptionsPrefix(prefix)
        ksp.setOperators(A)
        apply_default_solver(ksp, cfg, grid.size)
        ksp.setTolerances(rtol=1e-10, atol=1e-50, max_it=1000)
        ksp.setFromOptions()
        self.ksp = ksp
        self._check_symmetry_needs(A, cfg)
        self.b = A.createVecLeft()
        self.x = A.createVecRight()
        self.iterations = [0, 0, 0]

    def _check_symmetry_needs(self, A, cfg):
        """CG, MINRES and Cholesky/ICC silently give wrong answers on the
        non-symmetric matrix of the paper's pin rows: refuse them."""
        known, flag = A.isSymmetricKnown()
        if needs_symmetric(self.ksp) and not (known and flag):
            raise InputError(f"-constraint_method: '{cfg.constraint_method}' with pins makes A_t "
                             f"non-symmetric, but the solver {self.describe()} needs a symmetric "
                             "matrix; accepted: -constraint_method symmetric (same solution) or a "
                             "non-symmetric solver (LU, GMRES)")

    def describe(self):
        return describe_ksp(self.ksp)

    @property
    def uses_guess(self):
        """Whether solve() starts from a given guess (an iterative solver)."""
        return self.ksp.getType() != "preonly"

    def solve(self, rhs, guess=None):
        """Solve A x = rhs[:, k] for k = 0, 1, 2; returns (n_own, 3).  `guess`
        (n_own, 3) starts an iterative solver (ignored by a direct one).
        Raises SolveFailure."""
        PETSc = self.PETSc
        out = np.empty_like(rhs)
        use_guess = guess is not None and self.uses_guess
        self.ksp.setInitialGuessNonzero(use_guess)
        for k in range(3):
            # one strided copy straight into the Vecs' arrays (setArray would first
            # make the column contiguous, then copy it again)
            with self.b as arr:
                arr[:] = rhs[:, k]
            if use_guess:
                with self.x as arr:
                    arr[:] = guess[:, k]
            try:
                self.ksp.solve(self.b, self.x)
            except PETSc.Error as exc:
                raise SolveFailure(f"PETSc error {exc.ierr} in the {'xyz'[k]} solve "
                                   f"({self.describe()})") from None
            reason = self.ksp.getConvergedReason()
            self.iterations[k] = self.ksp.getIterationNumber()
            if reason < 0:
                raise SolveFailure(f"linear solve of the {'xyz'[k]} coordinate did not converge: "
                                   f"{reason_name(PETSc.KSP.ConvergedReason, reason)} after {self.iterations[k]} "
                                   f"iterations ({self.describe()})")
            out[:, k] = self.x.getArray(readonly=True)
        finite = bool(np.all(np.isfinite(out)))
        from mpi4py import MPI
        if not self.grid.comm.tompi4py().allreduce(finite, op=MPI.LAND):
            raise SolveFailure(f"the linear solve returned non-finite positions ({self.describe()})")
        return out
