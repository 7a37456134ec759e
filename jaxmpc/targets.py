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

The constrained targets of the state-space MPC (eqs. 197–203) keep u_s within the
input bounds; they are QPs solved by :mod:`jaxmpc.qp` (:func:`constrained_target_design`
sets one up, :func:`constrained_target` solves it for each r and e_f).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from . import _checks
from .status import Status
from ._compile import jit
from ._linalg import mm
from .qp import QPSetup, qp_setup, qp_solve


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


def measured_bias_map(C, Cr):
    """M (r_c × r): M[i, j] = 1 where controlled output i is measured output j (row i of
    C_r equals row j of C, to rounding), else 0. It carries the measured outputs' offsets
    (e_f, Cη η) over to the controlled outputs that are measured; a controlled output
    that is not measured (Example 1's concentration) has no offset of its own, and its
    target follows from the state disturbance alone."""
    scale = jnp.maximum(jnp.max(jnp.abs(C)), jnp.max(jnp.abs(Cr)))
    tol = 8 * jnp.finfo(C.dtype).eps * jnp.maximum(scale, 1.0)
    same = jnp.all(jnp.abs(Cr[:, None, :] - C[None, :, :]) <= tol, axis=-1)
    return (same & (jnp.cumsum(same, axis=1) == 1)).astype(C.dtype)


def innovation_bias_target(design: TargetDesign, Gamma, C, L, r, e_f):
    """Eqs. 100–103: w_s = L e_f, v_s = e_f, so u_s = K_u† (r − K_e e_f) with
    K_e = C (I − Φ)⁻¹ L + I."""
    return steady_state_target(design, Gamma, C, r, L @ e_f, e_f)


def augmented_target(design: TargetDesign, Gamma, C, Gamma_beta, C_eta, r, beta, eta):
    """Eqs. 114–115 with the estimated disturbances β̂, η̂ of the augmented model:

    u_s = K_u† [r − K_β β̂ − Cη η̂],  K_β = C (I − Φ)⁻¹ Γβ,  x_s = (I − Φ)⁻¹ (Γ u_s + Γβ β̂);

    output bias (Γβ = 0, Cη = I) gives eqs. 116–117, input bias (Γβ = Γ, Cη = 0)
    eqs. 118–119."""
    return steady_state_target(design, Gamma, C, r, Gamma_beta @ beta, C_eta @ eta)


class ConstrainedTarget(NamedTuple):
    """The target QP of eqs. 197–203, set up once: the factors of :func:`target_design`,
    K_e = C (I − Φ)⁻¹ L + I, the map ``f_map`` from b = r − K_e e_f to the QP's linear
    term, the input bounds, and the QP set-up. With m ≤ r the QP is the box-bounded least
    squares of eqs. 197–199; with m > r its first r rows are the equalities
    K_u u_s = b of eqs. 201–202."""

    design: TargetDesign
    L: jax.Array
    K_e: jax.Array
    f_map: jax.Array
    u_bounds: tuple
    qp: QPSetup


def constrained_target_design(Phi, Gamma, C, L, u_bounds, weight, offset=None) -> ConstrainedTarget:
    """Set up the constrained target problem of §4.3.1 for the innovation-bias model
    (eqs. 197–203), with y_s = K_u u_s + K_e e_f:

    * m ≤ r (eqs. 197–199): min (b − K_u u_s)ᵀ W (b − K_u u_s) s.t. u^L ≤ u_s ≤ u^H,
      W = ``weight`` (r×r, the w_e of eq. 197);
    * m > r (eqs. 200–203): min u_sᵀ W u_s s.t. K_u u_s = b, u^L ≤ u_s ≤ u^H,
      W = ``weight`` (m×m, the w_U of eq. 200);

    with b = r − K_e e_f. ``u_bounds`` is a (low, high) pair of m-vectors. For
    controlled outputs z = C_r x that are not the measured ones, pass C_r as ``C`` and
    :func:`measured_bias_map`'s M as ``offset`` (the measured outputs' offsets that z
    carries; identity by default): K_e = C (I − Φ)⁻¹ L + ``offset``.
    """
    dtype = _checks.common_dtype(Phi, Gamma, C, L)
    Phi, Gamma, C = _checks.state_space(("Phi", "Gamma", "C"), Phi, Gamma, C, dtype)
    (n, m), r = Gamma.shape, C.shape[0]
    offset = jnp.eye(r, dtype=dtype) if offset is None else _checks.as_array("offset", offset, dtype, ndim=2)
    L = _checks.as_array("L", L, dtype, ndim=2)
    _checks.check_shape("offset", offset, (r, offset.shape[1]))
    _checks.check_shape("L", L, (n, offset.shape[1]))
    size = m if m > r else r
    weight = _checks.as_array("weight", weight, dtype, ndim=2)
    _checks.check_shape("weight", weight, (size, size))
    _checks.check_symmetric("weight", weight)
    low, high = (jnp.asarray(b, dtype) for b in u_bounds)
    if low.shape != (m,) or high.shape != (m,):
        raise ValueError(f"u_bounds must be a (low, high) pair of {m}-vectors, got shapes "
                         f"{low.shape}, {high.shape}")
    return _constrained_target_design(Phi, Gamma, C, L, low, high, weight, offset)


@jit(level=0, one_problem=True)
def _constrained_target_design(Phi, Gamma, C, L, low, high, weight, offset):
    m, r = Gamma.shape[1], C.shape[0]
    design = target_design(Phi, Gamma, C)
    K_e = mm(mm(C, design.inv_I_minus_Phi), L) + offset
    Ku = design.Ku
    eye = jnp.eye(m, dtype=Phi.dtype)
    if m > r:
        H, A, f_map = 2.0 * weight, jnp.concatenate([Ku, eye]), jnp.zeros((m, r), Phi.dtype)
        zeros = jnp.zeros(r, Phi.dtype)
        lower, upper = jnp.concatenate([zeros, low]), jnp.concatenate([zeros, high])
    else:
        H, A, f_map = 2.0 * mm(mm(Ku.T, weight), Ku), eye, -2.0 * mm(Ku.T, weight)
        lower, upper = low, high
    return ConstrainedTarget(design, L, K_e, f_map, (low, high), qp_setup(H, A, lower, upper))


def constrained_target(target: ConstrainedTarget, Gamma, r, e_f):
    """(x_s, u_s, status) of eqs. 197–203 for setpoint r and filtered innovation e_f:
    u_s from the target QP, x_s = (I − Φ)⁻¹ (Γ u_s + L e_f) (eq. 197/201). If the QP
    fails (e.g. the setpoint is unreachable within the bounds when m > r), u_s is the
    unconstrained target of eq. 102 clipped to the bounds and ``status`` says why."""
    b = r - target.K_e @ e_f
    low, high = target.u_bounds
    m = low.shape[0]
    if target.qp.A.shape[0] > m:
        lower, upper = jnp.concatenate([b, low]), jnp.concatenate([b, high])
    else:
        lower, upper = low, high
    sol = qp_solve(target.qp, target.f_map @ b, lower, upper)
    ok = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
    u_s = jnp.where(ok, sol.x, jnp.clip(target.design.Ku_pinv @ b, low, high))
    x_s = target.design.inv_I_minus_Phi @ (Gamma @ u_s + target.L @ e_f)
    return x_s, u_s, sol.status
