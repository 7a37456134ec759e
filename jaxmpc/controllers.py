"""Controllers as pure ``init``/``step`` functions over pytrees (notes §3.4–§3.5).

``step(params, state, y, r) -> (u, state, info)``, so a closed loop is one
``lax.scan`` and a study is ``vmap`` of that scan; ``params`` can be batched and
differentiated.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._checks import Status
from .kalman import solve_kalman_predictor
from .model import LinearModel, Noise, validate_model, validate_noise
from .prediction import (MPCWeights, Prediction, innovation_bias_prediction, mpc_constraint_bounds,
                         mpc_constraint_matrix, mpc_hessian, mpc_linear_term, mpc_weights,
                         soften_output_bounds, soften_output_rows)
from .qp import QPSetup, qp_setup, qp_solve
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


class MPCParams(NamedTuple):
    """Conventional MPC with innovation-bias predictions (§4.2, eqs. 151–194).

    ``bounds`` holds the stacked (lower, upper) pairs for U, ΔU and Ŷ; the QP set-up
    (scalings, step sizes, factor) is computed once here and carried through the loop.
    """

    Phi: jax.Array
    Gamma: jax.Array
    C: jax.Array
    L: jax.Array
    alpha: jax.Array
    prediction: Prediction
    weights: MPCWeights
    qp: QPSetup
    u_bounds: tuple
    du_bounds: tuple
    y_bounds: tuple
    f_slack: jax.Array
    status: jax.Array

    @property
    def soft(self) -> bool:
        """Whether the output constraints are soft (the QP has the slack ε)."""
        return self.qp.A.shape[1] > self.prediction.S_u.shape[1]


class MPCState(NamedTuple):
    """x̂(k|k−1), e_f(k−1), u(k−1), and the previous move plan and duals (warm start)."""

    x_hat: jax.Array
    e_f: jax.Array
    u_prev: jax.Array
    plan: jax.Array
    duals: jax.Array


class MPCInfo(NamedTuple):
    """Innovation, QP status and iterations, whether the fallback plan was applied, and
    the output-constraint slack ε (0 with hard outputs)."""

    e: jax.Array
    qp_status: jax.Array
    qp_iterations: jax.Array
    fallback: jax.Array
    slack: jax.Array


def mpc_design(model: LinearModel, noise: Noise, p: int, q: int | None, w_e, w_du, w_inf, alpha,
               u_bounds, du_bounds, y_bounds, *, blocks=None, soft_outputs=True,
               slack_weight=1e2) -> MPCParams:
    """Design conventional MPC: Kalman predictor gain L (eqs. 46–47), predictions with
    the innovation bias (eqs. 172–174), weights (178–179), the QP Hessian (183) and
    constraint rows (194, corrected) with its set-up. Bounds are (low, high) pairs per
    step (m, m and r entries; ±inf for none), repeated over the horizons. Give the
    control horizon ``q`` or, with ``q=None``, input ``blocks`` (eqs. 147–150, Remark 7:
    u and Δu bounds then apply to the block moves).

    Output bounds are soft by default (:func:`~jaxmpc.prediction.soften_output_rows`,
    penalty ``slack_weight``), so noise or mismatch never makes the QP infeasible;
    input and rate bounds are always hard. The penalty is exact (soft = hard when the
    hard problem is feasible) once it exceeds the output multipliers; raise it if
    ``info.slack`` is positive where the bounds could be met. Much larger values than
    needed slow the ADMM solver (measured on the quadruple tank: 1e2 costs 2x the hard
    QP, 1e3–1e4 hit the iteration cap)."""
    model = validate_model(model)
    noise = validate_noise(noise, model.n, model.r)
    kf = solve_kalman_predictor(model.Phi, model.C, noise.R1, noise.R2, noise.R12)
    pred = innovation_bias_prediction(model.Phi, model.Gamma, model.C, p, q, blocks=blocks, L=kf.L)
    weights = mpc_weights(w_e, w_du, w_inf, p, pred.S_u.shape[1] // model.m)
    H = mpc_hessian(pred, weights)
    A = mpc_constraint_matrix(pred)
    dtype = model.Phi.dtype
    u_bounds, du_bounds, y_bounds = (tuple(jnp.asarray(b, dtype) for b in pair)
                                     for pair in (u_bounds, du_bounds, y_bounds))
    zeros_x, zeros_r, zeros_m = jnp.zeros(model.n, dtype), jnp.zeros(model.r, dtype), jnp.zeros(model.m, dtype)
    lower, upper = mpc_constraint_bounds(pred, zeros_x, zeros_r, zeros_m, u_bounds, du_bounds, y_bounds)
    n_y = pred.S_x.shape[0]
    f_slack = jnp.zeros(H.shape[0], dtype)
    if soft_outputs:
        H, A, f_slack = soften_output_rows(H, A, n_y, jnp.asarray(slack_weight, dtype))
        lower, upper = soften_output_bounds(lower, upper, n_y)
    setup = qp_setup(H, A, lower, upper)
    alpha = jnp.broadcast_to(jnp.asarray(alpha, dtype), (model.r,))
    return MPCParams(model.Phi, model.Gamma, model.C, kf.L, alpha, pred, weights, setup,
                     u_bounds, du_bounds, y_bounds, f_slack, kf.status)


def mpc_init(params: MPCParams, x_hat0=None, u_prev=None) -> MPCState:
    dtype = params.Phi.dtype
    n, m, r = params.Phi.shape[0], params.Gamma.shape[1], params.C.shape[0]
    n_u, n_rows = params.qp.A.shape[1], params.qp.A.shape[0]
    x_hat0 = jnp.zeros(n, dtype) if x_hat0 is None else jnp.asarray(x_hat0, dtype)
    u_prev = jnp.zeros(m, dtype) if u_prev is None else jnp.asarray(u_prev, dtype)
    n_moves = params.prediction.S_u.shape[1] // m
    plan = jnp.concatenate([jnp.tile(u_prev, n_moves), jnp.zeros(n_u - n_moves * m, dtype)])
    return MPCState(x_hat0, jnp.zeros(r, dtype), u_prev, plan, jnp.zeros(n_rows, dtype))


def mpc_step(params: MPCParams, state: MPCState, y, r):
    """One sample of conventional MPC:

    e(k) = y(k) − C x̂(k|k−1);  e_f(k) = α e_f(k−1) + (1 − α) e(k)        (44, 95)
    U_f = argmin ½ Uᵀ H U + F(k)ᵀ U  s.t. the rows of eq. 194            (182–194)
    u(k) = first move of U_f;  x̂(k+1|k) = Φ x̂ + Γ u(k) + L e(k)           (45)

    with R(k) = r(k) over the horizon. The QP is warm-started from the previous plan
    shifted by one move. If it fails, the previous plan, shifted, is applied (clipped to
    the input bounds) and ``info.fallback`` is set; u(k) is never NaN.
    """
    p = params
    m = p.Gamma.shape[1]
    e = y - p.C @ state.x_hat
    e_f = p.alpha * state.e_f + (1.0 - p.alpha) * e
    R = jnp.tile(r, p.prediction.S_x.shape[0] // r.shape[0])
    F = mpc_linear_term(p.prediction, p.weights, state.x_hat, e_f, state.u_prev, R)
    lower, upper = mpc_constraint_bounds(p.prediction, state.x_hat, e_f, state.u_prev,
                                         p.u_bounds, p.du_bounds, p.y_bounds)
    n_u = p.prediction.S_u.shape[1]
    if p.soft:
        F = jnp.concatenate([F, jnp.zeros(1, F.dtype)]) + p.f_slack
        lower, upper = soften_output_bounds(lower, upper, p.prediction.S_x.shape[0])
    moves = state.plan[:n_u]
    shifted = jnp.concatenate([moves[m:], moves[-m:], state.plan[n_u:]])
    sol = qp_solve(p.qp, F, lower, upper, x0=shifted, y0=state.duals)
    ok = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
    plan = jnp.where(ok, sol.x, shifted)
    u = jnp.where(ok, plan[:m], jnp.clip(plan[:m], p.u_bounds[0][:m], p.u_bounds[1][:m]))
    duals = jnp.where(ok, sol.y, jnp.zeros_like(sol.y))
    x_hat = p.Phi @ state.x_hat + p.Gamma @ u + p.L @ e
    slack = plan[n_u] if p.soft else jnp.zeros((), plan.dtype)
    return u, MPCState(x_hat, e_f, u, plan, duals), MPCInfo(e, sol.status, sol.iterations, ~ok, slack)


class MPCGains(NamedTuple):
    """Unconstrained MPC as linear feedback, eq. 187:
    u(k) = G_u u(k−1) − G_x x̂(k|k−1) + G_η e_f(k) + G_r R(k)."""

    G_u: jax.Array
    G_x: jax.Array
    G_eta: jax.Array
    G_r: jax.Array


def mpc_unconstrained_gains(params: MPCParams) -> MPCGains:
    """Gains of eq. 187 from eqs. 183–186 (with U_f = −H⁻¹F, ERRATA eq. 185):
    with K = 2 Λ0ᵀ H⁻¹ (first move), G_r = K S_uᵀ W_E, G_x = G_r S_x, G_η = −G_r S_η,
    G_u = K Λᵀ W_U Λ0."""
    pred, W = params.prediction, params.weights
    H = mpc_hessian(pred, W)
    m = pred.Lambda0.shape[1]
    K = 2.0 * jnp.linalg.solve(H, jnp.eye(H.shape[0], dtype=H.dtype))[:m]
    G_r = K @ pred.S_u.T @ W.W_E
    return MPCGains(K @ pred.Lambda.T @ W.W_U @ pred.Lambda0, G_r @ pred.S_x, -G_r @ pred.S_d, G_r)


def mpc_unconstrained_step(params: tuple[MPCParams, MPCGains], state: MPCState, y, r):
    """:func:`mpc_step` without constraints: the closed-form law of eq. 187."""
    p, g = params
    e = y - p.C @ state.x_hat
    e_f = p.alpha * state.e_f + (1.0 - p.alpha) * e
    R = jnp.tile(r, p.prediction.S_x.shape[0] // r.shape[0])
    u = g.G_u @ state.u_prev - g.G_x @ state.x_hat + g.G_eta @ e_f + g.G_r @ R
    x_hat = p.Phi @ state.x_hat + p.Gamma @ u + p.L @ e
    info = MPCInfo(e, jnp.int32(Status.SOLVED), jnp.int32(0), jnp.array(False), jnp.zeros((), u.dtype))
    return u, state._replace(x_hat=x_hat, e_f=e_f, u_prev=u), info
