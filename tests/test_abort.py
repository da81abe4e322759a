"""An unexpected exception on one rank ends the whole job instead of hanging it:
app.abort_on_uncaught (installed by `python -m petscdeform` on more than one rank)
prints it and calls MPI_Abort.  Without the hook, the other rank waits in its
collective for ever and the failing rank's MPI_Finalize waits for it (measured: the
probe below is still running after 20 s without the hook, and ends in under a second
with it)."""
import shutil
import subprocess
import sys

import pytest

from runner import child_env, kill_session

PROBE = '''
import sys
from petscdeform import _petsc
PETSc = _petsc.init([sys.argv[0]])
from petscdeform.app import abort_on_uncaught
if sys.argv[1] == "hook":
    abort_on_uncaught(PETSc)
comm = PETSc.COMM_WORLD.tompi4py()
if comm.Get_rank() == 1:
    raise RuntimeError("injected on rank 1")
comm.Barrier()
'''


def _run(tmp_path, mode, timeout):
    script = tmp_path / "probe.py"
    script.write_text(PROBE)
    mpiexec = shutil.which("mpiexec")
    if not mpiexec:
        pytest.fail("mpiexec not found (install openmpi-bin: make setup)")
    proc = subprocess.Popen([mpiexec, "-n", "2", sys.executable, str(script), mode], env=child_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        out, err = proc.communicate(timeout=timeout)
        return proc.returncode, err
    except subprocess.TimeoutExpired:
        kill_session(proc.pid)
        proc.communicate()
        return None, ""


def test_an_exception_on_one_rank_aborts_the_job(tmp_path):
    code, err = _run(tmp_path, "hook", timeout=120)
    assert code is not None, "the 2-rank job hung after an exception on rank 1"
    assert code != 0
    assert "injected on rank 1" in err and "aborting every rank" in err


def test_without_the_hook_the_job_hangs(tmp_path):
    """The control: the same probe without the hook does not end (so the test above
    can fail)."""
    code, _ = _run(tmp_path, "none", timeout=15)
    assert code is None
