"""The estimator side shared by every controller (notes §3.4, eqs. 44–57, 95; §2.2, eqs. 10–16; eq. 65).

The estimator's model for a plain or disturbance-augmented model, its predictor gain
(Kalman, or an observer of :mod:`jaxmpc.observers`), the innovation and its filter, the
predicted state, and measured disturbances fed forward.
"""

from __future__ import annotations


import jax.numpy as jnp
import numpy as np

from . import _checks
from .kalman import solve_kalman_predictor
from .model import AugmentedModel, LinearModel, Noise, validate_model, validate_noise
from .observers import estimator_gain, observer_spec


def estimator_model(model, noise, alpha, name, needs_noise=True):
    """(model, noise, Γβ, Cη) of the estimator for a plain or augmented model.

    An :class:`AugmentedModel` carries its noise, and its disturbance states replace the
    innovation bias, so ``noise`` and ``alpha`` must then be None. A LinearModel needs
    ``noise`` where the estimator is a Kalman gain (``needs_noise``); otherwise it may
    be None.
    """
    if isinstance(model, AugmentedModel):
        if noise is not None or alpha is not None:
            raise ValueError(f"{name}: an AugmentedModel carries its noise and estimates its "
                             "disturbances; pass noise=None and alpha=None")
        return model.model, model.noise, model.Gamma_beta, model.C_eta
    if noise is None and needs_noise:
        raise ValueError(f"{name}: noise is required with a LinearModel and a Kalman observer")
    model = validate_model(model)
    if alpha is not None:
        _checks.check_filter_constant("alpha", alpha, model.r)
    dtype = model.Phi.dtype
    noise = None if noise is None else validate_noise(noise, model.n, model.r, dtype=dtype)
    return model, noise, np.zeros((model.n, 0), dtype), np.zeros((model.r, 0), dtype)


def design_observer(observer, model, noise, alpha, name, estimator="predictor"):
    """Check a design's ``observer`` before tracing and return its kind, value and model.

    (kind, value, :func:`estimator_model`'s result) of a design's ``observer``
    (:func:`~jaxmpc.observers.observer_spec`), checked before tracing.
    """
    kalman = observer is None or (isinstance(observer, str) and observer == "kalman")
    estimator_parts = estimator_model(model, noise, alpha, name, needs_noise=kalman)
    est = estimator_parts[0]
    kind, value = observer_spec(observer, est.n, est.r, est.Phi.dtype)
    if kind != "kalman" and estimator != "predictor":
        raise ValueError(f"{name}: observer={kind!r} gives a predictor gain L; estimator='filter' needs the "
                         "Kalman filter (observer='kalman')")
    return kind, value, estimator_parts


def predictor_gain(kind, value, model: LinearModel, noise: Noise | None):
    """(L, status) of the estimator's predictor.

    The Kalman gain (eqs. 46–47) or the observer of
    :func:`~jaxmpc.observers.estimator_gain`.
    """
    if kind == "kalman":
        kf = solve_kalman_predictor(model.Phi, model.C, noise.R1, noise.R2, noise.R12)
    else:
        kf = estimator_gain(kind, value, model.Phi, model.C)
    return kf.L, kf.status


def innovation(params, state, y):
    """Return the innovation e(k) and its filtered value e_f(k) (eqs. 44, 95).

    The estimator's innovation e(k) = y(k) − C x̂(k|k−1) and its filtered value
    e_f(k) = α e_f(k−1) + (1 − α) e(k)  (eqs. 44, 95), for every controller whose
    params and state carry (C, α) and (x̂, e_f).
    """
    e = y - params.C @ state.x_hat
    return e, params.alpha * state.e_f + (1.0 - params.alpha) * e


def predicted_state(params, state, u, e, d_m=None):
    """x̂(k+1|k) = Φ x̂(k|k−1) + Γ u(k) + L e(k)  (eq. 45), + Γd d_m(k) for a measured disturbance d_m (eq. 6)."""
    x_next = params.Phi @ state.x_hat + params.Gamma @ u + params.L @ e
    return x_next if d_m is None else x_next + params.Gamma_m @ d_m


def measured_disturbance(params, d):
    """``d`` checked against a design's feedforward (``params.Gamma_m``).

    None for a design without, d(k) as an array of Γd's columns for one with (ValueError
    else).
    """
    if (params.Gamma_m is None) != (d is None):
        raise ValueError("a design with feedforward=True takes the measured disturbance d=d(k); "
                         "one without takes none" if d is None else
                         "d (a measured disturbance) was given but the design has no feedforward")
    if d is None:
        return None
    d = jnp.asarray(d, params.Gamma_m.dtype)
    if d.shape != (params.Gamma_m.shape[1],):
        raise ValueError(f"d must have shape ({params.Gamma_m.shape[1]},) (the columns of Gamma_d), got {d.shape}")
    return d


