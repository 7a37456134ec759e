"""Conventional MPC (§4.2, eqs. 151–194) as pure ``init``/``step`` functions.

The predictions with the innovation bias or an augmented model, the condensed QP with its u,
Δu and output rows and the terminal weights of :mod:`jaxmpc.terminal`. The warm-started
move plan and its fallback are :mod:`jaxmpc.move_plan`'s, the unconstrained gains of eq.
187 :mod:`jaxmpc.mpc_unconstrained`'s; their names are here too.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from .status import Status
from ._compile import jit
from ._linalg import affine, mv
from .model import AugmentedModel, LinearModel, Noise, disturbance_status
from .prediction import (MPCWeights, Prediction, augmented_prediction, innovation_bias_prediction,
                         mpc_constraint_bounds, mpc_constraint_matrix, mpc_hessian, mpc_linear_term, mpc_weights,
                         output_prediction, reference_trajectory, soften_output_bounds, soften_output_rows,
                         soften_qp_vectors, state_prediction, validate_horizons)
from .move_plan import MPCInfo, MPCState, solve_move_plan
from .qp import QPSetup, qp_setup, qp_working_set
from .targets import measured_bias_map
from .terminal import TERMINALS, TerminalCost, terminal_cost_design, terminal_hessian, terminal_linear_term
from .estimators import (design_observer, estimator_model, innovation, measured_disturbance, predicted_state,
                         predictor_gain)

__all__ = ["mpc_design", "mpc_init", "mpc_step", "mpc_unconstrained_gains", "mpc_unconstrained_step", "MPCGains",
           "MPCInfo", "MPCParams", "MPCState", "OUTPUT_BOUNDS", "solve_move_plan"]


class MPCParams(NamedTuple):
    """Conventional MPC (§4.2, eqs. 151–194) on innovation-bias or augmented-model predictions.

    The bounds are (low, high) pairs for u, Δu and ŷ; the QP set-up (scalings, step
    sizes, factor) is computed once here and carried through the loop. ``gamma`` holds
    the reference-filter constants of eq. 163 (0: the setpoint itself). ``terminal`` is
    the terminal cost the design computed (:mod:`jaxmpc.terminal`: the LQ cost-to-go or
    eq. 155's weight), else None (an r×r w∞ in W_E). ``Gamma_m`` is Γd of measured
    disturbances fed forward (None without): the prediction's S_d then has their
    columns after S_η's, d(k) = [e_f(k); d_m(k)]. With controlled outputs (the model's
    ``Cr``), ``prediction`` and the weights are those of z = Cz x̂ + z_offset e_f (Cz on
    the estimator's states), and ``bounds_prediction`` is that of the bounded outputs
    when they are the measured ones (None: the bounds are on ``prediction``'s outputs).

    Attributes
    ----------
    Phi, Gamma, C, L : array
        The estimator's model and predictor gain.
    alpha, gamma : array
        The innovation-filter and reference-filter constants.
    prediction : Prediction
        The prediction matrices.
    weights : MPCWeights
        The block weights W_E and W_U.
    qp : QPSetup
        The QP's set-up.
    u_bounds, du_bounds, y_bounds : tuple
        The stacked (low, high) bounds.
    f_slack : array
        The slack's linear weight (soft outputs).
    status : int array
        The design status; 0 means usable.
    terminal : array or None
        The computed terminal cost.
    Gamma_m : array or None
        Γd of the measured disturbances fed forward.
    Cz, z_offset : array or None
        The controlled outputs' map.
    bounds_prediction : Prediction or None
        The bounded outputs' prediction, where it is not ``prediction``.
    """

    Phi: jax.Array
    Gamma: jax.Array
    C: jax.Array
    L: jax.Array
    alpha: jax.Array
    gamma: jax.Array
    prediction: Prediction
    weights: MPCWeights
    qp: QPSetup
    u_bounds: tuple
    du_bounds: tuple
    y_bounds: tuple
    f_slack: jax.Array
    status: jax.Array
    terminal: TerminalCost | None = None
    Gamma_m: jax.Array | None = None
    Cz: jax.Array | None = None
    z_offset: jax.Array | None = None
    bounds_prediction: Prediction | None = None

    @property
    def soft(self) -> bool:
        """Whether the output constraints are soft (the QP has the slack ε)."""
        return self.qp.A.shape[1] > self.prediction.S_u.shape[1]

    @property
    def output_rows(self) -> np.ndarray:
        """Indices of the bounded predictions ŷ(k+j|k), j = p1…p (eq. 159), in Ŷ."""
        return window_rows(self.qp.A.shape[0] - 2 * self.prediction.S_u.shape[1], self.soft,
                           self.bounded.S_x.shape[0])

    @property
    def bounded(self) -> Prediction:
        """The predictions of the bounded outputs."""
        return self.prediction if self.bounds_prediction is None else self.bounds_prediction

    @property
    def tracked(self) -> int:
        """The number of tracked outputs (the controlled ones, r_c, or the measured, r)."""
        return self.C.shape[0] if self.Cz is None else self.Cz.shape[0]


def window_rows(rows: int, soft: bool, total: int) -> np.ndarray:
    """Return the last rows of a prediction vector that carry bounds.

    The last rows of a prediction vector of ``total`` entries that carry bounds, read
    off the number of QP ``rows`` they take (two per row and one slack row when soft).
    """
    count = (rows - 1) // 2 if soft else rows
    return np.arange(total - count, total)


def horizon_window(p: int, p1: int, size: int) -> np.ndarray:
    """Return the indices of steps p1…p of a stacked prediction with ``size`` entries per step."""
    p1 = _checks.check_positive_int("p1", p1)
    if p1 > p:
        raise ValueError(f"p1 = {p1} may not exceed the prediction horizon p = {p}")
    return np.arange((p1 - 1) * size, p * size)


def mpc_design(model: LinearModel | AugmentedModel, noise: Noise | None, p: int, q: int | None, w_e, w_du,
               w_inf, alpha, u_bounds, du_bounds, y_bounds, *, blocks=None, p1=1, gamma=0.0,
               soft_outputs=True, slack_weight=1e2, feedforward=False, output_bounds="controlled",
               terminal: str | None = None, observer=None) -> MPCParams:
    """Design conventional MPC.

    Kalman predictor gain L (eqs. 46–47), predictions with the innovation bias (eqs.
    172–174), weights (178–179), the QP Hessian (183) and constraint rows (194, corrected)
    with its set-up. Bounds are (low, high) pairs per step (m, m and r entries; ±inf for
    none), repeated over the horizons. ``terminal`` names the terminal weight
    (:mod:`jaxmpc.terminal`): ``"output"``, the r×r weight ``w_inf`` on the last predicted
    error (eq. 178; the default when ``w_inf`` is given); ``"lq"``, the LQ cost-to-go on
    [x̂(k+p|k) − x_s; u(k+p−1|k) − u_s] computed by the design (the default with
    ``w_inf=None``; needs w_du positive definite, not Φ stable; with q = p the unconstrained
    MPC is the infinite-horizon LQ law); or ``"lyapunov"``, the state weight of eq. 155, w∞
    = Cᵀ w_e C + Φᵀ w∞ Φ (Φ stable). The computed ones take ``w_inf=None``. Give the control
    horizon ``q`` or, with ``q=None``, input ``blocks`` (eqs. 147–150, Remark 7: u and Δu
    bounds then apply to the block moves). Output bounds hold over the window j = ``p1``…p
    (eq. 159). ``gamma`` (a scalar or one per output, 0 ≤ γ < 1) filters the setpoint
    trajectory (eq. 163). Zone control (Remark 8): give an output a zero weight in ``w_e``
    and ``w_inf`` and bounds in ``y_bounds``, and it is kept in its zone instead of at a
    setpoint.

    Output bounds are soft by default (:func:`~jaxmpc.prediction.soften_output_rows`,
    penalty ``slack_weight``), so noise or mismatch never makes the QP infeasible;
    input and rate bounds are always hard. The penalty is exact (soft = hard when the
    hard problem is feasible) once it exceeds the output multipliers; raise it if
    ``info.slack`` is positive where the bounds could be met. The default interior-point
    solver does not mind large values (quadruple-tank loop: 1e2 and 1e4 cost the same
    and never fall back); the ADMM method slows down with them.

    With an :class:`~jaxmpc.AugmentedModel` (output, input or disturbance bias) and
    ``noise`` and ``alpha`` None, the predictions are those of the augmented model
    (eqs. 142–145) driven by its raw innovation e_a(k) (α = 0), with the augmented
    Kalman gain (eqs. 110–113, corrected).

    ``feedforward=True`` measures the disturbances d of the model's Γd (a
    :class:`~jaxmpc.LinearModel` with ``Gamma_d``): the estimator adds Γd d(k) (eq. 6),
    the predictions hold d(k) over the horizon (eqs. 6–7 with d known: S_m =
    [C Σ_{i<j} Φⁱ Γd] beside S_η), and so do the targets; :func:`mpc_step` then takes
    ``d=d(k)`` (:func:`~jaxmpc.closed_loop`'s ``measured=True``).

    A model with controlled outputs z = C_r x (``Cr``; the notes' Example 1) is
    controlled on z: ``w_e``, ``w_inf``, ``gamma`` and the setpoints are z's, the
    predictions ẑ = C_r x̂ (+ e_f where a controlled output is measured, eq. 159), and
    ``y_bounds`` hold on z (``output_bounds="controlled"``) or on the measured outputs
    (``"measured"``).

    ``observer`` replaces the Kalman predictor gain, as in :func:`lqg_design` (a given
    L, ``jm.Poles``, or ``"open_loop"``; ``noise`` may then be None).

    Called eagerly, the design is one compiled program (its inputs are checked first).

    Parameters
    ----------
    model : LinearModel or AugmentedModel
        The controller's model.
    noise : Noise or None
        The covariances of the Kalman gain; None with an
        :class:`~jaxmpc.AugmentedModel` or a non-Kalman ``observer``.
    p : int
        Prediction horizon.
    q : int or None
        Control horizon (None: ``blocks`` decides).
    w_e : (r, r) array_like
        Error weight w_e, symmetric positive semi-definite.
    w_du : (m, m) array_like
        Move weight w_Δu, symmetric positive semi-definite.
    w_inf : (r, r) array_like or None
        Terminal weight on the last predicted error (``terminal="output"``).
    alpha : float or (r,) array_like
        Innovation-filter constant(s) α of eq. 95.
    u_bounds, du_bounds, y_bounds : tuple of array_like
        (low, high) per step for u, Δu and the outputs.
    blocks : sequence of int, optional
        Input blocking (moves held over the blocks' lengths).
    p1 : int
        First step of the output bounds' window.
    gamma : float or (r,) array_like
        Reference-filter constant(s) of eq. 163.
    soft_outputs : bool
        Soften the output bounds by a slack.
    slack_weight : float
        The slack's weight.
    feedforward : bool
        Measure the model's disturbances and feed them forward.
    output_bounds : {"controlled", "measured"}
        Which outputs ``y_bounds`` bound.
    terminal : {"output", "lq", "lyapunov"}, optional
        The terminal weight (module :mod:`jaxmpc.terminal`).
    observer : str, array_like or Poles, optional
        Replaces the Kalman gain.

    Returns
    -------
    MPCParams
        The design, with its status.
    """
    if feedforward and (not isinstance(model, LinearModel) or model.Gamma_d is None):
        raise ValueError("feedforward=True needs a LinearModel with Gamma_d (the measured disturbances' input)")
    if output_bounds not in OUTPUT_BOUNDS:
        raise ValueError(f"output_bounds must be one of {OUTPUT_BOUNDS}, got {output_bounds!r}")
    kind, gain, (est, *_) = design_observer(observer, model, noise, alpha, "mpc_design")
    m = est.m
    r = est.r if est.Cr is None else est.Cr.shape[0]  # the tracked outputs
    bounded = r if output_bounds == "controlled" else est.r
    _checks.weight("w_e", w_e, r, est.Phi.dtype)
    _checks.weight("w_du", w_du, m, est.Phi.dtype)
    terminal = terminal_kind(terminal, w_inf)
    if terminal == "lq":
        _checks.check_pd("w_du", w_du, "terminal='lq' makes the terminal weight an LQ cost-to-go with input "
                         "weight w_du")
    elif terminal == "output":
        _checks.weight("w_inf", w_inf, r, est.Phi.dtype)
    _checks.check_filter_constant("gamma", gamma, r)
    for name, pair, size in (("u_bounds", u_bounds, m), ("du_bounds", du_bounds, m),
                             ("y_bounds", y_bounds, bounded)):
        _checks.check_bounds(name, pair, size)
    blocks = None if blocks is None else tuple(int(b) for b in blocks)
    validate_horizons(p, q, blocks)  # before tracing: the design is traced with them
    return _mpc_design_jit(model, noise, w_e, w_du, w_inf, alpha, u_bounds, du_bounds, y_bounds, gamma,
                           slack_weight, p=p, q=q, blocks=blocks, p1=p1, soft_outputs=bool(soft_outputs),
                           feedforward=bool(feedforward), output_bounds=output_bounds, terminal=terminal,
                           observer=kind, gain=gain)


OUTPUT_BOUNDS = ("controlled", "measured")


def terminal_kind(terminal, w_inf) -> str:
    """Return the terminal weight's name, checked against ``w_inf``.

    The terminal weight's name (:data:`~jaxmpc.terminal.TERMINALS`), checked against
    ``w_inf``: given for "output" (its default), None for the computed "lq" (the
    default without it) and "lyapunov".
    """
    if terminal is None:
        return "lq" if w_inf is None else "output"
    if terminal not in TERMINALS:
        raise ValueError(f"terminal must be one of {TERMINALS}, got {terminal!r}")
    if (terminal == "output") == (w_inf is None):
        need = "an r×r w_inf" if terminal == "output" else "w_inf=None (the design computes the weight)"
        raise ValueError(f"terminal={terminal!r} takes {need}")
    return terminal


def _mpc_design(model, noise, w_e, w_du, w_inf, alpha, u_bounds, du_bounds, y_bounds, gamma, slack_weight, *,
                p, q, blocks, p1, soft_outputs, feedforward, output_bounds, terminal, observer, gain=None) -> MPCParams:
    augmented = isinstance(model, AugmentedModel)
    disturbances = disturbance_status(model) if augmented else Status.SOLVED
    model, noise, Gamma_beta, C_eta = estimator_model(model, noise, alpha, "mpc_design",
                                                      needs_noise=observer == "kalman")
    L, observer_status = predictor_gain(observer, gain, model, noise)
    if augmented:
        pred = augmented_prediction(model.Phi, model.Gamma, model.C, L, p, q, blocks=blocks)
    else:
        pred = innovation_bias_prediction(model.Phi, model.Gamma, model.C, p, q, blocks=blocks, L=L)
    dtype = model.Phi.dtype
    Gamma_m = jnp.asarray(model.Gamma_d, dtype) if feedforward else None
    # How d(k) enters the state predictions: L e_f, and Γd d_m when measured.
    disturbance_gain = L if Gamma_m is None else jnp.concatenate([L, Gamma_m], axis=1)
    n = Gamma_beta.shape[0]
    states = None
    if terminal != "output" or model.Cr is not None or feedforward:
        states = state_prediction(model.Phi, model.Gamma, disturbance_gain, p, q, blocks=blocks,
                                  first_step_only=augmented)
    if feedforward:  # S_m = [C Σ_{i<j} Φⁱ Γd] beside S_η: the measured columns seen through C
        S_m = output_prediction(states, model.C).S_d[:, model.r:]
        pred = pred._replace(S_d=jnp.concatenate([pred.S_d, S_m], axis=1))
    Cz = z_offset = bounds_pred = None
    tracked = model.C[:, :n]
    if model.Cr is not None:  # predictions and weights on z = C_r x̂ (+ the offsets of measured ones)
        tracked = model.Cr[:, :n]
        bias_map = measured_bias_map(model.C[:, :n], tracked)
        Cz = model.Cr.at[:, n + Gamma_beta.shape[1]:].set(bias_map @ C_eta) if augmented else model.Cr
        z_offset = jnp.zeros_like(bias_map) if augmented else bias_map
        offset = jnp.concatenate([z_offset, jnp.zeros((z_offset.shape[0], disturbance_gain.shape[1] - model.r),
                                                       dtype)], axis=1)
        bounds_pred = pred if output_bounds == "measured" else None
        pred = output_prediction(states, Cz, offset)
    r_z = tracked.shape[0]
    terminal_cost = None
    if terminal != "output":
        terminal_cost = terminal_cost_design(model.Phi[:n, :n], model.Gamma[:n], tracked, jnp.asarray(w_e, dtype),
                                             jnp.asarray(w_du, dtype), states, pred.expand, terminal)
        w_inf = jnp.zeros((r_z, r_z), dtype)  # the terminal cost holds the stage at k+p
    weights = mpc_weights(w_e, w_du, w_inf, p, pred.S_u.shape[1] // model.m)
    H = move_hessian(pred, weights, terminal_cost)
    bounded = pred if bounds_pred is None else bounds_pred
    rows = horizon_window(p, p1, bounded.S_x.shape[0] // p)
    A = mpc_constraint_matrix(bounded, rows)
    u_bounds, du_bounds, y_bounds = (tuple(jnp.asarray(b, dtype) for b in pair)
                                     for pair in (u_bounds, du_bounds, y_bounds))
    zeros_x, zeros_d, zeros_m = (jnp.zeros(size, dtype) for size in (model.n, pred.S_d.shape[1], model.m))
    lower, upper = mpc_constraint_bounds(bounded, zeros_x, zeros_d, zeros_m, u_bounds, du_bounds, y_bounds, rows)
    n_y = rows.shape[0]
    f_slack = jnp.zeros(H.shape[0], dtype)
    if soft_outputs:
        H, A, f_slack = soften_output_rows(H, A, n_y, jnp.asarray(slack_weight, dtype))
        lower, upper = soften_output_bounds(lower, upper, n_y)
    setup = qp_setup(H, A, lower, upper)
    alpha = jnp.broadcast_to(jnp.asarray(0.0 if augmented else 1.0 if alpha is None else alpha, dtype), (model.r,))
    gamma = jnp.broadcast_to(jnp.asarray(gamma, dtype), (r_z,))
    status = jnp.maximum(observer_status, disturbances)
    status = status if terminal_cost is None else jnp.maximum(status, terminal_cost.status)
    return MPCParams(model.Phi, model.Gamma, model.C, L, alpha, gamma, pred, weights, setup,
                     u_bounds, du_bounds, y_bounds, f_slack, status, terminal_cost, Gamma_m, Cz, z_offset, bounds_pred)


def move_hessian(pred: Prediction, weights: MPCWeights, terminal: TerminalCost | None):
    """Return the QP Hessian in the moves: eq. 183, plus the terminal cost's 2 Mᵀ P M."""
    H = mpc_hessian(pred, weights)
    return H if terminal is None else H + terminal_hessian(terminal)


def linear_term(params: MPCParams, x_hat, d, u_prev, R):
    """F(k) of eq. 184, plus the terminal cost's term for the target of y_r(k+p|k)."""
    F = mpc_linear_term(params.prediction, params.weights, x_hat, d, u_prev, R)
    if params.terminal is None:
        return F
    gain = params.L if params.Gamma_m is None else jnp.concatenate([params.L, params.Gamma_m], axis=1)
    tracked, offset = ((params.C, jnp.eye(params.C.shape[0], dtype=params.C.dtype)) if params.Cz is None
                       else (params.Cz, params.z_offset))
    return F + terminal_linear_term(params.terminal, params.Phi, params.Gamma, tracked, gain, x_hat, d,
                                    R[-params.tracked:], offset)


_mpc_design_jit = jit(_mpc_design, level=0, one_problem=True,
                      static_argnames=("p", "q", "blocks", "p1", "soft_outputs", "feedforward", "output_bounds",
                                       "terminal", "observer"))


def mpc_init(params: MPCParams, x_hat0=None, u_prev=None) -> MPCState:
    """Return the initial state: x̂(0|−1) and u(−1) (zeros by default), e_f = 0 and an empty working set.

    Parameters
    ----------
    params : MPCParams
        The design.
    x_hat0 : array_like, optional
        The initial estimate.
    u_prev : array_like, optional
        The input before the first sample.

    Returns
    -------
    MPCState
        The controller's initial state.
    """
    dtype = params.Phi.dtype
    n, m, r = params.Phi.shape[0], params.Gamma.shape[1], params.C.shape[0]
    n_u, n_rows = params.qp.A.shape[1], params.qp.A.shape[0]
    x_hat0 = jnp.zeros(n, dtype) if x_hat0 is None else jnp.asarray(x_hat0, dtype)
    u_prev = jnp.zeros(m, dtype) if u_prev is None else jnp.asarray(u_prev, dtype)
    n_moves = params.prediction.S_u.shape[1] // m
    plan = jnp.concatenate([jnp.tile(u_prev, n_moves), jnp.zeros(n_u - n_moves * m, dtype)])
    return MPCState(x_hat0, jnp.zeros(r, dtype), u_prev, plan, jnp.zeros(n_rows, dtype), qp_working_set(params.qp),
                    jnp.array(False))


def mpc_step(params: MPCParams, state: MPCState, y, r, *, qp_method="auto", d=None):
    """Compute one sample of conventional MPC.

    The law is:

    e(k) = y(k) − C x̂(k|k−1);  e_f(k) = α e_f(k−1) + (1 − α) e(k)        (44, 95)
    U_f = argmin ½ Uᵀ H U + F(k)ᵀ U  s.t. the rows of eq. 194            (182–194)
    u(k) = first move of U_f;  x̂(k+1|k) = Φ x̂ + Γ u(k) + L e(k)           (45)

    with R(k) the reference trajectory of eq. 163 (r(k) itself for γ = 0), or, given
    ``r`` as a (p, r) array of the setpoints ahead r(k+1…k+p) (setpoint preview:
    :func:`~jaxmpc.closed_loop`'s ``preview``, :func:`~jaxmpc.mpc_controller`'s),
    R(k) = those setpoints (γ is not applied to a preview). The QP is warm-started from the previous plan
    shifted by one move. If it fails, ``info.fallback`` is set and the previous plan,
    shifted, is applied, or before any QP has solved the unconstrained move (and
    ``info.unplanned``), either clipped to the Δu and u bounds; u(k) is never NaN. ``qp_method`` is
    :func:`~jaxmpc.qp_solve`'s ``method``: with "auto", a design that is a constant of
    the traced loop (closed over, as in the README) and has a positive-definite Hessian
    compiles the dual active-set method alone, a fraction of the program. A design with
    ``feedforward`` takes the measured disturbance ``d`` = d(k) (eqs. 6–7 with d known).

    Parameters
    ----------
    params : MPCParams
        The design.
    state : MPCState
        The controller's state.
    y : (r,) array_like
        The measurement y(k).
    r : (r,) or (p, r) array_like
        The setpoint, or the setpoints ahead.
    qp_method : str
        :func:`~jaxmpc.qp_solve`'s ``method``.
    d : (n_d,) array_like, optional
        The measured disturbance, for a design with feedforward.

    Returns
    -------
    u : (m,) array
        The input u(k).
    state : MPCState
        The next state.
    info : MPCInfo
        What the sample reports.
    """
    e, e_f = innovation(params, state, y)
    disturbance = _disturbance_signal(params, e_f, d)
    F, lower, upper = affine(partial(_qp_vectors, params), state.x_hat, disturbance, state.u_prev, r, y)
    u, state, info = solve_move_plan(params, state, e, F, lower, upper, qp_method)
    x_hat = predicted_state(params, state, u, e, d)
    return u, state._replace(x_hat=x_hat, e_f=e_f, u_prev=u), info


def tracked_output(params: MPCParams, x_hat, d, y):
    """Return the tracked outputs now, for eq. 163's filter.

    y(k), or the estimate of the controlled outputs Cz x̂(k|k−1) + z_offset e_f(k).
    """
    if params.Cz is None:
        return y
    return mv(params.Cz, x_hat) + mv(params.z_offset, d[:params.z_offset.shape[1]])


def _disturbance_signal(params: MPCParams, e_f, d):
    """Return the d(k) of the predictions: e_f(k), or [e_f(k); d_m(k)] with feedforward."""
    d = measured_disturbance(params, d)
    return e_f if d is None else jnp.concatenate([e_f, d])


def _qp_vectors(params: MPCParams, x_hat, e_f, u_prev, r, y):
    """(F, lower, upper) of :func:`mpc_step`'s QP (eqs. 163, 184, 194), affine in the signals.

    The step forms them as one product (:func:`~jaxmpc._linalg.affine`) in place of seven
    products with the prediction matrices and the bounds' concatenations.
    """
    R = reference(params, r, tracked_output(params, x_hat, e_f, y))
    F = linear_term(params, x_hat, e_f, u_prev, R)
    rows = params.output_rows
    lower, upper = mpc_constraint_bounds(params.bounded, x_hat, e_f, u_prev, params.u_bounds, params.du_bounds,
                                         params.y_bounds, rows)
    if params.soft:
        F, lower, upper = soften_qp_vectors(F, lower, upper, params.f_slack, rows.shape[0])
    return F, lower, upper


def reference(params: MPCParams, r, y):
    """R(k) over the horizon.

    Eq. 163 from the setpoint r(k) and the current tracked output ``y``, or a (p, r) preview
    of the setpoints ahead stacked as it is.
    """
    outputs = params.tracked
    p = params.prediction.S_x.shape[0] // outputs
    if r.ndim == 2:
        if r.shape != (p, outputs):
            raise ValueError(f"a setpoint preview must have shape ({p}, {outputs}) (p, r), got {r.shape}")
        return r.reshape(-1)
    return reference_trajectory(r, y, params.gamma, p)


# The unconstrained law builds on this module's design; its names are this module's too.
from .mpc_unconstrained import MPCGains, mpc_unconstrained_gains, mpc_unconstrained_step  # noqa: E402
