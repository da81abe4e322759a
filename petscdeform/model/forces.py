"""External forces F_t at R_t (docs/model.md sections 5 and 8): gravity mu g and
the obstacle's force along the surface normal; pinned nodes get none (paper
section 5.1).  With no obstacle this is a constant array and no collision code
runs."""
import numpy as np


class ExternalForces:
    def __init__(self, ops, patch, pins, mass, gravity, obstacle=None, timers=None):
        self.ops = ops
        self.owned = patch.owned
        self.pinned = pins.owned_mask.reshape(-1)
        n = int(np.prod(patch.owned_shape))
        self.gravity = np.tile(mass * np.asarray(gravity, float), (n, 1))
        self.gravity[self.pinned] = 0.0
        self.obstacle = obstacle
        self.timers = timers

    def __call__(self, Rg, R):
        """F_t for the owned nodes (n, 3) from R_t on the ghosted patch (Rg) and owned (R)."""
        if self.obstacle is None:
            return self.gravity
        with self.timers["collision"]:
            normal = self.ops.normal(Rg)[self.owned].reshape(-1, 3)
            f, _ = self.obstacle.force_and_clearance(R, normal)
            F = self.gravity + f
            F[self.pinned] = 0.0
        return F
