"""Named solver presets: `-solver NAME` (and the study tool's -study_solvers),
and the scene-aware default.

Each preset is a set of PETSc types for the per-step linear solver (the KSP of
the semi-implicit step, or the KSP inside the implicit integrator's SNES).  The
configuration resolves `-solver` (or the scene) to one Preset; the solver code
sets its types in code (`apply_preset`) and then calls setFromOptions, so any
-ksp_*/-pc_* option the user gives wins.  Nothing is written into the options
database.  Presets that need a symmetric matrix (CG, Cholesky) make the
configuration switch to `-constraint_method symmetric` (the same solution as
the paper's pin rows, docs/model.md section 6) unless -constraint_method is given.
"""
from dataclasses import dataclass
from typing import Dict

from ..errors import InputError


@dataclass(frozen=True)
class Preset:
    name: str
    options: Dict[str, str]
    doc: str
    symmetric: bool = False      # needs a symmetric A (CG, Cholesky)
    serial: bool = False         # runs on one rank only
    direct: bool = False
    multigrid: bool = False      # geometric multigrid on the scalar DMDA (semi-implicit only)
    reuse: bool = False          # keep the preconditioner while the iterations stay low
    error_tol: float = 0.0       # > 0: also stop when the preconditioned residual (~ the error's
                                 # 2-norm) is below this fraction of the bounding box (linear.py)

    def option_text(self):
        return " ".join(f"-{k} {v}" if v != "" else f"-{k}" for k, v in self.options.items())


def _lu(package):
    return {"ksp_type": "preonly", "pc_type": "lu", "pc_factor_mat_solver_type": package}


PRESETS = {p.name: p for p in [
    Preset("mumps", _lu("mumps"), "MUMPS parallel sparse LU", direct=True),
    Preset("superlu_dist", _lu("superlu_dist"), "SuperLU_DIST parallel sparse LU", direct=True),
    Preset("petsc_lu", _lu("petsc"), "PETSc's own sparse LU (serial)", serial=True, direct=True),
    Preset("umfpack", _lu("umfpack"), "SuiteSparse UMFPACK LU (serial)", serial=True, direct=True),
    Preset("cholmod", {"ksp_type": "preonly", "pc_type": "cholesky", "pc_factor_mat_solver_type": "cholmod"},
           "SuiteSparse CHOLMOD Cholesky (serial, symmetric)", symmetric=True, serial=True, direct=True),
    Preset("mumps_cholesky", {"ksp_type": "preonly", "pc_type": "cholesky",
                              "pc_factor_mat_solver_type": "mumps"},
           "MUMPS parallel Cholesky (symmetric)", symmetric=True, direct=True),
    Preset("gmres_ilu", {"ksp_type": "gmres", "pc_type": "bjacobi", "sub_pc_type": "ilu"},
           "GMRES, block Jacobi with ILU(0) per rank"),
    Preset("gmres_asm", {"ksp_type": "gmres", "pc_type": "asm", "sub_pc_type": "ilu"},
           "GMRES, additive Schwarz (overlap 1) with ILU(0) per subdomain"),
    Preset("cg_jacobi", {"ksp_type": "cg", "pc_type": "jacobi"},
           "CG, point Jacobi (symmetric)", symmetric=True),
    Preset("cg_gamg", {"ksp_type": "cg", "pc_type": "gamg"},
           "CG, PETSc's smoothed-aggregation algebraic multigrid (symmetric)", symmetric=True),
    Preset("cg_hypre", {"ksp_type": "cg", "pc_type": "hypre", "pc_hypre_type": "boomeramg"},
           "CG, hypre BoomerAMG (symmetric)", symmetric=True),
    Preset("mg", {"ksp_type": "richardson", "pc_type": "mg"},
           "geometric multigrid on the grid (cubic interpolation, Galerkin coarse operators, SOR "
           "forward before / backward after, direct coarse solve) in the program's Richardson iteration "
           "stopped by a max-norm error bound (GMRES with -xi), kept from step to step and rebuilt "
           "when the iterations grow (semi-implicit only; the bending default)",
           multigrid=True, reuse=True, error_tol=1e-7),
    Preset("mumps_reuse", {"ksp_type": "gmres", "pc_type": "lu", "pc_factor_mat_solver_type": "mumps"},
           "GMRES preconditioned by a MUMPS LU of an earlier A_t, refactored when the iterations grow",
           reuse=True, error_tol=1e-7),
]}

# the scene-aware default (README 'Solvers').  Membrane scenes (beta = xi = 0):
# A_t = K + c I with c = mu/dt^2 is diagonally dominant while the scheme is
# stable, so GMRES with block-Jacobi ILU(0) converges in 1-3 iterations and is an
# order of magnitude faster than a factorisation (hanging sheet, 2 ranks: 129^2
# 0.06 s against MUMPS 0.74 s for 10 steps); an indefinite A_t (an unstable
# step) makes the Krylov solve fail loudly instead of returning garbage.
# Bending (constant beta or xi): K is a fourth-order operator with entries
# ~ beta/h^4 >> c (condition number ~ 1e9 for Figure 6's plate at 513^2); ILU,
# GAMG and hypre stall.  The semi-implicit step's default is geometric
# multigrid on the DMDA (the `mg` preset, solvers/multigrid.py): its cost grows
# like the grid, where a factorisation every step (MUMPS, the default before)
# grows faster and costs ~40x more at 513^2 (runs/benchmarks/bending.py).  The
# implicit integrators' Jacobian (3 x 3 blocks) keeps MUMPS.
DEFAULT_MEMBRANE = Preset("default", {"ksp_type": "gmres", "pc_type": "bjacobi"},
                          "scene-aware default (membrane): GMRES, block Jacobi with ILU(0)")
DEFAULT_BENDING = Preset("default", _lu("mumps"), "scene-aware default (bending, implicit): MUMPS LU",
                         direct=True)
DEFAULT_BENDING_MG = Preset("default", PRESETS["mg"].options,
                            "scene-aware default (bending, semi-implicit): " + PRESETS["mg"].doc,
                            multigrid=True, reuse=True, error_tol=PRESETS["mg"].error_tol)


def default_preset(bending, integrator="semi-implicit"):
    if not bending:
        return DEFAULT_MEMBRANE
    return DEFAULT_BENDING_MG if integrator == "semi-implicit" else DEFAULT_BENDING


def preset_table():
    """Markdown table of the presets (README, -help)."""
    rows = ["| preset | PETSc options | notes |", "|---|---|---|"]
    for p in PRESETS.values():
        notes = [p.doc]
        if p.symmetric:
            notes.append("switches to -constraint_method symmetric")
        if p.serial:
            notes.append("1 rank only")
        rows.append(f"| `{p.name}` | `{p.option_text()}` | {'; '.join(notes)} |")
    return "\n".join(rows)


def check_preset(name, nranks, integrator="semi-implicit"):
    """The Preset for `name`; InputError for an unknown name, a serial one on >1 rank,
    or the scalar-grid multigrid with an implicit integrator."""
    if name not in PRESETS:
        raise InputError(f"-solver: unknown preset '{name}'; accepted: {', '.join(PRESETS)}")
    p = PRESETS[name]
    if p.multigrid and integrator != "semi-implicit":
        others = [q.name for q in PRESETS.values() if not q.multigrid]
        raise InputError(f"-solver: '{name}' is the semi-implicit step's multigrid on the scalar grid, "
                         f"but -integrator is '{integrator}'; accepted with it: {', '.join(others)}")
    if p.serial and nranks > 1:
        parallel = [q.name for q in PRESETS.values() if not q.serial]
        raise InputError(f"-solver: '{name}' ({p.doc}) runs on 1 rank only, but this run has "
                         f"{nranks} ranks; accepted on {nranks} ranks: {', '.join(parallel)}")
    return p


def apply_preset(ksp, preset):
    """Set the preset's types on ksp, in code; the caller's setFromOptions then
    lets every -ksp_*/-pc_* option override them.  The sub-solver 'ilu' of the
    block Jacobi and additive Schwarz presets is PETSc's own default for their
    blocks, so it needs no call."""
    o = preset.options
    ksp.setType(o["ksp_type"])
    pc = ksp.getPC()
    if preset.multigrid:
        return              # LinearSolver builds the hierarchy (solvers/multigrid.py)
    pc.setType(o["pc_type"])
    if "pc_factor_mat_solver_type" in o:
        pc.setFactorSolverType(o["pc_factor_mat_solver_type"])
    if "pc_hypre_type" in o:
        pc.setHYPREType(o["pc_hypre_type"])
