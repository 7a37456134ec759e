"""The integer status codes carried by every solution pytree (0 means success).

Each code has a message that says what it means for the result.
"""

from __future__ import annotations

import enum

__all__ = ["Status", "status_name"]


class Status(enum.IntEnum):
    """Status codes of the solvers and designs; ``Status(code).message`` says what one means for the result."""

    SOLVED = 0
    SOLVED_INACCURATE = 1
    MAX_ITERATIONS = 2
    PRIMAL_INFEASIBLE = 3
    DUAL_INFEASIBLE = 4
    NON_FINITE = 5
    NOT_STABILIZABLE = 6
    SINGULAR = 7

    @property
    def message(self) -> str:
        """What the status means for the result."""
        return _MESSAGES[self]


_MESSAGES = {
    Status.SOLVED: "solved to the tolerances",
    Status.SOLVED_INACCURATE: "solved, but only to within ten times the tolerances (or a DARE residual above √eps)",
    Status.MAX_ITERATIONS: "stopped at the iteration cap without a solution or a certificate; the result is not "
                           "valid",
    Status.PRIMAL_INFEASIBLE: "no point meets the constraints (an infeasibility certificate was found)",
    Status.DUAL_INFEASIBLE: "the objective is unbounded below on the constraints (a certificate was found)",
    Status.NON_FINITE: "the input had NaN or inf entries; the result is zeros",
    Status.NOT_STABILIZABLE: "no stabilising solution exists (a mode that no input or measurement reaches, or one "
                             "on the unit circle)",
    Status.SINGULAR: "a matrix the method must invert is singular (e.g. R + BᵀXB, or a target system)",
}


def status_name(code) -> str:
    """Name of a status code, e.g. ``status_name(0) == "SOLVED"``.

    Parameters
    ----------
    code : int or array
        A status code.

    Returns
    -------
    str
        Its name.
    """
    return Status(int(code)).name
