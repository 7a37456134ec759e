"""Riccati and Lyapunov equations of LQ design (notes §3.1–§3.3, eqs. 37–40).

``dare`` solves the discrete algebraic Riccati equation in scipy's form

    X = Aᵀ X A − (Aᵀ X B + S)(R + Bᵀ X B)⁻¹(Bᵀ X A + Sᵀ) + Q,

by the structure-preserving doubling algorithm (SDA; Chu, Fan, Lin and Wang, 2004),
which converges quadratically, needs no eigen- or Schur decomposition and so runs
under ``jit``/``vmap`` on any backend with a bounded iteration count (a singular R
is regularised; whether X stabilises is read off the doubling's own powers of the
closed loop). All examples of the DAREX collection with real data
(Benner, Laub and Mehrmann, 1995, as in scipy's tests) solve to scipy's accuracy. Its gradient is
implicit: the adjoint of the DARE at the stabilising solution is a Stein equation in
the closed-loop matrix A − B K, solved by doubling too.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks
from ._batching import in_parts, steps_then_while
from .status import Status
from ._compile import jit
from ._linalg import default_tol, eps, fro, masked, mm, solve, spectral_radius, stein_doubling, symmetrize

__all__ = ["dare", "dlyap", "lqr", "lqr_finite", "LQRSolution", "RiccatiSolution", "solve_dare", "solve_lqr"]


class RiccatiSolution(NamedTuple):
    """Result of :func:`solve_dare`.

    X: the solution; K = (R + Bᵀ X B)⁻¹(Bᵀ X A + Sᵀ), the gain of u = −K x;
    status: a :class:`~jaxmpc.Status` code; iterations: doubling steps taken;
    residual: ‖DARE residual‖_F / (‖X‖_F + ‖Q‖_F); closed_loop_radius: ρ(A − B K).

    Attributes
    ----------
    X : (n, n) array
        The stabilising solution.
    K : (m, n) array
        Gain of u = −K x.
    status : int array
        A :class:`~jaxmpc.Status` code; 0 means X is valid.
    iterations : int array
        Doubling steps taken.
    residual : array
        Relative residual of the DARE.
    closed_loop_radius : array
        ρ(A − B K).
    """

    X: jax.Array
    K: jax.Array
    status: jax.Array
    iterations: jax.Array
    residual: jax.Array
    closed_loop_radius: jax.Array


class LQRSolution(NamedTuple):
    """Result of :func:`solve_lqr`: gain G and cost matrix S of eqs. 39–40, with diagnostics.

    Attributes
    ----------
    G : (m, n) array
        The LQ gain G∞ of u = −G∞ x.
    S : (n, n) array
        The cost matrix S∞.
    status : int array
        A :class:`~jaxmpc.Status` code; 0 means usable.
    iterations : int array
        Doubling steps taken.
    residual : array
        Relative residual of eq. 40.
    closed_loop_radius : array
        ρ(Φ − Γ G∞).
    """

    G: jax.Array
    S: jax.Array
    status: jax.Array
    iterations: jax.Array
    residual: jax.Array
    closed_loop_radius: jax.Array


# ---------------------------------------------------------------------------------
# Doubling iteration and its implicit gradient


BATCH_STEPS = 6  # doubling steps a whole batch takes; members not converged then go on compacted
STABILITY_SQUARINGS = 16  # squarings of the doubling's closed-loop power P in the stability test


class _Doubling(NamedTuple):
    """What the doubling returns.

    X, the power S^(2^j) of the closed loop S that its last step formed (j + 1 steps), the
    steps k to convergence, j and flags.
    """

    X: jax.Array
    power: jax.Array
    iterations: jax.Array
    power_exponent: jax.Array
    converged: jax.Array
    blew_up: jax.Array
    singular_R: jax.Array


class _SDAState(NamedTuple):
    """The doubling's loop state.

    Steps to convergence k, steps taken j, the iterates (A_k, G_k, H_k), flags, and the
    step's (I + G_k H_k)⁻¹ A_k (the closed loop's power).
    """

    k: jax.Array
    j: jax.Array
    A: jax.Array
    G: jax.Array
    H: jax.Array
    converged: jax.Array
    blew_up: jax.Array
    power: jax.Array


def _sda(A, B, Q, R_inv_BS, S, max_iter, tol) -> _Doubling:
    """SDA for the DARE.

    A_(k+1) = A_k (I + G_k H_k)⁻¹ A_k, G_(k+1) = G_k + A_k (I + G_k H_k)⁻¹ G_k A_kᵀ,
    H_(k+1) = H_k + A_kᵀ H_k (I + G_k H_k)⁻¹ A_k from A_0 = A − B R⁻¹ Sᵀ,
    G_0 = B R⁻¹ Bᵀ, H_0 = Q − S R⁻¹ Sᵀ; H_k → X and A_k = (I + G_k X) S^(2^k), so
    the step's (I + G_k H_k)⁻¹ A_k tends to S^(2^k). ``R_inv_BS`` is R⁻¹[Bᵀ Sᵀ].
    Every member takes ``BATCH_STEPS`` steps (the doubling converges quadratically);
    one that has converged or blown up keeps its H and step count, while A_k and G_k go
    on. The members not converged then continue
    (:func:`jaxmpc._batching.steps_then_while`: under ``vmap`` a loop of fixed length
    for the batch, then alone).
    """
    n = A.shape[0]
    R_inv_BT, R_inv_ST = R_inv_BS[:, :n], R_inv_BS[:, n:]
    A0 = A - mm(B, R_inv_ST)
    H0 = symmetrize(Q - mm(S, R_inv_ST))
    G0 = symmetrize(mm(B, R_inv_BT))
    singular_R = ~(jnp.all(jnp.isfinite(A0)) & jnp.all(jnp.isfinite(H0)) & jnp.all(jnp.isfinite(G0)))
    tiny = jnp.finfo(A.dtype).tiny

    def running(c: _SDAState):
        return (c.k < max_iter) & ~c.converged & ~c.blew_up

    def body(c: _SDAState) -> _SDAState:
        Ak, Gk, Hk, converged, blew_up = c.A, c.G, c.H, c.converged, c.blew_up
        V = solve(jnp.eye(n, dtype=Ak.dtype) + mm(Gk, Hk), jnp.concatenate([Ak, Gk], axis=1))
        V1, V2 = V[:, :n], V[:, n:]
        A1 = mm(Ak, V1)
        G1 = symmetrize(Gk + mm(mm(Ak, V2), Ak.T))
        H1 = symmetrize(Hk + mm(mm(Ak.T, Hk), V1))
        # One sum tests all three for inf/NaN (a sum of finite entries overflows only
        # past the dtype's largest value).
        finite = jnp.isfinite(jnp.sum(jnp.abs(A1)) + jnp.sum(jnp.abs(G1)) + jnp.sum(jnp.abs(H1)))
        settled = converged | blew_up
        # X = H is returned: it stays at its value at convergence, or at its last
        # finite value where the doubling blew up.
        H1 = jnp.where(settled | ~finite, Hk, H1)
        converged = converged | (~settled & finite & (fro(H1 - Hk) <= tol * jnp.maximum(fro(H1), tiny)))
        return _SDAState(c.k + ~settled, c.j + 1, A1, G1, H1, converged, blew_up | (~settled & ~finite), V1)

    init = _SDAState(jnp.int32(0), jnp.int32(-1), A0, G0, H0, jnp.array(False), singular_R, A0)
    end = steps_then_while(running, body, init, min(BATCH_STEPS, max_iter), lambda c: c.j + 1)
    return _Doubling(end.H, end.power, end.k, jnp.maximum(end.j, 0), end.converged, end.blew_up & ~singular_R,
                     singular_R)


def _doubling(A, B, Q, R, S, max_iter, tol) -> _Doubling:
    """Run the doubling, a part of a large batch at a time.

    The doubling; under ``vmap`` a batch too large for the CPU's caches runs a part
    at a time (:func:`jaxmpc._batching.in_parts`).
    """
    return in_parts(partial(_regularised_sda, max_iter=max_iter, tol=tol), A, B, Q, R, S)


def _regularised_sda(A, B, Q, R, S, max_iter, tol) -> _Doubling:
    """Run :func:`_sda` on R + εI where R is singular.

    :func:`_sda` on R + εI where R is singular (no weight on an input, or
    noise-free measurements in the dual), ε = ε_mach^¾ (‖R‖ + ‖B‖² ‖Q‖): X moves by
    O(ε) relative (R + Bᵀ X B is regular at the solution): 9e-12 from scipy on DAREX example 3.
    """
    dtype = A.dtype
    scale = fro(R) + fro(B) ** 2 * fro(Q) + jnp.finfo(dtype).tiny
    shifted = R + eps(dtype) ** 0.75 * scale * jnp.eye(R.shape[0], dtype=dtype)
    # Both solves as one (a batch of two): the program has one elimination loop.
    plain, regularised = jax.vmap(solve, in_axes=(0, None))(jnp.stack([R, shifted]),
                                                              jnp.concatenate([B.T, S.T], axis=1))
    singular_R = ~jnp.all(jnp.isfinite(plain))
    return _sda(A, B, Q, jnp.where(singular_R, regularised, plain), S, max_iter, tol)


def _gain(A, B, R, S, X):
    """K = (R + Bᵀ X B)⁻¹ (Bᵀ X A + Sᵀ)."""
    XB = mm(X, B)
    return solve(R + mm(B.T, XB), mm(XB.T, A) + S.T)


@partial(jax.custom_vjp, nondiff_argnums=(5, 6))
def _dare_core(A, B, Q, R, S, max_iter, tol):
    return _doubling(A, B, Q, R, S, max_iter, tol)


def _dare_core_fwd(A, B, Q, R, S, max_iter, tol):
    out = _doubling(A, B, Q, R, S, max_iter, tol)
    return out, (A, B, R, S, out.X)


def _dare_core_bwd(max_iter, tol, saved, cotangents):
    """Adjoint of the DARE at its stabilising solution.

    With K the optimal gain and A_c = A − B K, the DARE reads
    X = A_cᵀ X A_c + Q + Kᵀ R K − S K − Kᵀ Sᵀ, stationary in K, so
    dX = A_cᵀ dX A_c + E(dA, dB, dQ, dR, dS). For a cotangent X̄ solve the Stein
    equation Y = A_c Y A_cᵀ + X̄; then Ā = 2 X A_c Y, B̄ = −2 X A_c Y Kᵀ, Q̄ = Y,
    R̄ = K Y Kᵀ, S̄ = −2 Y Kᵀ. Where A_c is not stable (a failed solve) the
    cotangents are zero, never NaN.
    """
    A, B, R, S, X = saved
    X_bar = symmetrize(cotangents[0])
    K = _gain(A, B, R, S, X)
    A_cl = A - mm(B, K)
    Y, ok = stein_doubling(A_cl, X_bar)
    ok = ok & jnp.all(jnp.isfinite(K))
    Y = masked(ok, Y)
    K = masked(ok, K)
    Z = 2.0 * mm(mm(X, A_cl), Y)
    Z = masked(ok, Z)
    return Z, -mm(Z, K.T), Y, mm(mm(K, Y), K.T), -2.0 * mm(Y, K.T)


_dare_core.defvjp(_dare_core_fwd, _dare_core_bwd)


def _solve_dare(A, B, Q, R, S, max_iter, tol):
    dtype = A.dtype
    finite_in = jnp.all(jnp.array([jnp.all(jnp.isfinite(M)) for M in (A, B, Q, R, S)]))
    clean = lambda M: jnp.where(finite_in, M, jnp.zeros_like(M))  # noqa: E731
    eye_m = jnp.eye(R.shape[0], dtype=dtype)
    A, B, Q, S = clean(A), clean(B), clean(Q), clean(S)
    R = jnp.where(finite_in, R, eye_m)
    Q, R = symmetrize(Q), symmetrize(R)

    out = _dare_core(A, B, Q, R, S, max_iter, tol)
    X = out.X
    K = _gain(A, B, R, S, X)
    ok_K = jnp.all(jnp.isfinite(K))
    K = masked(ok_K, K)

    residual, radius, stable = in_parts(
        _diagnostics, *map(lax.stop_gradient, (A, B, Q, S, X, K, out.power)), out.power_exponent)
    converged, blew_up, singular_R = out.converged, out.blew_up, out.singular_R
    accurate = residual <= jnp.sqrt(eps(dtype))
    status = jnp.select(
        [~finite_in, singular_R | ~ok_K, blew_up, ~converged, ~stable, ~accurate],
        [Status.NON_FINITE, Status.SINGULAR, Status.NOT_STABILIZABLE, Status.MAX_ITERATIONS,
         Status.NOT_STABILIZABLE, Status.SOLVED_INACCURATE],
        Status.SOLVED,
    ).astype(jnp.int32)
    return RiccatiSolution(X, K, status, out.iterations, residual, radius)


def _diagnostics(A, B, Q, S, X, K, P, j):
    """(‖DARE residual‖_F / (‖X‖_F + ‖Q‖_F), ρ(A − B K), whether X is stabilising)."""
    res = mm(mm(A.T, X), A) - X - mm(mm(mm(A.T, X), B) + S, K) + Q
    residual = fro(res) / jnp.maximum(fro(X) + fro(Q), jnp.finfo(A.dtype).tiny)
    return (residual, *_closed_loop_stability(A - mm(B, K), P, j))


def _closed_loop_stability(A_cl, P, j):
    """(ρ(A_cl) estimate, whether X is stabilising), read off the doubling's power P = S^(2^j) of the closed loop.

    Stabilising iff ρ(P) < 1 − √ε. Testing the power keeps the test's margin on ρ(S) at
    about √ε / 2^j, so a slow but stable loop that the doubling resolved in many steps (ρ =
    1 − 1e-8, DAREX example 14) is not taken for a unit-circle mode, which keeps ρ(P) = 1.
    ρ(S) = ρ(P)^(1/2^j); where P has underflowed (fast loops), the estimate is that of A_cl
    itself.

    ``STABILITY_SQUARINGS`` = 16 squarings suffice: the estimate overshoots ρ(P) by
    c^(2^-16) (2.5e-4 relative for an eigenvector conditioning c = 1e7), while once
    the doubling has converged ρ(P) is far below 1 (at most 1.3e-4 on 4,000 random
    plants, 6e-6 on DAREX example 14) and a unit-circle mode keeps it at 1. The
    radius of S rests on the 2^(16+j) powers of P's.
    """
    dtype = A_cl.dtype
    size = fro(P)
    use_P = jnp.isfinite(size) & (size > jnp.finfo(dtype).tiny / eps(dtype))
    estimate = spectral_radius(jnp.where(use_P, P, A_cl), STABILITY_SQUARINGS)
    radius = jnp.where(use_P, jnp.exp(jnp.log(estimate) / 2.0 ** j.astype(dtype)), estimate)
    return radius, estimate < 1.0 - jnp.sqrt(eps(dtype))


# The DARE on arguments already checked (validate_dare, iteration_settings): solve_dare, the LQR and the Kalman designs.
solve_checked_dare = jit(_solve_dare, level=0, one_problem=True, static_argnames=("max_iter", "tol"))


# ---------------------------------------------------------------------------------
# Validation and public entry points


def validate_dare(A, B, Q, R, S, names=("A", "B", "Q", "R", "S")):
    nA, nB, nQ, nR, nS = names
    dtype = _checks.common_dtype(A, B, Q, R, S)
    A = _checks.as_array(nA, A, dtype, ndim=2)
    n = _checks.check_square(nA, A)
    B = _checks.as_array(nB, B, dtype, ndim=2)
    if B.shape[0] != n:
        raise ValueError(f"{nB} must have {n} rows ({nA} is {n}x{n}), got shape {B.shape}")
    m = B.shape[1]
    Q = _checks.as_array(nQ, Q, dtype, ndim=2)
    _checks.check_shape(nQ, Q, (n, n))
    _checks.check_symmetric(nQ, Q)
    R = _checks.as_array(nR, R, dtype, ndim=2)
    _checks.check_shape(nR, R, (m, m))
    _checks.check_symmetric(nR, R)
    if S is None:
        S = np.zeros((n, m), dtype)
    else:
        S = _checks.as_array(nS, S, dtype, ndim=2)
        _checks.check_shape(nS, S, (n, m))
    return A, B, Q, R, S


def iteration_settings(dtype, max_iter, tol):
    max_iter = 50 if max_iter is None else _checks.check_positive_int("max_iter", max_iter)
    tol = default_tol(dtype, 1e-8, 1e-4) if tol is None else float(tol)
    if not tol > 0:
        raise ValueError(f"tol must be positive, got {tol}")
    return max_iter, tol


def raise_if_failed(func: str, status) -> None:
    """Raise ``LinAlgError`` (a ``ValueError``) for a concrete failed status; no-op under tracing."""
    if isinstance(status, jax.core.Tracer):
        return
    code = int(status)
    if code not in (Status.SOLVED, Status.SOLVED_INACCURATE):
        raise np.linalg.LinAlgError(
            f"{func} failed with status {Status(code).name} ({Status(code).message}); call the solve_* form to "
            f"inspect the status inside jit")


def solve_dare(A, B, Q, R, S=None, *, max_iter=None, tol=None) -> RiccatiSolution:
    """Solve the DARE of ``scipy.linalg.solve_discrete_are(A, B, Q, R, s=S)``.

    X = Aᵀ X A − (Aᵀ X B + S)(R + Bᵀ X B)⁻¹(Bᵀ X A + Sᵀ) + Q  (eq. 40 with a cross term).

    Returns a :class:`RiccatiSolution`. ``status`` is ``NOT_STABILIZABLE`` when no
    stabilising solution exists ((A, B) not stabilisable, or a mode on the unit circle
    invisible to Q), ``MAX_ITERATIONS`` when the doubling did not settle within
    ``max_iter`` steps (default 50, i.e. powers up to 2^50 of the closed loop),
    ``NON_FINITE`` for NaN/inf input and ``SINGULAR`` when R + Bᵀ X B is singular. A
    singular R (no weight on some input, noise-free measurements in the dual) is
    regularised by ε_mach^¾ of the data's scale (DAREX example 3: X within 1e-11 of scipy's).
    ``tol`` is the relative change of X that stops the doubling (default 1e-8 in
    float64, 1e-4 in float32; convergence is quadratic, so X is then accurate to
    rounding). Differentiable in all matrix arguments (implicit gradient).

    Parameters
    ----------
    A : (n, n) array_like
        State matrix.
    B : (n, m) array_like
        Input matrix.
    Q : (n, n) array_like
        State weight, symmetric positive semi-definite.
    R : (m, m) array_like
        Input weight, symmetric positive semi-definite.
    S : (n, m) array_like, optional
        Cross weight (default zero).
    max_iter : int, optional
        Most doubling steps (default 50).
    tol : float, optional
        Convergence tolerance (default from the dtype).

    Returns
    -------
    RiccatiSolution
        X, K, status and diagnostics.

    Examples
    --------
    >>> import numpy as np
    >>> sol = solve_dare(np.array([[1.1]]), np.array([[1.0]]), np.eye(1), np.eye(1))
    >>> int(sol.status), round(float(sol.X[0, 0]), 4)  # closed form (1.21 + √5.4641) / 2
    (0, 1.7738)
    """
    A, B, Q, R, S = validate_dare(A, B, Q, R, S)
    max_iter, tol = iteration_settings(A.dtype, max_iter, tol)
    return solve_checked_dare(A, B, Q, R, S, max_iter=max_iter, tol=tol)


def dare(A, B, Q, R, S=None, *, max_iter=None, tol=None) -> jax.Array:
    """Stabilising solution X of the DARE; a drop-in for ``scipy.linalg.solve_discrete_are``.

    Called eagerly, a failed solve raises ``numpy.linalg.LinAlgError``; inside ``jit`` or
    ``vmap`` use :func:`solve_dare`, whose ``status`` says whether X is valid.

    Parameters
    ----------
    A, B, Q, R, S : array_like
        As for :func:`solve_dare`.
    max_iter, tol : optional
        As for :func:`solve_dare`.

    Returns
    -------
    (n, n) array
        The stabilising solution X.

    Raises
    ------
    numpy.linalg.LinAlgError
        Eagerly, where the solve failed.
    """
    sol = solve_dare(A, B, Q, R, S, max_iter=max_iter, tol=tol)
    raise_if_failed("dare", sol.status)
    return sol.X


def solve_lqr(Phi, Gamma, Wx, Wu, *, max_iter=None, tol=None) -> LQRSolution:
    """Infinite-horizon LQ regulator (eqs. 39–40) with diagnostics.

    G∞ = (Wu + Γᵀ S∞ Γ)⁻¹ Γᵀ S∞ Φ for u = −G∞ x, where S∞ solves the ARE (40).
    Wx may be semi-definite provided (Φ, Wx^½) is detectable (Thm 2, corrected: docs/corrections.md).

    Parameters
    ----------
    Phi : (n, n) array_like
        State transition matrix Φ.
    Gamma : (n, m) array_like
        Input matrix Γ.
    Wx : (n, n) array_like
        State weight W_x, symmetric positive semi-definite.
    Wu : (m, m) array_like
        Input weight W_u, symmetric positive definite.
    max_iter, tol : optional
        As for :func:`solve_dare`.

    Returns
    -------
    LQRSolution
        G∞, S∞, status and diagnostics.
    """
    A, B, Q, R, S = validate_dare(Phi, Gamma, Wx, Wu, None, names=("Phi", "Gamma", "Wx", "Wu", "S"))
    max_iter, tol = iteration_settings(A.dtype, max_iter, tol)
    sol = solve_checked_dare(A, B, Q, R, S, max_iter=max_iter, tol=tol)
    return LQRSolution(sol.K, sol.X, sol.status, sol.iterations, sol.residual, sol.closed_loop_radius)


def lqr(Phi, Gamma, Wx, Wu, *, max_iter=None, tol=None):
    """(G∞, S∞) of eqs. 39–40; the state feedback is u = −G∞ x (eq. 41).

    Matches ``control.dlqr(Phi, Gamma, Wx, Wu)[:2]``. Eager failures raise
    ``LinAlgError``; inside ``jit`` use :func:`solve_lqr`.

    Parameters
    ----------
    Phi, Gamma, Wx, Wu : array_like
        As for :func:`solve_lqr`.
    max_iter, tol : optional
        As for :func:`solve_dare`.

    Returns
    -------
    G : (m, n) array
        The gain G∞.
    S : (n, n) array
        The cost matrix S∞.
    """
    sol = solve_lqr(Phi, Gamma, Wx, Wu, max_iter=max_iter, tol=tol)
    raise_if_failed("lqr", sol.status)
    return sol.G, sol.S


def _lqr_finite(Phi, Gamma, Wx, Wu, WN, N):
    def step(S_next, _):
        GtS = mm(Gamma.T, S_next)
        G = jax.scipy.linalg.cho_solve(jax.scipy.linalg.cho_factor(Wu + mm(GtS, Gamma)), mm(GtS, Phi))
        A_cl = Phi - mm(Gamma, G)
        S = symmetrize(mm(mm(A_cl.T, S_next), A_cl) + Wx + mm(mm(G.T, Wu), G))
        return S, (G, S)

    _, (G, S) = lax.scan(step, WN, None, length=N, reverse=True)
    return G, jnp.concatenate([S, WN[None]], axis=0)


_lqr_finite_jit = jit(_lqr_finite, level=0, one_problem=True, static_argnames=("N",))


def lqr_finite(Phi, Gamma, Wx, Wu, WN, N):
    """Finite-horizon LQ gains by the backward Riccati recursion, eqs. 37–38.

    G(k) = (Wu + Γᵀ S(k+1) Γ)⁻¹ Γᵀ S(k+1) Φ,
    S(k) = (Φ − Γ G(k))ᵀ S(k+1) (Φ − Γ G(k)) + Wx + G(k)ᵀ Wu G(k),  S(N) = W_N,

    as one reverse ``lax.scan``. Returns G with shape (N, m, n) (G[k] = G(k), for
    u(k) = −G(k) x(k)) and S with shape (N + 1, n, n).

    Parameters
    ----------
    Phi, Gamma, Wx, Wu : array_like
        As for :func:`solve_lqr`.
    WN : (n, n) array_like
        Terminal weight W_N.
    N : int
        Horizon.

    Returns
    -------
    G : (N, m, n) array
        The gains G(0), …, G(N−1).
    S : (N + 1, n, n) array
        The cost matrices S(0), …, S(N).
    """
    Phi, Gamma, Wx, Wu, _ = validate_dare(Phi, Gamma, Wx, Wu, None,
                                          names=("Phi", "Gamma", "Wx", "Wu", "S"))
    WN = _checks.as_array("WN", WN, Phi.dtype, ndim=2)
    _checks.check_shape("WN", WN, Phi.shape)
    _checks.check_symmetric("WN", WN)
    N = _checks.check_positive_int("N", N)
    return _lqr_finite_jit(Phi, Gamma, Wx, Wu, WN, N=N)


def _dlyap(A, Q):
    n = A.shape[0]
    lhs = jnp.eye(n * n, dtype=A.dtype) - jnp.kron(A, A)
    return jnp.linalg.solve(lhs, Q.reshape(-1)).reshape(n, n)


_dlyap_jit = jit(_dlyap, level=0, one_problem=True)


def dlyap(A, Q):
    """Solve A X Aᵀ − X + Q = 0, as ``scipy.linalg.solve_discrete_lyapunov(A, Q)``.

    Solved directly as (I − A ⊗ A) vec X = vec Q, so any A without eigenvalue pairs
    λᵢλⱼ = 1 works (sizes up to a few tens of states). The terminal weight of
    eqs. 155/206, X = Φᵀ X Φ + Q, is ``dlyap(Phi.T, Q)``.

    Parameters
    ----------
    A : (n, n) array_like
        The matrix A.
    Q : (n, n) array_like
        The right-hand side, symmetric.

    Returns
    -------
    (n, n) array
        The solution X.
    """
    dtype = _checks.common_dtype(A, Q)
    A = _checks.as_array("A", A, dtype, ndim=2)
    n = _checks.check_square("A", A)
    Q = _checks.as_array("Q", Q, dtype, ndim=2)
    _checks.check_shape("Q", Q, (n, n))
    return _dlyap_jit(A, Q)
