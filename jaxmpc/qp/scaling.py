"""The set-up of a QP (:class:`~jaxmpc.qp.types.QPSetup`).

Modified Ruiz equilibration of the KKT matrix and cost scaling (OSQP §5.1), ADMM step sizes
and factor, and the inverse products of the dual active-set phase; and the scaling of a
solve's vectors.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

from .._batching import custom_vmap
from .._linalg import HIGHEST, inf_norm, spd_inverse
from .types import QPSetup

RHO_EQ_SCALE = 1e3
RHO_MIN, RHO_MAX = 1e-6, 1e6
RHO, SIGMA, SCALING_ITERS = 0.1, 1e-6, 10  # set-up defaults (qp_setup and the one-shot solvers)
# Ruiz passes of the set-up that a one-shot solve's dual active-set phase reads: the
# first passes take out the orders of magnitude, which is what that method's numerics
# need; the later ones even out the norms for ADMM and the interior point, which form
# the full set-up for the members they run on (benchmarks/RESULTS.md).
DUAL_SCALING_ITERS = 2


def row_rho(rho, lower, upper):
    """ADMM's step size per row.

    The minimum on free rows, ``RHO_EQ_SCALE`` times ``rho`` on equality rows, ``rho``
    elsewhere (OSQP §5.2).
    """
    free = jnp.isinf(lower) & jnp.isinf(upper)
    equality = lower == upper
    return jnp.where(free, RHO_MIN, jnp.where(equality, RHO_EQ_SCALE * rho, rho))


KHATRI_RAO_MAX = 1 << 16


def _scaled_gram(A, w):
    return jnp.matmul((A * w[:, None]).T, A, precision=HIGHEST)


@jax.custom_jvp
def weighted_gram(A, w):
    """Compute Aᵀ diag(w) A.

    Aᵀ diag(w) A. Under ``vmap`` with A shared by the batch (one plant, many states)
    and small (m·n² ≤ ``KHATRI_RAO_MAX``), it is the product of the weights with the
    rows' outer products [a_k a_kᵀ] (m × n²): one matrix–matrix product over the batch
    in place of per-member products. With A batched too (many plants) the outer
    products would be per member, and the per-member product of A's scaled rows with A
    is faster.
    """
    return _gram_by_batching(A, w)


@weighted_gram.defjvp
def _weighted_gram_jvp(primals, tangents):
    """d(Aᵀ W A) = dAᵀ W A + Aᵀ W dA + Aᵀ diag(dw) A, in plain (transposable) products."""
    (A, w), (dA, dw) = primals, tangents
    AtWdA = jnp.matmul((A * w[:, None]).T, dA, precision=HIGHEST)
    return weighted_gram(A, w), AtWdA + AtWdA.T + _scaled_gram(A, dw)


def _gram_by_batching_rule(axis_size, in_batched, A, w):
    A_batched, w_batched = in_batched
    m, n = A.shape[-2:]
    if A_batched or m * n * n > KHATRI_RAO_MAX:
        return jax.vmap(_scaled_gram, in_axes=(0 if A_batched else None, 0 if w_batched else None))(A, w), True
    outer = (A[:, :, None] * A[:, None, :]).reshape(m, n * n)
    return jnp.matmul(w, outer, precision=HIGHEST).reshape(axis_size, n, n), True


_gram_by_batching = custom_vmap(_scaled_gram, _gram_by_batching_rule)


def kkt_inverse(H, A, rho, sigma):
    """Return (H + σI + Aᵀ diag(ρ) A)⁻¹, the inverse of ADMM's reduced KKT matrix."""
    n = H.shape[0]
    return spd_inverse(H + sigma * jnp.eye(n, dtype=H.dtype) + weighted_gram(A, rho))


def _ruiz(H, A, iters):
    """Equilibrate [[H, Aᵀ], [A, 0]] by the modified Ruiz method (OSQP §5.1).

    Each pass scales the columns by d = 1/√(column maxima) and the rows of A by e = 1/√(row
    maxima) of the scaled matrices D H D and E A D. Their maxima are read off |H| and |A|
    weighted by the scalings so far (max_i |D_i H_ij D_j| = D_j max_i |D_i H_ij|), so a pass
    reads H and A without writing a scaled copy; the scaled matrices are formed once, at
    the end. The absolute values are taken of the weighted entries: |A| itself, the same in
    every pass, would be hoisted out of the loop and written out.
    """
    n, m = H.shape[0], A.shape[0]
    dtype = H.dtype
    tiny = 1e-4

    def body(_, carry):
        D, E = carry
        col = D * jnp.maximum(jnp.max(jnp.abs(D[:, None] * H), axis=0),
                              jnp.max(jnp.abs(E[:, None] * A), axis=0, initial=0.0))
        row = E * jnp.max(jnp.abs(A * D[None, :]), axis=1, initial=0.0)
        return D / jnp.sqrt(jnp.clip(col, tiny, 1e4)), E / jnp.sqrt(jnp.clip(row, tiny, 1e4))

    D, E = lax.fori_loop(0, iters, body, (jnp.ones(n, dtype), jnp.ones(m, dtype)))
    Hs, As = D[:, None] * H * D[None, :], E[:, None] * A * D[None, :]
    mean_col = jnp.mean(jnp.max(jnp.abs(Hs), axis=0))
    c = 1.0 / jnp.clip(mean_col, tiny, 1e4)
    return D, E, c, c * Hs, As


def _dual_data(H, A):
    """(H⁻¹, A H⁻¹, ‖a_i‖_{H⁻¹}) for the dual active-set phase.

    H⁻¹ = 0 unless H is positive definite (its inverse finite and H H⁻¹ = I to √eps).
    """
    dtype = H.dtype
    H_inv = spd_inverse(H)
    eye = jnp.eye(H.shape[0], dtype=dtype)
    definite = (jnp.all(jnp.isfinite(H_inv))
                & (inf_norm(jnp.matmul(H, H_inv, precision=HIGHEST) - eye) <= jnp.sqrt(jnp.finfo(dtype).eps)))
    H_inv = jnp.where(definite, H_inv, 0.0)
    AH = jnp.matmul(A, H_inv, precision=HIGHEST)
    return H_inv, AH, jnp.sqrt(jnp.maximum(jnp.sum(A * AH, axis=1), jnp.finfo(dtype).tiny))


def build_setup(H, A, lower, upper, rho=RHO, sigma=SIGMA, scaling_iters=SCALING_ITERS, factor=True):
    """Scale the QP (Ruiz) and factor it once, for the solves that share H and A.

    ``factor`` False leaves ADMM's factor to ADMM (``K_inv`` None), which then forms it
    for the members it runs on: a set-up made for one solve (:func:`~jaxmpc.solve_qp`)
    forms it only where the dual active-set method and the interior point leave the QP.
    """
    H = 0.5 * (H + H.T)
    D, E, c, Hs, As = _ruiz(H, A, scaling_iters)
    rho_vec = row_rho(jnp.asarray(rho, H.dtype), lower, upper)
    sigma = jnp.asarray(sigma, H.dtype)
    K_inv = kkt_inverse(Hs, As, rho_vec, sigma) if factor else None
    return QPSetup(Hs, As, D, E, c, rho_vec, sigma, K_inv, *_dual_data(Hs, As))



def scaled(s: QPSetup, f, lower, upper, x0, y0):
    """Return the scaled vectors f̃ = c D f, l̃ = E l, ũ = E u, x̃ = D⁻¹ x0, ỹ = c E⁻¹ y0."""
    return s.cost_scale * s.D * f, s.E * lower, s.E * upper, x0 / s.D, s.cost_scale * y0 / s.E


def scaled_inputs(s: QPSetup, f, lower, upper, x0, y0, usable):
    """Check the inputs and return the scaled vectors.

    Whether the inputs are usable (``usable``, the caller's own test, and finite f,
    x0, y0 and NaN-free bounds), and the scaled vectors (:func:`scaled`; zeros and
    open bounds where the inputs are not usable).
    """
    ok = (usable & jnp.all(jnp.isfinite(f)) & ~jnp.any(jnp.isnan(lower)) & ~jnp.any(jnp.isnan(upper))
          & jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(y0)))
    fills = (0.0, -jnp.inf, jnp.inf, 0.0, 0.0)
    return ok, tuple(jnp.where(ok, v, fill) for v, fill in zip(scaled(s, f, lower, upper, x0, y0), fills))

