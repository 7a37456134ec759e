"""Kalman predictor and filter gains (notes §3.4.1, eqs. 44–57) and LQG closed-loop analysis (§3.4.2, eqs. 62–64).

The steady-state predictor is the dual of the LQ problem: P∞ solves the DARE with
(A, B, Q, R, S) = (Φᵀ, Cᵀ, R1, R2, R12), and L = Kᵀ of that solve.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks, _linalg
from ._compile import jit
from ._linalg import mm, solve, symmetrize
from .riccati import iteration_settings, solve_checked_dare, validate_dare, raise_if_failed

__all__ = ["kalman_filter", "kalman_predictor", "kalman_predictor_finite", "KalmanFilterSolution", "KalmanSolution",
           "lqg_closed_loop", "solve_kalman_filter", "solve_kalman_predictor", "spectral_radius"]


class KalmanSolution(NamedTuple):
    """Result of :func:`solve_kalman_predictor`: gain L, covariance P = P(k|k−1) and diagnostics.

    ``closed_loop_radius`` is ρ(Φ − L C).

    Attributes
    ----------
    L : (n, r) array
        Predictor gain.
    P : (n, n) array
        Prediction error covariance P(k|k−1).
    status : int array
        A :class:`~jaxmpc.Status` code; 0 means usable.
    iterations : int array
        Doubling steps taken.
    residual : array
        Relative residual of eq. 47.
    closed_loop_radius : array
        ρ(Φ − L C).
    """

    L: jax.Array
    P: jax.Array
    status: jax.Array
    iterations: jax.Array
    residual: jax.Array
    closed_loop_radius: jax.Array


class KalmanFilterSolution(NamedTuple):
    """Result of :func:`solve_kalman_filter`.

    Lc, P1 = P(k|k−1), P0 = P(k|k), and the
    predictor gain L = Φ Lc + R12 V⁻¹ implied by the same design.

    Attributes
    ----------
    Lc : (n, r) array
        Filter gain of x̂(k|k) = x̂(k|k−1) + Lc e(k).
    P1 : (n, n) array
        P(k|k−1).
    P0 : (n, n) array
        P(k|k).
    L : (n, r) array
        The predictor gain implied by the filter.
    status : int array
        A :class:`~jaxmpc.Status` code; 0 means usable.
    iterations : int array
        Doubling steps taken.
    residual : array
        Relative residual of the predictor DARE.
    closed_loop_radius : array
        ρ(Φ − L C).
    """

    Lc: jax.Array
    P1: jax.Array
    P0: jax.Array
    L: jax.Array
    status: jax.Array
    iterations: jax.Array
    residual: jax.Array
    closed_loop_radius: jax.Array


def _transpose(name, M):
    if M is None:
        raise ValueError(f"{name} is required")
    M = M if isinstance(M, jax.Array | np.ndarray) else np.asarray(M)
    if M.ndim != 2:
        raise ValueError(f"{name} must have 2 dimensions, got shape {tuple(M.shape)}")
    return _checks.transposed(M)


def _validate_kalman(Phi, C, R1, R2, R12):
    """Validate and return the estimation DARE in its dual variables A = Φᵀ, B = Cᵀ.

    The covariances R1 and R2 must be positive semi-definite.
    """
    A, B, Q, R, S = validate_dare(_transpose("Phi", Phi), _transpose("C", C), R1, R2, R12,
                                  names=("Phi^T", "C^T", "R1", "R2", "R12"))
    _checks.check_psd("R1", Q)
    _checks.check_psd("R2", R)
    return A, B, Q, R, S


def solve_kalman_predictor(Phi, C, R1, R2, R12=None, *, max_iter=None, tol=None) -> KalmanSolution:
    """Solve for the steady-state Kalman predictor of eqs. 46–47, with the cross covariance R12.

    L and P solve:

    L = (Φ P Cᵀ + R12)(C P Cᵀ + R2)⁻¹,
    P = Φ P Φᵀ + R1 − L (C P Cᵀ + R2) Lᵀ,

    for x̂(k+1|k) = Φ x̂(k|k−1) + Γ u(k) + L e(k), e(k) = y(k) − C x̂(k|k−1) (eqs. 44–45).
    ``status`` is ``NOT_STABILIZABLE`` when (Φ, C) is not detectable or (Φ, R1^½) has an
    unreachable mode on the unit circle (Thm 3–4 with (Φ, √R1), corrected: docs/corrections.md).

    Parameters
    ----------
    Phi : (n, n) array_like
        State transition matrix Φ.
    C : (r, n) array_like
        Measurement matrix.
    R1 : (n, n) array_like
        Process noise covariance.
    R2 : (r, r) array_like
        Measurement noise covariance.
    R12 : (n, r) array_like, optional
        Cross covariance (default zero).
    max_iter, tol : optional
        As for :func:`~jaxmpc.solve_dare`.

    Returns
    -------
    KalmanSolution
        L, P, status and diagnostics.
    """
    A, B, Q, R, S = _validate_kalman(Phi, C, R1, R2, R12)
    max_iter, tol = iteration_settings(A.dtype, max_iter, tol)
    sol = solve_checked_dare(A, B, Q, R, S, max_iter=max_iter, tol=tol)
    return KalmanSolution(_checks.transposed(sol.K), sol.X, sol.status, sol.iterations, sol.residual,
                          sol.closed_loop_radius)


def kalman_predictor(Phi, C, R1, R2, R12=None, *, max_iter=None, tol=None):
    """(L, P) of the steady-state predictor, eqs. 46–47; see :func:`solve_kalman_predictor`.

    Called eagerly, a failed design raises ``LinAlgError``.

    Parameters
    ----------
    Phi, C, R1, R2, R12 : array_like
        As for :func:`solve_kalman_predictor`.
    max_iter, tol : optional
        As for :func:`~jaxmpc.solve_dare`.

    Returns
    -------
    L : (n, r) array
        Predictor gain.
    P : (n, n) array
        Prediction error covariance.
    """
    sol = solve_kalman_predictor(Phi, C, R1, R2, R12, max_iter=max_iter, tol=tol)
    raise_if_failed("kalman_predictor", sol.status)
    return sol.L, sol.P


def _filter_from_predictor(Phi, C, R2, R12, sol: KalmanSolution) -> KalmanFilterSolution:
    P1 = sol.P
    V = mm(mm(C, P1), C.T) + R2
    Lc = solve(V, mm(C, P1)).T
    P0 = symmetrize(P1 - mm(mm(Lc, C), P1))
    L = mm(Phi, Lc) + solve(V, R12.T).T
    return KalmanFilterSolution(Lc, P1, P0, L, sol.status, sol.iterations, sol.residual,
                                sol.closed_loop_radius)


_filter_from_predictor_jit = jit(_filter_from_predictor, level=0, one_problem=True)


def solve_kalman_filter(Phi, C, R1, R2, R12=None, *, max_iter=None, tol=None) -> KalmanFilterSolution:
    """Solve for the steady-state current-state Kalman filter of eqs. 51–56, as corrected.

    The gains and covariances solve (docs/corrections.md):

    P1 = P(k|k−1) of the predictor DARE,  Lc = P1 Cᵀ (C P1 Cᵀ + R2)⁻¹   (55, no Φ),
    P0 = (I − Lc C) P1   (56),  and with R12 = 0, P1 = Φ P0 Φᵀ + R1   (54),

    for x̂(k|k) = x̂(k|k−1) + Lc e(k) (53). The measurement update does not involve R12;
    with R12 ≠ 0 the time update becomes x̂(k+1|k) = Φ x̂(k|k) + Γ u(k) + R12 V⁻¹ e(k)
    (V = C P1 Cᵀ + R2), so the predictor gain is L = Φ Lc + R12 V⁻¹, also returned.

    Parameters
    ----------
    Phi, C, R1, R2, R12 : array_like
        As for :func:`solve_kalman_predictor`.
    max_iter, tol : optional
        As for :func:`~jaxmpc.solve_dare`.

    Returns
    -------
    KalmanFilterSolution
        Lc, P1, P0, L, status and diagnostics.
    """
    A, B, Q, R, S = _validate_kalman(Phi, C, R1, R2, R12)
    max_iter, tol = iteration_settings(A.dtype, max_iter, tol)
    sol = solve_checked_dare(A, B, Q, R, S, max_iter=max_iter, tol=tol)
    pred = KalmanSolution(_checks.transposed(sol.K), sol.X, sol.status, sol.iterations, sol.residual,
                          sol.closed_loop_radius)
    return _filter_from_predictor_jit(_checks.transposed(A), _checks.transposed(B), R, S, pred)


def kalman_filter(Phi, C, R1, R2, R12=None, *, max_iter=None, tol=None):
    """(Lc, P1, P0) of the steady-state filter, eqs. 54–56 (corrected); see :func:`solve_kalman_filter`.

    Called eagerly, a failed design raises ``LinAlgError``.

    Parameters
    ----------
    Phi, C, R1, R2, R12 : array_like
        As for :func:`solve_kalman_predictor`.
    max_iter, tol : optional
        As for :func:`~jaxmpc.solve_dare`.

    Returns
    -------
    Lc : (n, r) array
        Filter gain.
    P1 : (n, n) array
        P(k|k−1).
    P0 : (n, n) array
        P(k|k).
    """
    sol = solve_kalman_filter(Phi, C, R1, R2, R12, max_iter=max_iter, tol=tol)
    raise_if_failed("kalman_filter", sol.status)
    return sol.Lc, sol.P1, sol.P0


def _kalman_predictor_finite(Phi, C, R1, R2, R12, P_init, N):
    def step(P, _):
        V = mm(mm(C, P), C.T) + R2
        L = solve(V, mm(mm(C, P), Phi.T) + R12.T).T
        P_next = symmetrize(mm(mm(Phi, P), Phi.T) + R1 - mm(mm(L, V), L.T))
        return P_next, (L, P_next)

    _, (L, P) = lax.scan(step, P_init, None, length=N)
    return L, jnp.concatenate([P_init[None], P], axis=0)


_kalman_predictor_finite_jit = jit(_kalman_predictor_finite, level=0, one_problem=True, static_argnames=("N",))


def kalman_predictor_finite(Phi, C, R1, R2, P_init, N, R12=None):
    """Compute the time-varying Kalman predictor gains of eqs. 49–50 (corrected, docs/corrections.md).

    The recursion is:

    L(k) = (Φ P(k|k−1) Cᵀ + R12)(C P(k|k−1) Cᵀ + R2)⁻¹,
    P(k+1|k) = Φ P(k|k−1) Φᵀ + R1 − L(k)(C P(k|k−1) Cᵀ + R2) L(k)ᵀ,

    from P(0|−1) = ``P_init``, as one ``lax.scan``. Returns L with shape (N, n, r) and
    P with shape (N + 1, n, n); P(k) tends to P∞ of :func:`kalman_predictor`.

    Parameters
    ----------
    Phi, C, R1, R2 : array_like
        As for :func:`solve_kalman_predictor`.
    P_init : (n, n) array_like
        P(0|−1).
    N : int
        Number of gains.
    R12 : (n, r) array_like, optional
        Cross covariance (default zero).

    Returns
    -------
    L : (N, n, r) array
        The gains L(0), …, L(N−1).
    P : (N + 1, n, n) array
        The covariances P(0|−1), …, P(N|N−1).
    """
    A, B, Q, R, S = _validate_kalman(Phi, C, R1, R2, R12)
    P_init = _checks.as_array("P_init", P_init, A.dtype, ndim=2)
    _checks.check_shape("P_init", P_init, A.shape)
    _checks.check_symmetric("P_init", P_init)
    N = _checks.check_positive_int("N", N)
    return _kalman_predictor_finite_jit(_checks.transposed(A), _checks.transposed(B), Q, R, S, P_init, N=N)


@jit(level=0, one_problem=True)
def _lqg_closed_loop(Phi, Gamma, C, G, L):
    n = Phi.shape[0]
    top = jnp.concatenate([Phi - mm(Gamma, G), mm(Gamma, G)], axis=1)
    bottom = jnp.concatenate([jnp.zeros((n, n), Phi.dtype), Phi - mm(L, C)], axis=1)
    return jnp.concatenate([top, bottom], axis=0)


def lqg_closed_loop(Phi, Gamma, C, G, L):
    """Return the closed-loop matrix of plant, LQ gain and Kalman predictor (eq. 63).

    In (x, ε) coordinates it is:

    Φc = [[Φ − Γ G, Γ G], [0, Φ − L C]],  ε = x − x̂(k|k−1).

    Its eigenvalues are those of Φ − Γ G and Φ − L C (separation principle, eq. 64).

    Parameters
    ----------
    Phi : (n, n) array_like
        State transition matrix Φ.
    Gamma : (n, m) array_like
        Input matrix Γ.
    C : (r, n) array_like
        Measurement matrix.
    G : (m, n) array_like
        LQ gain.
    L : (n, r) array_like
        Predictor gain.

    Returns
    -------
    (2n, 2n) array
        Φc.
    """
    return _lqg_closed_loop(*(M if isinstance(M, jax.Array) else np.asarray(M) for M in (Phi, Gamma, C, G, L)))


_spectral_radius = jit(_linalg.spectral_radius, level=0, one_problem=True, static_argnames=("squarings",))


def spectral_radius(M, squarings: int = 24):
    """Estimate the spectral radius ρ(M) by repeated squaring.

    Spectral radius ρ(M) from ‖M^(2^j)‖^(1/2^j) by repeated squaring (no
    non-symmetric eigensolver, so it runs under ``jit``/``vmap`` on every backend); see
    :func:`jaxmpc._linalg.spectral_radius` for its accuracy.

    Parameters
    ----------
    M : (n, n) array_like
        A square matrix.
    squarings : int
        Number of squarings j.

    Returns
    -------
    array
        The estimate of ρ(M).
    """
    return _spectral_radius(M if isinstance(M, jax.Array) else np.asarray(M), squarings=int(squarings))

