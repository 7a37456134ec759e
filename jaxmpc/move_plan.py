"""The move plan that both MPC families share (§4.2, eqs. 182–194).

The controller's state between samples, what a sample reports, and the QP solve of a step
warm-started from the previous working set, with its fallback move.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._linalg import mv
from .qp import QPSetup, QPWorkingSet, qp_solve_working
from .status import Status

__all__ = ["MPCInfo", "MPCState", "solve_move_plan"]


class MPCState(NamedTuple):
    """The conventional MPC's state between samples.

    x̂(k|k−1), e_f(k−1), u(k−1), and the previous QP's move plan, duals and working set
    (:class:`~jaxmpc.QPWorkingSet`), which warm-start the next; ``planned``: whether a
    QP has solved yet (the plan is then one it made).

    Attributes
    ----------
    x_hat : array
        x̂(k|k−1).
    e_f : (r,) array
        e_f(k−1).
    u_prev : (m,) array
        u(k−1).
    plan, duals : array
        The previous QP's solution and duals.
    working : QPWorkingSet
        The previous QP's working set.
    planned : bool array
        Whether a QP has solved yet.
    """

    x_hat: jax.Array
    e_f: jax.Array
    u_prev: jax.Array
    plan: jax.Array
    duals: jax.Array
    working: QPWorkingSet
    planned: jax.Array


class MPCInfo(NamedTuple):
    """What one sample of conventional MPC reports besides its move.

    Innovation, QP status and iterations, whether the fallback was applied, the
    output-constraint slack ε (0 with hard outputs), and whether the fallback had no plan
    of a solved QP and applied the clipped unconstrained move (``unplanned``).

    Attributes
    ----------
    e : (r,) array
        The innovation e(k).
    qp_status, qp_iterations : int array
        The QP's status and iterations.
    fallback : bool array
        Whether the fallback move was applied.
    slack : array
        The output-constraint slack ε.
    unplanned : bool array
        Whether the fallback applied the clipped unconstrained move.
    """

    e: jax.Array
    qp_status: jax.Array
    qp_iterations: jax.Array
    fallback: jax.Array
    slack: jax.Array
    unplanned: jax.Array


def solve_move_plan(params, state: MPCState, e, F, lower, upper, qp_method="auto"):
    """Solve an MPC step's QP from the previous working set, with the fallback of :func:`mpc_step`.

    The solve is warm-started from the previous plan shifted by one move. It returns (u,
    the state with the new plan, duals and working set, :class:`MPCInfo`). ``qp_method`` is
    :func:`~jaxmpc.qp_solve`'s ``method``.

    ``params`` needs ``qp``, ``prediction``, ``u_bounds``, ``du_bounds`` and ``Gamma``; a
    soft QP has one slack after the moves. The fallback move is the first of the shifted
    plan when a QP has solved before, else the first move of the unconstrained optimum
    −H⁻¹F (eq. 185, corrected); either is clipped to the Δu bounds from u(k−1), then to
    the u bounds.

    Parameters
    ----------
    params : MPCParams or StateSpaceMPCParams
        The design.
    state : MPCState
        The controller's state.
    e : (r,) array
        The innovation e(k).
    F, lower, upper : array
        The step's QP vectors.
    qp_method : str
        :func:`~jaxmpc.qp_solve`'s ``method``.

    Returns
    -------
    u : (m,) array
        The input u(k).
    state : MPCState
        The state with the new plan.
    info : MPCInfo
        What the solve reports.
    """
    m, n_u = params.Gamma.shape[1], params.prediction.S_u.shape[1]
    moves = state.plan[:n_u]
    shifted = jnp.concatenate([moves[m:], moves[-m:], state.plan[n_u:]])
    sol, working = qp_solve_working(params.qp, F, lower, upper, state.working, x0=shifted, y0=state.duals,
                                    method=qp_method)
    ok = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
    plan = jnp.where(ok, sol.x, shifted)
    (u_low, u_high), (du_low, du_high) = params.u_bounds, params.du_bounds
    fallback = jnp.where(state.planned, shifted[:m], _unconstrained_first_move(params.qp, F, m))
    fallback = jnp.clip(fallback, state.u_prev + du_low[:m], state.u_prev + du_high[:m])
    u = jnp.where(ok, plan[:m], jnp.clip(fallback, u_low[:m], u_high[:m]))
    duals = jnp.where(ok, sol.y, jnp.zeros_like(sol.y))
    slack = plan[n_u] if plan.shape[0] > n_u else jnp.zeros((), plan.dtype)
    info = MPCInfo(e, sol.status, sol.iterations, ~ok, slack, ~ok & ~state.planned)
    return u, state._replace(plan=plan, duals=duals, working=working, planned=state.planned | ok), info


def _unconstrained_first_move(setup: QPSetup, F, m: int):
    """Return the first move of the QP's unconstrained minimiser −H⁻¹F.

    The first move of the QP's unconstrained minimiser −H⁻¹F, from the set-up's scaled
    inverse (x = D x̃, x̃ = −H̃⁻¹ c D F; zero where H is not positive definite). The slack
    of a soft QP does not couple to the moves in H, so the moves are those of −H_uu⁻¹F_u.
    """
    return -setup.D[:m] * mv(setup.H_inv[:m], setup.cost_scale * setup.D * F)
