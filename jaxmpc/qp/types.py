"""The QP solver's data: the set-up shared by many solves, the solution, and the dual
active-set phase's working set."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp


class QPSetup(NamedTuple):
    """What depends only on (H, A) and the row types: scaled data, step sizes, factor.

    H and A are the scaled matrices c·D H D and E A D; ``D`` (n,) and ``E`` (m,) the
    Ruiz scalings, ``cost_scale`` c; ``rho`` (m,) and ``sigma`` the ADMM step sizes;
    ``K_inv`` the inverse of H + σI + Aᵀ diag(ρ) A. For the dual active-set phase:
    ``H_inv`` = H⁻¹ (zero when H is not positive definite, which skips the phase),
    ``AH`` = A H⁻¹ and ``row_norm`` the rows' H⁻¹ norms ‖a_i‖_{H⁻¹}.
    """

    H: jax.Array
    A: jax.Array
    D: jax.Array
    E: jax.Array
    cost_scale: jax.Array
    rho: jax.Array
    sigma: jax.Array
    K_inv: jax.Array
    H_inv: jax.Array
    AH: jax.Array
    row_norm: jax.Array


class QPSolution(NamedTuple):
    """x, the constraint duals y (y < 0 at an active lower bound, > 0 at an upper), the
    constraint values z = A x projected on the bounds, ``status`` (a
    :class:`~jaxmpc.Status`), iterations (the dual active-set steps, plus the
    interior-point steps and ADMM iterations where those phases ran; ADMM iterations
    for ``method="admm"``), and ∞-norm primal/dual residuals."""

    x: jax.Array
    y: jax.Array
    z: jax.Array
    status: jax.Array
    iterations: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array



class QPOptions(NamedTuple):
    """A solve's options with the defaults of its dtype filled in (``method`` resolved,
    never "auto"): hashable, so the compiled entry points take it as one static
    argument. Built by :func:`jaxmpc.qp.api.qp_options`."""

    method: str
    max_iter: int
    check_every: int
    eps_abs: float
    eps_rel: float
    eps_infeasible: float
    adaptive_rho: bool
    polish: bool


class QPWorkingSet(NamedTuple):
    """The dual active-set phase's working set at a solution, to start the next solve of
    the same set-up from (:func:`qp_solve_working`): the row in each of the n slots,
    its side (+1 upper bound, −1 lower, 0 an empty slot) and G⁻¹ = (N H⁻¹ Nᵀ)⁻¹ of the
    working rows N of the scaled problem (the identity on empty slots). Empty (every
    side 0, when G⁻¹ is not read) when the dual phase did not solve the QP."""

    row: jax.Array
    side: jax.Array
    G_inv: jax.Array


def empty_working_set(n, dtype) -> QPWorkingSet:
    return QPWorkingSet(jnp.zeros(n, jnp.int32), jnp.zeros(n, dtype), jnp.eye(n, dtype=dtype))

