"""petscdeform: install with `make setup` (or `pip install -e .` inside the project's venv).

petsc4py, mpi4py, h5py, numpy, scipy, matplotlib and meshio come from Debian's
packages (see the Makefile); they are deliberately not install_requires, so pip
never tries to build PETSc, MPI or HDF5 bindings from source.
"""
import re

from setuptools import find_packages, setup

version = re.search(r'__version__ = "([^"]+)"', open("petscdeform/__init__.py").read()).group(1)

setup(
    name="petscdeform",
    version=version,
    description="Physically based deformation of non-rigid surfaces (Terzopoulos 1987, Horta & Wu) on PETSc",
    packages=find_packages(include=["petscdeform", "petscdeform.*"]),
    python_requires=">=3.9",
    install_requires=[],
    entry_points={"console_scripts": ["petscdeform=petscdeform.app:main"]},
)
