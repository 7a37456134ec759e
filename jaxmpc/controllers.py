"""Controllers as pure ``init``/``step`` functions over pytrees (notes §3.4–§3.5).

``step(params, state, y, r) -> (u, state, info)``, so a closed loop is one
``lax.scan`` and a study is ``vmap`` of that scan; ``params`` can be batched and
differentiated.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .kalman import solve_kalman_predictor
from .model import LinearModel, Noise, validate_model, validate_noise
from .riccati import solve_lqr
from .targets import TargetDesign, innovation_bias_target, target_design


class LQGParams(NamedTuple):
    """LQ gain G, Kalman predictor gain L, innovation-filter constants α (eq. 95), the
    target factors, and the design status (the worst of the LQR, Kalman and target
    statuses; 0 means usable)."""

    Phi: jax.Array
    Gamma: jax.Array
    C: jax.Array
    G: jax.Array
    L: jax.Array
    alpha: jax.Array
    targets: TargetDesign
    status: jax.Array


class LQGState(NamedTuple):
    """x̂(k|k−1), the filtered innovation e_f(k−1)."""

    x_hat: jax.Array
    e_f: jax.Array


class LQGInfo(NamedTuple):
    e: jax.Array
    x_s: jax.Array
    u_s: jax.Array


def lqg_design(model: LinearModel, Wx, Wu, noise: Noise, alpha) -> LQGParams:
    """Design the innovation-bias LQG controller of §3.5.2 (eqs. 86–103).

    G from the LQ problem (Wx, Wu) (eqs. 39–40), L the steady-state Kalman predictor
    gain for ``noise`` (eqs. 46–47), and α (a scalar or one per output, 0 ≤ α < 1)
    the unity-gain innovation filter e_f(k) = α e_f(k−1) + (1 − α) e(k) (eq. 95).
    ``alpha = 1`` switches the innovation bias off: e_f stays 0 and the law is plain
    LQG tracking, which leaves an offset under plant mismatch.
    """
    model = validate_model(model)
    noise = validate_noise(noise, model.n, model.r)
    lq = solve_lqr(model.Phi, model.Gamma, Wx, Wu)
    kf = solve_kalman_predictor(model.Phi, model.C, noise.R1, noise.R2, noise.R12)
    targets = target_design(model.Phi, model.Gamma, model.C)
    alpha = jnp.broadcast_to(jnp.asarray(alpha, model.Phi.dtype), (model.r,))
    status = jnp.maximum(jnp.maximum(lq.status, kf.status), targets.status)
    return LQGParams(model.Phi, model.Gamma, model.C, lq.G, kf.L, alpha, targets, status)


def lqg_init(params: LQGParams, x_hat0=None) -> LQGState:
    """Initial state: x̂(0|−1) (zeros by default) and e_f = 0."""
    n, r = params.Phi.shape[0], params.C.shape[0]
    x_hat0 = jnp.zeros(n, params.Phi.dtype) if x_hat0 is None else jnp.asarray(x_hat0, params.Phi.dtype)
    return LQGState(x_hat0, jnp.zeros(r, params.Phi.dtype))


def lqg_step(params: LQGParams, state: LQGState, y, r):
    """One sample of the innovation-bias LQG law:

    e(k) = y(k) − C x̂(k|k−1)                          (44)
    e_f(k) = α e_f(k−1) + (1 − α) e(k)                 (95)
    x_s, u_s from eqs. 102–103 with e_f(k)
    u(k) = u_s − G (x̂(k|k−1) − x_s)                    (86, after 99)
    x̂(k+1|k) = Φ x̂(k|k−1) + Γ u(k) + L e(k)            (45)
    """
    p = params
    e = y - p.C @ state.x_hat
    e_f = p.alpha * state.e_f + (1.0 - p.alpha) * e
    x_s, u_s = innovation_bias_target(p.targets, p.Gamma, p.C, p.L, r, e_f)
    u = u_s - p.G @ (state.x_hat - x_s)
    x_hat = p.Phi @ state.x_hat + p.Gamma @ u + p.L @ e
    return u, LQGState(x_hat, e_f), LQGInfo(e, x_s, u_s)
