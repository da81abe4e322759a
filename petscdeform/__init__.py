"""petscdeform: physically based deformation of non-rigid surfaces on PETSc.

Terzopoulos et al. (1987) "Elastically deformable models", as extended by
Horta & Wu (fixed points, seams, collisions).  The exact discrete model is
docs/model.md; the options and the results file are docs/interface.md.

`petscdeform.load(F.h5)` reads a results file back (io/results.py).
"""
__version__ = "0.1.0"


def load(path, frames=None):
    """The frames, times and fields of a results file (petscdeform.io.results.load)."""
    from .io.results import load as _load
    return _load(path, frames)
