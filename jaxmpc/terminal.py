"""The terminal weight of conventional MPC (notes §4.2, eqs. 151, 155 and 178).

:func:`~jaxmpc.mpc_design` offers three, by its ``terminal`` argument:

* ``"output"``: an r×r weight w∞ on the last predicted error ε(k+p|k), in the last
  block of W_E (eq. 178); the user gives it as ``w_inf``.
* ``"lyapunov"``: eq. 155 as printed, w∞ = Cᵀ w_e C + Φᵀ w∞ Φ, weighing the terminal
  state x̂(k+p|k) − x_s: the cost of the errors from k+p on when the input stays at
  its target u_s from k+p, which needs Φ stable (the design's status is
  NOT_STABILIZABLE otherwise) and leaves the cost of the last move back to u_s out.
* ``"lq"`` (the default without ``w_inf``): the cost-to-go of the infinite-horizon LQ
  problem with the moves as input. In deviations from the steady-state target
  (x_s, u_s) of the last reference y_r(k+p|k) (eqs. 71–77 with the innovation bias or
  the disturbance states), the model x̃(j+1) = Φ x̃(j) + Γ ũ(j), ε(j) = −C x̃(j) is,
  with ξ(j) = [x̃(j); ũ(j−1)] and the move v(j) = Δu(j) as its input,

      ξ(j+1) = A_ξ ξ(j) + B_ξ v(j),   A_ξ = [Φ Γ; 0 I],   B_ξ = [Γ; I],

  with the stage cost ξᵀ Q_ξ ξ + vᵀ w_Δu v, Q_ξ = blkdiag(Cᵀ w_e C, 0). Its cost-to-go
  ξᵀ P ξ, P the stabilising DARE solution (w_Δu ≻ 0), is the terminal cost; with
  q = p free moves the unconstrained MPC is then the infinite-horizon LQ law
  Δu(k) = −K ξ(k). It needs no stable Φ: it is the weight of the constrained LQR of
  Scokaert and Rawlings (1998), stabilising whenever the bounds are inactive beyond
  k+p. (Muske and Rawlings (1993), whom the notes cite for unstable Φ, instead add a
  terminal constraint that zeroes the unstable modes at k+p.)

Both computed weights hold the stage at k+p, so the last output block of W_E is then
zero. They are ξᵀ P ξ on the same ξ, with P = blkdiag(w∞, 0) for eq. 155.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ._linalg import mm, mv, spectral_radius
from .prediction import Prediction
from .riccati import dlyap, solve_lqr
from .status import Status
from .targets import TargetDesign, steady_state_target, target_design

__all__ = ["terminal_cost_design", "terminal_hessian", "terminal_linear_term", "TerminalCost", "TERMINALS"]


class TerminalCost(NamedTuple):
    """ξᵀ P ξ on ξ = [x̂(k+p|k) − x_s; u(k+p−1|k) − u_s] = M U_f + ξ0 (module docstring).

    ``M`` maps the moves U_f to ξ; ``T_x`` and ``T_d`` give the estimator's state at k+p
    without the moves, z = T_x x̂(k|k−1) + T_d d (its first n entries the plant state,
    the rest the disturbance states of an augmented model, constant after k+1);
    ``targets`` factors the target of the plant (Φ, Γ, C). ``status`` is the worst of
    the DARE's (or, for eq. 155, NOT_STABILIZABLE where Φ is not stable) and the
    target's.
    """

    P: jax.Array
    M: jax.Array
    T_x: jax.Array
    T_d: jax.Array
    targets: TargetDesign
    status: jax.Array


TERMINALS = ("output", "lyapunov", "lq")


def terminal_cost_design(Phi, Gamma, C, w_e, w_du, state_pred: Prediction, expand, kind: str = "lq") -> TerminalCost:
    """Design the terminal cost ``kind`` for the plant.

    The terminal cost ``kind`` ("lq" or "lyapunov", module docstring) for the plant
    (Φ, Γ, C) (the first n states of the estimator), from ``state_pred``, the
    predictions of the estimator's state (C = I) over the horizon, and ``expand``, the
    map from U_f to the per-step inputs.
    """
    n, m = Gamma.shape
    dtype = Phi.dtype
    Q_x = mm(mm(C.T, w_e), C)
    if kind == "lyapunov":  # eq. 155: w∞ = Cᵀ w_e C + Φᵀ w∞ Φ, for stable Φ
        stable = spectral_radius(Phi) < 1.0
        P = jax.scipy.linalg.block_diag(dlyap(jnp.where(stable, Phi, 0.0).T, Q_x), jnp.zeros((m, m), dtype))
        weight_status = jnp.where(stable, Status.SOLVED, Status.NOT_STABILIZABLE).astype(jnp.int32)
    else:
        A = jnp.block([[Phi, Gamma], [jnp.zeros((m, n), dtype), jnp.eye(m, dtype=dtype)]])
        B = jnp.concatenate([Gamma, jnp.eye(m, dtype=dtype)])
        lq = solve_lqr(A, B, jax.scipy.linalg.block_diag(Q_x, jnp.zeros((m, m), dtype)), w_du)
        P, weight_status = lq.S, lq.status
    n_est = state_pred.S_x.shape[1]
    last = slice(state_pred.S_x.shape[0] - n_est, None)
    M = jnp.concatenate([state_pred.S_u[last][:n], expand[-m:]])
    targets = target_design(Phi, Gamma, C)
    return TerminalCost(P, M, state_pred.S_x[last], state_pred.S_d[last], targets,
                        jnp.maximum(weight_status, targets.status))


def terminal_hessian(terminal: TerminalCost):
    """Return the terminal cost's part of the QP Hessian, 2 Mᵀ P M."""
    return 2.0 * mm(mm(terminal.M.T, terminal.P), terminal.M)


def terminal_linear_term(terminal: TerminalCost, Phi, Gamma, C, L, x_hat, d, r_last, offset):
    """Return the terminal cost's part of F(k).

    The terminal cost's part of F(k), 2 Mᵀ P ξ0, with ξ0 = [z[:n] − x_s; −u_s] and the
    target (x_s, u_s) of ``r_last`` = y_r(k+p|k) under the disturbances the estimator
    predicts: w_s = L e_f (+ Γd d_m, measured), v_s = ``offset`` e_f with the innovation
    bias (eqs. 100–103; offset I, or the map of the controlled outputs that are measured),
    or the couplings of the disturbance states z[n:] of an augmented model (eqs.
    114–115). ``C`` gives the tracked outputs (C_r for controlled ones).
    """
    n = terminal.targets.particular.shape[1]
    z = mv(terminal.T_x, x_hat) + mv(terminal.T_d, d)
    if Phi.shape[0] > n:
        w_s, v_s = mv(Phi[:n, n:], z[n:]), mv(C[:, n:], z[n:])
    else:  # d = e_f, or [e_f; d_m] with measured disturbances (L then [L, Γd])
        w_s, v_s = mv(L, d), mv(offset, d[:offset.shape[1]])
    x_s, u_s = steady_state_target(terminal.targets, Gamma[:n], C[:, :n], r_last, w_s, v_s)
    xi0 = jnp.concatenate([z[:n] - x_s, -u_s])
    return 2.0 * mv(terminal.M.T, mv(terminal.P, xi0))
