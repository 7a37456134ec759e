"""Dense convex QP:  min ½ xᵀH x + fᵀx  subject to  lower ≤ A x ≤ upper.

:func:`qp_setup` scales and factors (H, A) once (OSQP §5.1); :func:`qp_solve` and
:func:`qp_solve_working` then solve for new (f, lower, upper), a closed loop's QPs
sharing one set-up; :func:`solve_qp` is the one-shot form and :func:`solve_box_qp` the
fast path for bounds on x alone. ``method`` picks the phases: the dual active-set
method (``"dual"``), that method then an interior point and ADMM behind it (``"ipm"``),
ADMM alone (``"admm"``), or ``"auto"`` (the default), "dual" where H is known to be
positive definite before tracing. Under ``vmap`` a phase runs only on the members that
still need it, and a member's result equals its solo solve. Gradients are implicit, on
the active set at the solution. ``docs/qp.md`` describes the methods; the modules
follow the data flow: :mod:`.types`, :mod:`.scaling`, :mod:`.kkt`, :mod:`.dual`,
:mod:`.ipm`, :mod:`.admm`, :mod:`.pipeline`, :mod:`.box`, :mod:`.adjoint`, :mod:`.api`.
"""

from .api import definite_setup, qp_setup, qp_solve, qp_solve_working, qp_working_set, solve_box_qp, solve_qp
from .types import QPSetup, QPSolution, QPWorkingSet

__all__ = ["QPSetup", "QPSolution", "QPWorkingSet", "definite_setup", "qp_setup", "qp_solve", "qp_solve_working",
           "qp_working_set", "solve_box_qp", "solve_qp"]
