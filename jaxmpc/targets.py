"""Steady-state targets for tracking and offset-free regulation.

The notes' §3.5 (eqs. 71–77, 84–86, 100–103, 114–119) and §4.3.1 (eqs. 197–203).

A target is a steady state of the model driven by constant offsets w_s (on the state)
and v_s (on the output):

    (I − Φ) x_s − Γ u_s = w_s,   C x_s = r − v_s.

The notes solve it through K_u = C (I − Φ)⁻¹ Γ (eqs. 75, 102), which needs I − Φ
invertible and so fails for integrating plants (a level, a position) and for any pole
of Φ at 1. Here the equations are solved as the equality system they are, with no
inverse of I − Φ: the steady states of the dynamics are z = [x_s; u_s] = N⁺ w_s + Z t,
N = [I − Φ, −Γ] and Z a basis of its null space (m columns), and t puts the outputs
K t = r − v_s − C N⁺ w_s, K = [C 0] Z, on the setpoint. Where m = r the solution is
unique; where m < r it is the least-squares one, and where m > r the one of least
‖u_s‖ (the pseudo-inverse solutions after eq. 119, which this reproduces exactly for
stable Φ). The design is ``Status.SINGULAR`` only where the target system itself is:
a pole of Φ at 1 that no input moves (N without full row rank) or outputs that the
steady states cannot place (K of lower rank than min(m, r)).

Innovation bias (100–103): w_s = L e_f, v_s = e_f. Known or estimated disturbances
(84–85, 114–115): w_s = Γβ β, v_s = Cη η. The constrained targets of the state-space
MPC (eqs. 197–203) keep u_s within the input bounds; they are QPs in t solved by
:mod:`jaxmpc.qp` (:func:`constrained_target_design` sets one up,
:func:`constrained_target` solves it for each r and e_f).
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

__all__ = ["augmented_target", "constrained_target", "constrained_target_design", "ConstrainedTarget",
           "innovation_bias_target", "measured_bias_map", "steady_state_target", "target_design", "TargetDesign"]


class TargetDesign(NamedTuple):
    """The target equations factored once (module docstring).

    ``solution`` maps [r − v_s; w_s] to [x_s; u_s] (an (n+m) × (r+n) matrix);
    ``particular`` is N⁺ ((n+m) × n), ``basis`` Z ((n+m) × m, orthonormal columns) and
    ``gain`` K = [C 0] Z (r × m), the steady-state gain in the coordinates t, which the
    constrained targets use; ``status`` is SOLVED or SINGULAR.

    Attributes
    ----------
    solution : array
        The map from [r − v_s; w_s] to [x_s; u_s].
    particular : array
        N⁺.
    basis : array
        Z, the null-space basis of N.
    gain : array
        K = [C 0] Z.
    status : int array
        SOLVED or SINGULAR.
    """

    solution: jax.Array
    particular: jax.Array
    basis: jax.Array
    gain: jax.Array
    status: jax.Array


def _kept_inverse(s, tol):
    """(1/σ for the singular values above ``tol`` · max(σ₁, 1), else 0; which are kept)."""
    keep = s > tol * jnp.maximum(s[0], 1.0)
    return jnp.where(keep, 1.0 / jnp.where(keep, s, 1.0), 0.0), keep


def _pinv_rank(M, tol):
    """(M⁺ with the singular values of :func:`_kept_inverse` only, numerical rank)."""
    U, s, Vh = jnp.linalg.svd(M, full_matrices=False)
    inv_s, keep = _kept_inverse(s, tol)
    return mm(Vh.T * inv_s, U.T), jnp.sum(keep)


def target_design(Phi, Gamma, C) -> TargetDesign:
    """Factor the target equations of (Φ, Γ, C) (eqs. 71–77, 100–103; module docstring).

    No inverse of I − Φ: integrating plants and poles at 1 get targets wherever the
    equations have a steady state. For m > r, among the outputs' exact solutions the
    one of least ‖u_s‖ is taken (least ‖t‖ if that still leaves a choice). ``status``
    is SINGULAR when a pole of Φ at 1 is not moved by any input or the outputs cannot
    all be placed (rank of K below min(m, r)); the maps are then the least-squares,
    least-norm ones, finite but not a steady state.

    Parameters
    ----------
    Phi, Gamma, C : array_like
        The model (C: the controlled outputs).

    Returns
    -------
    TargetDesign
        The factored target equations.
    """
    (n, m), r = Gamma.shape, C.shape[0]
    dtype = Phi.dtype
    tol = jnp.sqrt(jnp.finfo(dtype).eps)
    N = jnp.concatenate([jnp.eye(n, dtype=dtype) - Phi, -Gamma], axis=1)
    U, s, Vh = jnp.linalg.svd(N, full_matrices=True)  # full: the null-space basis too
    inv_s, keep = _kept_inverse(s, tol)
    particular = mm(Vh[:n].T * inv_s, U.T)
    basis = Vh[n:].T
    E = jnp.concatenate([C, jnp.zeros((r, m), dtype)], axis=1)
    gain = mm(E, basis)
    gain_pinv, gain_rank = _pinv_rank(gain, tol)
    # t = K⁺ b with b = r − v_s − [C 0] N⁺ w_s; for m > r, among the t with K t = b the
    # one of least ‖u_s‖ = ‖N⁺_u w_s + Z_u t‖, a move s along null(K) = span(Q).
    from_output, from_state = gain_pinv, -mm(gain_pinv, mm(E, particular))
    if m > r:
        null_K = jnp.linalg.svd(gain, full_matrices=True)[2][r:].T
        correction = mm(null_K, _pinv_rank(mm(basis[n:], null_K), tol)[0])  # s = −P (Z_u t + N⁺_u w_s)
        from_output = from_output - mm(correction, mm(basis[n:], from_output))
        from_state = from_state - mm(correction, mm(basis[n:], from_state) + particular[n:])
    from_output, from_state = mm(basis, from_output), particular + mm(basis, from_state)
    ok = jnp.all(keep) & (gain_rank == min(m, r))
    status = jnp.where(ok, Status.SOLVED, Status.SINGULAR).astype(jnp.int32)
    return TargetDesign(jnp.concatenate([from_output, from_state], axis=1), particular, basis, gain, status)


def steady_state_target(design: TargetDesign, Gamma, C, r, w_s, v_s):
    """(x_s, u_s) for setpoint r under constant state and output offsets w_s, v_s.

    The solution of (I − Φ) x_s − Γ u_s = w_s, C x_s = r − v_s factored by
    :func:`target_design` (``Gamma`` gives n; the factors hold C).

    Parameters
    ----------
    design : TargetDesign
        The factored target equations.
    Gamma, C : array_like
        The model's Γ and C.
    r : array_like
        The setpoint.
    w_s, v_s : array_like
        The state and output offsets.

    Returns
    -------
    x_s, u_s : array
        The target.
    """
    n = Gamma.shape[0]
    z = design.solution @ jnp.concatenate([r - v_s, w_s])
    return z[:n], z[n:]


def measured_bias_map(C, Cr):
    """Return the map M from measured outputs to controlled outputs.

    M (r_c × r): M[i, j] = 1 where controlled output i is measured output j (row i of
    C_r equals row j of C, to rounding), else 0. It carries the measured outputs' offsets
    (e_f, Cη η) over to the controlled outputs that are measured; a controlled output
    that is not measured (Example 1's concentration) has no offset of its own, and its
    target follows from the state disturbance alone.
    """
    scale = jnp.maximum(jnp.max(jnp.abs(C)), jnp.max(jnp.abs(Cr)))
    tol = 8 * jnp.finfo(C.dtype).eps * jnp.maximum(scale, 1.0)
    same = jnp.all(jnp.abs(Cr[:, None, :] - C[None, :, :]) <= tol, axis=-1)
    return (same & (jnp.cumsum(same, axis=1) == 1)).astype(C.dtype)


def innovation_bias_target(design: TargetDesign, Gamma, C, L, r, e_f):
    """Return the innovation-bias target of eqs. 100–103.

    Eqs. 100–103: the target under w_s = L e_f, v_s = e_f (for stable Φ,
    u_s = K_u† (r − K_e e_f) with K_e = C (I − Φ)⁻¹ L + I).

    Parameters
    ----------
    design : TargetDesign
        The factored target equations.
    Gamma, C, L : array_like
        The model and predictor gain.
    r : array_like
        The setpoint.
    e_f : array_like
        The filtered innovation.

    Returns
    -------
    x_s, u_s : array
        The target.
    """
    return steady_state_target(design, Gamma, C, r, L @ e_f, e_f)


def augmented_target(design: TargetDesign, Gamma, C, Gamma_beta, C_eta, r, beta, eta):
    """Eqs. 114–115 with the estimated disturbances β̂, η̂ of the augmented model.

    The target under w_s = Γβ β̂, v_s = Cη η̂ (for stable Φ, u_s = K_u† [r − K_β β̂ − Cη
    η̂], K_β = C (I − Φ)⁻¹ Γβ, x_s = (I − Φ)⁻¹ (Γ u_s + Γβ β̂)). Output bias (Γβ = 0, Cη =
    I) gives eqs. 116–117, input bias (Γβ = Γ, Cη = 0) eqs. 118–119.

    Parameters
    ----------
    design : TargetDesign
        The factored target equations (plant states).
    Gamma, C : array_like
        The plant model.
    Gamma_beta, C_eta : array_like
        The disturbance couplings.
    r : array_like
        The setpoint.
    beta, eta : array_like
        The estimated disturbances.

    Returns
    -------
    x_s, u_s : array
        The target.
    """
    return steady_state_target(design, Gamma, C, r, Gamma_beta @ beta, C_eta @ eta)


class ConstrainedTarget(NamedTuple):
    """The target QP of eqs. 197–203, set up once.

    It is posed in the coordinates t of the steady states,
    z_s = [x_s; u_s] = N⁺ L e_f + Z t (:class:`TargetDesign`). Its outputs
    are y_s = K t + K_e e_f, K_e = [C 0] N⁺ L + ``offset``, and its input
    u_s = Z_u t + U_e e_f, U_e the input rows of N⁺ L. ``f_map`` and ``f_input`` map
    b = r − K_e e_f and U_e e_f to the QP's linear term; ``u_bounds`` are the input
    bounds; ``free_map`` and ``free_offset`` give the unconstrained target's t from b
    and e_f, and ``input_pinv`` is Z_u⁺, for the fallback of :func:`constrained_target`.
    With m ≤ r the QP is the bounded least squares of eqs. 197–199; with m > r its
    first r rows are the equalities K t = b of eqs. 201–202.

    Attributes
    ----------
    design : TargetDesign
        The factored target equations.
    L, K_e : array
        The predictor gain and the offset map of the outputs.
    f_map, f_input : array
        Maps to the QP's linear term.
    u_bounds : tuple
        The input bounds.
    qp : QPSetup
        The target QP's set-up.
    U_e : array
        The input rows of N⁺ L.
    free_map, free_offset : array
        The unconstrained target's t.
    input_pinv : array
        Z_u⁺.
    """

    design: TargetDesign
    L: jax.Array
    K_e: jax.Array
    f_map: jax.Array
    u_bounds: tuple
    qp: QPSetup
    U_e: jax.Array
    f_input: jax.Array
    free_map: jax.Array
    free_offset: jax.Array
    input_pinv: jax.Array


def constrained_target_design(Phi, Gamma, C, L, u_bounds, weight, offset=None) -> ConstrainedTarget:
    """Set up the constrained target problem of §4.3.1 (eqs. 197–203).

    The problem is posed for the innovation-bias model, with y_s the steady outputs
    under e_f:

    * m ≤ r (eqs. 197–199): min (r − y_s)ᵀ W (r − y_s) s.t. u^L ≤ u_s ≤ u^H,
      W = ``weight`` (r×r, the w_e of eq. 197);
    * m > r (eqs. 200–203): min u_sᵀ W u_s s.t. y_s = r, u^L ≤ u_s ≤ u^H,
      W = ``weight`` (m×m, the w_U of eq. 200);

    over the steady states of the model, so that integrating plants have targets too
    (:class:`ConstrainedTarget`; for stable Φ, y_s = K_u u_s + K_e e_f as printed).
    ``u_bounds`` is a (low, high) pair of m-vectors. For controlled outputs z = C_r x
    that are not the measured ones, pass C_r as ``C`` and :func:`measured_bias_map`'s M
    as ``offset`` (the measured outputs' offsets that z carries; identity by default).

    Parameters
    ----------
    Phi, Gamma, C, L : array_like
        The model and predictor gain.
    u_bounds : tuple of array_like
        (low, high) of the inputs.
    weight : array_like
        The target QP's weight (r×r for m ≤ r, m×m for m > r).
    offset : array_like, optional
        The outputs' offset map (default I).

    Returns
    -------
    ConstrainedTarget
        The target problem, set up once.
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
    n, m, r = Phi.shape[0], Gamma.shape[1], C.shape[0]
    design = target_design(Phi, Gamma, C)
    K, Z_u = design.gain, design.basis[n:]
    particular = mm(design.particular, L)
    K_e = mm(C, particular[:n]) + offset
    U_e = particular[n:]
    if m > r:
        # K t = b on the feasible set, so adding ‖K t − b‖² (scaled like the objective)
        # changes nothing there and makes the Hessian definite along the directions of t
        # that Z_uᵀ W Z_u leaves flat (a state at a pole of 1 that moves with no input).
        H_u = mm(mm(Z_u.T, weight), Z_u)
        scale = jnp.trace(H_u) / jnp.maximum(jnp.trace(mm(K.T, K)), jnp.finfo(Phi.dtype).tiny)
        H = 2.0 * (H_u + scale * mm(K.T, K))
        f_map, f_input = -2.0 * scale * K.T, 2.0 * mm(Z_u.T, weight)
        A = jnp.concatenate([K, Z_u])
        zeros = jnp.zeros(r, Phi.dtype)
        lower, upper = jnp.concatenate([zeros, low]), jnp.concatenate([zeros, high])
    else:
        H, A, f_map = 2.0 * mm(mm(K.T, weight), K), Z_u, -2.0 * mm(K.T, weight)
        f_input = jnp.zeros((m, m), Phi.dtype)
        lower, upper = low, high
    # The unconstrained target's t = free_map b + free_offset e_f, from z_s of
    # [r − offset e_f; L e_f] with r − offset e_f = b + C N⁺_x L e_f.
    from_output, from_state = design.solution[:, :r], design.solution[:, r:]
    free_map = mm(design.basis.T, from_output)
    free_offset = mm(design.basis.T, mm(from_output, mm(C, particular[:n])) + mm(from_state, L) - particular)
    return ConstrainedTarget(design, L, K_e, f_map, (low, high), qp_setup(H, A, lower, upper), U_e, f_input,
                             free_map, free_offset, jnp.linalg.pinv(Z_u))


def constrained_target(target: ConstrainedTarget, Gamma, r, e_f):
    """(x_s, u_s, status) of eqs. 197–203 for setpoint r and filtered innovation e_f.

    t from the target QP and z_s = N⁺ L e_f + Z t (eq. 197/201). If the QP fails (e.g. the
    setpoint is unreachable within the bounds when m > r), u_s is the unconstrained target
    of eq. 102 clipped to the bounds, x_s its steady state (for stable Φ), and ``status``
    says why.

    Parameters
    ----------
    target : ConstrainedTarget
        The target problem.
    Gamma : array_like
        The model's Γ.
    r : array_like
        The setpoint.
    e_f : array_like
        The filtered innovation.

    Returns
    -------
    x_s, u_s : array
        The target.
    status : int array
        The target QP's status.
    """
    n = Gamma.shape[0]
    design = target.design
    b = r - target.K_e @ e_f
    u_p = target.U_e @ e_f
    low, high = target.u_bounds
    Z_u = design.basis[n:]
    if target.qp.A.shape[0] > low.shape[0]:
        lower, upper = jnp.concatenate([b, low - u_p]), jnp.concatenate([b, high - u_p])
    else:
        lower, upper = low - u_p, high - u_p
    sol = qp_solve(target.qp, target.f_map @ b + target.f_input @ u_p, lower, upper)
    ok = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
    # The fallback: the unconstrained t, its input clipped and moved back into t along
    # the directions that change u_s (all of them for stable Φ).
    t_free = target.free_map @ b + target.free_offset @ e_f
    u_clipped = jnp.clip(Z_u @ t_free + u_p, low, high)
    t_fallback = t_free + target.input_pinv @ (u_clipped - u_p - Z_u @ t_free)
    t = jnp.where(ok, sol.x, t_fallback)
    z = design.particular @ (target.L @ e_f) + design.basis @ t
    return z[:n], jnp.where(ok, z[n:], u_clipped), sol.status
