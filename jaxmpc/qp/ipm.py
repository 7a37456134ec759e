"""Mehrotra's predictor–corrector interior point on the scaled QP (the second phase of ``method="ipm"``)."""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from ..status import Status
from .._linalg import jacobi_spd_inverse
from .kkt import UNDECIDED, accept_polish, dual_infeasible, finish, primal_infeasible, residuals
from .scaling import scaled_inputs, weighted_gram
from .types import QPSetup

WARM_EQ_QP_ITERS = 4  # equality-QP steps of the interior point's polish (ADMM's: EQ_QP_ITERS)
IPM_STALL = 4
IPM_STALL_MERIT = 1e4  # stalls count once the best merit is within a factor 1e4 of the tolerances
STALLED = -2  # loop status: no progress, leave with the best iterate


class _IPMState(NamedTuple):
    x: jax.Array
    s_u: jax.Array
    s_l: jax.Array
    lam_u: jax.Array
    lam_l: jax.Array
    nu: jax.Array
    dx: jax.Array
    dy: jax.Array


class _Direction(NamedTuple):
    """A step direction of :func:`ipm` (Δs, Δλ zero on rows without that bound)."""

    dx: jax.Array
    ds_u: jax.Array
    ds_l: jax.Array
    dlam_u: jax.Array
    dlam_l: jax.Array
    dnu: jax.Array


class _IPMLoop(NamedTuple):
    """:func:`ipm`'s loop state.

    Steps taken, the iterate, its status, the best iterate so far and its merit, and the
    steps since the best improved.
    """

    k: jax.Array
    state: _IPMState
    status: jax.Array
    best: _IPMState
    best_merit: jax.Array
    stall: jax.Array


def ipm(setup: QPSetup, f, lower, upper, x0, *, max_iter, eps_abs, eps_rel, eps_infeasible):
    """Mehrotra predictor–corrector interior point on the scaled QP (see the module docstring).

    Rows with a finite upper (lower) bound get a slack s_u (s_l) and a multiplier λ_u (λ_l)
    ≥ 0; equality rows a free multiplier ν through the regularised KKT row A_i Δx − δ Δν_i =
    −(A_i x − b_i). Each step solves one n×n system (H + δI + Aᵀ diag(w) A) Δx = rhs, w =
    λ_u/s_u + λ_l/s_l (+ 1/δ on equality rows), twice (predictor and corrector).
    """
    dtype = setup.H.dtype
    crossed = jnp.any(lower > upper)
    finite_in, (fs, ls, us, x, _) = scaled_inputs(setup, f, lower, upper, x0, jnp.zeros_like(lower),
                                                   jnp.all(jnp.isfinite(setup.H)) & jnp.all(jnp.isfinite(setup.A)))
    equality = ls == us
    on_u = jnp.isfinite(us) & ~equality
    on_l = jnp.isfinite(ls) & ~equality
    u_fin = jnp.where(on_u, us, 0.0)
    l_fin = jnp.where(on_l, ls, 0.0)
    b_eq = jnp.where(equality, ls, 0.0)
    n_ineq = jnp.maximum(jnp.sum(on_u) + jnp.sum(on_l), 1).astype(dtype)
    delta = jnp.sqrt(jnp.finfo(dtype).eps)
    eye = jnp.eye(setup.H.shape[0], dtype=dtype)

    Ax = setup.A @ x
    s_u = jnp.where(on_u, jnp.maximum(u_fin - Ax, 1.0), 1.0)
    s_l = jnp.where(on_l, jnp.maximum(Ax - l_fin, 1.0), 1.0)
    lam_u, lam_l = jnp.where(on_u, 1.0, 0.0), jnp.where(on_l, 1.0, 0.0)
    zero_y = jnp.zeros_like(ls)
    state = _IPMState(x, s_u, s_l, lam_u, lam_l, zero_y, jnp.zeros_like(x), zero_y)

    def multipliers(st):
        return st.lam_u - st.lam_l + st.nu

    def step_residuals(st):
        Ax = setup.A @ st.x
        r_d = setup.H @ st.x + fs + setup.A.T @ multipliers(st)
        r_u = jnp.where(on_u, Ax + st.s_u - u_fin, 0.0)
        r_l = jnp.where(on_l, -Ax + st.s_l + l_fin, 0.0)
        r_e = jnp.where(equality, Ax - b_eq, 0.0)
        return Ax, r_d, r_u, r_l, r_e

    def direction(st, K, K_inv, r_d, r_u, r_l, r_e, comp_u, comp_l):
        # comp = target complementarity minus current: σμ − s λ (− Δs_aff Δλ_aff).
        c_u = jnp.where(on_u, (comp_u + st.lam_u * r_u) / st.s_u, 0.0)
        c_l = jnp.where(on_l, (comp_l + st.lam_l * r_l) / st.s_l, 0.0)
        rhs = -r_d - setup.A.T @ (c_u - c_l + jnp.where(equality, r_e / delta, 0.0))
        dx = K_inv @ rhs
        dx = dx + K_inv @ (rhs - K @ dx)
        Adx = setup.A @ dx
        ds_u = jnp.where(on_u, -r_u - Adx, 0.0)
        ds_l = jnp.where(on_l, -r_l + Adx, 0.0)
        dlam_u = jnp.where(on_u, st.lam_u / st.s_u * Adx + c_u, 0.0)
        dlam_l = jnp.where(on_l, -st.lam_l / st.s_l * Adx + c_l, 0.0)
        dnu = jnp.where(equality, (Adx + r_e) / delta, 0.0)
        return _Direction(dx, ds_u, ds_l, dlam_u, dlam_l, dnu)

    def max_step(v, dv):
        ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))

    def step_length(st, step: _Direction):
        return jnp.minimum(jnp.minimum(max_step(st.s_u, step.ds_u), max_step(st.s_l, step.ds_l)),
                           jnp.minimum(max_step(st.lam_u, step.dlam_u), max_step(st.lam_l, step.dlam_l)))

    def check(st):
        """(status, merit): merit ≤ 1 means solved (the largest residual over its tolerance)."""
        y = multipliers(st)
        z = jnp.clip(setup.A @ st.x, ls, us)
        r_prim, r_dual, p_scale, d_scale = residuals(setup, fs, st.x, z, y)
        gap = (jnp.sum(st.s_u * st.lam_u) + jnp.sum(st.s_l * st.lam_l)) / setup.cost_scale
        objective = jnp.abs(0.5 * st.x @ (setup.H @ st.x) + fs @ st.x) / setup.cost_scale
        merit = jnp.maximum(jnp.maximum(r_prim / (eps_abs + eps_rel * p_scale),
                                        r_dual / (eps_abs + eps_rel * d_scale)),
                            gap / (eps_abs + eps_rel * jnp.maximum(objective, 1.0)))
        merit = jnp.where(jnp.isnan(merit), jnp.inf, merit)
        p_inf = primal_infeasible(setup, ls, us, st.dy, eps_infeasible)
        d_inf = dual_infeasible(setup, fs, ls, us, st.dx, eps_infeasible)
        status = jnp.select([merit <= 1.0, p_inf, d_inf], [Status.SOLVED, Status.PRIMAL_INFEASIBLE,
                            Status.DUAL_INFEASIBLE], UNDECIDED).astype(jnp.int32)
        return status, merit

    def body(loop: _IPMLoop) -> _IPMLoop:
        st, best, best_merit, stall = loop.state, loop.best, loop.best_merit, loop.stall
        _, r_d, r_u, r_l, r_e = step_residuals(st)
        w = (jnp.where(on_u, st.lam_u / st.s_u, 0.0) + jnp.where(on_l, st.lam_l / st.s_l, 0.0)
             + jnp.where(equality, 1.0 / delta, 0.0))
        K = setup.H + delta * eye + weighted_gram(setup.A, w)
        K_inv = jacobi_spd_inverse(K)
        mu = (jnp.sum(st.s_u * st.lam_u) + jnp.sum(st.s_l * st.lam_l)) / n_ineq
        aff = direction(st, K, K_inv, r_d, r_u, r_l, r_e, -st.s_u * st.lam_u, -st.s_l * st.lam_l)
        a = step_length(st, aff)
        mu_aff = (jnp.sum((st.s_u + a * aff.ds_u) * (st.lam_u + a * aff.dlam_u))
                  + jnp.sum((st.s_l + a * aff.ds_l) * (st.lam_l + a * aff.dlam_l))) / n_ineq
        sigma = jnp.clip(mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny), 0.0, 1.0) ** 3
        target = sigma * mu
        comp_u = jnp.where(on_u, target - st.s_u * st.lam_u - aff.ds_u * aff.dlam_u, 0.0)
        comp_l = jnp.where(on_l, target - st.s_l * st.lam_l - aff.ds_l * aff.dlam_l, 0.0)
        step = direction(st, K, K_inv, r_d, r_u, r_l, r_e, comp_u, comp_l)
        a = 0.99 * step_length(st, step)
        dx, ds_u, ds_l, dlam_u, dlam_l, dnu = (a * v for v in step)
        new = _IPMState(st.x + dx, jnp.where(on_u, st.s_u + ds_u, 1.0),
                        jnp.where(on_l, st.s_l + ds_l, 1.0), st.lam_u + dlam_u,
                        st.lam_l + dlam_l, st.nu + dnu, dx, dlam_u - dlam_l + dnu)
        status, merit = check(new)
        better = merit < best_merit
        best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), new, best)
        # Near the solution rounding ends progress (w = λ/s spans many decades): stop
        # after IPM_STALL steps there without a better iterate, or at a non-finite one.
        stall = jnp.where(better | (best_merit > IPM_STALL_MERIT), 0, stall + 1)
        ended = (stall >= IPM_STALL) | ~jnp.all(jnp.isfinite(new.x))
        status = jnp.where((status == UNDECIDED) & ended, STALLED, status)
        return _IPMLoop(loop.k + 1, new, status, best, jnp.minimum(merit, best_merit), stall)

    def cond(loop: _IPMLoop):
        return (loop.k < max_iter) & (loop.status == UNDECIDED)

    status0, merit0 = check(state)
    init_status = jnp.where(finite_in, jnp.where(crossed, Status.PRIMAL_INFEASIBLE, status0),
                            Status.NON_FINITE).astype(jnp.int32)
    loop = lax.while_loop(cond, body, _IPMLoop(jnp.int32(0), state, init_status, state, merit0, jnp.int32(0)))
    k, status, st = loop.k, loop.status, loop.best
    x, y = st.x, multipliers(st)
    z = jnp.clip(setup.A @ x, ls, us)
    # The interior point stops at the tolerances, strictly inside the active bounds;
    # the active-set polish on its (by then reliable) active set lands on them.
    x, z, y, _ = accept_polish(setup, fs, ls, us, x, z, y, eps_abs, eps_rel, WARM_EQ_QP_ITERS,
                               allowed=status == Status.SOLVED)
    return finish(setup, fs, x, z, y, jnp.where(status == STALLED, UNDECIDED, status), k, eps_abs, eps_rel)

