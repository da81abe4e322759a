"""Fixed points (paper section 5.1, docs/model.md section 6): the pinned nodes as masks."""
import numpy as np


class PinSet:
    """Pinned nodes as boolean masks over the ghosted patch."""

    def __init__(self, patch, pins, M=None, N=None):
        self.pins = tuple(pins)
        mask = np.zeros(patch.ghost_shape, bool)
        gm = patch.global_m()
        gn = patch.global_n()
        # periodic ghosts carry indices outside [0, M): wrap them onto their node
        if M is not None:
            gm = gm % M
        if N is not None:
            gn = gn % N
        for (i, j) in self.pins:
            mask |= (gn[:, None] == j) & (gm[None, :] == i)
        self.ghost_mask = mask
        self.owned_mask = mask[patch.owned]

    def __bool__(self):
        return bool(self.pins)


class PinMotion:
    """Moving fixed points: every pinned node at its start position plus
    `velocity` t (-pin_velocity), and chosen pinned nodes along keyframed paths
    (-pin_keyframes: piecewise linear in t between the keyframes, from the start
    position at t = 0 to the first keyframe, held after the last).  Positions are
    absolute functions of t, so a restarted run follows the same paths.

    start_g: the ghosted (gny, gnx, 3) positions at t = 0; keyframes: {(i, j):
    (times (K,), positions (K, 3))} with strictly increasing times > 0."""

    def __init__(self, patch, pins, start_g, velocity=None, keyframes=None, M=None, N=None):
        self.mask_g = pins.ghost_mask
        self.owned = patch.owned
        self.start_g = np.array(start_g, float)
        self.velocity = np.zeros(3) if velocity is None else np.asarray(velocity, float)
        gm = patch.global_m() % M if M else patch.global_m()
        gn = patch.global_n() % N if N else patch.global_n()
        self.paths = []                  # (ghosted (row, col) indices of the node, times, positions)
        for (i, j), (times, pos) in (keyframes or {}).items():
            rows, cols = np.nonzero((gn[:, None] == j) & (gm[None, :] == i))
            if rows.size:
                self.paths.append((rows, cols, np.asarray(times, float), np.asarray(pos, float)))

    def ghosted(self, t):
        """The pinned nodes' positions at time t on the ghosted patch (the other
        nodes keep their start positions, which nothing reads)."""
        X = self.start_g + t * self.velocity
        for rows, cols, times, pos in self.paths:
            start = self.start_g[rows[0], cols[0]]
            T = np.concatenate([[0.0], times])
            P = np.vstack([start, pos])
            x = np.array([np.interp(t, T, P[:, c]) for c in range(3)])
            X[rows, cols] = x
        return X

    def owned_targets(self, t):
        return self.ghosted(t)[self.owned].reshape(-1, 3)

    def velocities(self, t):
        """d/dt of ghosted(t) on the ghosted patch: `velocity`, and on a keyframed
        node the slope of its segment at t (the one that starts at t at a keyframe;
        0 after the last)."""
        Vg = np.broadcast_to(self.velocity, self.start_g.shape).copy()
        for rows, cols, times, pos in self.paths:
            start = self.start_g[rows[0], cols[0]]
            T = np.concatenate([[0.0], times])
            P = np.vstack([start, pos])
            k = int(np.searchsorted(T, t, side="right")) - 1
            Vg[rows, cols] = (P[k + 1] - P[k]) / (T[k + 1] - T[k]) if 0 <= k < len(T) - 1 else 0.0
        return Vg


def read_keyframes(path, M, N, pinned):
    """{(i, j): (times, positions)} from a CSV file with columns t,i,j,x,y,z (a
    header line is allowed; negative i, j count from the end of the M x N grid).
    InputError naming -pin_keyframes for a missing or unreadable file, a bad row,
    times that do not increase for a node, a time <= 0, or a node not pinned."""
    import os
    from ..errors import InputError
    accepted = "a CSV file of rows t,i,j,x,y,z with increasing t > 0 per pinned node (i, j)"
    if not os.path.isfile(path) or not os.access(path, os.R_OK):
        raise InputError(f"-pin_keyframes: '{path}' is not a readable file; accepted: {accepted}")
    rows = []
    with open(path) as f:
        for k, line in enumerate(f, 1):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = [p.strip() for p in line.split(",")]
            try:
                t, i, j, x, y, z = float(parts[0]), int(parts[1]), int(parts[2]), *map(float, parts[3:6])
                if len(parts) != 6 or not all(np.isfinite([t, x, y, z])):
                    raise ValueError
            except (ValueError, IndexError):
                if not rows and k == 1 and parts and parts[0].lower() == "t":
                    continue                                  # the header
                raise InputError(f"-pin_keyframes: '{path}' line {k} '{line}' is not t,i,j,x,y,z; "
                                 f"accepted: {accepted}") from None
            if not (-M <= i < M and -N <= j < N):
                raise InputError(f"-pin_keyframes: '{path}' line {k}: node ({i},{j}) is outside the {M} x {N} "
                                 f"grid; accepted: {accepted}")
            rows.append((t, (i % M, j % N), (x, y, z), k))
    if not rows:
        raise InputError(f"-pin_keyframes: '{path}' has no keyframes; accepted: {accepted}")
    out = {}
    for t, node, pos, k in rows:
        if node not in pinned:
            raise InputError(f"-pin_keyframes: '{path}' line {k}: node {node} is not pinned (-pin); "
                             f"accepted: {accepted}")
        times, ps = out.setdefault(node, ([], []))
        if t <= 0.0 or (times and t <= times[-1]):
            raise InputError(f"-pin_keyframes: '{path}' line {k}: time {t:g} for node {node} does not "
                             f"increase (or is <= 0); accepted: {accepted}")
        times.append(t)
        ps.append(pos)
    return {n: (np.array(ts), np.array(ps)) for n, (ts, ps) in out.items()}
