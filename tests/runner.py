"""How the tests start the real program (no pytest, no PETSc here, so that
tests/make_references.py can use it as a plain script).

    run_program(args, nranks=1, cwd=None, quiet=True)
        runs [mpiexec -n k] python -m petscdeform ARGS [-quiet] and returns the
        subprocess.CompletedProcess (text stdout/stderr).
"""
import os
import shutil
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
OPTIONS_DIR = os.path.join(ROOT, "options")
DATA_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data")

# a direct parallel solver: the same answer to roundoff on any number of ranks
DIRECT = ["-ksp_type", "preonly", "-pc_type", "lu", "-pc_factor_mat_solver_type", "mumps"]

# Open MPI as root and on 2 cores (the Makefile exports the same)
MPI_ENV = {"OMPI_ALLOW_RUN_AS_ROOT": "1", "OMPI_ALLOW_RUN_AS_ROOT_CONFIRM": "1",
           "OMPI_MCA_rmaps_base_oversubscribe": "1"}


def child_env():
    """The environment for a child run: ours, minus anything that ties it to this
    process's own MPI job (a singleton or an mpiexec'd rank) or that would add
    options behind the test's back (PETSC_OPTIONS), plus what the children need
    (PYTHONPATH to this tree, Open MPI as root, oversubscription)."""
    env = {k: v for k, v in os.environ.items()
           if not k.startswith(("OMPI_", "PMIX_", "PRTE_", "ORTE_", "OPAL_", "HYDRA_", "PMI_"))
           and k != "PETSC_OPTIONS"}
    env.update(MPI_ENV)
    env["PYTHONPATH"] = ROOT + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    return env


def command(args, nranks=1, quiet=True):
    cmd = [sys.executable, "-m", "petscdeform"] + [str(a) for a in args]
    if quiet:
        cmd.append("-quiet")
    if nranks != 1:
        mpiexec = shutil.which("mpiexec")
        if not mpiexec:
            raise RuntimeError("mpiexec not found (install openmpi-bin: make setup)")
        cmd = [mpiexec, "-n", str(nranks)] + cmd
    return cmd


def run_program(args, nranks=1, cwd=None, quiet=True, timeout=300):
    return subprocess.run(command(args, nranks, quiet), cwd=cwd, env=child_env(),
                          stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                          timeout=timeout)
