"""External forces F_t at R_t (docs/model.md sections 5 and 8): gravity mu g and
the obstacle's force along the surface normal; pinned nodes get none (paper
section 5.1).  With no obstacle this is a constant array and no collision code
runs."""
import numpy as np


class ExternalForces:
    def __init__(self, ops, patch, pins, mass, gravity, obstacle=None, timers=None, wind=None):
        self.ops = ops
        self.owned = patch.owned
        self.pinned = pins.owned_mask.reshape(-1)
        n = int(np.prod(patch.owned_shape))
        self.gravity = np.tile(mass * np.asarray(gravity, float), (n, 1))
        self.gravity[self.pinned] = 0.0
        self.obstacle = obstacle
        self.timers = timers
        self.wind = wind              # explicit at (R_t, V_t): the semi-implicit step's

    def __call__(self, Rg, R, V=None):
        """F_t for the owned nodes (n, 3) from R_t on the ghosted patch (Rg) and owned
        (R), and V_t (owned) for the wind."""
        if self.wind is not None:
            n = self.ops.normal(Rg)[self.owned].reshape(-1, 3)
            F = self.gravity + self.wind.force(n, V)
            F[self.pinned] = 0.0
            return F if self.obstacle is None else F + self._obstacle(Rg, R) - self.gravity
        if self.obstacle is None:
            return self.gravity
        return self._obstacle(Rg, R)

    def _obstacle(self, Rg, R):
        with self.timers["collision"]:
            normal = self.ops.normal(Rg)[self.owned].reshape(-1, 3)
            f, _ = self.obstacle.force_and_clearance(R, normal)
            F = self.gravity + f
            F[self.pinned] = 0.0
        return F


class Wind:
    """The normal drag of a membrane in a stream (-wind w, -wind_drag c_w): the
    force density f = c_w ((w - v) . n) n at every free node, v the node's
    velocity, n its unit normal (0 at a collapsed pole)."""

    def __init__(self, velocity, drag):
        self.w = np.asarray(velocity, float)
        self.cw = float(drag)

    def force(self, n, v):
        """f for unit normals n and velocities v, (..., 3) each."""
        a = np.einsum("...k,...k->...", self.w - v, n)
        return (self.cw * a)[..., None] * n

    def jacobian_blocks(self, n, inv, t1, t2, v, dt):
        """The 3x3 blocks of df/dR for the implicit step, v = (R - R_t)/dt, as
        (M0, M1, M2) over the nodes (..., 3, 3): df_k/dR_p = M0 delta_kp + s1[k, p] M1
        + s2[k, p] M2, s_d the tangent stencils (dn = (I - n n^T)/|t1 x t2| (dt1 x t2
        + t1 x dt2))."""
        u = self.w - v
        a = np.einsum("...k,...k->...", u, n)
        nn = n[..., :, None] * n[..., None, :]
        M0 = -(self.cw / dt) * nn
        eye = np.eye(3)
        P = (eye - nn) * inv[..., None, None]
        B = self.cw * (n[..., :, None] * u[..., None, :] + a[..., None, None] * eye)
        BP = np.einsum("...ij,...jk->...ik", B, P)
        return M0, np.einsum("...ij,...jk->...ik", BP, -_cross_matrix(t2)), \
            np.einsum("...ij,...jk->...ik", BP, _cross_matrix(t1))


def _cross_matrix(a):
    """[a]x: [a]x b = a x b, over (..., 3)."""
    z = np.zeros(a.shape[:-1])
    x, y, w = a[..., 0], a[..., 1], a[..., 2]
    return np.stack([np.stack([z, -w, y], -1), np.stack([w, z, -x], -1), np.stack([-y, x, z], -1)], -2)
