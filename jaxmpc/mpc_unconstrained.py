"""Unconstrained conventional MPC as linear feedback.

The gains of eq. 187 (from eqs. 183–186) and the closed-form step that applies them.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._compile import jit
from .estimators import innovation, measured_disturbance, predicted_state
from .move_plan import MPCInfo, MPCState
from .mpc import MPCParams, linear_term, move_hessian, reference, tracked_output
from .status import Status

__all__ = ["MPCGains", "mpc_unconstrained_gains", "mpc_unconstrained_step"]


class MPCGains(NamedTuple):
    """Unconstrained MPC as linear feedback, eq. 187.

    u(k) = G_u u(k−1) − G_x x̂(k|k−1) + G_η e_f(k) + G_r R(k) (+ G_m d_m(k), the measured
    disturbances of a design with feedforward; None without).

    Attributes
    ----------
    G_u, G_x, G_eta, G_r : array
        The gains on u(k−1), x̂(k|k−1), e_f(k) and R(k).
    G_m : array or None
        The gain on the measured disturbances.
    """

    G_u: jax.Array
    G_x: jax.Array
    G_eta: jax.Array
    G_r: jax.Array
    G_m: jax.Array | None = None


def mpc_unconstrained_gains(params: MPCParams) -> MPCGains:
    """Gains of eq. 187 from eqs. 183–186 (with U_f = −H⁻¹F, eq. 185 corrected: docs/corrections.md).

    The first move of −H⁻¹ F(k), F being linear in (x̂, e_f, u(k−1), R) — without a terminal
    cost, K = 2 Λ0ᵀ H⁻¹, G_r = K S_uᵀ W_E, G_x = G_r S_x, G_η = −G_r S_η, G_u = K Λᵀ W_U Λ0.
    Called eagerly, one compiled program.

    Parameters
    ----------
    params : MPCParams
        The design.

    Returns
    -------
    MPCGains
        The gains of eq. 187.
    """
    return _gains_jit(params)


def _unconstrained_gains(params: MPCParams) -> MPCGains:
    pred = params.prediction
    H = move_hessian(pred, params.weights, params.terminal)
    m, r, n = pred.Lambda0.shape[1], params.C.shape[0], params.Phi.shape[0]
    first_rows = jnp.linalg.solve(H, jnp.eye(H.shape[0], dtype=H.dtype))[:m]
    dtype = H.dtype
    signals = (jnp.zeros(n, dtype), jnp.zeros(pred.S_d.shape[1], dtype), jnp.zeros(m, dtype),
               jnp.zeros(pred.S_x.shape[0], dtype))
    J_x, J_d, J_u, J_R = jax.jacfwd(partial(linear_term, params), argnums=(0, 1, 2, 3))(*signals)
    G_d = -first_rows @ J_d
    return MPCGains(-first_rows @ J_u, first_rows @ J_x, G_d[:, :r], -first_rows @ J_R,
                    None if params.Gamma_m is None else G_d[:, r:])


_gains_jit = jit(_unconstrained_gains, level=0, one_problem=True)


def mpc_unconstrained_step(params: tuple[MPCParams, MPCGains], state: MPCState, y, r, *, d=None):
    """:func:`mpc_step` without constraints: the closed-form law of eq. 187.

    Parameters
    ----------
    params : tuple of (MPCParams, MPCGains)
        The design and its gains.
    state : MPCState
        The controller's state.
    y, r : array_like
        The measurement and the setpoint.
    d : array_like, optional
        The measured disturbance.

    Returns
    -------
    u : (m,) array
        The input u(k).
    state : MPCState
        The next state.
    info : MPCInfo
        What the sample reports (no QP).
    """
    mpc, gains = params
    e, e_f = innovation(mpc, state, y)
    R = reference(mpc, r, tracked_output(mpc, state.x_hat, e_f, y))
    u = gains.G_u @ state.u_prev - gains.G_x @ state.x_hat + gains.G_eta @ e_f + gains.G_r @ R
    d = measured_disturbance(mpc, d)
    if d is not None:
        u = u + gains.G_m @ d
    x_hat = predicted_state(mpc, state, u, e, d)
    info = MPCInfo(e, jnp.int32(Status.SOLVED), jnp.int32(0), jnp.array(False), jnp.zeros((), u.dtype),
                   jnp.array(False))
    return u, state._replace(x_hat=x_hat, e_f=e_f, u_prev=u), info
