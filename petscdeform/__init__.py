"""petscdeform: physically based deformation of non-rigid surfaces on PETSc.

Terzopoulos et al. (1987) "Elastically deformable models", as extended by
Horta & Wu (fixed points, seams, collisions).  See MODEL.md for the exact model.
"""
__version__ = "0.1.0"
