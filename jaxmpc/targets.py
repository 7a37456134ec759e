"""Steady-state targets for tracking and offset-free regulation (notes §3.5, eqs. 71–77,
84–86, 100–103, 114–119).

All targets solve the steady state of the model driven by a constant disturbance,

    x_s = Φ x_s + Γ u_s + w_s,   r = C x_s + v_s,

through the steady-state gain K_u = C (I − Φ)⁻¹ Γ:

    u_s = K_u† [r − v_s − C (I − Φ)⁻¹ w_s],   x_s = (I − Φ)⁻¹ (Γ u_s + w_s),

with K_u† the inverse when m = r and the pseudo-inverse otherwise (after eq. 119).
Innovation bias (100–103): w_s = L e_f, v_s = e_f. Known or estimated disturbances
(84–85, 114–115): w_s = Γβ β, v_s = Cη η. A pole of Φ at 1 makes I − Φ singular: the
design reports ``Status.SINGULAR`` instead of returning garbage.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._checks import Status
from ._linalg import mm


class TargetDesign(NamedTuple):
    """Factors for repeated target computation: (I − Φ)⁻¹, K_u, K_u†, and a status."""

    inv_I_minus_Phi: jax.Array
    Ku: jax.Array
    Ku_pinv: jax.Array
    status: jax.Array


def target_design(Phi, Gamma, C) -> TargetDesign:
    """K_u = C (I − Φ)⁻¹ Γ and its (pseudo-)inverse (eqs. 75, 102).

    ``status`` is ``SINGULAR`` when I − Φ is singular to working precision (an
    integrating plant) or K_u has lower rank than min(m, r); the matrices are then zeros.
    """
    n = Phi.shape[0]
    eye = jnp.eye(n, dtype=Phi.dtype)
    I_minus_Phi = eye - Phi
    # Relative reciprocal condition estimate from singular values (n is small).
    sv = jnp.linalg.svd(I_minus_Phi, compute_uv=False)
    tol = jnp.sqrt(jnp.finfo(Phi.dtype).eps)
    regular = sv[-1] > tol * jnp.maximum(sv[0], 1.0)
    inv = jnp.linalg.solve(jnp.where(regular, I_minus_Phi, eye), eye)
    Ku = mm(mm(C, inv), Gamma)
    sk = jnp.linalg.svd(Ku, compute_uv=False)
    full_rank = sk[-1] > tol * jnp.maximum(sk[0], 1.0)
    ok = regular & full_rank
    Ku_pinv = jnp.linalg.pinv(jnp.where(ok, Ku, jnp.zeros_like(Ku)))
    status = jnp.where(ok, Status.SOLVED, Status.SINGULAR).astype(jnp.int32)
    zero = lambda M: jnp.where(ok, M, jnp.zeros_like(M))  # noqa: E731
    return TargetDesign(zero(inv), zero(Ku), zero(Ku_pinv), status)


def steady_state_target(design: TargetDesign, Gamma, C, r, w_s, v_s):
    """(x_s, u_s) for setpoint r under constant state and output offsets w_s, v_s.

    u_s = K_u† [r − v_s − C (I − Φ)⁻¹ w_s],  x_s = (I − Φ)⁻¹ (Γ u_s + w_s).
    """
    u_s = design.Ku_pinv @ (r - v_s - C @ (design.inv_I_minus_Phi @ w_s))
    x_s = design.inv_I_minus_Phi @ (Gamma @ u_s + w_s)
    return x_s, u_s


def innovation_bias_target(design: TargetDesign, Gamma, C, L, r, e_f):
    """Eqs. 100–103: w_s = L e_f, v_s = e_f, so u_s = K_u† (r − K_e e_f) with
    K_e = C (I − Φ)⁻¹ L + I."""
    return steady_state_target(design, Gamma, C, r, L @ e_f, e_f)
