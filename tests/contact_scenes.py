"""Scenes shared by tests/test_contact_integration.py (serial suite) and
tests/mpi/test_contact_parallel.py (2 ranks): the drop of a 9 x 9 sheet onto a
contact-barrier obstacle, a bumpy planar point cloud, and the two drops whose
1- and 2-rank runs are compared.  No PETSc here."""
import numpy as np

MU, G = 1.0, np.array([0.0, -9.8, 0.0])
DT = 0.01
# a 9 x 9 unit sheet in the xz plane (y up), free, damped, fully implicit; every step written
DROP = ["-da_grid_x", "9", "-da_grid_y", "9", "-sheet_plane", "xz", "-mass", str(MU), "-eta", "10",
        "-damping", "0.1", "-dt", str(DT), "-integrator", "implicit", "-output_every", "1", "-quiet"]
CLOUD_DELTA, CLOUD_SPACING = 0.04, 0.05


def cloud_points(seed=7):
    """A bumpy floor: a planar grid of points over [-0.2, 1.2]^2 (spacing 0.05) at
    y = -delta, each moved by up to 0.004 in y (seeded), so that the tops of the
    delta-spheres are near y = 0.  The spheres cover the floor without holes: a
    cell's centre is 0.0354 < delta from its corners (with delta = 0.03 the
    lattice would have holes of radius 0.0054 at the cells' centres, through which
    a thrown sheet legitimately passes; the program warns about such a cloud)."""
    rng = np.random.default_rng(seed)
    s = np.arange(-0.2, 1.2 + 1e-9, CLOUD_SPACING)
    X, Z = np.meshgrid(s, s)
    return np.stack([X.ravel(), -CLOUD_DELTA + rng.uniform(-0.004, 0.004, X.size), Z.ravel()], axis=1)


def write_cloud(path, seed=7):
    """Write cloud_points(seed) to `path` (any format meshio writes, by extension); returns the points."""
    import meshio
    pts = cloud_points(seed)
    meshio.write_points_cells(str(path), pts, [])
    return pts


def cloud_tokens(path):
    return ["-obstacle", "points", "-obstacle_file", str(path), "-obstacle_delta", str(CLOUD_DELTA)]


def parallel_scene(kind, cloud_path):
    """A drop from rest whose contact is not uniform: a tilted plane (one corner
    lands first, the sheet slides) or the bumpy cloud; 30 steps."""
    if kind == "plane":
        ob = ["-obstacle", "plane", "-obstacle_point", "0,0,0", "-obstacle_normal", "0.3,1,0.2"]
        origin = "0,0.2,0"
    else:
        ob = cloud_tokens(cloud_path)
        origin = "0.013,0.1,-0.021"
    return DROP + ob + ["-origin", origin, "-steps", "30"]
