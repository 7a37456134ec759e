"""MPC prediction matrices and the condensed QP (notes §4.1–§4.2.3, eqs. 120–194).

Predictions over p steps, with the future inputs parametrised by q decision moves
U_f = [u(k|k); …] through input blocks (eqs. 146–150): block i holds its move for
``blocks[i]`` steps, so a control horizon q is ``blocks = (1,)*(q-1) + (p-q+1,)``
(eq. 146/171). Then

    Ŷ = S_x x̂(k|k−1) + S_u U_f + S_d d(k)                                  (172)

where d(k) is the filtered innovation e_f(k) (innovation bias, eq. 173: S_η) or the
augmented-model innovation e_a(k) (eqs. 142–145: the first step carries L_a e_a). The
state-space MPC predicts states instead (eqs. 195–196: C = I, L e_f at every step).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks
from ._compile import jit
from ._linalg import mm, mv

__all__ = ["augmented_prediction", "control_horizon_blocks", "innovation_bias_prediction", "mpc_constraint_bounds",
           "mpc_constraint_matrix", "mpc_hessian", "mpc_linear_term", "mpc_weights", "MPCWeights",
           "output_prediction", "Prediction", "reference_trajectory", "soften_output_bounds", "soften_output_rows",
           "soften_qp_vectors", "state_prediction", "tile_over_horizon"]


class Prediction(NamedTuple):
    """Ŷ = S_x x̂ + S_u U_f + S_d d (eq. 172), ΔU = Λ U_f − Λ0 u(k−1) (eq. 180).

    Shapes: S_x (p·r, n), S_u (p·r, q·m), S_d (p·r, r), Lambda (q·m, q·m),
    Lambda0 (q·m, m), and ``expand`` (p·m, q·m) maps U_f to the p per-step inputs.

    Attributes
    ----------
    S_x, S_u, S_d : array
        The prediction matrices on x̂, U_f and d.
    Lambda, Lambda0 : array
        The move maps Λ and Λ0.
    expand : array
        The map from U_f to the p per-step inputs.
    """

    S_x: jax.Array
    S_u: jax.Array
    S_d: jax.Array
    Lambda: jax.Array
    Lambda0: jax.Array
    expand: jax.Array


def control_horizon_blocks(p: int, q: int) -> tuple[int, ...]:
    """Blocks of a control horizon q over p steps: moves free for q−1 steps, then held (eq. 146).

    Parameters
    ----------
    p : int
        Prediction horizon.
    q : int
        Control horizon, 1 ≤ q ≤ p.

    Returns
    -------
    tuple of int
        The block lengths, summing to p.
    """
    p = _checks.check_positive_int("p", p)
    q = _checks.check_positive_int("q", q)
    if q > p:
        raise ValueError(f"the control horizon q = {q} may not exceed the prediction horizon p = {p}")
    return (1,) * (q - 1) + (p - q + 1,)


def validate_horizons(p, q, blocks) -> tuple[int, ...]:
    """Check the horizons and return the input blocks of a prediction horizon ``p``.

    The input blocks of a prediction horizon ``p`` with a control horizon ``q`` or given
    ``blocks`` (one of the two), checked: a ValueError names the argument at fault.
    """
    if blocks is None:
        return control_horizon_blocks(p, p if q is None else q)
    if q is not None:
        raise ValueError("give either q (control horizon) or blocks (input blocking), not both")
    blocks = tuple(int(b) for b in blocks)
    if not blocks or min(blocks) < 1 or sum(blocks) != p:
        raise ValueError(f"blocks must be positive integers summing to p = {p}, got {blocks}")
    return blocks


def _expansion(blocks, m, dtype):
    """(p·m × q·m) 0/1 matrix: step j takes the move of the block it falls in (eqs. 147–149)."""
    owner = np.repeat(np.arange(len(blocks)), blocks)
    E = (owner[:, None] == np.arange(len(blocks))[None, :]).astype(np.float64)
    return jnp.asarray(np.kron(E, np.eye(m)), dtype)


def _differencing(q, m, dtype):
    """Λ and Λ0 of eq. 181 (moves between block starts, Remark 7)."""
    Lam = np.eye(q * m) - np.eye(q * m, k=-m)
    Lam0 = np.zeros((q * m, m))
    Lam0[:m] = np.eye(m)
    return jnp.asarray(Lam, dtype), jnp.asarray(Lam0, dtype)


def _markov(Phi, Gamma, C, p):
    """[CΦʲ] for j = 1…p and [CΦʲΓ] for j = 0…p−1, by one scan."""
    def step(P, _):  # P = Φʲ
        return mm(Phi, P), (mm(C, mm(Phi, P)), mm(C, mm(P, Gamma)), P)

    n = Phi.shape[0]
    _, (CPhi, CPhiG, powers) = lax.scan(step, jnp.eye(n, dtype=Phi.dtype), None, length=p)
    return CPhi, CPhiG, powers


def _build(Phi, Gamma, C, first_step, p, blocks, disturbance):
    """Build the prediction matrices for the given disturbance formulation.

    Prediction matrices; ``disturbance`` says how d enters: "innovation" (through
    L at every step plus the output offset I, eq. 173), "augmented" (through L_a at the
    first step only, eqs. 142–145) or "state" (through L at every step, eq. 195).
    """
    r, m = C.shape[0], Gamma.shape[1]
    CPhi, CPhiG, powers = _markov(Phi, Gamma, C, p)
    S_x = CPhi.reshape(p * r, -1)
    j = np.arange(p)
    lag = j[:, None] - j[None, :]  # block (j, i): C Φ^(j−i) Γ for j ≥ i
    full = jnp.where((lag >= 0)[:, :, None, None], CPhiG[np.clip(lag, 0, p - 1)], 0.0)
    full = full.transpose(0, 2, 1, 3).reshape(p * r, p * m)
    expand = _expansion(blocks, m, Phi.dtype)
    S_u = mm(full, expand)
    # Disturbance term: C Φ^(j−1) · first_step, or Σ_{i<j} C Φ^i · first_step when it acts every step.
    acting = powers if disturbance == "augmented" else jnp.cumsum(powers, axis=0)
    S_d = jnp.einsum("ri,jik,kl->jrl", C, acting, first_step)
    if disturbance == "innovation":
        S_d = S_d + jnp.eye(r, dtype=Phi.dtype)
    Lam, Lam0 = _differencing(len(blocks), m, Phi.dtype)
    return Prediction(S_x, S_u, S_d.reshape(p * r, -1), Lam, Lam0, expand)


_build_jit = jit(_build, level=0, one_problem=True, static_argnames=("p", "blocks", "disturbance"))


def _validate_system(Phi, Gamma, C, gain, gain_name):
    dtype = _checks.common_dtype(Phi, Gamma, C, gain)
    Phi, Gamma, C = _checks.state_space(("Phi", "Gamma", "C"), Phi, Gamma, C, dtype)
    n, r = Phi.shape[0], C.shape[0]
    gain = jnp.zeros((n, r), dtype) if gain is None else _checks.as_array(gain_name, gain, dtype, ndim=2)
    _checks.check_shape(gain_name, gain, (n, r))
    return Phi, Gamma, C, gain


def innovation_bias_prediction(Phi, Gamma, C, p, q=None, *, blocks=None, L=None) -> Prediction:
    """Predictions of the innovation-bias formulation, eqs. 129–135 and 172–174.

    ŷ(k+j|k) = CΦʲ x̂(k|k−1) + Σ CΦ^(j−1−i) Γ u(k+i|k) + [C(Φ^(j−1)+…+I)L + I] e_f(k),

    so ``S_d`` is S_η of eq. 173. ``L = None`` is the open-loop observer of Remark 5
    (S_η = [I; …; I], eqs. 136–139). ``q`` is the control horizon (default p) or
    ``blocks`` the input-blocking lengths m_i (eqs. 147–150).

    Parameters
    ----------
    Phi, Gamma, C : array_like
        The model.
    p : int
        Prediction horizon.
    q : int, optional
        Control horizon (default p).
    blocks : sequence of int, optional
        Input-blocking lengths (instead of q).
    L : (n, r) array_like, optional
        Predictor gain (None: the open-loop observer).

    Returns
    -------
    Prediction
        S_x, S_u, S_η and the move maps.
    """
    Phi, Gamma, C, L = _validate_system(Phi, Gamma, C, L, "L")
    p = _checks.check_positive_int("p", p)
    return _build_jit(Phi, Gamma, C, L, p=p, blocks=validate_horizons(p, q, blocks),
                      disturbance="innovation")


def augmented_prediction(Phi_a, Gamma_a, C_a, L_a, p, q=None, *, blocks=None) -> Prediction:
    """Build the predictions of the state-augmentation formulation, eqs. 142–145.

    They are:

    x̂a(k+1|k) = Φa x̂a(k|k−1) + Γua u(k|k) + La e_a(k), later steps without La, so
    ŷ(k+j|k) = Ca Φaʲ x̂a(k|k−1) + Σ Ca Φa^(j−1−i) Γua u(k+i|k) + Ca Φa^(j−1) La e_a(k).
    ``S_d`` multiplies e_a(k).

    Parameters
    ----------
    Phi_a, Gamma_a, C_a : array_like
        The augmented model.
    L_a : array_like
        Its predictor gain.
    p : int
        Prediction horizon.
    q : int, optional
        Control horizon (default p).
    blocks : sequence of int, optional
        Input-blocking lengths.

    Returns
    -------
    Prediction
        The output predictions.
    """
    Phi_a, Gamma_a, C_a, L_a = _validate_system(Phi_a, Gamma_a, C_a, L_a, "L_a")
    p = _checks.check_positive_int("p", p)
    return _build_jit(Phi_a, Gamma_a, C_a, L_a, p=p, blocks=validate_horizons(p, q, blocks),
                      disturbance="augmented")


def state_prediction(Phi, Gamma, L, p, q=None, *, blocks=None, first_step_only=False) -> Prediction:
    """Build the state predictions of the state-space MPC, eqs. 195–196.

    They are:

    ẑ(k+j) = Φ ẑ(k+j−1) + Γ u(k+j−1|k) + L e_f(k),  ẑ(k) = x̂(k|k−1),

    stacked as Ẑ = S_x x̂ + S_u U_f + S_d e_f over j = 1…p (the prediction matrices
    with C = I; ``S_d`` = [(Φ^(j−1) + … + I) L]). ``L = None`` is the open-loop observer.
    With ``first_step_only``, L e(k) enters at the first step alone: the states of the
    augmented-model predictions (eqs. 142–145), ``S_d`` = [Φ^(j−1) L].

    Parameters
    ----------
    Phi, Gamma : array_like
        The model.
    L : (n, r) array_like or None
        Predictor gain.
    p : int
        Prediction horizon.
    q : int, optional
        Control horizon (default p).
    blocks : sequence of int, optional
        Input-blocking lengths.
    first_step_only : bool
        Let L e(k) enter at the first step alone.

    Returns
    -------
    Prediction
        The state predictions.
    """
    dtype = _checks.common_dtype(Phi, Gamma, L)
    Phi = _checks.as_array("Phi", Phi, dtype, ndim=2)
    n = _checks.check_square("Phi", Phi)
    Phi, Gamma, C, _ = _validate_system(Phi, Gamma, jnp.eye(n, dtype=dtype), None, "L")
    L = jnp.zeros((n, 1), dtype) if L is None else _checks.as_array("L", L, dtype, ndim=2)
    if L.shape[0] != n:
        raise ValueError(f"L must have {n} rows (Phi is {n}x{n}), got shape {tuple(L.shape)}")
    p = _checks.check_positive_int("p", p)
    return _build_jit(Phi, Gamma, C, L, p=p, blocks=validate_horizons(p, q, blocks),
                      disturbance="augmented" if first_step_only else "state")


def output_prediction(states: Prediction, C, offset=None) -> Prediction:
    """Build the output predictions from the state predictions.

    Predictions of the outputs C x̂(k+j|k) (+ ``offset`` d at every step) from the
    state predictions ``states`` (:func:`state_prediction`): blkdiag(C) S_x, blkdiag(C)
    S_u and blkdiag(C) S_d + [offset; …; offset]. The innovation-bias outputs are
    C x̂ + e_f (offset I, eq. 172); controlled outputs z = C_r x̂ carry the offset of the
    measured outputs they are (:func:`~jaxmpc.targets.measured_bias_map`).
    """
    p = states.S_x.shape[0] // states.S_x.shape[1]
    blocks = jnp.kron(jnp.eye(p, dtype=C.dtype), C)
    S_d = mm(blocks, states.S_d)
    if offset is not None:
        S_d = S_d + jnp.tile(offset, (p, 1))
    return states._replace(S_x=mm(blocks, states.S_x), S_u=mm(blocks, states.S_u), S_d=S_d)


class MPCWeights(NamedTuple):
    """Block weights W_E = blkdiag(w_e, …, w_e, w∞) and W_U = blkdiag(w_Δu, …) (eqs. 178–179).

    Attributes
    ----------
    W_E : array
        The block error weight.
    W_U : array
        The block move weight.
    """

    W_E: jax.Array
    W_U: jax.Array


def mpc_weights(w_e, w_du, w_inf, p: int, q: int) -> MPCWeights:
    """Build the block weights W_E and W_U of eqs. 178–179.

    W_E = blkdiag(w_e, …, w_e, w∞) over p output blocks (eq. 178; w∞ is an r×r weight on
    the last predicted error) and W_U = blkdiag(w_Δu, …) over q move blocks (eq. 179).

    Parameters
    ----------
    w_e : (r, r) array_like
        Error weight.
    w_du : (m, m) array_like
        Move weight.
    w_inf : (r, r) array_like or None
        Weight on the last predicted error (None: w_e).
    p, q : int
        Prediction horizon and number of move blocks.

    Returns
    -------
    MPCWeights
        W_E and W_U.
    """
    w_e, w_du, w_inf = (jnp.asarray(w) for w in (w_e, w_du, w_inf))
    blocks_e = [w_e] * (p - 1) + [w_inf]
    return MPCWeights(jax.scipy.linalg.block_diag(*blocks_e), jax.scipy.linalg.block_diag(*[w_du] * q))


def reference_trajectory(r, y, gamma, p: int):
    """Return the filtered setpoint trajectory of eq. 163, stacked over j = 1…p.

    It is:

    y_r(k+j|k) = y(k) + (I − Φ_r^j)(r(k) − y(k)) = r − Φ_r^j (r − y),  Φ_r = diag(γ),

    the closed form of x_r(k+j+1|k) = Φ_r x_r(k+j|k) + (I − Φ_r)(r − y), x_r(k|k) = 0.
    γ = 0 gives r at every step. Powers by cumulative product (a finite gradient at γ = 0).

    Parameters
    ----------
    r : (r,) array_like
        The setpoint.
    y : (r,) array_like
        The measurement y(k).
    gamma : float or (r,) array_like
        The filter constants γ.
    p : int
        Prediction horizon.

    Returns
    -------
    (p·r,) array
        The stacked trajectory.
    """
    powers = jnp.cumprod(jnp.broadcast_to(gamma, (p,) + jnp.shape(r)), axis=0)
    return (r[None, :] - powers * (r - y)[None, :]).reshape(-1)


def mpc_hessian(pred: Prediction, weights: MPCWeights):
    """H = 2 (S_uᵀ W_E S_u + Λᵀ W_U Λ), eq. 183.

    Parameters
    ----------
    pred : Prediction
        The predictions.
    weights : MPCWeights
        The block weights.

    Returns
    -------
    array
        The Hessian H.
    """
    return 2.0 * (mm(mm(pred.S_u.T, weights.W_E), pred.S_u)
                  + mm(mm(pred.Lambda.T, weights.W_U), pred.Lambda))


def mpc_linear_term(pred: Prediction, weights: MPCWeights, x_hat, d, u_prev, R):
    """F(k) = −2 [S_uᵀ W_E (R − S_x x̂ − S_d d) + Λᵀ W_U Λ0 u(k−1)], eq. 184 (with S_η e_f, docs/corrections.md).

    The unconstrained optimum is U_f = −H⁻¹ F (eq. 185, corrected).

    Parameters
    ----------
    pred : Prediction
        The predictions.
    weights : MPCWeights
        The block weights.
    x_hat : array_like
        x̂(k|k−1).
    d : array_like
        The disturbance term (e_f for the innovation bias).
    u_prev : (m,) array_like
        u(k−1).
    R : array_like
        The stacked reference trajectory.

    Returns
    -------
    array
        F(k).
    """
    free = R - mv(pred.S_x, x_hat) - mv(pred.S_d, d)
    return -2.0 * (mv(pred.S_u.T, mv(weights.W_E, free))
                   + mv(pred.Lambda.T, mv(weights.W_U, mv(pred.Lambda0, u_prev))))


def _output_rows(v, output_rows):
    """``v[output_rows]`` (all of v for None).

    A NumPy array of consecutive rows (the window p1…p) is taken as a slice, which under
    ``vmap`` on CPU costs less than a gather.
    """
    if output_rows is None:
        return v
    if isinstance(output_rows, np.ndarray) and output_rows.size and np.array_equal(
            output_rows, output_rows[0] + np.arange(output_rows.size)):
        return v[int(output_rows[0]):int(output_rows[0]) + output_rows.size]
    return v[jnp.asarray(output_rows)]


def mpc_constraint_matrix(pred: Prediction, output_rows=None):
    """Rows of eq. 194 as two-sided constraints: A = [I; Λ; S_u(window)].

    ``output_rows`` (an index array into the p·r predicted outputs, e.g. the window
    p1…p of eq. 159) selects the output rows; default all.

    Parameters
    ----------
    pred : Prediction
        The predictions.
    output_rows : array_like of int, optional
        The predicted outputs that carry bounds.

    Returns
    -------
    array
        The constraint rows A.
    """
    n_u = pred.S_u.shape[1]
    S_y = _output_rows(pred.S_u, output_rows)
    return jnp.concatenate([jnp.eye(n_u, dtype=pred.S_u.dtype), pred.Lambda, S_y], axis=0)


def tile_over_horizon(name, v, total):
    """Return a per-step bound vector tiled over the horizon (or an already stacked one)."""
    if total % v.shape[-1]:
        raise ValueError(f"{name} has {v.shape[-1]} entries, which does not divide {total}")
    return jnp.tile(v, total // v.shape[-1])


def mpc_constraint_bounds(pred: Prediction, x_hat, d, u_prev, u_bounds, du_bounds, y_bounds,
                          output_rows=None):
    """(lower, upper) of eq. 194 (corrected).

    U^L ≤ U ≤ U^H, ΔU^L + Λ0 u(k−1) ≤ Λ U ≤ ΔU^H + Λ0 u(k−1), Y^L − S_x x̂ − S_d d ≤ S_u U ≤
    Y^H − S_x x̂ − S_d d  (Y^L, not Y^H, in the last block).

    Each bounds argument is a pair (low, high) of per-step vectors (m or r entries,
    repeated over the horizon) or of stacked vectors; ±inf means unbounded.

    Parameters
    ----------
    pred : Prediction
        The predictions.
    x_hat, d : array_like
        x̂(k|k−1) and the disturbance term.
    u_prev : (m,) array_like
        u(k−1).
    u_bounds, du_bounds, y_bounds : tuple of array_like
        (low, high) for u, Δu and the outputs.
    output_rows : array_like of int, optional
        The predicted outputs that carry bounds.

    Returns
    -------
    lower, upper : array
        The bounds of the rows of :func:`mpc_constraint_matrix`.
    """
    dtype = pred.S_u.dtype
    q_m, p_r = pred.S_u.shape[1], pred.S_x.shape[0]
    (uL, uH), (duL, duH), (yL, yH) = (
        tuple(tile_over_horizon(name, jnp.asarray(b, dtype), total) for b in bounds)
        for name, bounds, total in (("u_bounds", u_bounds, q_m), ("du_bounds", du_bounds, q_m),
                                    ("y_bounds", y_bounds, p_r)))
    shift = mv(pred.Lambda0, u_prev)
    free = mv(pred.S_x, x_hat) + mv(pred.S_d, d)
    yL, yH = _output_rows(yL - free, output_rows), _output_rows(yH - free, output_rows)
    return jnp.concatenate([uL, duL + shift, yL]), jnp.concatenate([uH, duH + shift, yH])


def soften_output_rows(H, A, n_outputs: int, slack_weight):
    """Soft output constraints with one slack ε ≥ 0 (MATLAB's equal concern for relaxation).

    The output rows Y^L ≤ S_u U ≤ Y^H (the last ``n_outputs`` rows of A, eq. 194) become
    S_u U + ε ≥ Y^L and S_u U − ε ≤ Y^H, and the cost gains ρ ε + ρ ε² (ρ =
    ``slack_weight``). The linear term is an exact penalty: when the hard problem is
    feasible and ρ exceeds its output multipliers, the soft solution equals the hard one;
    otherwise the QP stays feasible. Returns (H, A, f_slack) for [U; ε]; bounds come from
    :func:`soften_output_bounds`.
    """
    n_u = H.shape[0]
    hard, S_y = A[:-n_outputs], A[-n_outputs:]
    dtype = H.dtype
    H_soft = jnp.zeros((n_u + 1, n_u + 1), dtype).at[:n_u, :n_u].set(H).at[n_u, n_u].set(2.0 * slack_weight)
    col = lambda value, rows: jnp.full((rows, 1), value, dtype)  # noqa: E731
    A_soft = jnp.concatenate([
        jnp.concatenate([hard, col(0.0, hard.shape[0])], axis=1),
        jnp.concatenate([S_y, col(1.0, n_outputs)], axis=1),
        jnp.concatenate([S_y, col(-1.0, n_outputs)], axis=1),
        jnp.concatenate([jnp.zeros((1, n_u), dtype), col(1.0, 1)], axis=1),
    ], axis=0)
    f_slack = jnp.zeros(n_u + 1, dtype).at[n_u].set(slack_weight)
    return H_soft, A_soft, f_slack


def soften_qp_vectors(F, lower, upper, f_slack, n_outputs: int):
    """Return a step's (F, lower, upper) for the softened QP.

    A step's (F, lower, upper) for the QP of :func:`soften_output_rows`: F with the
    slack's entry and its linear weight ``f_slack`` (the design's), the bounds by
    :func:`soften_output_bounds`.
    """
    F = jnp.concatenate([F, jnp.zeros(1, F.dtype)]) + f_slack
    return (F, *soften_output_bounds(lower, upper, n_outputs))


def soften_output_bounds(lower, upper, n_outputs: int):
    """Bounds for the rows of :func:`soften_output_rows` from the hard (lower, upper)."""
    inf = jnp.full((n_outputs,), jnp.inf, lower.dtype)
    yL, yH = lower[-n_outputs:], upper[-n_outputs:]
    lower = jnp.concatenate([lower[:-n_outputs], yL, -inf, jnp.zeros(1, lower.dtype)])
    upper = jnp.concatenate([upper[:-n_outputs], inf, yH, jnp.full((1,), jnp.inf, upper.dtype)])
    return lower, upper
