"""Options -> a validated, immutable configuration (the only place options are read).

The data path is one-way: PETSc options database -> Config -> Scene -> the
simulation loop -> the writer.  Physics code never touches PETSc.Options.
Every petscdeform option is declared once in OPTIONS, which also drives -help.
"""
import math
from ..errors import InputError  # noqa: F401  (re-exported)
from dataclasses import dataclass, field
from typing import Optional, Tuple


@dataclass(frozen=True)
class OptionSpec:
    name: str
    default: str
    help: str
    group: str


OPTIONS = [
    # scene
    OptionSpec("-scene", "sheet", "rest shape: sheet, cylinder, sphere, torus", "Scene"),
    OptionSpec("-da_grid_x", "scene's own", "nodes M along a1 (DMDA x); at least 3 "
               "(sheet 21, cylinder 32, sphere 32, torus 32)", "Scene"),
    OptionSpec("-da_grid_y", "scene's own", "nodes N along a2 (DMDA y); at least 3 "
               "(sheet 21, cylinder 11, sphere 17, torus 16)", "Scene"),
    OptionSpec("-seam", "welded", "cylinder, sphere: open (the seam column is duplicated and may tear "
               "open: natural boundary) or welded (a1 periodic); the torus is welded both ways", "Scene"),
    OptionSpec("-sheet_size", "1,1", "sheet W,H: node (m,n) at origin + (m W/(M-1), n H/(N-1), 0)", "Scene"),
    OptionSpec("-sheet_plane", "xy", "sheet plane: xy, or xz (origin + (m h1, 0, n h2))", "Scene"),
    OptionSpec("-cylinder_radius", "1", "cylinder: radius R > 0; node (R cos t_m, n h2, R sin t_m)", "Scene"),
    OptionSpec("-cylinder_length", "2", "cylinder: length L > 0 along y, h2 = L/(N-1)", "Scene"),
    OptionSpec("-sphere_radius", "1", "sphere: radius R > 0; rows n = 0 and N-1 are the poles", "Scene"),
    OptionSpec("-torus_radii", "1,0.3", "torus: R,r with 0 < r < R", "Scene"),
    OptionSpec("-origin", "0,0,0", "translation x,y,z of the rest shape", "Scene"),
    OptionSpec("-initial_scale", "1", "start from the rest shape scaled by s about its centroid (s>0)", "Scene"),
    OptionSpec("-initial_velocity", "0,0,0", "initial velocity vx,vy,vz of every free node", "Scene"),
    # material
    OptionSpec("-eta", "0.3", "eta_ij (eq. 16): e, or e11,e12,e22", "Material, forces, constraints"),
    OptionSpec("-xi", "0", "xi_ij (eq. 17): x, or x11,x12,x22; >= 0", "Material, forces, constraints"),
    OptionSpec("-beta", "unset", "constant beta_ij = b >= 0 (exclusive with a nonzero -xi)", "Material, forces, constraints"),
    OptionSpec("-mass", "1", "mass density mu > 0", "Material, forces, constraints"),
    OptionSpec("-damping", "0", "damping density gamma >= 0", "Material, forces, constraints"),
    OptionSpec("-gravity", "0,-9.8,0", "acceleration gx,gy,gz; force density mu g", "Material, forces, constraints"),
    OptionSpec("-pin", "none", "pinned nodes i,j[,i,j...] by grid index; negative counts from the end", "Material, forces, constraints"),
    OptionSpec("-constraint_method", "row", "pins: row (paper), symmetric, celniker (MODEL.md 6)", "Material, forces, constraints"),
    OptionSpec("-obstacle", "none", "obstacle: none, sphere, plane, points (MODEL.md 8)", "Obstacles"),
    OptionSpec("-obstacle_center", "0,0,0", "sphere: centre x,y,z", "Obstacles"),
    OptionSpec("-obstacle_radius", "1", "sphere: radius R > 0", "Obstacles"),
    OptionSpec("-obstacle_point", "0,0,0", "plane: a point x,y,z on it", "Obstacles"),
    OptionSpec("-obstacle_normal", "0,1,0", "plane: normal x,y,z (not zero; h > 0 on its side)", "Obstacles"),
    OptionSpec("-obstacle_file", "none", "points: a mesh file meshio reads (STL, OBJ, PLY, VTU, ...); "
               "its vertices carry delta-spheres", "Obstacles"),
    OptionSpec("-obstacle_delta", "0.01", "points: radius delta > 0 of each point's sphere", "Obstacles"),
    OptionSpec("-obstacle_epsilon", "0.01", "force range eps > 0", "Obstacles"),
    OptionSpec("-obstacle_strength", "1", "force strength s >= 0", "Obstacles"),
    OptionSpec("-adapt_contact", "off", "repeat a step at dt/2 (down to -dt_min) when a node would end "
               "closer than -contact_clearance to the obstacle; dt doubles back after 4 clear steps", "Obstacles"),
    OptionSpec("-contact_clearance", "0", "with -adapt_contact: the smallest clearance h >= 0 a step may leave", "Obstacles"),
    # time stepping
    OptionSpec("-dt", "0.03", "time step > 0", "Time stepping and solvers"),
    OptionSpec("-steps", "100", "number of steps >= 0 (exclusive with -t_final)", "Time stepping and solvers"),
    OptionSpec("-t_final", "unset", "run until this time (exclusive with -steps)", "Time stepping and solvers"),
    OptionSpec("-integrator", "semi-implicit", "semi-implicit (eqs. 22-25, the paper's) or implicit "
               "(Newton on the fully implicit step, MODEL.md 5)", "Time stepping and solvers"),
    OptionSpec("-adapt", "off", "retry a failed step (non-finite, solver failure, stretch above "
               "-max_stretch) at dt/2 down to -dt_min; dt doubles back after 4 good steps", "Time stepping and solvers"),
    OptionSpec("-adapt_max_change", "0.1", "with -adapt: a step also fails if an edge's stretch "
               "(length / rest length) changes by more than this in one step", "Time stepping and solvers"),
    OptionSpec("-dt_min", "dt/1024", "smallest step -adapt and -adapt_contact may use (0 < dt_min <= dt)", "Time stepping and solvers"),
    OptionSpec("-max_stretch", "100", "a step fails if an edge grows beyond this multiple of its rest "
               "length (> 1)", "Time stepping and solvers"),
    OptionSpec("-restart", "none", "continue the run stored in F.h5 from its last frame (position, "
               "velocity, time, dt); appends to F unless -output names another file", "Time stepping and solvers"),
    OptionSpec("-solver", "scene-aware", "a named solver preset (README 'Solvers'): mumps, superlu_dist, "
               "petsc_lu, umfpack, cholmod, mumps_cholesky, gmres_ilu, gmres_asm, cg_jacobi, cg_gamg, cg_hypre",
               "Time stepping and solvers"),
    OptionSpec("-ksp_type, -pc_type, -snes_type, ...", "scene-aware", "any PETSc KSP/PC/SNES option "
               "(overrides -solver); default: see README 'Solvers'", "Time stepping and solvers"),
    # output
    OptionSpec("-output", "<options file stem>.h5", "HDF5 results file (an XDMF sidecar .xmf is written beside it)", "Output and diagnostics"),
    OptionSpec("-output_every", "1", "write every k-th step; the first and last states are always written", "Output and diagnostics"),
    OptionSpec("-monitor", "off", "per-step line: max edge stretch, kinetic and elastic energy, iterations", "Output and diagnostics"),
    OptionSpec("-quiet", "off", "no progress line", "Output and diagnostics"),
    OptionSpec("-help", "", "print this list and exit", "Output and diagnostics"),
]

SCENES = ("sheet", "cylinder", "sphere", "torus")
PLANNED_SCENES = ()
CONSTRAINT_METHODS = ("row", "symmetric", "celniker")
INTEGRATORS = ("semi-implicit", "implicit")
PLANNED_INTEGRATORS = ()
OBSTACLES = ("none", "sphere", "plane", "points")
PLANNED_OBSTACLES = ()

SCENE_GRID = {"sheet": (21, 21), "cylinder": (32, 11), "sphere": (32, 17), "torus": (32, 16)}


def help_text():
    lines = ["petscdeform options (PETSc options: -options_file F, command line, PETSC_OPTIONS)", ""]
    group = None
    width = max(len(o.name) for o in OPTIONS)
    for o in OPTIONS:
        if o.group != group:
            group = o.group
            lines.append(group + ":")
        default = f" [default: {o.default}]" if o.default else ""
        lines.append(f"  {o.name:<{width}}  {o.help}{default}")
    lines.append("")
    lines.append("Options that nothing reads are reported at exit (PETSc -options_left).")
    return "\n".join(lines)


@dataclass(frozen=True)
class Config:
    scene: str = "sheet"
    grid: Tuple[int, int] = (21, 21)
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
    pins: Tuple[Tuple[int, int], ...] = ()
    constraint_method: str = "row"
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
    contact_clearance: float = 0.0
    adapt: bool = False
    dt_min: Optional[float] = None
    max_stretch: float = 100.0
    adapt_max_change: float = 0.1
    restart: Optional[str] = None
    solver: Optional[str] = None
    dt: float = 0.03
    steps: int = 100
    integrator: str = "semi-implicit"
    output: str = "petscdeform.h5"
    output_every: int = 1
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


class OptionReader:
    """Typed, validated access to the PETSc options database."""

    def __init__(self, opts):
        self.opts = opts
        self.effective = {}

    def has(self, name):
        return self.opts.hasName(name[1:])

    def raw(self, name):
        if not self.has(name):
            return None
        value = self.opts.getString(name[1:], "")
        if value is None or str(value).strip() == "":
            raise InputError(f"{name}: a value is required (see -help)")
        return str(value).strip()

    def choice(self, name, choices, default, planned=()):
        value = self.raw(name)
        if value is None:
            value = default
        if value in planned:
            raise InputError(f"{name}: '{value}' is not available yet in this version; accepted: {', '.join(choices)}")
        if value not in choices:
            raise InputError(f"{name}: unknown value '{value}'; accepted: {', '.join(choices)}")
        self.effective[name] = value
        return value

    def real(self, name, default, check=None, accepted="a finite number"):
        value = self.raw(name)
        if value is None:
            self.effective[name] = repr(default) if default is not None else "unset"
            return default
        try:
            x = float(value)
        except ValueError:
            raise InputError(f"{name}: '{value}' is not a number; accepted: {accepted}")
        if not math.isfinite(x) or (check is not None and not check(x)):
            raise InputError(f"{name}: '{value}' is out of range; accepted: {accepted}")
        self.effective[name] = repr(x)
        return x

    def integer(self, name, default, check=None, accepted="an integer"):
        value = self.raw(name)
        if value is None:
            self.effective[name] = str(default)
            return default
        try:
            x = int(value)
        except ValueError:
            raise InputError(f"{name}: '{value}' is not an integer; accepted: {accepted}")
        if check is not None and not check(x):
            raise InputError(f"{name}: '{value}' is out of range; accepted: {accepted}")
        self.effective[name] = str(x)
        return x

    def reals(self, name, default, counts, check=None, accepted="finite numbers"):
        value = self.raw(name)
        if value is None:
            self.effective[name] = ",".join(repr(v) for v in default)
            return tuple(default)
        parts = [p for p in value.replace(" ", "").split(",")]
        want = " or ".join(str(c) for c in counts)
        if len(parts) not in counts:
            raise InputError(f"{name}: got {len(parts)} value(s) '{value}'; accepted: {want} "
                             f"comma-separated numbers ({accepted})")
        try:
            xs = tuple(float(p) for p in parts)
        except ValueError:
            raise InputError(f"{name}: '{value}' is not a list of numbers; accepted: {want} "
                             f"comma-separated numbers ({accepted})")
        if not all(math.isfinite(x) for x in xs) or (check is not None and not all(check(x) for x in xs)):
            raise InputError(f"{name}: '{value}' is out of range; accepted: {want} comma-separated {accepted}")
        self.effective[name] = ",".join(repr(x) for x in xs)
        return xs

    def flag(self, name):
        value = self.opts.getBool(name[1:], False) if self.has(name) else False
        self.effective[name] = "true" if value else "false"
        return bool(value)


def _positive(x):
    return x > 0


def _read_obstacle(r, kw):
    kind = r.choice("-obstacle", OBSTACLES, "none", PLANNED_OBSTACLES)
    kw["obstacle"] = kind
    kw["adapt_contact"] = r.flag("-adapt_contact")
    if kind == "none":
        if kw["adapt_contact"]:
            raise InputError("-adapt_contact: given with -obstacle none; accepted: -adapt_contact "
                             "with -obstacle sphere, plane or points")
        return
    kw["obstacle_epsilon"] = r.real("-obstacle_epsilon", 0.01, _positive, "a number > 0 (the force range)")
    kw["obstacle_strength"] = r.real("-obstacle_strength", 1.0, lambda v: v >= 0, "a number >= 0")
    kw["contact_clearance"] = r.real("-contact_clearance", 0.0, lambda v: v >= 0, "a number >= 0")
    if kind == "sphere":
        kw["obstacle_center"] = r.reals("-obstacle_center", (0.0, 0.0, 0.0), (3,))
        kw["obstacle_radius"] = r.real("-obstacle_radius", 1.0, _positive, "a number > 0")
    elif kind == "plane":
        kw["obstacle_point"] = r.reals("-obstacle_point", (0.0, 0.0, 0.0), (3,))
        normal = r.reals("-obstacle_normal", (0.0, 1.0, 0.0), (3,))
        if math.sqrt(sum(x * x for x in normal)) == 0.0:
            raise InputError(f"-obstacle_normal: '{r.effective['-obstacle_normal']}' is the zero vector; "
                             "accepted: a nonzero vector x,y,z")
        kw["obstacle_normal"] = normal
    else:
        f = r.raw("-obstacle_file")
        if f is None:
            raise InputError("-obstacle_file: required with -obstacle points; accepted: a mesh file "
                             "that meshio reads (STL, OBJ, PLY, VTU, ...)")
        kw["obstacle_file"] = f
        r.effective["-obstacle_file"] = f
        kw["obstacle_delta"] = r.real("-obstacle_delta", 0.01, _positive, "a number > 0 (the radius of each point's sphere)")


def read_config(opts, default_output="petscdeform.h5"):
    """Read and validate every petscdeform option once.  Raises InputError."""
    r = OptionReader(opts)
    scene = r.choice("-scene", SCENES, "sheet", PLANNED_SCENES)
    gx, gy = SCENE_GRID[scene]
    M = r.integer("-da_grid_x", gx, lambda v: v >= 3, "an integer >= 3 (nodes along a1)")
    N = r.integer("-da_grid_y", gy, lambda v: v >= 3, "an integer >= 3 (nodes along a2)")
    kw = dict(scene=scene, grid=(M, N))
    if scene == "sheet":
        if r.has("-seam"):
            raise InputError(f"-seam: '{r.opts.getString('seam', '')}' given for a sheet, which has no seam; "
                             "accepted: -seam only with -scene cylinder or sphere")
        kw["sheet_size"] = r.reals("-sheet_size", (1.0, 1.0), (2,), _positive, "numbers > 0")
        kw["sheet_plane"] = r.choice("-sheet_plane", ("xy", "xz"), "xy")
    elif scene == "torus":
        if r.has("-seam") and r.raw("-seam") != "welded":
            raise InputError(f"-seam: '{r.raw('-seam')}' given for a torus, which is welded in both "
                             "directions; accepted: -seam open|welded only with -scene cylinder or sphere")
        kw["seam"] = r.choice("-seam", ("welded",), "welded")
        R, rr = r.reals("-torus_radii", (1.0, 0.3), (2,), _positive, "numbers > 0")
        if not rr < R:
            raise InputError(f"-torus_radii: '{r.effective['-torus_radii']}' has r >= R, which "
                             "self-intersects; accepted: R,r with 0 < r < R")
        kw["torus_radii"] = (R, rr)
    else:
        kw["seam"] = r.choice("-seam", ("open", "welded"), "welded")
        if scene == "cylinder":
            kw["cylinder_radius"] = r.real("-cylinder_radius", 1.0, _positive, "a number > 0")
            kw["cylinder_length"] = r.real("-cylinder_length", 2.0, _positive, "a number > 0")
        else:
            kw["sphere_radius"] = r.real("-sphere_radius", 1.0, _positive, "a number > 0")
    kw["origin"] = r.reals("-origin", (0.0, 0.0, 0.0), (3,))
    kw["initial_scale"] = r.real("-initial_scale", 1.0, _positive, "a number > 0")
    kw["initial_velocity"] = r.reals("-initial_velocity", (0.0, 0.0, 0.0), (3,))

    eta = r.reals("-eta", (0.3,), (1, 3), None, "finite numbers")
    kw["eta"] = eta * 3 if len(eta) == 1 else eta
    xi = r.reals("-xi", (0.0,), (1, 3), lambda v: v >= 0, "numbers >= 0")
    kw["xi"] = xi * 3 if len(xi) == 1 else xi
    beta = r.real("-beta", None, lambda v: v >= 0, "a number >= 0")
    if beta is not None and any(x != 0.0 for x in kw["xi"]):
        raise InputError(f"-beta: '{beta:g}' given together with a nonzero -xi '{r.effective['-xi']}'; "
                         "accepted: either a constant -beta or xi (eq. 17), not both")
    kw["beta"] = beta
    kw["mass"] = r.real("-mass", 1.0, _positive, "a number > 0")
    kw["damping"] = r.real("-damping", 0.0, lambda v: v >= 0, "a number >= 0")
    kw["gravity"] = r.reals("-gravity", (0.0, -9.8, 0.0), (3,))

    pin = r.raw("-pin")
    pins = ()
    if pin is not None and pin.lower() != "none":
        parts = pin.replace(" ", "").split(",")
        try:
            ints = [int(p) for p in parts]
        except ValueError:
            raise InputError(f"-pin: '{pin}' is not a list of integers; accepted: i,j[,i,j...] grid indices")
        if len(ints) % 2:
            raise InputError(f"-pin: '{pin}' has an odd number of values ({len(ints)}); "
                             "accepted: pairs i,j[,i,j...]")
        for i, j in zip(ints[0::2], ints[1::2]):
            if not (-M <= i < M) or not (-N <= j < N):
                raise InputError(f"-pin: node ({i},{j}) is outside the {M} x {N} grid; accepted: "
                                 f"i in [{-M}, {M - 1}], j in [{-N}, {N - 1}] (negative counts from the end)")
        pins = tuple(sorted({(i % M, j % N) for i, j in zip(ints[0::2], ints[1::2])}))
    r.effective["-pin"] = ",".join(f"{i},{j}" for i, j in pins) or "none"
    kw["pins"] = pins
    kw["constraint_method"] = r.choice("-constraint_method", CONSTRAINT_METHODS, "row")
    _read_obstacle(r, kw)

    kw["dt"] = r.real("-dt", 0.03, _positive, "a finite number > 0")
    if r.has("-steps") and r.has("-t_final"):
        raise InputError("-t_final: given together with -steps; accepted: one of -steps K or -t_final T")
    if r.has("-t_final"):
        t_final = r.real("-t_final", None, lambda v: v >= 0, "a finite number >= 0")
        kw["steps"] = int(math.ceil(t_final / kw["dt"] - 1e-9))
        r.effective["-steps"] = str(kw["steps"])
    else:
        kw["steps"] = r.integer("-steps", 100, lambda v: v >= 0, "an integer >= 0")
    kw["integrator"] = r.choice("-integrator", INTEGRATORS, "semi-implicit", PLANNED_INTEGRATORS)
    kw["adapt"] = r.flag("-adapt")
    dt = kw["dt"]
    kw["dt_min"] = r.real("-dt_min", dt / 1024.0, _positive, "a number > 0, at most -dt")
    if kw["dt_min"] > dt:
        raise InputError(f"-dt_min: '{kw['dt_min']:g}' is larger than -dt '{dt:g}'; accepted: "
                         "0 < dt_min <= dt")
    kw["max_stretch"] = r.real("-max_stretch", 100.0, lambda v: v > 1, "a number > 1")
    if kw["adapt"]:
        kw["adapt_max_change"] = r.real("-adapt_max_change", 0.1, _positive, "a number > 0")
    else:
        kw["adapt_max_change"] = math.inf
    restart = r.raw("-restart")
    if restart is not None and restart.lower() != "none":
        kw["restart"] = restart
    r.effective["-restart"] = kw.get("restart") or "none"
    solver = r.raw("-solver")
    if solver is not None:
        from ..solvers.presets import PRESETS
        if solver not in PRESETS:
            raise InputError(f"-solver: unknown preset '{solver}'; accepted: {', '.join(PRESETS)}")
        kw["solver"] = solver
        if PRESETS[solver].symmetric and not r.has("-constraint_method"):
            kw["constraint_method"] = "symmetric"
            r.effective["-constraint_method"] = "symmetric"
    r.effective["-solver"] = solver or "default"
    out = r.raw("-output")
    # a restart appends to the file it continues unless -output names another one
    kw["output"] = out if out is not None else (kw.get("restart") or default_output)
    r.effective["-output"] = kw["output"]
    kw["output_every"] = r.integer("-output_every", 1, lambda v: v >= 1, "an integer >= 1")
    kw["monitor"] = r.flag("-monitor")
    kw["quiet"] = r.flag("-quiet")
    return Config(effective=dict(r.effective), **kw)
