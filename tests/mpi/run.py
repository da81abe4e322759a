"""Run the in-process MPI tests on every rank: `mpiexec -n 2 python tests/mpi/run.py`.

Each rank runs the same pytest session (the tests are collective); only rank 0
prints.  The exit status is the worst over the ranks.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from petscdeform import _petsc  # noqa: E402

PETSc = _petsc.init([sys.argv[0]])
from mpi4py import MPI  # noqa: E402
import pytest  # noqa: E402

rank = MPI.COMM_WORLD.Get_rank()
if rank != 0:
    sys.stdout = open(os.devnull, "w")
code = pytest.main(["-p", "no:cacheprovider", "--color=no", os.path.dirname(os.path.abspath(__file__))] + sys.argv[1:])
code = MPI.COMM_WORLD.allreduce(int(code), op=MPI.MAX)
sys.exit(code)
