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
