"""The time loop's collective paths on every rank (run under mpiexec -n 2):
-adapt's stretch-change reduction and a rejected step retried at dt/2."""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))
from petscdeform import _petsc  # noqa: E402
from petscdeform.app import run_case  # noqa: E402
from conftest import shared_tmpdir  # noqa: E402  (tests/conftest.py)

PETSc = _petsc.init([sys.argv[0]])
OPTS = os.path.join(os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))), "options")


def _out(name):
    d = shared_tmpdir("loop_")
    return os.path.join(d, name)


def test_adapt_recovers_on_every_rank():
    """The h = 1/20 Figure 1 sheet blows up at fixed dt; with -adapt every rank
    takes the same reductions and the run completes (a pickled allreduce of
    numpy arrays once raised on one rank and hung the other)."""
    tokens = ["-options_file", os.path.join(OPTS, "fig1_two_pins.opts"), "-sheet_size", "1,1", "-steps", "20",
              "-quiet", "-adapt"]
    stats = run_case(PETSc, tokens, output=_out("adapt.h5"))
    assert stats.status == "ok", stats.status
    assert stats.reductions > 0 and stats.steps > 20
    fixed = run_case(PETSc, tokens[:-1], output=_out("fixed.h5"))
    assert fixed.failure is not None and fixed.failure.kind == "failure"
