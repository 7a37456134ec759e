"""The estimators the notes allow besides the Kalman gains (§2.2, §3.4.2, Remark 5).

They are:

* a given predictor gain L, e.g. the Kalman gain of an innovations model identified from
  data (eqs. 10–16: x(k+1) = Φ x(k) + Γ u(k) + L e(k), y(k) = C x(k) + e(k));
* pole placement (eq. 65): L such that Φ − L C has the chosen eigenvalues;
* the open-loop observer (eq. 66, Remark 5): L = 0, for stable Φ.

Each is a predictor x̂(k+1|k) = Φ x̂(k|k−1) + Γ u(k) + L e(k) (eq. 45), and by the
separation principle (eq. 65) the nominal loop is stable when Φ − Γ G and Φ − L C are.
The designs (:func:`~jaxmpc.lqg_design`, :func:`~jaxmpc.mpc_design`,
:func:`~jaxmpc.state_space_mpc_design`) take one as ``observer``: ``"kalman"`` (the
default), ``"open_loop"``, :class:`Poles` or an array, the given L.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._compile import jit
from ._linalg import mm, solve, spectral_radius
from .status import Status

__all__ = ["ObserverSolution", "Poles", "solve_pole_placement"]


class Poles(NamedTuple):
    """The estimator poles of eq. 65.

    The n eigenvalues wanted for Φ − L C (real, or complex in conjugate pairs), as
    ``observer=jm.Poles([...])``.

    Attributes
    ----------
    values : sequence of complex
        The n wanted eigenvalues.
    """

    values: jax.Array


class ObserverSolution(NamedTuple):
    """A predictor gain L, its status, and ρ(Φ − L C).

    Attributes
    ----------
    L : (n, r) array
        The predictor gain.
    status : int array
        A :class:`~jaxmpc.Status` code; ``SINGULAR`` where no gain places the poles.
    closed_loop_radius : array
        ρ(Φ − L C).
    """

    L: jax.Array
    status: jax.Array
    closed_loop_radius: jax.Array


OBSERVERS = ("kalman", "open_loop")


def observer_spec(observer, n: int, r: int, dtype) -> tuple[str, object]:
    """(kind, value) of a design's ``observer`` argument, checked before tracing.

    Kind is "kalman", "open_loop", "poles" (value the poles) or "gain" (value L, n×r).
    """
    if observer is None:
        return "kalman", None
    if isinstance(observer, str):
        if observer not in OBSERVERS:
            raise ValueError(f"observer must be one of {OBSERVERS}, a Poles or an n×r gain L, got {observer!r}")
        return observer, None
    if isinstance(observer, Poles):
        return "poles", _checked_poles(observer.values, n, dtype)
    L = _checks.as_array("observer", observer, dtype, ndim=2)
    _checks.check_shape("observer", L, (n, r))
    return "gain", L


def _checked_poles(values, n: int, dtype):
    """Return the poles as real and imaginary parts, checked.

    The poles as a (real parts, imaginary parts) pair of n-vectors in ``dtype``, closed
    under conjugation where concrete (the traced programs take no complex numbers).
    """
    if np.ndim(values) != 1 or np.shape(values)[0] != n:
        raise ValueError(f"poles must be a vector of {n} entries (one per estimator state), got shape "
                         f"{np.shape(values)}")
    if _checks.is_concrete(values):
        p = np.asarray(values, np.complex128)
        if not np.all(np.isfinite(p)):
            raise ValueError("poles must be finite")
        if not np.allclose(np.sort_complex(p), np.sort_complex(p.conj()), rtol=1e-10, atol=1e-12):
            raise ValueError("poles must be real or come in complex-conjugate pairs (a real gain L)")
        return np.real(p).astype(dtype), np.imag(p).astype(dtype)
    return jnp.real(values).astype(dtype), jnp.imag(values).astype(dtype)


def estimator_gain(kind: str, value, Phi, C) -> ObserverSolution:
    """Return the predictor gain of a non-Kalman ``kind`` (:func:`observer_spec`) for (Φ, C), traceable.

    ``status`` is NOT_STABILIZABLE where Φ − L C is not stable (a given gain, or L = 0 with
    Φ unstable) and SINGULAR where pole placement has no rank-one gain.
    """
    if kind == "poles":
        return _place(Phi, C, *value)
    L = jnp.zeros((Phi.shape[0], C.shape[0]), Phi.dtype) if kind == "open_loop" else value
    radius = spectral_radius(Phi - mm(L, C))
    status = jnp.where(radius < 1.0, Status.SOLVED, Status.NOT_STABILIZABLE).astype(jnp.int32)
    return ObserverSolution(L, status, radius)


def _place(Phi, C, poles_real, poles_imag) -> ObserverSolution:
    """Ackermann's formula on one output combination.

    C = wᵀ C, the sum of C's rows each scaled to unit norm, ℓ = p(Φ) O⁻¹ eₙ with O = [c; c
    Φ; …; c Φⁿ⁻¹] and p the polynomial with the poles as roots, L = ℓ wᵀ (then det(λI − Φ +
    L C) = p(λ)). SINGULAR where (Φ, c) is not observable, e.g. two modes of one eigenvalue
    seen by two outputs, which no rank-one gain can both move.
    """
    n, dtype = Phi.shape[0], Phi.dtype
    w = 1.0 / jnp.maximum(jnp.linalg.norm(C, axis=1), jnp.finfo(dtype).tiny)  # every output counted alike
    c = w @ C
    rows = [c]
    for _ in range(n - 1):
        rows.append(rows[-1] @ Phi)
    O = jnp.stack(rows)
    # The coefficients 1, a1, …, an of ∏ (λ − pᵢ), in real and imaginary parts.
    re, im, zero = jnp.ones(1, dtype), jnp.zeros(1, dtype), jnp.zeros(1, dtype)
    for a, b in zip(poles_real, poles_imag):  # c ← [c, 0] − (a + ib) [0, c]
        re_shift, im_shift = jnp.concatenate([zero, re]), jnp.concatenate([zero, im])
        re, im = (jnp.concatenate([re, zero]) - (a * re_shift - b * im_shift),
                  jnp.concatenate([im, zero]) - (a * im_shift + b * re_shift))
    coefficients = re
    p_Phi = jnp.zeros_like(Phi)
    for a in coefficients:  # Horner: p(Φ) = (…(Φ + a1 I)Φ + …)Φ + an I
        p_Phi = mm(p_Phi, Phi) + a * jnp.eye(n, dtype=dtype)
    sv = jnp.linalg.svd(O, compute_uv=False)
    observable = sv[-1] > jnp.sqrt(jnp.finfo(dtype).eps) * jnp.maximum(sv[0], jnp.finfo(dtype).tiny)
    ell = mm(p_Phi, solve(jnp.where(observable, O, jnp.eye(n, dtype=dtype)), jnp.eye(n, dtype=dtype)[:, -1:]))
    L = jnp.where(observable, mm(ell, w[None, :]), 0.0)
    radius = spectral_radius(Phi - mm(L, C))
    status = jnp.where(observable, Status.SOLVED, Status.SINGULAR).astype(jnp.int32)
    return ObserverSolution(L, status, radius)


_place_jit = jit(_place, level=0, one_problem=True)


def solve_pole_placement(Phi, C, poles) -> ObserverSolution:
    """Place the eigenvalues of Φ − L C at ``poles`` (eq. 65).

    The predictor gain L that puts the eigenvalues of Φ − L C at ``poles`` (eq. 65),
    as an :class:`ObserverSolution`; for one output it is the unique gain, that of
    ``scipy.signal.place_poles(Φᵀ, Cᵀ, poles).gain_matrix.T``. For several outputs L
    has rank one (:func:`_place`); for a robust multi-output gain, compute one with
    ``scipy.signal.place_poles`` and give it as ``observer=L``. Pure: ``vmap`` it over
    plants or pole sets.

    Parameters
    ----------
    Phi : (n, n) array_like
        State transition matrix Φ.
    C : (r, n) array_like
        Measurement matrix.
    poles : Poles or sequence of complex
        The n eigenvalues wanted for Φ − L C.

    Returns
    -------
    ObserverSolution
        L, its status and ρ(Φ − L C).
    """
    dtype = _checks.common_dtype(Phi, C)
    Phi = _checks.as_array("Phi", Phi, dtype, ndim=2)
    n = _checks.check_square("Phi", Phi)
    C = _checks.as_array("C", C, dtype, ndim=2)
    if C.shape[1] != n:
        raise ValueError(f"C must have {n} columns, got shape {tuple(C.shape)}")
    return _place_jit(Phi, C, *_checked_poles(poles, n, dtype))
