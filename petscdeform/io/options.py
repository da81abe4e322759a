"""Options -> a validated, immutable configuration, in one pass.

Every petscdeform option is one `Spec` in OPTIONS (name, kind, default, check,
help).  The same table drives `read_config`, `-help` and the results file's
`option:-<name>` attributes, so a default lives in one place.  The data path is
one-way: PETSc options database -> Config -> scene set-up -> the time loop ->
the writer; nothing below the command line reads the options database.

PETSc parses some options itself (`-da_*`, `-ksp_type`, `-pc_type`,
`-snes_type`, ...).  The ones a user is likely to get wrong are checked here
too (PETSC_SPECS), before any object is made, so that a bad value fails like
ours: one line naming the option, the value and what is accepted, exit 2.
Values that parse but cannot be used (a dt whose square underflows, a grid
whose estimated memory exceeds the machine's) are refused here as well.

Grid-dependent values (the pins' negative indices) are resolved after the DMDA
exists (`resolve_pins`), so `-da_refine` and `-da_grid_*` from any source give
the same result.
"""
import math
import os
from dataclasses import dataclass, field
from typing import Callable, Optional, Tuple

from ..errors import InputError
from ..solvers.presets import PRESETS, Preset, check_preset, default_preset

SCENES = ("sheet", "cylinder", "sphere", "torus")
CONSTRAINT_METHODS = ("row", "symmetric", "celniker")
INTEGRATORS = ("semi-implicit", "implicit", "ts")
OBSTACLES = ("none", "sphere", "plane", "points")
OUTPUT_FIELDS = ("velocity", "stretch", "energy_density", "clearance")   # clearance: with an obstacle
SCENE_GRID = {"sheet": (21, 21), "cylinder": (32, 11), "sphere": (32, 17), "torus": (32, 16)}

# bytes per node a run needs at the least (measured at 1025^2 on 2 ranks:
# semi-implicit membrane 1004 B/node, implicit 3560 B/node; bending's 5 x 5
# stencil at least doubles the matrix); a grid beyond the machine's memory is refused
BYTES_PER_NODE = {"semi-implicit": 1000, "implicit": 3500, "ts": 5000}


@dataclass(frozen=True)
class Spec:
    """One option.  kind: choice, real, int, reals, flag, str.  `default` is the
    value when the option is not given (None: unset), or a function of the
    values read so far; `when(kw)` says whether the option applies (an option
    that does not apply is not read, so PETSc reports it as unused), and
    `refuse` gives the error for an inapplicable option that must not pass."""
    name: str
    kind: str
    default: object
    help: str
    group: str
    check: Optional[Callable] = None
    accepted: str = ""
    choices: Tuple[str, ...] = ()
    counts: Tuple[int, ...] = (1,)
    when: Optional[Callable] = None
    refuse: Optional[Callable] = None
    shown: Optional[str] = None        # the default as -help shows it
    key: Optional[str] = None          # the Config field (default: name without '-')

    @property
    def field(self):
        return self.key or self.name[1:]

    def default_text(self):
        if self.shown is not None:
            return self.shown
        d = self.default
        if d is None:
            return "unset"
        if self.kind == "flag":
            return "off" if not d else "on"
        if isinstance(d, tuple):
            return ",".join(f"{v:g}" for v in d)
        if isinstance(d, float):
            return f"{d:g}"
        return str(d)


def _pos(x):
    return x > 0


def _nonneg(x):
    return x >= 0


def _refuse_distance(text):
    """-self_collision_distance without -self_collision: still a bad value is refused."""
    try:
        ok = float(text) > 0 and math.isfinite(float(text))
    except ValueError:
        ok = False
    return None if ok else f"-self_collision_distance: '{text}' is out of range; accepted: a number > 0"


def _is_obstacle(*kinds):
    return lambda kw: kw["obstacle"] in kinds if kinds else kw["obstacle"] != "none"


# -integrator ts
from ..timestep.ts import EXPLICIT_TS_TYPES, TS_TYPES  # noqa: E402
from ..timestep.ts_estimate import (DEFAULT_GLOBAL_FACTOR as ESTIMATE_GLOBAL_FACTOR,  # noqa: E402
                                    DEFAULT_ON as ESTIMATE_DEFAULT, DEFAULT_RATIO as ESTIMATE_RATIO)


def _is_ts(kw):
    return kw["integrator"] == "ts"


def _ts_only(name):
    """The error for a -ts_* option given without -integrator ts."""
    return lambda kw, v: (f"{name}: '{v}' given with -integrator {kw['integrator']}; accepted: {name} "
                          "only with -integrator ts")


SCENE, MATERIAL, OBST, TIME, OUT = ("Scene", "Material, forces, constraints", "Obstacles",
                                    "Time stepping and solvers", "Output and diagnostics")
_NOT_SHEET = ("cylinder", "sphere", "torus")

OPTIONS = [
    Spec("-scene", "choice", "sheet", "rest shape", SCENE, choices=SCENES),
    Spec("-da_grid_x", "int", lambda kw: SCENE_GRID[kw["scene"]][0],
         "nodes M along a1 (DMDA x); at least 3 (sheet 21, cylinder 32, sphere 32, torus 32)", SCENE,
         check=lambda v: v >= 3, accepted="an integer >= 3 (nodes along a1)", shown="scene's own"),
    Spec("-da_grid_y", "int", lambda kw: SCENE_GRID[kw["scene"]][1],
         "nodes N along a2 (DMDA y); at least 3 (sheet 21, cylinder 11, sphere 17, torus 16)", SCENE,
         check=lambda v: v >= 3, accepted="an integer >= 3 (nodes along a2)", shown="scene's own"),
    Spec("-seam", "choice", "welded", "cylinder, sphere: open (the seam column is duplicated and may "
         "tear open: natural boundary) or welded (a1 periodic); the torus is welded both ways", SCENE,
         choices=("open", "welded"), when=lambda kw: kw["scene"] in _NOT_SHEET,
         refuse=lambda kw, v: (f"-seam: '{v}' given for a sheet, which has no seam; accepted: -seam only "
                               "with -scene cylinder or sphere")),
    Spec("-sheet_size", "reals", (1.0, 1.0), "sheet W,H: node (m,n) at origin + (m W/(M-1), n H/(N-1), 0)",
         SCENE, check=_pos, accepted="numbers > 0", counts=(2,), when=lambda kw: kw["scene"] == "sheet"),
    Spec("-sheet_plane", "choice", "xy", "sheet plane: xy, or xz (origin + (m h1, 0, n h2))", SCENE,
         choices=("xy", "xz"), when=lambda kw: kw["scene"] == "sheet"),
    Spec("-cylinder_radius", "real", 1.0, "cylinder: radius R > 0; node (R cos t_m, n h2, R sin t_m)", SCENE,
         check=_pos, accepted="a number > 0", when=lambda kw: kw["scene"] == "cylinder"),
    Spec("-cylinder_length", "real", 2.0, "cylinder: length L > 0 along y, h2 = L/(N-1)", SCENE,
         check=_pos, accepted="a number > 0", when=lambda kw: kw["scene"] == "cylinder"),
    Spec("-sphere_radius", "real", 1.0, "sphere: radius R > 0; rows n = 0 and N-1 are the poles", SCENE,
         check=_pos, accepted="a number > 0", when=lambda kw: kw["scene"] == "sphere"),
    Spec("-torus_radii", "reals", (1.0, 0.3), "torus: R,r with 0 < r < R", SCENE, check=_pos,
         accepted="numbers > 0", counts=(2,), when=lambda kw: kw["scene"] == "torus"),
    Spec("-origin", "reals", (0.0, 0.0, 0.0), "translation x,y,z of the rest shape", SCENE, counts=(3,)),
    Spec("-initial_scale", "real", 1.0, "start from the rest shape scaled by s about its centroid (s>0)",
         SCENE, check=_pos, accepted="a number > 0"),
    Spec("-initial_velocity", "reals", (0.0, 0.0, 0.0), "initial velocity vx,vy,vz of every free node",
         SCENE, counts=(3,)),
    # material
    Spec("-eta", "reals", (0.3,), "eta_ij (eq. 16): e, or e11,e12,e22", MATERIAL, counts=(1, 3),
         accepted="finite numbers"),
    Spec("-xi", "reals", (0.0,), "xi_ij (eq. 17): x, or x11,x12,x22; >= 0", MATERIAL, counts=(1, 3),
         check=_nonneg, accepted="numbers >= 0"),
    Spec("-beta", "real", None, "constant beta_ij = b >= 0 (exclusive with a nonzero -xi)", MATERIAL,
         check=_nonneg, accepted="a number >= 0"),
    Spec("-mass", "real", 1.0, "mass density mu > 0", MATERIAL, check=_pos, accepted="a number > 0"),
    Spec("-damping", "real", 0.0, "damping density gamma >= 0", MATERIAL, check=_nonneg,
         accepted="a number >= 0"),
    Spec("-gravity", "reals", (0.0, -9.8, 0.0), "acceleration gx,gy,gz; force density mu g", MATERIAL,
         counts=(3,)),
    Spec("-pin", "str", None, "pinned nodes i,j[,i,j...] by grid index; negative counts from the end "
         "(resolved on the grid after -da_refine)", MATERIAL, shown="none", key="pins"),
    Spec("-pin_velocity", "reals", None, "move every pinned node at this velocity vx,vy,vz from its "
         "start position", MATERIAL, counts=(3,), when=lambda kw: bool(kw["pins"]), shown="none",
         refuse=lambda kw, v: f"-pin_velocity: '{v}' given without pins; accepted: -pin_velocity with -pin"),
    Spec("-pin_keyframes", "str", None, "a CSV file t,i,j,x,y,z: pinned node (i,j) at (x,y,z) at time t, "
         "linear in t between keyframes (from its start at t = 0), held after the last", MATERIAL,
         when=lambda kw: bool(kw["pins"]), shown="none",
         refuse=lambda kw, v: f"-pin_keyframes: '{v}' given without pins; accepted: -pin_keyframes with -pin"),
    Spec("-constraint_method", "choice", "row", "pins: row (paper), symmetric, celniker "
         "(docs/model.md section 6); symmetric presets switch to symmetric", MATERIAL,
         choices=CONSTRAINT_METHODS),
    # obstacles
    Spec("-integrator", "choice", "semi-implicit", "semi-implicit (eqs. 22-25, the paper's), implicit "
         "(Newton on the fully implicit step, docs/model.md section 5) or ts (a PETSc TS: -ts_type, "
         "error control with -ts_adapt_type, docs/ts.md)", TIME, choices=INTEGRATORS),
    Spec("-wind", "reals", None, "wind velocity wx,wy,wz: the force density c ((w - v) . n) n on every "
         "free node (the normal drag of a membrane in a stream; explicit in the semi-implicit step, with "
         "its Jacobian in the implicit one)", MATERIAL, counts=(3,), shown="none"),
    Spec("-wind_drag", "real", 1.0, "the wind's drag coefficient c >= 0", MATERIAL, check=_nonneg,
         accepted="a number >= 0", when=lambda kw: kw["wind"] is not None,
         refuse=lambda kw, v: f"-wind_drag: '{v}' given without -wind; accepted: -wind_drag with -wind"),
    Spec("-obstacle", "choice", "none", "obstacle: none, sphere, plane, points (docs/model.md section 8)",
         OBST, choices=OBSTACLES),
    Spec("-obstacle_center", "reals", (0.0, 0.0, 0.0), "sphere: centre x,y,z", OBST, counts=(3,),
         when=_is_obstacle("sphere")),
    Spec("-obstacle_radius", "real", 1.0, "sphere: radius R > 0", OBST, check=_pos, accepted="a number > 0",
         when=_is_obstacle("sphere")),
    Spec("-obstacle_point", "reals", (0.0, 0.0, 0.0), "plane: a point x,y,z on it", OBST, counts=(3,),
         when=_is_obstacle("plane")),
    Spec("-obstacle_normal", "reals", (0.0, 1.0, 0.0), "plane: normal x,y,z (not zero; h > 0 on its side)",
         OBST, counts=(3,), when=_is_obstacle("plane")),
    Spec("-obstacle_file", "str", None, "points: a mesh file meshio reads (STL, OBJ, PLY, VTU, ...); its "
         "vertices carry delta-spheres", OBST, when=_is_obstacle("points"), shown="none"),
    Spec("-obstacle_delta", "real", 0.01, "points: radius delta > 0 of each point's sphere", OBST,
         check=_pos, accepted="a number > 0 (the radius of each point's sphere)", when=_is_obstacle("points")),
    Spec("-obstacle_epsilon", "real", 0.01, "force range eps > 0", OBST, check=lambda v: v > 0 and math.isfinite(1.0 / v),
         accepted="a number > 0 (the force range)", when=_is_obstacle()),
    Spec("-obstacle_strength", "real", 1.0, "force strength s >= 0", OBST, check=_nonneg,
         accepted="a number >= 0", when=_is_obstacle()),
    Spec("-adapt_contact", "flag", False, "repeat a step at dt/2 (down to -dt_min) when a node would end "
         "closer than -contact_clearance to the obstacle; dt doubles back after 4 clear steps", OBST,
         when=_is_obstacle(),
         refuse=lambda kw, v: ("-adapt_contact: given with -obstacle none; accepted: -adapt_contact "
                               "with -obstacle sphere, plane or points") if v else None),
    Spec("-contact", "choice", lambda kw: "barrier" if kw["integrator"] in ("implicit", "ts") else "paper",
         "paper (the explicit exponential force of eq. 26, docs/model.md section 8) or barrier (a log "
         "barrier in each node's distance: in the implicit step's potential, or with -integrator ts its "
         "force and Hessian in the TS residual with every Newton update cut by CCD: no node can cross); "
         "default paper with -integrator semi-implicit, barrier with implicit and ts", OBST,
         choices=("paper", "barrier"), when=_is_obstacle(), shown="paper (semi-implicit), barrier (implicit, ts)"),
    Spec("-contact_distance", "real", None, "with -contact barrier: the barrier's reach d > 0 (it is 0 for "
         "h >= d); default half the smallest grid spacing", OBST, check=_pos, accepted="a number > 0",
         when=lambda kw: kw["obstacle"] != "none" and kw["contact"] == "barrier", shown="min(h1,h2)/2"),
    Spec("-contact_stiffness", "real", None, "with -contact barrier: kappa >= 0; 0 or unset: chosen from "
         "the scene (the barrier's force at d/2 equals the largest of a node's weight and the inertial "
         "force (c + 4 eta/h^2) d) and reported", OBST, check=_nonneg, accepted="a number >= 0",
         when=lambda kw: kw["obstacle"] != "none" and kw["contact"] == "barrier", shown="auto"),
    Spec("-contact_strict", "flag", False, "a step that would end with a node inside the obstacle fails "
         "(exit 3; with -adapt_contact it is first retried at dt/2 down to -dt_min); without it such a run "
         "completes with a status that says how many nodes, when and how deep", OBST, when=_is_obstacle(),
         refuse=lambda kw, v: ("-contact_strict: given with -obstacle none; accepted: -contact_strict "
                               "with -obstacle sphere, plane or points") if v else None),
    Spec("-contact_clearance", "real", 0.0, "with -adapt_contact: the smallest clearance h >= 0 a step "
         "may leave", OBST, check=_nonneg, accepted="a number >= 0", when=_is_obstacle()),
    # self-collision (issue 12, docs/selfcontact.md)
    Spec("-self_collision", "flag", False, "keep the surface from passing through itself: IPC's barrier "
         "between its points and triangles and between its edges, inside the implicit step's potential, "
         "with a line search that never crosses (needs -integrator implicit, trust or linesearch)", OBST,
         when=lambda kw: kw["integrator"] == "implicit",
         refuse=lambda kw, v: ("-self_collision: needs -integrator implicit (the barrier is part of the "
                               "implicit step's potential); accepted: -self_collision with -integrator "
                               "implicit") if v else None),
    Spec("-self_collision_distance", "real", None, "with -self_collision: the surface's thickness d > 0 "
         "(the barrier is 0 beyond d); default half the smallest grid spacing", OBST, check=_pos,
         accepted="a number > 0", when=lambda kw: kw["self_collision"], shown="min(h1,h2)/2",
         refuse=lambda kw, v: _refuse_distance(v)),
    # time stepping
    Spec("-dt", "real", 0.03, "time step > 0", TIME, check=_pos, accepted="a finite number > 0"),
    Spec("-t_final", "real", None, "run until this time (exclusive with -steps)", TIME, check=_nonneg,
         accepted="a finite number >= 0"),
    Spec("-steps", "int", lambda kw: (int(math.ceil(kw["t_final"] / kw["dt"] - 1e-9))
                                      if kw["t_final"] is not None else 100),
         "number of steps >= 0 (exclusive with -t_final)", TIME, check=_nonneg,
         accepted="an integer >= 0", shown="100"),
    Spec("-implicit_globalization", "choice", None, "-integrator implicit: trust (Newton on the step's "
         "potential in a trust region: Steihaug CG preconditioned by a Cholesky of the Hessian's positive "
         "part; a Levenberg-Marquardt shift with a -solver preset), linesearch (exact Newton + Armijo on "
         "the potential) or snes (PETSc SNES on the residual: every -snes_* option); default trust, and "
         "snes with -xi, -constraint_method celniker or -wind (no potential) or when -snes_type is given",
         TIME, choices=("trust", "linesearch", "snes"), when=lambda kw: kw["integrator"] == "implicit",
         shown="trust"),
    # -- the implicit step's cost (issue 14, runs/benchmarks/README.md section 5) --
    Spec("-implicit_jacobian", "choice", "reuse", "-integrator implicit (every globalization) and ts: "
         "reuse (a step's first Newton iteration keeps the last Jacobian and its preconditioner while a "
         "fresh one converges in one iteration; a second iteration, a failed solve or a new dt (TS: a new "
         "shift) assembles it afresh, and a failed solve is retried with a fresh one) or fresh (assembled "
         "at every Newton iteration)", TIME, choices=("reuse", "fresh"),
         when=lambda kw: kw["integrator"] in ("implicit", "ts")),
    Spec("-implicit_matrix", "choice", "auto", "-integrator implicit and ts: the Jacobian's PETSc layout: aij, "
         "baij (block size 3: a faster MatMult and 4 bytes per entry less; for preconditioners that read "
         "only its diagonal blocks: -pc_type jacobi, pbjacobi or none on the matrix they read) or auto "
         "(baij where the preconditioner allows it, else aij)", TIME, choices=("auto", "aij", "baij"),
         when=lambda kw: kw["integrator"] in ("implicit", "ts")),
    Spec("-adapt", "flag", False, "retry a failed step (non-finite, solver failure, stretch above "
         "-max_stretch) at dt/2 down to -dt_min; dt doubles back after 4 good steps", TIME),
    Spec("-adapt_max_change", "real", lambda kw: 0.1 if kw["adapt"] else math.inf, "with -adapt: a step also fails if an edge's stretch "
         "(length / rest length) changes by more than this in one step", TIME, check=_pos,
         accepted="a number > 0", when=lambda kw: kw["adapt"], shown="0.1"),
    Spec("-dt_min", "real", lambda kw: kw["dt"] / 1024.0, "smallest step -adapt and -adapt_contact may use "
         "(0 < dt_min <= dt)", TIME, check=_pos, accepted="a number > 0, at most -dt", shown="dt/1024"),
    Spec("-max_stretch", "real", 100.0, "a step fails if an edge grows beyond this multiple of its rest "
         "length (> 1)", TIME, check=lambda v: v > 1, accepted="a number > 1"),
    Spec("-restart", "str", None, "continue the run stored in F.h5 from its last frame (position, "
         "velocity, time, dt); appends to F unless -output names another file", TIME, shown="none"),
    Spec("-solver", "choice", None, "a named solver preset (README 'Solvers'): " + ", ".join(PRESETS)
         + "; default: scene-aware (membrane: GMRES + block Jacobi ILU; bending, semi-implicit: mg, "
         "geometric multigrid; bending, implicit: MUMPS LU)",
         TIME, choices=tuple(PRESETS), shown="scene-aware"),
    # -integrator ts (docs/ts.md): PETSc reads these itself (ts.setFromOptions); they are
    # checked here first, and every other -ts_* option goes to the TS unchecked
    Spec("-ts_type", "str", "alpha2", "-integrator ts: " + ", ".join(TS_TYPES) + " (alpha2: generalised-alpha "
         "on the second-order system; bdf, theta, beuler, cn on the first-order one; explicit types are "
         "refused)", TIME, when=_is_ts, refuse=_ts_only("-ts_type"), accepted=", ".join(TS_TYPES)),
    Spec("-ts_adapt_type", "choice", "basic", "-integrator ts: basic (error control: TSAdapt picks dt to "
         "meet -ts_rtol, -ts_atol) or none (fixed -dt)", TIME, choices=("basic", "none"), when=_is_ts,
         refuse=_ts_only("-ts_adapt_type")),
    Spec("-ts_rtol", "real", 1e-4, "-integrator ts: relative tolerance of the local error (> 0)", TIME,
         check=_pos, accepted="a number > 0", when=_is_ts, refuse=_ts_only("-ts_rtol")),
    Spec("-ts_atol", "real", 1e-4, "-integrator ts: absolute tolerance of the local error (> 0; in the "
         "units of r and v)", TIME, check=_pos, accepted="a number > 0", when=_is_ts, refuse=_ts_only("-ts_atol")),
    Spec("-ts_adapt_dt_min", "real", lambda kw: kw["dt"] * 1e-6, "-integrator ts with error control: the "
         "smallest step; a run that needs a smaller one to meet its tolerance stops (exit 3)", TIME,
         check=_pos, accepted="a number > 0", when=_is_ts, refuse=_ts_only("-ts_adapt_dt_min"), shown="dt*1e-6"),
    Spec("-ts_bdf_order", "int", 2, "-ts_type bdf: order 1..6", TIME, check=lambda v: 1 <= v <= 6,
         accepted="an integer 1..6", when=lambda kw: _is_ts(kw) and kw["ts_type"] == "bdf",
         refuse=lambda kw, v: f"-ts_bdf_order: '{v}' given without -integrator ts -ts_type bdf; accepted: "
                              "-ts_bdf_order with -ts_type bdf"),
    Spec("-ts_theta_theta", "real", 0.5, "-ts_type theta: theta in (0, 1] (0.5: implicit midpoint, with "
         "-ts_theta_endpoint Crank-Nicolson)", TIME, check=lambda v: 0 < v <= 1, accepted="a number in (0, 1]",
         when=lambda kw: _is_ts(kw) and kw["ts_type"] == "theta",
         refuse=lambda kw, v: f"-ts_theta_theta: '{v}' given without -integrator ts -ts_type theta; accepted: "
                              "-ts_theta_theta with -ts_type theta"),
    Spec("-ts_theta_endpoint", "flag", False, "-ts_type theta: the endpoint variant (Crank-Nicolson at 0.5)",
         TIME, when=lambda kw: _is_ts(kw) and kw["ts_type"] == "theta",
         refuse=lambda kw, v: ("-ts_theta_endpoint: given without -integrator ts -ts_type theta; accepted: "
                               "-ts_theta_endpoint with -ts_type theta") if v else None),
    Spec("-ts_alpha_radius", "real", 1.0, "-ts_type alpha2: spectral radius at infinite frequency in [0, 1] "
         "(1: no numerical damping)", TIME, check=lambda v: 0 <= v <= 1, accepted="a number in [0, 1]",
         when=lambda kw: _is_ts(kw) and kw["ts_type"] == "alpha2",
         refuse=lambda kw, v: f"-ts_alpha_radius: '{v}' given without -integrator ts -ts_type alpha2; "
                              "accepted: -ts_alpha_radius with -ts_type alpha2"),
    # -ts_error_estimate (issue 13 item 5; timestep/ts_estimate.py, docs/ts.md "Global error estimate")
    Spec("-ts_error_estimate", "flag", ESTIMATE_DEFAULT, "-integrator ts with error control: integrate a "
         "companion run at -ts_rtol/-ts_atol x -ts_error_estimate_ratio side by side, estimate this run's "
         "global error at every output time (/error_estimate) and stop (exit 3) when it exceeds "
         "-ts_global_tol", TIME, when=lambda kw: _is_ts(kw) and kw["ts_adapt_type"] == "basic",
         refuse=lambda kw, v: ("-ts_error_estimate: given without error control (-integrator ts "
                               "-ts_adapt_type basic); accepted: -ts_error_estimate with -integrator ts "
                               "-ts_adapt_type basic") if v else None),
    Spec("-ts_error_estimate_ratio", "real", ESTIMATE_RATIO, "-ts_error_estimate: the companion's tolerance "
         "over this run's (> 0, not 1; < 1 a tighter companion: reliable; > 1 a looser one: cheaper)", TIME,
         check=lambda v: v > 0 and math.isfinite(v) and abs(v - 1.0) > 1e-3,
         accepted="a number > 0 other than 1", when=lambda kw: kw.get("ts_error_estimate", False),
         refuse=lambda kw, v: f"-ts_error_estimate_ratio: '{v}' given without -ts_error_estimate; accepted: "
                              "-ts_error_estimate_ratio with -ts_error_estimate"),
    Spec("-ts_global_tol", "real", lambda kw: ESTIMATE_GLOBAL_FACTOR * kw["ts_rtol"], "-ts_error_estimate: "
         "the largest estimated global error (the largest node distance over the rest shape's bounding-box "
         "diagonal) a run may reach; beyond it the run stops (exit 3)", TIME, check=lambda v: v > 0 and
         math.isfinite(v), accepted="a number > 0", when=lambda kw: kw.get("ts_error_estimate", False),
         refuse=lambda kw, v: f"-ts_global_tol: '{v}' given without -ts_error_estimate; accepted: "
                              "-ts_global_tol with -ts_error_estimate", shown=f"{ESTIMATE_GLOBAL_FACTOR:g} x -ts_rtol"),
    # -ts_error_per (issue 13 item 3: a final error that follows the tolerance for bdf and
    # beuler; docs/ts.md "What the tolerance bounds")
    Spec("-ts_error_per", "choice", lambda kw: "unit_step" if kw["ts_type"] in ("bdf", "beuler") else "step",
         "-integrator ts with error control: step (PETSc's TSAdapt: -ts_rtol/-ts_atol bound each step's "
         "local error) or unit_step (they bound the local error per unit time x t_final: TSAdapt gets them "
         "times dt/t_final, so the final error of bdf and beuler follows the tolerance)", TIME,
         choices=("unit_step", "step"), when=_is_ts, refuse=_ts_only("-ts_error_per"),
         shown="unit_step for bdf and beuler, else step"),
    # output
    Spec("-output", "str", lambda kw: kw["restart"] or kw["_default_output"], "HDF5 results file (an XDMF "
         "sidecar .xmf is written beside it)", OUT, shown="<options file stem>.h5"),
    Spec("-output_every", "int", 1, "write every k-th step; the first and last states are always written",
         OUT, check=lambda v: v >= 1, accepted="an integer >= 1"),
    Spec("-output_fields", "str", "all",
         "point data ParaView colours by (HDF5 datasets declared in the XDMF file): a comma list of "
         + ", ".join(OUTPUT_FIELDS) + " (clearance with an obstacle), all, or none", OUT,
         accepted=", ".join(OUTPUT_FIELDS) + " (comma-separated), all or none",
         shown="all that apply"),
    Spec("-monitor", "flag", False, "per-step line: max edge stretch, kinetic and elastic energy, iterations",
         OUT),
    Spec("-quiet", "flag", False, "no progress line", OUT),
]

# PETSc's own options that we check before PETSc sees them (PETSc parses them
# itself; a bad value would otherwise be a multi-line PETSc error or a traceback)
PETSC_SPECS = [
    Spec("-da_refine", "int", 0, "refine the grid k times (DMDA: M -> 2^k (M-1) + 1, periodic 2^k M)",
         SCENE, check=_nonneg, accepted="an integer >= 0"),
    Spec("-da_refine_x", "int", 2, "DMDA refinement factor in x", SCENE, check=lambda v: v >= 1,
         accepted="an integer >= 1"),
    Spec("-da_refine_y", "int", 2, "DMDA refinement factor in y", SCENE, check=lambda v: v >= 1,
         accepted="an integer >= 1"),
    Spec("-da_processors_x", "int", None, "ranks along x", SCENE, check=lambda v: v >= 1,
         accepted="an integer >= 1"),
    Spec("-da_processors_y", "int", None, "ranks along y", SCENE, check=lambda v: v >= 1,
         accepted="an integer >= 1"),
    Spec("-ksp_rtol", "real", None, "", TIME, check=_pos, accepted="a number > 0"),
    Spec("-ksp_atol", "real", None, "", TIME, check=_nonneg, accepted="a number >= 0"),
    Spec("-ksp_max_it", "int", None, "", TIME, check=_nonneg, accepted="an integer >= 0"),
    Spec("-snes_rtol", "real", None, "", TIME, check=_nonneg, accepted="a number >= 0"),
    Spec("-snes_atol", "real", None, "", TIME, check=_nonneg, accepted="a number >= 0"),
    Spec("-snes_stol", "real", None, "", TIME, check=_nonneg, accepted="a number >= 0"),
    Spec("-snes_max_it", "int", None, "", TIME, check=_nonneg, accepted="an integer >= 0"),
]
# PETSc type options: checked by making an object of that type (so a type this
# PETSc build lacks is refused too); accepted values listed from petsc4py
PETSC_TYPES = {"-ksp_type": "KSP", "-pc_type": "PC", "-snes_type": "SNES",
               "-sub_ksp_type": "KSP", "-sub_pc_type": "PC"}
LINESEARCH_TYPES = ("bt", "basic", "l2", "cp", "nleqerr", "shell")


@dataclass(frozen=True)
class Config:
    scene: str = "sheet"
    grid: Tuple[int, int] = (21, 21)                 # as given; the DMDA may refine it
    refined_grid: Tuple[int, int] = (21, 21)         # the grid after -da_refine (predicted)
    sheet_size: Tuple[float, float] = (1.0, 1.0)
    sheet_plane: str = "xy"
    seam: str = "welded"
    cylinder_radius: float = 1.0
    cylinder_length: float = 2.0
    sphere_radius: float = 1.0
    torus_radii: Tuple[float, float] = (1.0, 0.3)
    origin: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_scale: float = 1.0
    initial_velocity: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    eta: Tuple[float, float, float] = (0.3, 0.3, 0.3)
    xi: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    beta: Optional[float] = None
    mass: float = 1.0
    damping: float = 0.0
    gravity: Tuple[float, float, float] = (0.0, -9.8, 0.0)
    pins: Tuple[Tuple[int, int], ...] = ()       # as given (negative: from the end)
    constraint_method: str = "row"
    pin_velocity: Optional[Tuple[float, float, float]] = None
    wind: Optional[Tuple[float, float, float]] = None
    wind_drag: float = 1.0
    pin_keyframes: Optional[str] = None
    obstacle: str = "none"
    obstacle_center: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    obstacle_radius: float = 1.0
    obstacle_point: Tuple[float, float, float] = (0.0, 0.0, 0.0)
    obstacle_normal: Tuple[float, float, float] = (0.0, 1.0, 0.0)
    obstacle_file: Optional[str] = None
    obstacle_delta: float = 0.01
    obstacle_epsilon: float = 0.01
    obstacle_strength: float = 1.0
    adapt_contact: bool = False
    contact_strict: bool = False
    contact: str = "paper"
    contact_distance: Optional[float] = None
    contact_stiffness: Optional[float] = None
    contact_clearance: float = 0.0
    self_collision: bool = False                     # issue 12: the self-collision barrier
    self_collision_distance: Optional[float] = None
    adapt: bool = False
    dt_min: Optional[float] = None
    max_stretch: float = 100.0
    adapt_max_change: float = 0.1
    restart: Optional[str] = None
    solver: Optional[str] = None                     # -solver as given
    solver_preset: Optional[Preset] = None           # the solver defaults in effect (preset or scene default)
    snes_atol: Optional[float] = None                # -snes_atol as given (else scaled per step)
    snes_rtol: Optional[float] = None                # -snes_rtol, -snes_stol, -snes_max_it as given
    snes_stol: Optional[float] = None
    snes_max_it: Optional[int] = None
    implicit_globalization: Optional[str] = None     # trust, linesearch, snes (implicit only)
    implicit_jacobian: str = "reuse"                 # reuse, fresh (implicit, ts)
    implicit_matrix: str = "auto"                    # auto, aij, baij (implicit)
    ksp_atol: Optional[float] = None                 # -ksp_atol as given
    snes_linesearch: str = "fullstep"
    dt: float = 0.03
    t_final: Optional[float] = None
    steps: int = 100
    integrator: str = "semi-implicit"
    ts_type: str = "alpha2"                          # -integrator ts (docs/ts.md)
    ts_adapt_type: str = "basic"
    ts_rtol: float = 1e-4
    ts_atol: float = 1e-4
    ts_adapt_dt_min: Optional[float] = None
    ts_bdf_order: int = 2
    ts_theta_theta: float = 0.5
    ts_theta_endpoint: bool = False
    ts_alpha_radius: float = 1.0
    ts_error_estimate: bool = False                  # -ts_error_estimate (timestep/ts_estimate.py)
    ts_error_estimate_ratio: float = 0.1
    ts_global_tol: Optional[float] = None
    ts_error_per: str = "step"                       # -ts_error_per: step or unit_step
    output: str = "petscdeform.h5"
    output_every: int = 1
    output_fields: Tuple[str, ...] = OUTPUT_FIELDS[:3]
    monitor: bool = False
    quiet: bool = False
    effective: dict = field(default_factory=dict, compare=False)

    @property
    def bending(self):
        """Bending needs the 5x5 stencil: constant beta > 0 or a nonzero xi."""
        return (self.beta is not None and self.beta != 0.0) or any(x != 0.0 for x in self.xi)

    @property
    def stencil_width(self):
        return 2 if self.bending else 1


def help_text():
    lines = ["petscdeform options (PETSc options: -options_file F, command line, PETSC_OPTIONS)", ""]
    group = None
    width = max(len(o.name) for o in OPTIONS)
    rows = OPTIONS + [Spec("-ksp_type, -pc_type, -snes_type, ...", "str", None,
                           "any PETSc KSP/PC/SNES/DMDA option (overrides -solver); default: see README "
                           "'Solvers'", TIME, shown="scene-aware"),
                      Spec("-help", "flag", None, "print this list and exit", OUT, shown="")]
    width = max(width, 12)
    for o in sorted(rows, key=lambda o: [SCENE, MATERIAL, OBST, TIME, OUT].index(o.group)):
        if o.group != group:
            group = o.group
            lines.append(group + ":")
        d = o.default_text()
        default = f" [default: {d}]" if d else ""
        choices = f" ({', '.join(o.choices)})" if o.choices and o.name not in ("-solver",) else ""
        lines.append(f"  {o.name:<{width}}  {o.help}{choices}{default}")
    lines.append("")
    checked = [o.name for o in PETSC_SPECS] + list(PETSC_TYPES) + ["-pc_factor_mat_solver_type",
                                                                   "-snes_linesearch_type"]
    lines.append("PETSc options checked before PETSc reads them: " + " ".join(checked))
    lines.append("Options that nothing reads are reported at exit.")
    return "\n".join(lines)


# ---------------------------------------------------------------------------
class _Reader:
    """Typed access to the options database for the specs (the only reader)."""

    def __init__(self, opts):
        self.opts = opts

    def given(self, name):
        return self.opts.hasName(name[1:])

    def raw(self, name):
        if not self.given(name):
            return None
        value = self.opts.getString(name[1:], "")
        if value is None or str(value).strip() == "":
            raise InputError(f"{name}: a value is required (see -help)")
        return str(value).strip()

    def value(self, spec):
        """(parsed value, given?) of one spec; raises InputError for a bad value."""
        name, kind = spec.name, spec.kind
        if kind == "flag":
            if not self.given(name):
                return False, False
            try:
                return bool(self.opts.getBool(name[1:], False)), True
            except Exception:
                raise InputError(f"{name}: '{self.opts.getString(name[1:], '')}' is not a boolean; "
                                 "accepted: nothing, true or false") from None
        text = self.raw(name)
        if text is None:
            return None, False
        if kind == "str":
            return text, True
        if kind == "choice":
            if text not in spec.choices:
                what = "preset" if name == "-solver" else "value"
                raise InputError(f"{name}: unknown {what} '{text}'; accepted: {', '.join(spec.choices)}")
            return text, True
        if kind in ("int", "real"):
            cast, what = (int, "an integer") if kind == "int" else (float, "a number")
            default = "an integer" if kind == "int" else "a finite number"
            try:
                x = cast(text)
            except ValueError:
                raise InputError(f"{name}: '{text}' is not {what}; accepted: "
                                 f"{spec.accepted or default}") from None
            if (kind == "real" and not math.isfinite(x)) or (spec.check is not None and not spec.check(x)):
                raise InputError(f"{name}: '{text}' is out of range; accepted: {spec.accepted or default}")
            return x, True
        assert kind == "reals", kind
        accepted = spec.accepted or "finite numbers"
        parts = text.replace(" ", "").split(",")
        want = " or ".join(str(c) for c in spec.counts)
        if len(parts) not in spec.counts:
            raise InputError(f"{name}: got {len(parts)} value(s) '{text}'; accepted: {want} "
                             f"comma-separated numbers ({accepted})")
        try:
            xs = tuple(float(p) for p in parts)
        except ValueError:
            raise InputError(f"{name}: '{text}' is not a list of numbers; accepted: {want} "
                             f"comma-separated numbers ({accepted})") from None
        if not all(math.isfinite(x) for x in xs) or (spec.check is not None and not all(spec.check(x) for x in xs)):
            raise InputError(f"{name}: '{text}' is out of range; accepted: {want} comma-separated {accepted}")
        return xs, True


def _effective(spec, value):
    """The `option:-<name>` attribute text of a value."""
    if value is None:
        return "unset" if spec.name not in ("-pin", "-restart", "-obstacle_file", "-solver", "-pin_velocity",
                                            "-pin_keyframes", "-wind") else "none"
    if spec.kind == "flag":
        return "true" if value else "false"
    if spec.kind == "reals":
        return ",".join(repr(x) for x in value)
    if spec.kind == "real":
        return repr(value)
    return str(value)


def _parse_fields(text, obstacle):
    """-output_fields: names of OUTPUT_FIELDS (comma-separated), all or none -> tuple in table order."""
    accepted = f"accepted: {', '.join(OUTPUT_FIELDS)} (comma-separated), all or none"
    names = [t for t in text.replace(" ", "").split(",") if t]
    if names in (["none"], ["all"]):
        return () if names == ["none"] else tuple(f for f in OUTPUT_FIELDS if obstacle or f != "clearance")
    bad = [t for t in names if t not in OUTPUT_FIELDS]
    if bad or not names:
        raise InputError(f"-output_fields: unknown field '{bad[0] if bad else text}'; {accepted}")
    if "clearance" in names and not obstacle:
        raise InputError("-output_fields: 'clearance' needs an obstacle (-obstacle is none); "
                         f"{accepted} (clearance only with -obstacle sphere|plane|points)")
    return tuple(f for f in OUTPUT_FIELDS if f in names)


def _parse_pins(text):
    if text is None or text.lower() == "none":
        return ()
    parts = text.replace(" ", "").split(",")
    try:
        ints = [int(p) for p in parts]
    except ValueError:
        raise InputError(f"-pin: '{text}' is not a list of integers; accepted: i,j[,i,j...] grid indices") from None
    if len(ints) % 2:
        raise InputError(f"-pin: '{text}' has an odd number of values ({len(ints)}); accepted: pairs i,j[,i,j...]")
    return tuple(zip(ints[0::2], ints[1::2]))


def resolve_pins(pins, M, N):
    """The pinned nodes (i, j) on the M x N grid the DMDA made (after -da_refine),
    negative indices counted from the end, sorted and distinct.  InputError
    names -pin for a node outside the grid."""
    for i, j in pins:
        if not (-M <= i < M) or not (-N <= j < N):
            raise InputError(f"-pin: node ({i},{j}) is outside the {M} x {N} grid; accepted: "
                             f"i in [{-M}, {M - 1}], j in [{-N}, {N - 1}] (negative counts from the end)")
    return tuple(sorted({(i % M, j % N) for i, j in pins}))


def refined_size(n, periodic, refine, factor):
    """The DMDA's size after `refine` refinements by `factor` (DMRefine_DA)."""
    for _ in range(refine):
        n = n * factor if periodic else (n - 1) * factor + 1
    return n


def _check_petsc_types(PETSc, r):
    """-ksp_type, -pc_type, ... : make an object of that type on COMM_SELF."""
    if PETSc is None:
        return
    for name, cls in PETSC_TYPES.items():
        value = r.raw(name)
        if value is None:
            continue
        kind = getattr(PETSc, cls)
        obj = kind().create(comm=PETSc.COMM_SELF)
        try:
            obj.setType(value)
            ok = True
        except PETSc.Error:
            ok = False
        finally:
            obj.destroy()
        if not ok:
            known = sorted({v for k, v in vars(kind.Type).items() if not k.startswith("_") and isinstance(v, str)})
            raise InputError(f"{name}: unknown or unavailable {cls} type '{value}'; accepted: {', '.join(known)}")
    value = r.raw("-pc_factor_mat_solver_type")
    if value is not None:
        known = sorted({v for k, v in vars(PETSc.Mat.SolverType).items() if not k.startswith("_")})

        def built(v):       # the configure package behind a solver type
            package = "suitesparse" if v in ("umfpack", "cholmod", "klu", "spqr") else v
            return v == "petsc" or PETSc.Sys.hasExternalPackage(package)
        ok = value in known and built(value)
        if not ok:
            have = [v for v in known if built(v)]
            raise InputError(f"-pc_factor_mat_solver_type: '{value}' is not a factorisation package of "
                             f"this PETSc build; accepted: {', '.join(have)}")
    value = r.raw("-snes_linesearch_type")
    if value is not None and value not in LINESEARCH_TYPES:
        raise InputError(f"-snes_linesearch_type: unknown value '{value}'; accepted: {', '.join(LINESEARCH_TYPES)}")


def _machine_memory():
    try:
        return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")
    except (ValueError, OSError, AttributeError):
        return None


def read_config(opts, default_output="petscdeform.h5", nranks=1, PETSc=None):
    """Read and validate every petscdeform option once (and check the PETSc
    options listed in PETSC_SPECS / PETSC_TYPES).  Raises InputError."""
    r = _Reader(opts)
    kw = {"_default_output": default_output}
    effective = {}
    for spec in OPTIONS:
        if spec.when is not None and not spec.when(kw):
            if spec.refuse is not None and r.given(spec.name):
                msg = spec.refuse(kw, r.value(spec)[0] if spec.kind == "flag" else r.raw(spec.name))
                if msg:
                    raise InputError(msg)
            kw[spec.field] = spec.default(kw) if callable(spec.default) else spec.default
            continue
        if spec.name == "-steps" and r.given("-steps") and kw["t_final"] is not None:
            raise InputError("-t_final: given together with -steps; accepted: one of -steps K or -t_final T")
        value, given = r.value(spec)
        if not given:
            value = spec.default(kw) if callable(spec.default) else spec.default
        kw[spec.field] = value
        effective[spec.name] = _effective(spec, value)
        _after(spec.name, kw, effective, given)
    petsc = {}
    for spec in PETSC_SPECS:
        value, given = r.value(spec)
        petsc[spec.name] = value if given else spec.default
    _check_petsc_types(PETSc, r)
    for k in ("atol", "rtol", "stol", "max_it"):
        kw["snes_" + k] = petsc["-snes_" + k]
    _resolve_ts(kw, r)
    kw["ksp_atol"] = petsc["-ksp_atol"]
    _resolve_globalization(kw, effective, r)
    kw["snes_linesearch"] = r.raw("-snes_linesearch_type") or "fullstep"   # issue 14: newton.py
    kw.pop("_default_output")
    _resolve_solver(kw, effective, r, nranks)
    _resolve_grid(kw, petsc)
    return Config(effective=effective, **kw)


def _after(name, kw, effective, given):
    """Rules that tie an option to the ones read before it."""
    if name == "-torus_radii" and kw["scene"] == "torus":
        R, rr = kw["torus_radii"]
        if not rr < R:
            raise InputError(f"-torus_radii: '{effective['-torus_radii']}' has r >= R, which "
                             "self-intersects; accepted: R,r with 0 < r < R")
    elif name == "-seam" and kw["scene"] == "torus" and kw["seam"] != "welded":
        raise InputError(f"-seam: '{kw['seam']}' given for a torus, which is welded in both "
                         "directions; accepted: -seam open|welded only with -scene cylinder or sphere")
    elif name in ("-eta", "-xi") and len(kw[name[1:]]) == 1:
        kw[name[1:]] = kw[name[1:]] * 3
    elif name == "-beta" and kw["beta"] is not None and any(x != 0.0 for x in kw["xi"]):
        raise InputError(f"-beta: '{kw['beta']:g}' given together with a nonzero -xi '{effective['-xi']}'; "
                         "accepted: either a constant -beta or xi (eq. 17), not both")
    elif name == "-pin":
        kw["pins"] = _parse_pins(kw["pins"])
        effective["-pin"] = ",".join(f"{i},{j}" for i, j in kw["pins"]) or "none"
    elif name == "-obstacle_normal" and kw["obstacle"] == "plane":
        if math.sqrt(sum(x * x for x in kw["obstacle_normal"])) == 0.0:
            raise InputError(f"-obstacle_normal: '{effective['-obstacle_normal']}' is the zero vector; "
                             "accepted: a nonzero vector x,y,z")
    elif name == "-obstacle_file" and kw["obstacle"] == "points" and kw["obstacle_file"] is None:
        raise InputError("-obstacle_file: required with -obstacle points; accepted: a mesh file "
                         "that meshio reads (STL, OBJ, PLY, VTU, ...)")
    elif name == "-dt":
        dt = kw["dt"]
        if not (dt * dt > 0.0 and math.isfinite(kw["mass"] / (dt * dt))):
            raise InputError(f"-dt: '{dt!r}' is too small: mu/dt^2 (-mass {kw['mass']:g}) is not a finite "
                             "number in double precision; accepted: a dt with dt^2 > 0 and mu/dt^2 finite "
                             "(dt > 1e-150 or so)")
    elif name == "-t_final":
        kw["t_final_given"] = given
    elif name == "-steps":
        if kw.pop("t_final_given"):
            effective["-steps"] = str(kw["steps"])
    elif name == "-dt_min":
        dt_min, dt = kw["dt_min"], kw["dt"]
        if dt_min > dt:
            raise InputError(f"-dt_min: '{dt_min:g}' is larger than -dt '{dt:g}'; accepted: 0 < dt_min <= dt")
        if not (dt_min * dt_min > 0.0 and math.isfinite(kw["mass"] / (dt_min * dt_min))):
            raise InputError(f"-dt_min: '{dt_min!r}' is too small: mu/dt_min^2 is not a finite number in "
                             "double precision; accepted: a dt_min with mu/dt_min^2 finite")
    elif name == "-output_fields":
        kw["output_fields"] = _parse_fields(kw["output_fields"], kw["obstacle"] != "none")
        effective["-output_fields"] = ",".join(kw["output_fields"]) or "none"
    elif name == "-ts_type" and kw["integrator"] == "ts":
        _check_ts_type(kw["ts_type"])
    elif name == "-restart" and kw["restart"] is not None and kw["restart"].lower() == "none":
        kw["restart"] = None
        effective["-restart"] = "none"


def _check_ts_type(v):
    accepted = f"accepted: {', '.join(TS_TYPES)}"
    if v in EXPLICIT_TS_TYPES or v.startswith(("rk", "ssp", "euler")):
        raise InputError(f"-ts_type: '{v}' is not supported: petscdeform gives the TS an implicit form "
                         "(mu r'' + gamma r' + K(r) r = f with its exact Jacobian) and explicit or IMEX "
                         "types would need r'' = (f - gamma r' - K r)/mu on the right-hand side, stable only "
                         f"for dt below the membrane's h sqrt(mu/eta); {accepted}")
    if v not in TS_TYPES:
        raise InputError(f"-ts_type: unknown value '{v}'; {accepted}")


def _resolve_ts(kw, r):
    """-integrator ts: the options of the other integrators' step control and the
    forces it does not model are refused."""
    if kw["integrator"] != "ts":
        return
    for name in ("-adapt", "-adapt_max_change", "-dt_min"):
        if r.given(name):
            raise InputError(f"{name}: given with -integrator ts, whose step size is TSAdapt's; accepted: "
                             "-ts_adapt_type basic|none, -ts_rtol, -ts_atol, -ts_adapt_dt_min")
    if kw["adapt_contact"]:
        raise InputError("-adapt_contact: given with -integrator ts, whose step size is TSAdapt's; "
                         "accepted: -ts_adapt_type basic with -ts_rtol/-ts_atol")
    if kw["ts_error_estimate"] and kw["restart"] is not None:
        raise InputError(f"-ts_error_estimate: cannot continue -restart '{kw['restart']}': the companion run's "
                         "state is not stored in the results file; accepted: -ts_error_estimate on a run from "
                         "the start, or -restart without -ts_error_estimate")


def _resolve_globalization(kw, effective, r):
    """-implicit_globalization: the potential methods need a step that is the
    minimisation of a potential (no xi: eq. 17 is not a gradient; no celniker
    pins: K acts on R with the pins zeroed)."""
    if kw["integrator"] != "implicit":
        if kw["contact"] == "barrier" and kw["obstacle"] != "none" and kw["integrator"] != "ts":
            raise InputError("-contact: 'barrier' needs an implicit step (the barrier is part of its "
                             "potential) or -integrator ts (its force in the TS residual); accepted: -contact "
                             "paper with -integrator semi-implicit, or -integrator implicit|ts")
        return
    why = ("-xi (eq. 17 is not the gradient of an energy)" if any(x != 0.0 for x in kw["xi"]) else
           "-constraint_method celniker (not the gradient of a potential)"
           if kw["constraint_method"] == "celniker" else
           "-wind (a non-conservative force)" if kw["wind"] is not None else None)
    g = kw["implicit_globalization"]
    if kw["self_collision"]:
        if why:
            raise InputError(f"-self_collision: the barrier adds to the step's potential, which does not exist "
                             f"with {why}; accepted: -self_collision without it")
        if g == "snes":
            raise InputError("-implicit_globalization: 'snes' solves the residual, but -self_collision needs "
                             "the step's potential (a barrier the surface cannot cross); accepted: trust or "
                             "linesearch with -self_collision")
    barrier = (kw["obstacle"] != "none" and kw["contact"] == "barrier") or kw["self_collision"]
    if barrier and why:
        raise InputError(f"-contact: 'barrier' adds to the step's potential, which does not exist with {why}; "
                         "accepted: -contact paper")
    if barrier and g == "snes":
        raise InputError("-implicit_globalization: 'snes' solves the residual, but -contact barrier needs the "
                         "step's potential (a barrier no node can cross); accepted: trust or linesearch "
                         "with -contact barrier, or -contact paper")
    if g is None:
        # the potential's trust region where the step is a minimisation (it
        # completes the peer's sheet at 129^2 where SNES stops at step 2);
        # SNES for xi and celniker pins, or when a -snes_type asks for it
        g = "snes" if (why or (r.given("-snes_type") and not barrier)) else "trust"
    elif g != "snes" and why:
        raise InputError(f"-implicit_globalization: '{g}' minimises the step's potential, which does not "
                         f"exist with {why}; accepted: snes")
    kw["implicit_globalization"] = g
    effective["-implicit_globalization"] = g


def _resolve_solver(kw, effective, r, nranks):
    """The solver defaults in effect: the -solver preset, else the scene-aware
    default.  A symmetric preset switches to -constraint_method symmetric (same
    solution, docs/model.md section 6) unless that was given."""
    name = kw["solver"]
    bending = (kw["beta"] is not None and kw["beta"] != 0.0) or any(x != 0.0 for x in kw["xi"])
    if name is None:
        kw["solver_preset"] = default_preset(bending, kw["integrator"])
        effective["-solver"] = "default"
        return
    preset = check_preset(name, nranks, kw["integrator"])
    kw["solver_preset"] = preset
    if preset.symmetric and not r.given("-constraint_method"):
        kw["constraint_method"] = "symmetric"
        effective["-constraint_method"] = "symmetric"


def _check_spacing(kw, M, N):
    """The grid spacings h1, h2 must leave 1/h^4 (bending's scale) finite."""
    from types import SimpleNamespace
    from ..mesh.restshape import make_rest_shape
    shape = make_rest_shape(SimpleNamespace(**kw), M, N)
    for h, name in ((shape.h1, "a1"), (shape.h2, "a2")):
        if not (math.isfinite(h) and h > 0.0 and h ** 4 > 0.0 and math.isfinite(1.0 / h ** 4)):
            opt = {"sheet": "-sheet_size", "cylinder": "-cylinder_radius", "sphere": "-sphere_radius",
                   "torus": "-torus_radii"}[kw["scene"]]
            raise InputError(f"{opt}: the grid spacing along {name} would be {h:g}, too small (or large) for "
                             "double precision (1/h^4 must be finite); accepted: a size with spacings "
                             "between about 1e-75 and 1e75")


def _resolve_grid(kw, petsc):
    """The grid after -da_refine, and a memory estimate refused before anything
    is allocated."""
    M, N = kw["da_grid_x"], kw["da_grid_y"]
    kw["grid"] = (M, N)
    del kw["da_grid_x"], kw["da_grid_y"]
    periodic_x = kw["scene"] == "torus" or (kw["scene"] in ("cylinder", "sphere") and kw["seam"] == "welded")
    periodic_y = kw["scene"] == "torus"
    k = petsc["-da_refine"]
    Mr = refined_size(M, periodic_x, k, petsc["-da_refine_x"])
    Nr = refined_size(N, periodic_y, k, petsc["-da_refine_y"])
    kw["refined_grid"] = (Mr, Nr)
    _check_spacing(kw, Mr, Nr)
    nodes = Mr * Nr
    per_node = BYTES_PER_NODE[kw["integrator"]]
    if (kw["beta"] not in (None, 0.0)) or any(x != 0.0 for x in kw["xi"]):
        per_node *= 2
    need = nodes * per_node
    have = _machine_memory()
    if have is not None and need > have:
        grid = f"{M} x {N}" + (f" (refined to {Mr} x {Nr})" if (Mr, Nr) != (M, N) else "")
        raise InputError(f"-da_grid_x: the grid {grid} has {nodes:.3g} nodes and needs about "
                         f"{need / 2**30:.3g} GiB, more than this machine's {have / 2**30:.3g} GiB; "
                         f"accepted: at most about {have // per_node:.3g} nodes")
