"""The errors petscdeform raises, in one place (imported by every layer, importing none).

InputError and its kinds end a run before it starts: exit 2, one line naming the
option, the value and what is accepted.  SolveFailure is one step's failed solve;
RunFailed ends a run that started (exit 3) and carries its statistics.
"""


class InputError(Exception):
    """Bad input: the message names the option, the value and what is accepted."""


class GridError(InputError):
    """A grid that cannot be decomposed over the ranks."""


class OptionsFileError(InputError):
    """An -options_file that cannot be read, or that includes itself."""


class OutputError(InputError):
    """An output or restart file that cannot be written or read."""


class SolveFailure(Exception):
    """A linear (or nonlinear) solve failed; the message names the reason, and
    linear_its / newton_its count the iterations spent on the failed step."""

    def __init__(self, message, linear_its=0, newton_its=0):
        super().__init__(message)
        self.linear_its = linear_its
        self.newton_its = newton_its


class ToleranceFailure(SolveFailure):
    """An error-controlled step that cannot meet its tolerance above the smallest
    step allowed (-ts_adapt_dt_min): the run stops, it is not retried."""


# what the PETSc error codes a solver's set-up or solve raises mean to a user (petscerror.h)
PETSC_ERRORS = {
    55: "out of memory",
    56: "an operation the chosen solver does not support",
    71: "a zero pivot in a factorisation",
    73: "an object in the wrong state",
    76: "a failure in a library PETSc calls (the solver package)",
    86: "an unknown solver type",
    92: "no solver package for this factorisation of this matrix type (on more than one rank "
        "-pc_type ilu or icc has none: -pc_type bjacobi, whose blocks use ILU, or -pc_type asm)",
}

# errors no shift of the matrix or smaller step changes: retrying is pointless
PETSC_FATAL = (55, 56, 86, 92)


def petsc_error(exc):
    """'PETSc error N (what it means)' for a PETSc.Error."""
    code = getattr(exc, "ierr", None)
    what = PETSC_ERRORS.get(code)
    return f"PETSc error {code}" + (f" ({what})" if what else "")


class RunFailed(Exception):
    """A started run failed; `stats` (RunStats) says where and why."""

    def __init__(self, message, stats=None):
        super().__init__(message)
        self.stats = stats
