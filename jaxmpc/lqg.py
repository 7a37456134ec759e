"""The offset-free LQG controller of §3.5 (eqs. 44–57, 86–119) as pure ``init``/``step`` functions.

The LQ gain, a Kalman predictor or filter (or another observer), and steady-state targets
from the innovation bias or the states of a disturbance model.
"""

from __future__ import annotations

import functools
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _checks
from ._compile import jit
from .kalman import solve_kalman_filter
from .model import AugmentedModel, LinearModel, Noise, disturbance_status
from .riccati import solve_lqr
from .targets import TargetDesign, measured_bias_map, steady_state_target, target_design
from .estimators import (design_observer, estimator_model, innovation, measured_disturbance, predicted_state,
                         predictor_gain)

__all__ = ["ESTIMATORS", "lqg_design", "lqg_init", "lqg_step", "LQGInfo", "LQGParams", "LQGState"]


class LQGParams(NamedTuple):
    """The designed offset-free LQG controller: its gains, estimator, targets and status.

    LQ gain G (on the plant states), the estimator (its model Φ, Γ, C — augmented
    with the disturbance states when a disturbance model is used — its predictor gain L
    and, for the current-state filter, its gain Lc; zeros for the predictor), the
    innovation-filter constants α (eq. 95), the disturbance couplings Γβ and Cη of the
    targets (eqs. 114–115; zero columns without a disturbance model), the target factors,
    and the design status (the worst of the LQR, Kalman and target statuses; 0 means
    usable). ``Cr`` (on the plant states) and ``bias_map`` are set when the model's
    controlled outputs are not its measured ones (:class:`~jaxmpc.LinearModel`'s
    ``Cr``): the targets then place z = C_r x on r (:func:`~jaxmpc.targets.measured_bias_map`).
    ``Gamma_m`` is Γd of measured disturbances fed forward (None without).

    Attributes
    ----------
    Phi, Gamma, C : array
        The estimator's model (augmented under a disturbance model).
    G : (m, n) array
        The LQ gain on the plant states.
    L : array
        The predictor gain.
    alpha : (r,) array
        The innovation-filter constants α.
    targets : TargetDesign
        The factored target system.
    status : int array
        The design status; 0 means usable.
    Lc : array
        The current-state filter gain (zeros for the predictor).
    Gamma_beta, C_eta : array
        The disturbance couplings Γβ and Cη of the targets.
    Cr, bias_map : array or None
        The controlled outputs and their measured-offset map.
    Gamma_m : array or None
        Γd of the measured disturbances fed forward.
    """

    Phi: jax.Array
    Gamma: jax.Array
    C: jax.Array
    G: jax.Array
    L: jax.Array
    alpha: jax.Array
    targets: TargetDesign
    status: jax.Array
    Lc: jax.Array
    Gamma_beta: jax.Array
    C_eta: jax.Array
    Cr: jax.Array | None = None
    bias_map: jax.Array | None = None
    Gamma_m: jax.Array | None = None


class LQGState(NamedTuple):
    """x̂(k|k−1) (augmented with β̂, η̂ under a disturbance model), the filtered innovation e_f(k−1).

    Attributes
    ----------
    x_hat : array
        x̂(k|k−1).
    e_f : (r,) array
        e_f(k−1).
    """

    x_hat: jax.Array
    e_f: jax.Array


class LQGInfo(NamedTuple):
    """What one sample of LQG reports besides its move: the innovation e(k) and the target (x_s, u_s).

    Attributes
    ----------
    e : (r,) array
        The innovation e(k).
    x_s : (n,) array
        The state target.
    u_s : (m,) array
        The input target.
    """

    e: jax.Array
    x_s: jax.Array
    u_s: jax.Array


ESTIMATORS = ("predictor", "filter")


def _accepts_old_order(design):
    """Keep calls of lqg_design's earlier signature, (model, Wx, Wu, noise=None, alpha=None), working for a release.

    Each warns (``DeprecationWarning``): a second positional argument that is neither a
    :class:`~jaxmpc.Noise` nor None is Wx, and ``Wx=``/``Wu=`` are w_x, w_u.
    """
    @functools.wraps(design)
    def wrapper(model, *args, **kwargs):
        old_order = bool(args) and args[0] is not None and not isinstance(args[0], Noise)
        old_names = [name for name in ("Wx", "Wu") if name in kwargs]
        if old_order or old_names:
            warnings.warn("lqg_design(model, Wx, Wu, noise, alpha) is deprecated; use lqg_design(model, noise, "
                          "w_x, w_u, alpha), the order of the MPC designs", DeprecationWarning, stacklevel=2)
            given = {"w_" + name[1].lower(): kwargs.pop(name) for name in old_names}
            positional = {}
            if old_order:
                if len(args) > 4:
                    raise TypeError(f"lqg_design() takes at most 5 positional arguments, got {len(args) + 1}")
                positional, args = dict(zip(("w_x", "w_u", "noise", "alpha"), args)), ()
            twice = sorted(set(positional) & (set(given) | set(kwargs)) | set(given) & set(kwargs))
            if twice:
                raise TypeError(f"lqg_design() got multiple values for {twice}")
            kwargs.update(given, **positional)
            if not args:
                kwargs.setdefault("noise", None)
        return design(model, *args, **kwargs)
    return wrapper


@_accepts_old_order
def lqg_design(model: LinearModel | AugmentedModel, noise: Noise | None, w_x, w_u, alpha=None, *,
               estimator: str = "predictor", feedforward: bool = False, observer=None) -> LQGParams:
    """Design an offset-free LQG controller of §3.5 (eqs. 44–57, 86–119).

    G from the LQ problem (w_x, w_u: the notes' W_x, W_u) on the plant states (eqs. 39–40) and the
    steady-state Kalman gains of the estimator for ``noise`` — the predictor L
    (eqs. 46–47, ``estimator="predictor"``) or the current-state filter Lc (eqs. 51–56,
    corrected, ``estimator="filter"``). Offset-free action comes from either

    * a :class:`~jaxmpc.LinearModel` with the innovation bias (eqs. 95–103): α (a scalar
      or one per output, 0 ≤ α < 1) filters the innovation, e_f(k) = α e_f(k−1) +
      (1 − α) e(k); ``alpha=1`` (the default) switches it off and leaves plain LQG
      tracking, which has an offset under plant mismatch; or
    * an :class:`~jaxmpc.AugmentedModel` (output, input or disturbance bias, eqs.
      104–115; from :func:`~jaxmpc.output_bias` and friends) with ``noise`` and
      ``alpha`` None: the augmented Kalman gain estimates β and η, and the targets are
      those of eqs. 114–115.

    ``feedforward=True`` measures the disturbances d of the model's Γd: the estimator
    adds Γd d(k) (eq. 6) and the targets hold it (w_s + Γd d, eqs. 84–85 with d known);
    :func:`lqg_step` then takes ``d=d(k)`` (:func:`~jaxmpc.closed_loop`'s ``measured``).

    ``observer`` replaces the Kalman gain (:mod:`jaxmpc.observers`; ``noise`` may then be
    None): a given predictor gain L (an identified innovations model, eqs. 10–16),
    ``jm.Poles([...])`` for the estimator poles of eq. 65, or ``"open_loop"`` for L = 0
    (eq. 66, Φ stable); the status says where Φ − L C is not stable.

    Called eagerly, the design is one compiled program (its inputs are checked first).

    Parameters
    ----------
    model : LinearModel or AugmentedModel
        The controller's model.
    noise : Noise or None
        The covariances that the Kalman gain is designed for; None with an
        :class:`~jaxmpc.AugmentedModel` (it carries its own) or a non-Kalman ``observer``.
    w_x : (n, n) array_like
        State weight of the LQ problem, symmetric positive semi-definite.
    w_u : (m, m) array_like
        Input weight of the LQ problem, symmetric positive definite.
    alpha : float or (r,) array_like, optional
        Innovation-filter constant(s) α of eq. 95; None (or 1) switches the filter off.
    estimator : {"predictor", "filter"}
        The Kalman predictor or the current-state filter.
    feedforward : bool
        Measure the model's disturbances d and feed them forward.
    observer : str, array_like or Poles, optional
        Replaces the Kalman gain ("kalman", "open_loop", an n×r gain L or ``jm.Poles``).

    Returns
    -------
    LQGParams
        The design, with its status.
    """
    if estimator not in ESTIMATORS:
        raise ValueError(f"estimator must be one of {ESTIMATORS}, got {estimator!r}")
    kind, gain, (est, *_) = design_observer(observer, model, noise, alpha, "lqg_design", estimator)
    if feedforward and est.Gamma_d is None:
        raise ValueError("feedforward=True needs a model with Gamma_d (the measured disturbances' input)")
    for name, weight in (("w_x", w_x), ("w_u", w_u)):
        weight = _checks.as_array(name, weight, None, ndim=2)
        _checks.check_symmetric(name, weight)
        _checks.check_psd(name, weight)
    return _lqg_design_jit(model, noise, w_x, w_u, alpha, gain, estimator=estimator, feedforward=bool(feedforward),
                           observer=kind)


def _lqg_design(model, noise, w_x, w_u, alpha, gain=None, *, estimator, feedforward, observer="kalman") -> LQGParams:
    est, est_noise, Gamma_beta, C_eta = estimator_model(model, noise, alpha, "lqg_design",
                                                        needs_noise=observer == "kalman")
    dtype = est.Phi.dtype
    n = Gamma_beta.shape[0]
    Phi, Gamma, C = est.Phi[:n, :n], est.Gamma[:n], est.C[:, :n]
    lq = solve_lqr(Phi, Gamma, w_x, w_u)
    if estimator == "filter":
        kf = solve_kalman_filter(est.Phi, est.C, est_noise.R1, est_noise.R2, est_noise.R12)
        L, Lc, observer_status = kf.L, kf.Lc, kf.status
    else:
        L, observer_status = predictor_gain(observer, gain, est, est_noise)
        Lc = jnp.zeros_like(L)
    Cr = None if est.Cr is None else est.Cr[:, :n]
    targets = target_design(Phi, Gamma, C if Cr is None else Cr)
    alpha = jnp.broadcast_to(jnp.asarray(1.0 if alpha is None else alpha, dtype), (est.r,))
    status = jnp.maximum(jnp.maximum(lq.status, observer_status), targets.status)
    if isinstance(model, AugmentedModel):
        status = jnp.maximum(status, disturbance_status(model))
    return LQGParams(est.Phi, est.Gamma, est.C, lq.G, L, alpha, targets, status, Lc, Gamma_beta, C_eta, Cr,
                     None if Cr is None else measured_bias_map(C, Cr),
                     jnp.asarray(est.Gamma_d, dtype) if feedforward else None)


_lqg_design_jit = jit(_lqg_design, level=0, one_problem=True, static_argnames=("estimator", "feedforward", "observer"))


def lqg_init(params: LQGParams, x_hat0=None) -> LQGState:
    """Return the initial state: x̂(0|−1) (zeros by default; estimator-sized) and e_f = 0.

    Parameters
    ----------
    params : LQGParams
        The design.
    x_hat0 : array_like, optional
        The initial estimate.

    Returns
    -------
    LQGState
        The controller's initial state.
    """
    n, r = params.Phi.shape[0], params.C.shape[0]
    x_hat0 = jnp.zeros(n, params.Phi.dtype) if x_hat0 is None else jnp.asarray(x_hat0, params.Phi.dtype)
    return LQGState(x_hat0, jnp.zeros(r, params.Phi.dtype))


def lqg_step(params: LQGParams, state: LQGState, y, r, *, d=None):
    """Compute one sample of the offset-free LQG law.

    The law is:

    e(k) = y(k) − C x̂(k|k−1)                                   (44, 110 corrected)
    e_f(k) = α e_f(k−1) + (1 − α) e(k)                          (95)
    x̂(k|k) = x̂(k|k−1) + Lc e(k) = [x̂; β̂; η̂]                    (53; Lc = 0: predictor)
    u_s, x_s from eqs. 102–103 (innovation bias) or 114–115 (β̂, η̂ of x̂(k|k))
    u(k) = u_s − G (x̂(k|k) − x_s − Lc e_f)                      (86)
    x̂(k+1|k) = Φ x̂(k|k−1) + Γ u(k) + L e(k)                    (45, 111 corrected)

    The Lc e_f shift puts the target where the filtered estimate settles, so the filter
    form is offset-free too. With controlled outputs z = C_r x (the model's ``Cr``), r
    is their setpoint and the targets solve r = C_r x_s + M v_s (eqs. 71–77 with K_u on
    C_r; M of :func:`~jaxmpc.targets.measured_bias_map`). A design with ``feedforward``
    takes the measured disturbance ``d`` = d(k): Γd d joins w_s and eq. 45.

    Parameters
    ----------
    params : LQGParams
        The design.
    state : LQGState
        The controller's state.
    y : (r,) array_like
        The measurement y(k).
    r : (r,) array_like
        The setpoint.
    d : (n_d,) array_like, optional
        The measured disturbance d(k), for a design with feedforward.

    Returns
    -------
    u : (m,) array
        The input u(k).
    state : LQGState
        The next state.
    info : LQGInfo
        The innovation and the targets.
    """
    n, s = params.Gamma_beta.shape
    d = measured_disturbance(params, d)
    e, e_f = innovation(params, state, y)
    x_now = state.x_hat + params.Lc @ e
    x, beta, eta = x_now[:n], x_now[n:n + s], x_now[n + s:]
    Gamma, C = params.Gamma[:n], params.C[:, :n]
    if s + params.C_eta.shape[1]:  # eqs. 114–115
        w_s, v_s = params.Gamma_beta @ beta, params.C_eta @ eta
    else:  # eqs. 100–103
        w_s, v_s = params.L[:n] @ e_f, e_f
    if params.Cr is not None:  # the controlled outputs z = C_r x on r
        C, v_s = params.Cr, params.bias_map @ v_s
    if d is not None:
        w_s = w_s + params.Gamma_m[:n] @ d
    x_s, u_s = steady_state_target(params.targets, Gamma, C, r, w_s, v_s)
    u = u_s - params.G @ (x - x_s - params.Lc[:n] @ e_f)
    x_hat = predicted_state(params, state, u, e, d)
    return u, LQGState(x_hat, e_f), LQGInfo(e, x_s, u_s)


