"""-integrator ts with -contact barrier (petscdeform/timestep/ts.py, docs/ts.md):
the barrier's force -grad B(r) in the TS residual, its exact Hessian in the
Jacobian, every Newton update and first guess cut by the obstacle's CCD.

Against the DOP853 reference of tests/test_ts.py with the same barrier force (no
TS, no Newton, no CCD), no node inside in any accepted step, the energy of a drop
onto a floor never above its start, and a point cloud (with the barrier and with
the paper's force)."""
import numpy as np

from conftest import read_h5, run_inprocess
from test_ts import reference

SPHERE = ["-da_grid_x", "7", "-da_grid_y", "7", "-sheet_plane", "xz", "-mass", "1", "-damping", "0.2", "-eta", "1",
          "-obstacle", "sphere", "-obstacle_center", "0.5,-0.3,0.5", "-obstacle_radius", "0.25",
          "-contact_distance", "0.08", "-contact_stiffness", "300", "-pin", "0,0,-1,0"]


def test_barrier_second_order_on_a_sphere(tmp_path):
    """A 7 x 7 sheet pinned at two near corners falls onto a sphere (the default
    -contact barrier with -integrator ts, d 0.08, kappa 300 given so that the model
    does not change with dt) and rests on it, the barrier active all along (min h
    0.013-0.05 < d): alpha2 and cn at fixed dt 0.01, 0.005 against DOP853 with the
    same force are second order (measured 1.91, 1.98), and every frame has every
    node outside."""
    exact = reference(SPHERE, 0.4)
    for ts in ("alpha2", "cn"):
        errs = []
        for dt in (0.01, 0.005):
            stats = run_inprocess(SPHERE + ["-integrator", "ts", "-ts_type", ts, "-ts_adapt_type", "none", "-dt",
                                            str(dt), "-t_final", "0.4", "-output_every", "10"],
                                  output=tmp_path / "s.h5", check=True)
            d = read_h5(tmp_path / "s.h5")
            assert d["attrs"]["contact"].startswith("barrier")
            assert stats.inside_steps == 0                     # every accepted step (StepCheck)
            assert d["nodes_inside"].max() == 0 and d["min_clearance"].min() > 0.0
            assert d["min_clearance"][-1] < 0.08               # resting in the barrier's reach
            errs.append(float(np.abs(d["position"][-1] - exact).max()))
        assert np.log2(errs[0] / errs[1]) >= 1.8, (ts, errs)


def _energy(d, mu, g, floor_y, dist, kappa):
    """Kinetic + elastic + gravity + barrier energy per frame (a floor y = floor_y)."""
    from petscdeform.model.contact import barrier_terms
    R, V = d["position"], d["velocity"]
    kin = 0.5 * mu * np.einsum("kjic,kjic->k", V, V)
    ela = d["energy_density"].reshape(len(R), -1).sum(axis=1)
    grav = mu * g * R[..., 1].reshape(len(R), -1).sum(axis=1)
    bar = barrier_terms(R[..., 1] - floor_y, dist, kappa)[0].reshape(len(R), -1).sum(axis=1)
    return kin + ela + grav + bar


def test_barrier_drop_onto_a_floor(tmp_path):
    """A free 7 x 7 sheet thrown at a floor (y = -0.1) at 3 per second, with error
    control (alpha2 at tol 1e-4, bdf2 at 1e-3; the first dt 0.02 is larger than the gap): no node
    is ever inside or on the floor, the sheet bounces and settles in the barrier,
    and the total energy (kinetic + elastic + gravity + barrier) of every frame is
    at most its start's (+1e-3 relative: the damping 0.2 only takes energy out)."""
    scene = ["-da_grid_x", "7", "-da_grid_y", "7", "-sheet_plane", "xz", "-mass", "1", "-damping", "0.2",
             "-eta", "1", "-obstacle", "plane", "-obstacle_point", "0,-0.1,0", "-obstacle_normal", "0,1,0",
             "-initial_velocity", "0,-3,0", "-contact_distance", "0.05", "-contact_stiffness", "400",
             "-integrator", "ts", "-dt", "0.02", "-t_final", "0.4", "-output_every", "1",
             "-output_fields", "energy_density"]
    # alpha2 at tol 1e-3 gains 13% energy at the impact (its error estimate misses the
    # barrier's stiff onset; docs/ts.md); at 1e-4 it does not
    for ts, tol in (("alpha2", "1e-4"), ("bdf", "1e-3")):
        stats = run_inprocess(scene + ["-ts_type", ts, "-ts_rtol", tol, "-ts_atol", tol], output=tmp_path / "f.h5",
                              check=True)
        d = read_h5(tmp_path / "f.h5")
        assert stats.inside_steps == 0
        assert d["nodes_inside"].max() == 0 and d["min_clearance"].min() > 0.0, ts
        assert d["min_clearance"].min() < 0.05, ts                 # it did reach the barrier
        E = _energy(d, 1.0, 9.8, -0.1, 0.05, 400.0)
        assert np.all(E <= E[0] + 1e-3 * abs(E[0])), (ts, E.max() - E[0], E[0])
        assert E[-1] < E[0]


def _cloud_floor(tmp_path):
    import meshio
    x = np.arange(-0.3, 1.31, 0.1)
    P = np.array([(a, -0.15, b) for a in x for b in x])
    path = str(tmp_path / "floor.vtu")
    meshio.write(path, meshio.Mesh(P, [("vertex", np.arange(len(P)).reshape(-1, 1))]))
    return path


def test_paper_force_point_cloud_floor(tmp_path):
    """-obstacle points -contact paper with -integrator ts: the cloud's force (eq. 26
    summed over the points) in the TS residual with its Jacobian through each pair's
    h_k (ts.py _cloud_blocks); a 6 x 6 sheet pinned at a corner settles onto the
    floor's force (min h 0.048, eps 0.02): alpha2 and bdf2 at dt 0.01, 0.005 against
    DOP853 with the same force are second order (measured 2.10, 2.37)."""
    scene = ["-da_grid_x", "6", "-da_grid_y", "6", "-sheet_plane", "xz", "-mass", "1", "-damping", "0.2",
             "-eta", "1", "-obstacle", "points", "-obstacle_file", _cloud_floor(tmp_path), "-obstacle_delta", "0.08",
             "-contact", "paper", "-obstacle_epsilon", "0.02", "-obstacle_strength", "2", "-pin", "0,0"]
    exact = reference(scene, 0.3)
    for ts in ("alpha2", "bdf"):
        errs = []
        for dt in (0.01, 0.005):
            run_inprocess(scene + ["-integrator", "ts", "-ts_type", ts, "-ts_adapt_type", "none", "-dt", str(dt),
                                   "-t_final", "0.3", "-output_every", "1000"], output=tmp_path / "q.h5", check=True)
            d = read_h5(tmp_path / "q.h5")
            assert d["attrs"]["contact"].startswith("paper")
            errs.append(float(np.abs(d["position"][-1] - exact).max()))
        assert np.log2(errs[0] / errs[1]) >= 1.8, (ts, errs)


def test_barrier_point_cloud_floor(tmp_path):
    """-obstacle points with -integrator ts: a floor of delta-spheres (spacing 0.1,
    delta 0.08: closed) catches a sheet dropped onto it; no node inside any point's
    sphere in any frame, and alpha2 at dt 0.01, 0.005 against DOP853 with the same
    barrier force is second order."""
    scene = ["-da_grid_x", "6", "-da_grid_y", "6", "-sheet_plane", "xz", "-mass", "1", "-damping", "0.2",
             "-eta", "1", "-obstacle", "points", "-obstacle_file", _cloud_floor(tmp_path), "-obstacle_delta", "0.08",
             "-contact_distance", "0.05", "-contact_stiffness", "400", "-pin", "0,0"]
    exact = reference(scene, 0.3)
    errs = []
    for dt in (0.01, 0.005):
        stats = run_inprocess(scene + ["-integrator", "ts", "-ts_adapt_type", "none", "-dt", str(dt),
                                       "-t_final", "0.3", "-output_every", "1"], output=tmp_path / "p.h5", check=True)
        d = read_h5(tmp_path / "p.h5")
        assert stats.inside_steps == 0
        assert d["nodes_inside"].max() == 0 and d["min_clearance"].min() > 0.0
        assert d["min_clearance"].min() < 0.05
        errs.append(float(np.abs(d["position"][-1] - exact).max()))
    assert np.log2(errs[0] / errs[1]) >= 1.8, errs
