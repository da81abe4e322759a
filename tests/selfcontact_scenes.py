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
    # a vertical sheet dropped on its edge onto a slightly tilted floor: it folds onto itself.
    # The floor also slopes across the sheet (the normal's z): on a floor level across it
    # the sheet, a uniform translation in z apart, is symmetric in z, so the side it buckles
    # to at step 5 is a bifurcation that roundoff decides (two minima of that step's potential
    # with the same energy; 1e-7 changes of the input moved the sheet by 3% of its size)
    "folds": ["-da_grid_x", "9", "-da_grid_y", "9", "-sheet_plane", "xy", "-origin", "-0.5,0.03,0",
              "-eta", "10", "-damping", "0.5", "-obstacle", "plane", "-obstacle_normal", "0.05,1,0.1",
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


def seam_restart_scene(directory):
    """An open-seam cylinder (13 x 4, radius 0.5, no gravity) whose seam opens and
    closes again: column 1 is pinned, the seam column M-1 (pinned) is moved radially
    out by 3 d at t = 0.04 (the seam's held pairs are released) and back in (t = 0.1:
    0.06 outside column 0; t = 0.2: 0.1 inside), so that from step 9 on the
    released pairs are within d of each other and get the barrier, which pushes
    the free column 0 inwards.  A restart at step 9 must carry the held set over:
    re-deriving it from the restart state would hold those pairs again (no barrier,
    no CCD) and move column 0 differently (by ~0.2 d).  Returns the program's
    arguments (the keyframes file written into `directory`)."""
    import os
    rows = ["t,i,j,x,y,z"]
    for t, x in ((0.04, 0.8), (0.1, 0.56), (0.2, 0.4)):
        rows += [f"{t},-1,{j},{x},{0.2 * j:.1f},0.0" for j in range(4)]
    path = os.path.join(str(directory), "seam_keyframes.csv")
    with open(path, "w") as f:
        f.write("\n".join(rows) + "\n")
    return ["-scene", "cylinder", "-seam", "open", "-da_grid_x", "13", "-da_grid_y", "4",
            "-cylinder_radius", "0.5", "-cylinder_length", "0.6", "-gravity", "0,0,0", "-eta", "1",
            "-mass", "1", "-damping", "0.5", "-pin", "1,0,1,1,1,2,1,3,-1,0,-1,1,-1,2,-1,3",
            "-pin_keyframes", path, "-dt", "0.01"] + COMMON
