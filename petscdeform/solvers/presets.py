"""Named solver presets: `-solver NAME` (and the study tool's -study_solvers).

Each preset is a set of PETSc options for the per-step linear solver (the KSP of
the semi-implicit step, or the KSP inside the implicit integrator's SNES).
Options the user gives explicitly on the command line or in an options file win
over the preset.  Presets that need a symmetric matrix (CG, Cholesky) switch to
`-constraint_method symmetric` themselves (the same solution as the paper's pin
rows, MODEL.md section 6) unless -constraint_method is given.
"""
from dataclasses import dataclass, field
from typing import Dict


@dataclass(frozen=True)
class Preset:
    name: str
    options: Dict[str, str]
    doc: str
    symmetric: bool = False      # needs a symmetric A (CG, Cholesky)
    serial: bool = False         # runs on one rank only
    direct: bool = False
    extra: Dict[str, str] = field(default_factory=dict)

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
]}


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


def check_preset(name, nranks):
    """The Preset for `name`; InputError for an unknown name or a serial one on >1 rank."""
    from ..errors import InputError
    if name not in PRESETS:
        raise InputError(f"-solver: unknown preset '{name}'; accepted: {', '.join(PRESETS)}")
    p = PRESETS[name]
    if p.serial and nranks > 1:
        parallel = [q.name for q in PRESETS.values() if not q.serial]
        raise InputError(f"-solver: '{name}' ({p.doc}) runs on 1 rank only, but this run has "
                         f"{nranks} ranks; accepted on {nranks} ranks: {', '.join(parallel)}")
    return p


def apply_preset(opts, name, nranks):
    """Insert the preset's options into the PETSc options database where the user
    has not set them.  Returns (preset, list of option names inserted)."""
    p = check_preset(name, nranks)
    inserted = []
    for k, v in p.options.items():
        if not opts.hasName(k):
            opts.setValue(k, v)
            inserted.append(k)
    return p, inserted
