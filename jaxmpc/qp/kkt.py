"""What the QP methods share.

OSQP's residuals and infeasibility certificates (§3.3, §3.4), the equality-constrained QP on
an active set and the active-set polish, and the unscaled solution.
"""

from __future__ import annotations

import jax.numpy as jnp
from jax import lax

from ..status import Status
from .._linalg import inf_norm, masked, mv, spd_inverse
from .scaling import weighted_gram
from .types import QPSetup, QPSolution

POLISH_ROUNDS = 2
UNDECIDED = -1  # a method's loop status while it goes on; finish() decides it
EQ_QP_ITERS = 10


def residuals(s: QPSetup, f, x, z, y):
    """Unscaled ∞-norm residuals and their tolerance scales (OSQP §3.4): (r_prim, r_dual, prim_scale, dual_scale)."""
    Ax, E_inv = mv(s.A, x), 1.0 / s.E
    r_prim = inf_norm(E_inv * (Ax - z))
    prim_scale = jnp.maximum(inf_norm(E_inv * Ax), inf_norm(E_inv * z))
    r_dual, dual_scale = dual_residual(s, f, x, y)
    return r_prim, r_dual, prim_scale, dual_scale


def dual_residual(s: QPSetup, f, x, y):
    """Return the unscaled ‖H x + f + Aᵀy‖∞ and its tolerance scale, the largest of ‖H x‖∞, ‖Aᵀy‖∞ and ‖f‖∞ (OSQP §3.4).

    The four norms are one reduction, cheaper under ``vmap`` than four.
    """
    Hx, ATy, D_inv = mv(s.H, x), mv(s.A.T, y), 1.0 / s.D
    norms = jnp.max(jnp.abs(D_inv * jnp.stack([Hx + f + ATy, Hx, ATy, f])), axis=-1) / s.cost_scale
    return norms[0], jnp.max(norms[1:])


def primal_infeasible(s, lower, upper, dy, eps):
    """δy certifies infeasibility: Aᵀδy ≈ 0 and uᵀδy₊ + lᵀδy₋ < 0 (OSQP §3.3)."""
    dy_unscaled = s.E * dy
    norm = inf_norm(dy_unscaled)
    support = jnp.sum(jnp.where(dy > 0, upper * dy, 0.0) + jnp.where(dy < 0, lower * dy, 0.0))
    support = jnp.where(jnp.isfinite(support), support, jnp.inf)
    return (norm > 0) & (inf_norm((s.A.T @ dy) / s.D) <= eps * norm) & (support <= -eps * norm)


def dual_infeasible(s, f, lower, upper, dx, eps):
    """δx certifies unboundedness: Hδx ≈ 0, fᵀδx < 0 and Aδx within the recession cone."""
    norm = inf_norm(s.D * dx)
    Adx = s.A @ dx / s.E
    in_cone = jnp.all(jnp.where(jnp.isinf(upper), True, Adx <= eps * norm)
                      & jnp.where(jnp.isinf(lower), True, Adx >= -eps * norm))
    return ((norm > 0) & (inf_norm((s.H @ dx) / s.D) <= s.cost_scale * eps * norm)
            & (f @ dx < -s.cost_scale * eps * norm) & in_cone)


def equality_qp(H, g, A, b, active, x0, y0=None, iters=EQ_QP_ITERS):
    """Min ½xᵀHx + gᵀx s.t.

    A_i x = b_i on ``active`` rows, by the proximal method of multipliers in correction
    form: with K = H + δI + Aᵀ M A/δ (M the active mask),

        x ← x − K⁻¹ (H x + g + Aᵀ (y + M (A x − b)/δ)),   y ← y + M (A x − b)/δ.

    The correction form keeps an explicit, inexact K⁻¹ harmless (it only scales the
    step), so each step is two mat-vecs. δ = 10·√eps balances the conditioning of K
    against the contraction per step. Returns (x, y), y zero on inactive rows; for an
    inconsistent active set the multipliers grow and the caller's residual test fails.
    The multipliers start from ``y0``: with dependent active rows (more than the
    variables, as when predicted outputs ride a bound) they are not unique, and the
    iteration stays near the start, so a start of the right signs keeps them so.
    """
    n = H.shape[0]
    delta = 10.0 * jnp.sqrt(jnp.finfo(H.dtype).eps)
    mask = active.astype(H.dtype)
    K_inv = spd_inverse(H + delta * jnp.eye(n, dtype=H.dtype) + weighted_gram(A, mask / delta))

    def body(_, carry):
        x, y = carry
        x = x - K_inv @ (H @ x + g + A.T @ (y + mask * (A @ x - b) / delta))
        return x, y + mask * (A @ x - b) / delta

    y0 = jnp.zeros_like(b) if y0 is None else jnp.where(active, y0, 0.0)
    return lax.fori_loop(0, iters, body, (x0, y0))


def _active_sets(Ax, y, lower, upper):
    """Guessed active rows: lower if A x − l < −y, upper if u − A x < y, equalities always.

    Applied to an ADMM point this is OSQP's polish guess; applied to an equality-QP
    solution it is the primal-dual active-set update (violated rows enter, rows with
    a multiplier of the wrong sign leave).
    """
    equality = lower == upper
    return equality | (Ax - lower < -y), ~equality & (upper - Ax < y)


def polish_active_set(s, f, lower, upper, x, z, y, rounds, iters=EQ_QP_ITERS):
    """Solve the equality QP on the guessed active set (``iters`` steps), re-guess and repeat ``rounds`` times.

    Returns (x, z, y) with y projected on its sign cone.
    """
    def round_(_, carry):
        x, y, _, (lower_active, upper_active) = carry
        b = jnp.where(lower_active, lower, jnp.where(upper_active, upper, 0.0))
        x, y = equality_qp(s.H, f, s.A, b, lower_active | upper_active, x, y, iters)
        return x, y, (lower_active, upper_active), _active_sets(s.A @ x, y, lower, upper)

    guess = _active_sets(z, y, lower, upper)
    x, y, (lower_used, upper_used), _ = lax.fori_loop(0, rounds, round_, (x, y, guess, guess))
    Ax = s.A @ x
    equality = lower == upper
    y = jnp.where(equality, y, jnp.where(lower_used, jnp.minimum(y, 0.0),
                                         jnp.where(upper_used, jnp.maximum(y, 0.0), 0.0)))
    # z holds the bound on the rows the multipliers were computed for, so the primal
    # residual ‖Ax − z‖ also measures complementarity there (a row left off its bound
    # with a multiplier fails the caller's test instead of passing as optimal).
    z = jnp.where(lower_used, lower, jnp.where(upper_used, upper, jnp.clip(Ax, lower, upper)))
    return x, z, y



def accept_polish(s, f, lower, upper, x, z, y, eps_abs, eps_rel, iters=EQ_QP_ITERS, allowed=True):
    """Accept the polished point where it is finite and meets the tolerances.

    (x, z, y) polished (:func:`polish_active_set`, ``POLISH_ROUNDS`` rounds of
    ``iters`` steps) where the polished point is finite and meets the tolerances (and
    ``allowed``), else as given; and whether the polish was kept.
    """
    xp, zp, yp = polish_active_set(s, f, lower, upper, x, z, y, POLISH_ROUNDS, iters)
    r_prim, r_dual, p_scale, d_scale = residuals(s, f, xp, zp, yp)
    kept = (allowed & jnp.all(jnp.isfinite(xp)) & jnp.all(jnp.isfinite(yp))
            & (r_prim <= eps_abs + eps_rel * p_scale) & (r_dual <= eps_abs + eps_rel * d_scale))
    x, z, y = (jnp.where(kept, new, old) for new, old in ((xp, x), (zp, z), (yp, y)))
    return x, z, y, kept


def finish(s: QPSetup, fs, x, z, y, status, iterations, eps_abs, eps_rel) -> QPSolution:
    """Unscale (x, y, z) and settle an undecided status.

    An UNDECIDED status becomes SOLVED_INACCURATE when the
    residuals are within ten times the tolerances, else MAX_ITERATIONS.
    """
    r_prim, r_dual, p_scale, d_scale = residuals(s, fs, x, z, y)
    near = (r_prim <= 10 * (eps_abs + eps_rel * p_scale)) & (r_dual <= 10 * (eps_abs + eps_rel * d_scale))
    status = jnp.where(status >= 0, status, jnp.where(near, Status.SOLVED_INACCURATE, Status.MAX_ITERATIONS))
    return solution(s, x, z, y, status, iterations, r_prim, r_dual)


def solution(s: QPSetup, x, z, y, status, iterations, r_prim, r_dual) -> QPSolution:
    """Return the unscaled solution; zeros where the status is NON_FINITE."""
    ok = status != Status.NON_FINITE
    x_out, y_out, z_out = masked(ok, (s.D * x, s.E * y / s.cost_scale, z / s.E))
    return QPSolution(x_out, y_out, jnp.where(jnp.isfinite(z_out), z_out, 0.0),
                      status.astype(jnp.int32), iterations, r_prim, r_dual)

