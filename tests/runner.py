"""How the tests start the real program (no pytest, no PETSc here, so that
tests/make_references.py can use it as a plain script).

    run_program(args, nranks=1, cwd=None, quiet=True, timeout=300, max_data=None)
        runs [mpiexec -n k] python -m petscdeform ARGS [-quiet] in a session of
        its own and returns the subprocess.CompletedProcess (text stdout/stderr).
        A run still going after `timeout` s is killed as a whole (mpiexec and
        every rank: kill_session) and subprocess.TimeoutExpired is raised.
        max_data (bytes) caps each process's data size (RLIMIT_DATA), so that
        an input that makes the program allocate without bound fails inside
        the child instead of exhausting the machine.
    session_groups(sid), kill_session(pid)
        the process groups of a run's session (Open MPI's launcher puts each
        rank in a group of its own inside the launcher's session), and
        SIGTERM then SIGKILL to all of them.
"""
import os
import shutil
import signal
import subprocess
import sys
import time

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


def session_groups(sid):
    """Process groups of every live (not zombie) process in session `sid`."""
    groups = set()
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        state, pgrp, session = fields[0], int(fields[2]), int(fields[3])
        if session == sid and state != "Z":
            groups.add(pgrp)
    return groups


def kill_session(pid, signals=(signal.SIGTERM, signal.SIGKILL), grace=5.0):
    """Send each signal to every process group of the session led by `pid`
    (SIGTERM first lets mpiexec take its ranks down), until none is left."""
    for sig in signals:
        groups = session_groups(pid) | {pid}
        for g in groups:
            try:
                os.killpg(g, sig)
            except (ProcessLookupError, PermissionError):
                pass
        deadline = time.monotonic() + grace
        while time.monotonic() < deadline:
            if not session_groups(pid):
                return
            time.sleep(0.05)


def _limit_data(max_data):
    def apply():
        import resource
        _, hard = resource.getrlimit(resource.RLIMIT_DATA)
        cap = max_data if hard == resource.RLIM_INFINITY else min(max_data, hard)
        resource.setrlimit(resource.RLIMIT_DATA, (cap, hard))
    return apply


def run_program(args, nranks=1, cwd=None, quiet=True, timeout=300, max_data=None):
    proc = subprocess.Popen(command(args, nranks, quiet), cwd=cwd, env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True,
                            preexec_fn=_limit_data(max_data) if max_data else None)
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_session(proc.pid)
        out, err = proc.communicate()
        raise subprocess.TimeoutExpired(proc.args, timeout, output=out, stderr=err) from None
    return subprocess.CompletedProcess(proc.args, proc.returncode, out, err)
