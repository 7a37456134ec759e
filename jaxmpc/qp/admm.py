"""The operator-splitting ADMM of OSQP (Stellato et al., 2020) on the scaled QP.

It is ``method="admm"``, and the rescue behind the interior point.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._batching import iterate
from .._checks import is_concrete
from ..status import Status
from .kkt import UNDECIDED, accept_polish, dual_infeasible, finish, primal_infeasible, residuals
from .scaling import RHO, RHO_MAX, RHO_MIN, kkt_inverse, row_rho, scaled_inputs
from .types import QPSetup

ALPHA = 1.6


class _State(NamedTuple):
    x: jax.Array
    z: jax.Array
    y: jax.Array
    dx: jax.Array
    dy: jax.Array
    rho: jax.Array
    K_inv: jax.Array


def _admm_step(s: QPSetup, f, lower, upper, st: _State) -> _State:
    rhs = s.sigma * st.x - f + s.A.T @ (st.rho * st.z - st.y)
    x_tilde = st.K_inv @ rhs
    z_tilde = s.A @ x_tilde
    x_new = ALPHA * x_tilde + (1.0 - ALPHA) * st.x
    z_relax = ALPHA * z_tilde + (1.0 - ALPHA) * st.z
    z_new = jnp.clip(z_relax + st.y / st.rho, lower, upper)
    y_new = st.y + st.rho * (z_relax - z_new)
    return _State(x_new, z_new, y_new, x_new - st.x, y_new - st.y, st.rho, st.K_inv)


def _solve_rho(s: QPSetup, lower, upper):
    """Return the step sizes and KKT inverse of a solve on bounds (lower, upper).

    The set-up's, except on rows that the set-up took as free (made without bounds, or with
    infinite ones) and that this solve bounds. Those get the default step size (times the
    equality scale on equality rows), and K is factored afresh: at the free rows' minimum
    step size the iteration would barely move their multipliers. A concrete set-up without
    free rows is used as it is; a set-up without a factor (``K_inv`` None) is factored here.
    """
    factored = s.K_inv is not None
    if factored and is_concrete(s.rho) and not np.any(np.asarray(s.rho) == RHO_MIN):
        return s.rho, s.K_inv
    retyped = (s.rho == RHO_MIN) & (jnp.isfinite(lower) | jnp.isfinite(upper))
    rho = jnp.where(retyped, row_rho(jnp.asarray(RHO, s.rho.dtype), lower, upper), s.rho)
    if not factored:
        return rho, kkt_inverse(s.H, s.A, rho, s.sigma)
    K_inv = lax.cond(jnp.any(retyped), lambda: kkt_inverse(s.H, s.A, rho, s.sigma), lambda: s.K_inv)
    return rho, K_inv


class _Loop(NamedTuple):
    k: jax.Array
    state: _State
    status: jax.Array


def admm(setup: QPSetup, f, lower, upper, x0, y0, *, max_iter, check_every, eps_abs, eps_rel,
          eps_infeasible, adaptive_rho, polish, queued=False):
    """Run OSQP's iteration from (x0, y0).

    OSQP's iteration from (x0, y0), its residuals and certificates checked every
    ``check_every`` steps, up to ``max_iter``. With ``queued`` the checks are the steps
    of a work queue (:func:`~jaxmpc._batching.iterate`): under ``vmap`` a batch then pays
    for the iterations its members take, not for its slowest member's times the batch
    (ADMM's counts vary by orders of magnitude), at the cost of a second copy of the
    loop in the program. The rescue behind the interior point, which runs on the few
    members left over, does without.
    """
    crossed = jnp.any(lower > upper)
    base_rho, K_inv = _solve_rho(setup, lower, upper)  # the row types: the same bounds scaled or not
    finite_in, (fs, ls, us, xs, ys) = scaled_inputs(setup, f, lower, upper, x0, y0, jnp.all(jnp.isfinite(K_inv)))
    zs = jnp.clip(setup.A @ xs, ls, us)
    zero_x, zero_y = jnp.zeros_like(xs), jnp.zeros_like(ys)
    state = _State(xs, zs, ys, zero_x, zero_y, base_rho, K_inv)

    def check(s: QPSetup, fs, ls, us, base_rho, st: _State):
        r_prim, r_dual, p_scale, d_scale = residuals(s, fs, st.x, st.z, st.y)
        solved = (r_prim <= eps_abs + eps_rel * p_scale) & (r_dual <= eps_abs + eps_rel * d_scale)
        if polish:
            x, z, y, polished = accept_polish(s, fs, ls, us, st.x, st.z, st.y, eps_abs, eps_rel)
            st = st._replace(x=x, z=z, y=y)
            solved = solved | polished
        p_inf = primal_infeasible(s, ls, us, st.dy, eps_infeasible)
        d_inf = dual_infeasible(s, fs, ls, us, st.dx, eps_infeasible)
        status = jnp.select([solved, p_inf, d_inf], [Status.SOLVED, Status.PRIMAL_INFEASIBLE,
                                                    Status.DUAL_INFEASIBLE], UNDECIDED)
        if adaptive_rho:
            ratio = jnp.sqrt((r_prim / jnp.maximum(p_scale, 1e-30))
                             / jnp.maximum(r_dual / jnp.maximum(d_scale, 1e-30), 1e-30))
            ratio = jnp.clip(ratio, 1e-3, 1e3)
            move = (ratio > 5.0) | (ratio < 0.2)
            rho = jnp.clip(st.rho * jnp.where(move, ratio, 1.0), RHO_MIN, RHO_MAX)
            rho = jnp.where(base_rho == RHO_MIN, RHO_MIN, rho)
            K_inv = lax.cond(move, lambda: kkt_inverse(s.H, s.A, rho, s.sigma), lambda: st.K_inv)
            st = st._replace(rho=rho, K_inv=jnp.where(jnp.all(jnp.isfinite(K_inv)), K_inv, st.K_inv))
        return st, status.astype(jnp.int32)

    def running(loop: _Loop):
        return (loop.k < max_iter) & (loop.status == UNDECIDED)

    def body(loop: _Loop, s, fs, ls, us, base_rho):
        st = lax.fori_loop(0, check_every, lambda _, st: _admm_step(s, fs, ls, us, st), loop.state)
        st, status = check(s, fs, ls, us, base_rho, st)
        return _Loop(loop.k + check_every, st, status)

    init_status = jnp.where(finite_in, jnp.where(crossed, Status.PRIMAL_INFEASIBLE, UNDECIDED),
                            Status.NON_FINITE).astype(jnp.int32)
    loop = _Loop(jnp.int32(0), state, init_status)
    if queued:
        loop = iterate(running, body, loop, setup, fs, ls, us, base_rho)
    else:
        loop = lax.while_loop(running, lambda loop: body(loop, setup, fs, ls, us, base_rho), loop)
    st = loop.state
    return finish(setup, fs, st.x, st.z, st.y, loop.status, loop.k, eps_abs, eps_rel)

