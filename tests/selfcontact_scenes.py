"""Small self-collision scenes for the serial and the 2-rank suites, and the checks
their runs must pass: every written frame has no crossing by the independent
segment-triangle test (proximity.surface_crossings: every grid edge and quad
diagonal against every triangle that shares no node), no node inside the obstacle,
and the total energy (kinetic, gravitational, elastic, the obstacle's and the
self-contact's barrier: the step potential's per-node terms) does not grow from
frame to frame (each scene is damped; backward Euler then dissipates)."""
import numpy as np

# each scene: at least a few pairs within d in some written frame (checked)
SCENES = {
    # a soft welded sphere dropped on a floor: it collapses, its top onto its bottom
    "sphere": ["-scene", "sphere", "-da_grid_x", "10", "-da_grid_y", "7", "-sphere_radius", "0.3",
               "-eta", "2", "-origin", "0,0.31,0", "-initial_velocity", "0,-3,0", "-damping", "0.5",
               "-obstacle", "plane", "-dt", "0.01", "-steps", "10"],
    # a vertical sheet dropped on its edge onto a slightly tilted floor: it folds onto itself
    "folds": ["-da_grid_x", "9", "-da_grid_y", "9", "-sheet_plane", "xy", "-origin", "-0.5,0.03,0",
              "-eta", "10", "-damping", "0.5", "-obstacle", "plane", "-obstacle_normal", "0.05,1,0",
              "-initial_velocity", "0,-3,0.3", "-dt", "0.01", "-steps", "12"],
}
COMMON = ["-integrator", "implicit", "-self_collision", "-output_every", "1"]
ENERGY_RTOL = 1e-7


def energy_recorder(records):
    """A run_case `prepare` hook: after each written frame, append (t, E) to records,
    E the total energy (collective)."""
    def prepare(sim):
        from mpi4py import MPI
        frame = sim._frame
        comm = sim.comm
        g = np.asarray(sim.cfg.gravity, float)
        mu = sim.cfg.mass

        def recording(t, dt, k):
            frame(t, dt, k)
            R = sim.R.getArray(readonly=True).reshape(-1, 3)
            V = sim.V.getArray(readonly=True).reshape(-1, 3)
            Rg = sim.grid.ghosted(sim.R)
            e = float(sim.model.energy_density(Rg)[sim.grid.patch.owned].sum())
            local = 0.5 * mu * float((V * V).sum()) - mu * float((R @ g).sum()) + e
            if sim.barrier is not None:
                local += sim.barrier.energy(R)
            total = comm.allreduce(local, op=MPI.SUM) + sim.self_contact.total_energy(sim.R)
            records.append((t, total, comm.allreduce(sim.self_contact.pairs_last[0] +
                                                     sim.self_contact.pairs_last[1], op=MPI.SUM)))
        sim._frame = recording
    return prepare


def check_frames(a, records, name):
    """The results `a` (petscdeform.load) and the energy records of one run."""
    from petscdeform.model import proximity as px
    P = a.position
    T = P.shape[0]
    quads = a.mesh_quads
    ids = px.coincident_ids(P[0].reshape(-1, 3) + 0.0)
    for k in range(T):
        c = px.surface_crossings(P[k].reshape(-1, 3), quads, node_ids=ids)
        assert c.count == 0, f"{name}: frame {k}: {c.count} crossing(s)"
    assert np.all(a.fields["nodes_inside"] == 0), f"{name}: nodes inside the obstacle"
    assert np.all(a.fields["min_clearance"] > 0)
    assert np.all(a.fields["min_self_distance"] > 0)
    E = np.array([r[1] for r in records])
    scale = np.abs(E).max()
    rise = np.diff(E).max() / scale
    assert rise <= ENERGY_RTOL, f"{name}: the energy grew by {rise:.3g} of its scale in one frame"
    active = max(r[2] for r in records)
    assert active > 0, f"{name}: no pair came within d: the scene does not test self-contact"
    return active
