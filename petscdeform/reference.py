"""A converged reference of the semi-discrete model, by no integrator of petscdeform.

    mu r'' + gamma r' + K(r) r = F,   pinned nodes fixed,   r(0), r'(0) from the scene

is written as a first-order ODE in (r, r') and integrated by scipy's
solve_ivp (DOP853, an explicit Runge-Kutta method of order 8 with its own
error control; or Radau) at a tight tolerance (default rtol = atol = 1e-12, the
absolute one relative to the rest shape's size).  The force K(r) r is the
program's own (solvers/jacobian.py ImplicitSystem.elastic_force on the scene's
grid, model and pins) and F is gravity (model/forces.py), so the reference is
the exact solution of the same spatial discretisation that every integrator
approximates.  It runs on one process (a COMM_SELF grid on rank 0 of the caller)
and is meant for small grids.

    from petscdeform.reference import solve
    ref = solve(PETSc, ["-options_file", "runs/solver_study/hanging_sheet.opts"], times=[1.5, 3.0])
    ref.position            # (len(times), N, M, 3); ref.velocity likewise; ref.L the size

Scenes with what the ODE above does not contain are refused (InputError): an
obstacle, wind, moving pins, a restart.  Collective over PETSc.COMM_WORLD: the
result is broadcast from rank 0.
"""
import hashlib
import json
import os
import time as _time
from dataclasses import dataclass

import numpy as np

from .errors import InputError

METHODS = ("DOP853", "Radau", "RK45")


class _TooExpensive(RuntimeError):
    pass


@dataclass
class Reference:
    times: np.ndarray          # (T,)
    position: np.ndarray       # (T, N, M, 3)
    velocity: np.ndarray       # (T, N, M, 3)
    rest: np.ndarray           # (N, M, 3) the rest shape
    L: float                   # bounding-box diagonal of the rest shape
    nfev: int
    wall_s: float
    method: str
    rtol: float
    atol: float                # absolute tolerance used (relative atol x L)


def _config(PETSc, tokens):
    """The scene's Config from the tokens, on a clean options database (restored after)."""
    from .io.argv import option_pairs
    from .io.options import read_config
    opts = PETSc.Options()
    try:
        pairs = option_pairs(list(tokens))
    except (OSError, UnicodeDecodeError) as exc:
        raise InputError(f"-options_file: {exc}") from None
    # the end time is the caller's (times); the rest of the run options do not matter here
    pairs = [(k, v) for k, v in pairs if k not in ("steps", "t_final", "output", "restart_from")]
    before = dict(opts.getAll())
    for k, v in pairs:
        opts.setValue(k, v)
    try:
        return read_config(opts, nranks=1, PETSc=PETSc)
    finally:
        for k, v in opts.getAll().items():
            if k not in before:
                opts.delValue(k)
            elif before[k] != v:
                opts.setValue(k, before[k])


def _refuse(cfg):
    why = []
    if cfg.obstacle != "none":
        why.append(f"-obstacle {cfg.obstacle}")
    if getattr(cfg, "wind", None) is not None:
        why.append("-wind")
    if cfg.pin_velocity is not None or getattr(cfg, "pin_keyframes", None) is not None:
        why.append("moving pins")
    if cfg.restart:
        why.append("-restart")
    if why:
        raise InputError("reference: the scene has " + ", ".join(why) + "; accepted: scenes whose "
                         "dynamics is mu r'' + gamma r' + K(r) r = mu g with fixed pins")


class ODE:
    """The scene's semi-discrete model on one process: rhs(t, y) for y = (R, V)."""

    def __init__(self, PETSc, cfg):
        from .io.options import resolve_pins
        from .mesh.grid import Grid
        from .mesh.restshape import make_rest_shape
        from .mesh.stencil import Operators
        from .model.constraints import PinSet
        from .model.elastic import ElasticModel
        from .model.forces import ExternalForces
        from .solvers.jacobian import ImplicitSystem
        M, N = cfg.grid
        probe = make_rest_shape(cfg, M, N)
        self.grid = grid = Grid(PETSc, M, N, cfg.stencil_width, probe.periodic, comm=PETSc.COMM_SELF)
        shape = make_rest_shape(cfg, grid.M, grid.N)
        p = grid.patch
        ops = Operators(p, grid.M, grid.N, shape.periodic, shape.h1, shape.h2)
        rest_g = shape.positions(p.global_m(), p.global_n())
        self.model = ElasticModel(ops, rest_g, cfg.eta, cfg.xi, cfg.beta)
        pins = PinSet(p, resolve_pins(cfg.pins, grid.M, grid.N), grid.M, grid.N)
        self.system = ImplicitSystem(grid, self.model, pins, cfg.constraint_method)
        self.F = ExternalForces(ops, p, pins, cfg.mass, cfg.gravity).gravity
        self.mu, self.gamma = cfg.mass, cfg.damping
        self.pinned = pins.owned_mask.reshape(-1)
        self.shape = p.owned_shape
        rest = rest_g[p.owned].reshape(-1, 3)
        self.L = float(np.linalg.norm(rest.max(axis=0) - rest.min(axis=0)))
        self.rest = rest.reshape(p.owned_shape + (3,)).copy()
        start = rest
        if cfg.initial_scale != 1.0:
            cen = rest.mean(axis=0)
            start = cen + cfg.initial_scale * (rest - cen)
        v0 = np.tile(np.asarray(cfg.initial_velocity, float), (start.shape[0], 1))
        v0[self.pinned] = 0.0
        self.y0 = np.concatenate([start.reshape(-1), v0.reshape(-1)])
        self.n = start.size
        self._vec = grid.da.createGlobalVec()
        self.nfev = 0
        self.max_nfev = None

    def force(self, R):
        """K(R) R (n, 3) from owned positions (n, 3)."""
        self._vec.setArray(np.ascontiguousarray(R).reshape(-1))
        return self.system.elastic_force(self.grid.ghosted(self._vec))

    def rhs(self, t, y):
        self.nfev += 1
        if self.max_nfev and self.nfev > self.max_nfev:
            raise _TooExpensive(f"reference: more than {self.max_nfev} right-hand sides before t = {t:.6g}")
        R = y[:self.n].reshape(-1, 3)
        V = y[self.n:].reshape(-1, 3)
        A = (self.F - self.force(R) - self.gamma * V) / self.mu
        A[self.pinned] = 0.0
        return np.concatenate([V.reshape(-1), A.reshape(-1)])

    def destroy(self):
        self._vec.destroy()
        self.grid.da.destroy()


def integrate(PETSc, cfg, times, rtol=1e-12, atol=1e-12, method="DOP853", max_nfev=None):
    """Serial: the Reference at `times` (increasing, > 0) for the Config cfg.  RuntimeError
    when solve_ivp fails or needs more than max_nfev right-hand sides (if given)."""
    from scipy.integrate import solve_ivp
    _refuse(cfg)
    if method not in METHODS:
        raise InputError(f"reference: method '{method}'; accepted: {', '.join(METHODS)}")
    times = np.asarray(sorted(float(t) for t in times))
    ode = ODE(PETSc, cfg)
    ode.max_nfev = max_nfev
    try:
        t0 = _time.perf_counter()
        a = atol * ode.L
        sol = solve_ivp(ode.rhs, (0.0, float(times[-1])), ode.y0, method=method, t_eval=times,
                        rtol=rtol, atol=a)
        wall = _time.perf_counter() - t0
        if not sol.success:
            raise RuntimeError(f"reference: solve_ivp ({method}) failed: {sol.message}")
        Y = sol.y.T
        shp = (len(times),) + ode.shape + (3,)
        return Reference(times, Y[:, :ode.n].reshape(shp), Y[:, ode.n:].reshape(shp), ode.rest, ode.L,
                         ode.nfev, wall, method, rtol, a)
    finally:
        ode.destroy()


def check(PETSc, tokens):
    """Raise InputError if the scene of `tokens` is one the reference does not model."""
    _refuse(_config(PETSc, tokens))


def _key(cfg, times, rtol, atol, method):
    eff = sorted((k, str(v)) for k, v in cfg.effective.items()
                 if k not in ("-output", "-output_every", "-quiet", "-monitor", "-solver", "-integrator",
                              "-dt", "-steps", "-t_final"))
    blob = json.dumps([eff, [repr(float(t)) for t in times], rtol, atol, method, 2])
    return hashlib.sha1(blob.encode()).hexdigest()[:16]


def solve(PETSc, tokens, times, rtol=1e-12, atol=1e-12, method="DOP853", cache=None, max_nfev=None):
    """Collective: the Reference of the scene given by `tokens` at `times`, computed on
    rank 0 and broadcast.  With cache (a directory) the result is stored there as
    ref-<hash>.npz, keyed by the scene's effective options, the times, tolerances and
    method, and read back when present."""
    comm = PETSc.COMM_WORLD.tompi4py()
    cfg = _config(PETSc, tokens)
    out, err = None, None
    if comm.rank == 0:
        try:
            path = None
            if cache:
                path = os.path.join(cache, f"ref-{_key(cfg, times, rtol, atol, method)}.npz")
            if path and os.path.exists(path):
                z = np.load(path)
                out = Reference(z["times"], z["position"], z["velocity"], z["rest"], float(z["L"]), int(z["nfev"]),
                                float(z["wall_s"]), str(z["method"]), float(z["rtol"]), float(z["atol"]))
            else:
                out = integrate(PETSc, cfg, times, rtol, atol, method, max_nfev)
                if path:
                    os.makedirs(cache, exist_ok=True)
                    np.savez(path, **{k: getattr(out, k) for k in Reference.__dataclass_fields__})
        except (InputError, RuntimeError) as exc:
            err = (type(exc).__name__, str(exc))
    err = comm.bcast(err, root=0)
    if err is not None:
        raise (InputError if err[0] == "InputError" else RuntimeError)(err[1])
    return comm.bcast(out, root=0)
