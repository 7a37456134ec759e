"""State-space MPC (notes §4.3–§4.4, eqs. 195–210) on the innovation-bias model.

At each sample the constrained targets (z_s, u_s) come from the target QP of eqs.
197–203 (:func:`~jaxmpc.targets.constrained_target`), the states are predicted by
eqs. 195–196 (:func:`~jaxmpc.prediction.state_prediction`,
Ẑ = S_x x̂ + S_u U_f + S_d e_f), and the moves minimise

    J = Σ_{j=1}^{p} (ẑ(k+j) − z_s)ᵀ w_j (ẑ(k+j) − z_s) + Σ_{j=0}^{q−1} (u(k+j) − u_s)ᵀ w_u (u(k+j) − u_s)
        + Σ_{j=0}^{q−1} Δu(k+j)ᵀ w_Δu Δu(k+j)                                   (204–205)

with w_j = w_x for j < p and w_p = w∞ (the last stage carries w∞ in place of w_x:
eq. 204 as printed counts w_x twice at j = p, and the w∞ of eq. 206 already includes
it); w_Δu is an optional rate weight (0 in the notes). Constraints: u and Δu bounds
(207–209), optional state bounds over j = p1…p (210, soft by default like the output
bounds of the conventional MPC), and optionally the terminal equality ẑ(k+p) = z_s of
§4.4.1. The state vector carries the conventional MPC's warm start and fallback.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._linalg import spectral_radius
from .status import Status
from .estimators import design_observer, innovation, predicted_state, predictor_gain
from .move_plan import MPCState, solve_move_plan
from .mpc import horizon_window, mpc_init, window_rows
from .model import LinearModel, Noise
from .prediction import (MPCWeights, Prediction, mpc_constraint_matrix, mpc_hessian, mpc_linear_term, mpc_weights,
                         soften_output_bounds, soften_output_rows, soften_qp_vectors, state_prediction,
                         tile_over_horizon, validate_horizons)
from .qp import QPSetup, qp_setup
from .riccati import dlyap, solve_lqr
from .targets import ConstrainedTarget, constrained_target, constrained_target_design, measured_bias_map

__all__ = ["state_space_mpc_design", "state_space_mpc_init", "state_space_mpc_step", "StateSpaceMPCInfo",
           "StateSpaceMPCParams"]


class StateSpaceMPCParams(NamedTuple):
    """The designed state-space MPC: estimator, predictions, weights and targets.

    State-space MPC: the innovation-bias estimator (Φ, Γ, C, L, α), state
    predictions, the block weights (W_E over states with w∞ last, W_U on Δu) and the
    input-deviation weight ``W_u`` = blkdiag(w_u, …), the QP set-up, the stacked u and
    Δu bounds and the state bounds of the window rows, the target problem and the
    design status.

    Attributes
    ----------
    Phi, Gamma, C, L : array
        The estimator's model and predictor gain.
    alpha : (r,) array
        The innovation-filter constants.
    prediction : Prediction
        The state predictions.
    weights : MPCWeights
        W_E and W_U.
    W_u : array
        The input-deviation weight.
    qp : QPSetup
        The QP's set-up.
    u_bounds, du_bounds, x_bounds : tuple
        The stacked (low, high) bounds.
    f_slack : array
        The slack's linear weight.
    target : ConstrainedTarget
        The target problem.
    status : int array
        The design status; 0 means usable.
    """

    Phi: jax.Array
    Gamma: jax.Array
    C: jax.Array
    L: jax.Array
    alpha: jax.Array
    prediction: Prediction
    weights: MPCWeights
    W_u: jax.Array
    qp: QPSetup
    u_bounds: tuple
    du_bounds: tuple
    x_bounds: tuple
    f_slack: jax.Array
    target: ConstrainedTarget
    status: jax.Array

    @property
    def soft(self) -> bool:
        """Whether the state bounds are soft (the QP has the slack ε)."""
        return self.qp.A.shape[1] > self.prediction.S_u.shape[1]

    @property
    def terminal_equality(self) -> bool:
        """Whether the QP holds the terminal rows ẑ(k+p) = z_s (read off the row count)."""
        return self.qp.A.shape[0] - 2 * self.prediction.S_u.shape[1] - self._bounded_rows > 0

    @property
    def _bounded_rows(self) -> int:
        count = self.x_bounds[0].shape[0]
        return 2 * count + 1 if self.soft else count

    @property
    def state_rows(self):
        """Indices of the bounded predicted states ẑ(k+j), j = p1…p (eq. 210), in Ẑ."""
        return window_rows(self._bounded_rows, self.soft, self.prediction.S_x.shape[0])


class StateSpaceMPCInfo(NamedTuple):
    """What one sample of state-space MPC reports besides its move.

    The conventional MPC's info (innovation, QP status and iterations, fallback,
    slack, unplanned fallback) and the sample's targets with the target QP's status.

    Attributes
    ----------
    e, qp_status, qp_iterations, fallback, slack, unplanned
        As in :class:`~jaxmpc.MPCInfo`.
    x_s, u_s : array
        The sample's targets.
    target_status : int array
        The target QP's status.
    """

    e: jax.Array
    qp_status: jax.Array
    qp_iterations: jax.Array
    fallback: jax.Array
    slack: jax.Array
    unplanned: jax.Array
    x_s: jax.Array
    u_s: jax.Array
    target_status: jax.Array


def _terminal_weight(Phi, Gamma, w_x, w_u):
    """w∞ of eq. 206 (w∞ = w_x + Φᵀ w∞ Φ) for stable Φ.

    For unstable Φ the DARE solution, the LQ cost-to-go (the terminal weight of constrained
    LQR, Scokaert and Rawlings 1998; Muske and Rawlings 1993, whom the notes cite, instead
    zero the unstable modes at k+p, as ``terminal_equality`` does for all of them).
    Stability by :func:`~jaxmpc._linalg.spectral_radius` (no non-symmetric eigensolver,
    which JAX has on CPU only).
    """
    stable = spectral_radius(Phi) < 1.0
    lyap = dlyap(jnp.where(stable, Phi, 0.0).T, w_x)
    riccati = solve_lqr(Phi, Gamma, w_x, w_u).S
    return jnp.where(stable, lyap, riccati)


def state_space_mpc_design(model: LinearModel, noise: Noise, p: int, q: int | None, w_x, w_u, w_inf, alpha,
                           u_bounds, du_bounds, x_bounds=None, *, blocks=None, p1=1, w_du=None,
                           terminal_equality=False, target_weight=None, soft_states=True,
                           slack_weight=1e2, observer=None) -> StateSpaceMPCParams:
    """Design the state-space MPC of §4.3–§4.4 (module docstring).

    ``w_x`` (n×n), ``w_u`` (m×m) and ``w_inf`` (n×n; None: eq. 206 for stable Φ, the
    DARE solution otherwise) weight state and input deviations from the targets; α is
    the innovation filter of eq. 95. ``u_bounds``, ``du_bounds`` and ``x_bounds``
    (optional; over j = ``p1``…p) are (low, high) pairs per step. ``target_weight`` is
    the w_e of eq. 197 (r×r) when m ≤ r or the w_U of eq. 200 (m×m) when m > r
    (identity by default). ``terminal_equality`` adds ẑ(k+p) = z_s (§4.4.1), which
    needs enough free moves to reach the target in p steps: the design's ``status`` is
    PRIMAL_INFEASIBLE when the moves cannot place the terminal state on every target
    (the terminal rows of S_u lack full row rank). Where the bounds keep a sample's
    target out of reach, that QP fails and the fallback of
    :func:`~jaxmpc.solve_move_plan` is applied: the shifted plan of the last solved QP,
    or before any, the clipped unconstrained move (``info.unplanned``), which moves the
    plant towards the target until the QP is feasible. With the model's ``Cr`` the
    targets place the controlled outputs z = C_r x on r (r and ``target_weight`` are
    z's; :func:`~jaxmpc.targets.measured_bias_map`). ``observer`` replaces the Kalman
    predictor gain, as in :func:`~jaxmpc.lqg_design` (a given L, ``jm.Poles``, or
    ``"open_loop"``; ``noise`` may then be None).

    Parameters
    ----------
    model : LinearModel
        The controller's model.
    noise : Noise or None
        The covariances of the Kalman gain (None with a non-Kalman ``observer``).
    p : int
        Prediction horizon.
    q : int or None
        Control horizon (None: ``blocks`` decides).
    w_x : (n, n) array_like
        State-deviation weight.
    w_u : (m, m) array_like
        Input-deviation weight.
    w_inf : (n, n) array_like or None
        Terminal weight (None: computed).
    alpha : float or (r,) array_like
        Innovation-filter constant(s) α.
    u_bounds, du_bounds : tuple of array_like
        (low, high) per step for u and Δu.
    x_bounds : tuple of array_like, optional
        (low, high) for the states.
    blocks : sequence of int, optional
        Input blocking.
    p1 : int
        First step of the state bounds' window.
    w_du : (m, m) array_like, optional
        Move weight.
    terminal_equality : bool
        Add ẑ(k+p) = z_s.
    target_weight : array_like, optional
        Weight of the target QP.
    soft_states : bool
        Soften the state bounds by a slack.
    slack_weight : float
        The slack's weight.
    observer : str, array_like or Poles, optional
        Replaces the Kalman gain.

    Returns
    -------
    StateSpaceMPCParams
        The design, with its status.
    """
    validate_horizons(p, q, blocks)
    kind, gain, (model, noise, _, _) = design_observer(observer, model, noise, alpha, "state_space_mpc_design")
    n, m, r = model.n, model.m, model.r
    dtype = model.Phi.dtype
    L, observer_status = predictor_gain(kind, gain, model, noise)
    pred = state_prediction(model.Phi, model.Gamma, L, p, q, blocks=blocks)
    n_moves = pred.S_u.shape[1] // m
    w_x, w_u = _checks.weight("w_x", w_x, n, dtype), _checks.weight("w_u", w_u, m, dtype)
    if w_inf is None:
        w_inf = _terminal_weight(model.Phi, model.Gamma, w_x, w_u)
    else:
        w_inf = _checks.weight("w_inf", w_inf, n, dtype)
    w_du = jnp.zeros((m, m), dtype) if w_du is None else _checks.weight("w_du", w_du, m, dtype)
    for name, pair, size in (("u_bounds", u_bounds, m), ("du_bounds", du_bounds, m), ("x_bounds", x_bounds, n)):
        if pair is not None:
            _checks.check_bounds(name, pair, size)
    weights = mpc_weights(w_x, w_du, w_inf, p, n_moves)
    W_u = jax.scipy.linalg.block_diag(*[w_u] * n_moves)
    H = mpc_hessian(pred, weights) + 2.0 * W_u
    u_bounds, du_bounds = (tuple(tile_over_horizon(name, jnp.asarray(b, dtype), pred.S_u.shape[1]) for b in pair)
                           for name, pair in (("u_bounds", u_bounds), ("du_bounds", du_bounds)))
    rows = horizon_window(p, p1, n) if x_bounds is not None else np.arange(0)
    x_bounds = tuple(tile_over_horizon("x_bounds", jnp.asarray(b, dtype), p * n)[rows]
                     for b in ((jnp.zeros(n), jnp.zeros(n)) if x_bounds is None else x_bounds))
    zeros_n = jnp.zeros(n, dtype)
    A = mpc_constraint_matrix(pred, rows)
    if terminal_equality:
        A = _insert_terminal(A, pred.S_u[-n:], pred)
    lower, upper = _bounds(pred, u_bounds, du_bounds, x_bounds, rows, zeros_n, jnp.zeros(r, dtype),
                           jnp.zeros(m, dtype), zeros_n if terminal_equality else None)
    f_slack = jnp.zeros(H.shape[0], dtype)
    if soft_states and rows.shape[0]:
        H, A, f_slack = soften_output_rows(H, A, rows.shape[0], jnp.asarray(slack_weight, dtype))
        lower, upper = soften_output_bounds(lower, upper, rows.shape[0])
    tracked, offset = model.C, None  # the targets put the controlled outputs on r
    if model.Cr is not None:
        tracked, offset = model.Cr, measured_bias_map(model.C, model.Cr)
    r_z = tracked.shape[0]
    target_weight = jnp.eye(m if m > r_z else r_z, dtype=dtype) if target_weight is None else target_weight
    target = constrained_target_design(model.Phi, model.Gamma, tracked, L, (u_bounds[0][:m], u_bounds[1][:m]),
                                       target_weight, offset)
    alpha = jnp.broadcast_to(jnp.asarray(1.0 if alpha is None else alpha, dtype), (r,))
    status = jnp.maximum(observer_status, target.design.status)
    if terminal_equality:  # ẑ(k+p) = z_s for every target needs full row rank of its rows in U
        reachable = jnp.linalg.matrix_rank(pred.S_u[-n:]) == n
        status = jnp.where(reachable, status, jnp.maximum(status, Status.PRIMAL_INFEASIBLE)).astype(status.dtype)
    return StateSpaceMPCParams(model.Phi, model.Gamma, model.C, L, alpha, pred, weights, W_u,
                               qp_setup(H, A, lower, upper), u_bounds, du_bounds, x_bounds, f_slack, target,
                               status)


def _insert_terminal(v, terminal, pred: Prediction):
    """Put the terminal rows (of A or of a bound vector) after the u and Δu rows.

    The state rows, which soft bounds expect last, stay last.
    """
    split = 2 * pred.S_u.shape[1]
    return jnp.concatenate([v[:split], terminal, v[split:]])


def _bounds(pred: Prediction, u_bounds, du_bounds, x_bounds, rows, x_hat, e_f, u_prev, terminal):
    """(lower, upper) of the QP rows.

    U^L ≤ U ≤ U^H, ΔU^L + Λ0 u(k−1) ≤ Λ U ≤ ΔU^H + Λ0 u(k−1), S_u[last n] U = ``terminal``
    (if not None), and the windowed state rows x^L − S_x x̂ − S_d e_f ≤ S_u U ≤ x^H − S_x x̂
    − S_d e_f (eqs. 207–210).
    """
    shift = pred.Lambda0 @ u_prev
    free = (pred.S_x @ x_hat + pred.S_d @ e_f)[rows]
    lower = jnp.concatenate([u_bounds[0], du_bounds[0] + shift, x_bounds[0] - free])
    upper = jnp.concatenate([u_bounds[1], du_bounds[1] + shift, x_bounds[1] - free])
    if terminal is not None:
        lower, upper = _insert_terminal(lower, terminal, pred), _insert_terminal(upper, terminal, pred)
    return lower, upper


def state_space_mpc_init(params: StateSpaceMPCParams, x_hat0=None, u_prev=None) -> MPCState:
    """Return the initial state, as :func:`~jaxmpc.mpc_init`.

    Parameters
    ----------
    params : StateSpaceMPCParams
        The design.
    x_hat0, u_prev : array_like, optional
        The initial estimate and input.

    Returns
    -------
    MPCState
        The controller's initial state.
    """
    return mpc_init(params, x_hat0, u_prev)


def state_space_mpc_step(params: StateSpaceMPCParams, state: MPCState, y, r, *, qp_method="auto"):
    """Compute one sample of the state-space MPC.

    The law is:

    e(k) = y(k) − C x̂(k|k−1);  e_f(k) = α e_f(k−1) + (1 − α) e(k)       (44, 95)
    (z_s, u_s) from the target QP                                       (197–203)
    U_f = argmin ½ Uᵀ H U + Fᵀ U s.t. (207–210) [and ẑ(k+p) = z_s],
      H = 2 (S_uᵀ W_E S_u + Λᵀ W_Δu Λ + W_u),
      F = −2 [S_uᵀ W_E (Z_s − S_x x̂ − S_d e_f) + Λᵀ W_Δu Λ0 u(k−1) + W_u U_s]  (204–205)
    u(k) = first move;  x̂(k+1|k) = Φ x̂ + Γ u(k) + L e(k)                 (45)

    with the warm start, fallback and ``qp_method`` of :func:`~jaxmpc.mpc_step`.

    Parameters
    ----------
    params : StateSpaceMPCParams
        The design.
    state : MPCState
        The controller's state.
    y, r : array_like
        The measurement y(k) and the setpoint.
    qp_method : str
        :func:`~jaxmpc.qp_solve`'s ``method``.

    Returns
    -------
    u : (m,) array
        The input u(k).
    state : MPCState
        The next state.
    info : StateSpaceMPCInfo
        What the sample reports.
    """
    n = params.Phi.shape[0]
    e, e_f = innovation(params, state, y)
    x_s, u_s, target_status = constrained_target(params.target, params.Gamma, r, e_f)
    horizon, n_moves = params.prediction.S_x.shape[0] // n, params.W_u.shape[0] // u_s.shape[0]
    F = mpc_linear_term(params.prediction, params.weights, state.x_hat, e_f, state.u_prev, jnp.tile(x_s, horizon)) \
        - 2.0 * params.W_u @ jnp.tile(u_s, n_moves)
    rows = params.state_rows
    terminal = None
    if params.terminal_equality:
        terminal = x_s - params.prediction.S_x[-n:] @ state.x_hat - params.prediction.S_d[-n:] @ e_f
    lower, upper = _bounds(params.prediction, params.u_bounds, params.du_bounds, params.x_bounds, rows, state.x_hat,
                           e_f, state.u_prev, terminal)
    if params.soft:
        F, lower, upper = soften_qp_vectors(F, lower, upper, params.f_slack, rows.shape[0])
    u, state, info = solve_move_plan(params, state, e, F, lower, upper, qp_method)
    x_hat = predicted_state(params, state, u, e)
    return u, state._replace(x_hat=x_hat, e_f=e_f, u_prev=u), StateSpaceMPCInfo(*info, x_s, u_s, target_status)
