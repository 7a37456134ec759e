"""Dense convex QP:  min ½ xᵀH x + fᵀx  subject to  lower ≤ A x ≤ upper.

Set-up (:func:`qp_setup`, once per (H, A)): modified Ruiz equilibration of the KKT
matrix and cost scaling (OSQP §5.1), ADMM step sizes and factor. A closed loop that
only changes (f, lower, upper) reuses it. The methods solve on the scaled problem:

``method="ipm"`` has three phases:

1. A dual active-set method (Goldfarb and Idnani, 1983, in the explicit form of DAQP,
   Arnström, Bemporad and Axehill, 2022) for positive-definite H: from a dual-feasible
   start it adds the most violated row, or first drops a row whose multiplier reaches
   zero, one row per step, with G⁻¹ = (N H⁻¹ Nᵀ)⁻¹ of the working rows N kept by
   rank-one updates; the first primal-feasible iterate is optimal and exact. Its start
   is a working set: the one of the previous solve with its G⁻¹ as it is
   (:func:`qp_solve_working`), or one guessed from (x0, y0) (rows with a multiplier)
   with G⁻¹ computed afresh (:func:`qp_solve`), or, failing those, the empty set at the
   unconstrained minimum; the first steps drop its rows with λ < 0 one at a time. In a
   closed loop the previous solution mostly has the right active set, and then it ends
   in zero steps; the others take about one step per row that enters or leaves. The
   steps cost a few n×n mat-vecs each, where an interior-point step needs an n×n
   inverse and 6–14 steps.
2. Members it leaves unsolved (semi-definite H, a step cap of ``DUAL_STEPS`` × n, an
   infeasible problem) go on to a Mehrotra predictor–corrector interior point from
   x0. Each row with a finite bound gets a slack and a multiplier; equality rows a free
   multiplier through a regularised KKT row. A step solves one n×n SPD system
   H + δI + Aᵀ diag(λ/s) A twice (predictor, corrector), by Jacobi-scaled
   Gauss–Jordan with one refinement step. Its iteration count hardly depends on the
   data: 6–14 on random and closed-loop MPC QPs. It stops at the tolerances (∞-norm
   residuals of OSQP §3.4 plus the complementarity gap), at an infeasibility
   certificate (OSQP §3.3's tests on its last step, δy for primal, δx for dual
   infeasibility), or when rounding stalls it near the solution (it keeps the best
   iterate). An active-set polish on its active set then lands on the bounds.
3. Members it leaves with neither a solution nor a certificate (MAX_ITERATIONS: in
   float32, rounding can stall it) continue in ADMM from its point.

``method="dual"`` is the first phase alone, for positive-definite H: a member it
leaves is PRIMAL_INFEASIBLE where the dual ray of its last step certifies it
(Goldfarb and Idnani's test, checked as OSQP's), else MAX_ITERATIONS. Its program is a
fraction of the size, and compiles in a fraction of the time. ``method="auto"`` (the
default of :func:`qp_solve`, :func:`qp_solve_working` and :func:`solve_qp`) is "dual"
where the set-up is known before tracing with a positive-definite H, and "ipm"
otherwise; an eager call that "dual" leaves unsolved is solved again by "ipm", and
inside a traced program (no second try) "dual" is taken in float64 only.

Under ``vmap`` a loop runs until its slowest member is done, so the members that the
start leaves running go through a work queue of lanes, each lane taking the next
member when its own stops (:func:`jaxmpc._batching.iterate`), and phases 2 and 3 run
only on the members that need them, gathered an eighth of the batch at a time
(:func:`jaxmpc._batching.unless`). A step of a Monte Carlo closed loop where a few
runs are in a transient costs those runs, not the batch. Under ``vmap`` over set-ups
of ``vmap`` over each one's QPs, the set-ups run in sequence when each has at least
16 QPs (:func:`jaxmpc._batching.per_setup`): a set-up's QPs then share its matrices.
With fewer, the queue and the gathered parts take the QPs of all set-ups together.

``method="admm"``: the operator-splitting ADMM of OSQP (Stellato et al., 2020), with
  * step sizes ρ per row (×1e3 on equality rows, ρ_min on free rows) and the inverse
    of H + σI + Aᵀ diag(ρ) A from the set-up; ρ is adapted per problem at
    termination checks (every ``check_every`` iterations), refactoring when it moves
    by 5× (which makes that member's inverse its own);
  * primal and dual infeasibility certificates from successive differences (δy, δx);
  * an active-set polish at every check: the equality-constrained QP on the guessed
    active rows is solved by a proximal method of multipliers, the guess is updated as
    in a primal-dual active-set method and the QP solved again; a member stops as soon
    as its polished point meets the tolerances.
ADMM warm-starts well but has a long tail: on closed-loop MPC QPs most solves end at
the first check (25 iterations), but a few after the setpoint changes take 1,000 or
more, and under ``vmap`` that tail sets the time of the whole batch (measured: about
4x slower than the interior point in the closed loop).

:func:`solve_box_qp` (bounds on x alone, e.g. the input bounds of an MPC in the
inputs) first runs a primal–dual active-set method, one SPD solve per step, which
settles in 1–5 steps on closed-loop MPC QPs; the members it leaves unsolved go to the
method above with A = I (measured: 4–5 µs per QP against 7–21 for the general path
and 28 for the OSQP loop at 1e-6, 10 variables, batch of 1,000).

Inverses use :func:`~jaxmpc._linalg.spd_inverse` (no LAPACK call inside the loops;
see there for the jaxlib deadlock this avoids). Work under ``vmap`` is bounded by
``max_iter`` (default 50 interior-point steps, then 4,000 ADMM iterations for members
left unsolved; 4n dual steps for "dual").
A batch member's result equals its solo solve.

Gradients (:func:`solve_qp`) are implicit: the KKT system on the active set at the
solution, never the unrolled iterations; members that did not solve get zero
cotangents.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from . import _checks, _compile
from ._batching import iterate, per_setup, unless
from ._checks import Status
from ._compile import jit
from ._linalg import HIGHEST, masked, mm, mv, spd_inverse

RHO_EQ_SCALE = 1e3
RHO_MIN, RHO_MAX = 1e-6, 1e6
RHO, SIGMA, SCALING_ITERS = 0.1, 1e-6, 10  # set-up defaults (qp_setup and the one-shot solvers)
ALPHA = 1.6
POLISH_ROUNDS = 2
EQ_QP_ITERS = 10
WARM_EQ_QP_ITERS = 4  # equality-QP steps of the interior point's polish (ADMM's: EQ_QP_ITERS)
DUAL_STEPS = 4  # the dual active-set phase's step cap, per variable (random dense QPs with about n active rows take up to 3.8n)
METHODS = {"ipm": 50, "dual": None, "admm": 4000}  # method: default iteration cap ("dual": DUAL_STEPS × n)
IPM_STALL = 4
IPM_STALL_MERIT = 1e4  # stalls count once the best merit is within 1e4x the tolerances
STALLED = -2  # internal loop status: no progress, leave with the best iterate


class QPSetup(NamedTuple):
    """What depends only on (H, A) and the row types: scaled data, step sizes, factor.

    H and A are the scaled matrices c·D H D and E A D; ``D`` (n,) and ``E`` (m,) the
    Ruiz scalings, ``cost_scale`` c; ``rho`` (m,) and ``sigma`` the ADMM step sizes;
    ``K_inv`` the inverse of H + σI + Aᵀ diag(ρ) A. For the dual active-set phase:
    ``H_inv`` = H⁻¹ (zero when H is not positive definite, which skips the phase),
    ``AH`` = A H⁻¹ and ``row_norm`` the rows' H⁻¹ norms ‖a_i‖_{H⁻¹}.
    """

    H: jax.Array
    A: jax.Array
    D: jax.Array
    E: jax.Array
    cost_scale: jax.Array
    rho: jax.Array
    sigma: jax.Array
    K_inv: jax.Array
    H_inv: jax.Array
    AH: jax.Array
    row_norm: jax.Array


class QPSolution(NamedTuple):
    """x, the constraint duals y (y < 0 at an active lower bound, > 0 at an upper), the
    constraint values z = A x projected on the bounds, ``status`` (a
    :class:`~jaxmpc.Status`), iterations (the dual active-set steps, plus the
    interior-point steps and ADMM iterations where those phases ran; ADMM iterations
    for ``method="admm"``), and ∞-norm primal/dual residuals."""

    x: jax.Array
    y: jax.Array
    z: jax.Array
    status: jax.Array
    iterations: jax.Array
    primal_residual: jax.Array
    dual_residual: jax.Array


def _inf_norm(v):
    return jnp.max(jnp.abs(v), initial=0.0)


def _row_rho(rho, lower, upper):
    free = jnp.isinf(lower) & jnp.isinf(upper)
    equality = lower == upper
    return jnp.where(free, RHO_MIN, jnp.where(equality, RHO_EQ_SCALE * rho, rho))


KHATRI_RAO_MAX = 1 << 16


def _scaled_gram(A, w):
    return jnp.matmul((A * w[:, None]).T, A, precision=HIGHEST)


@jax.custom_jvp
def _weighted_gram(A, w):
    """Aᵀ diag(w) A. Under ``vmap`` with A shared by the batch (one plant, many states)
    and small (m·n² ≤ ``KHATRI_RAO_MAX``), it is the product of the weights with the
    rows' outer products [a_k a_kᵀ] (m × n²): one matrix–matrix product over the batch,
    about 4x faster on CPU than per-member products (m = 60, n = 10, batch of 1,000).
    With A batched too (many plants) the outer products would be per member, and the
    per-member product of A's scaled rows with A is 2–4x faster (m = 60, n = 10)."""
    return _gram_by_batching(A, w)


@_weighted_gram.defjvp
def _weighted_gram_jvp(primals, tangents):
    """d(Aᵀ W A) = dAᵀ W A + Aᵀ W dA + Aᵀ diag(dw) A, in plain (transposable) products."""
    (A, w), (dA, dw) = primals, tangents
    AtWdA = jnp.matmul((A * w[:, None]).T, dA, precision=HIGHEST)
    return _weighted_gram(A, w), AtWdA + AtWdA.T + _scaled_gram(A, dw)


@jax.custom_batching.custom_vmap
def _gram_by_batching(A, w):
    return _scaled_gram(A, w)


@_gram_by_batching.def_vmap
def _gram_by_batching_rule(axis_size, in_batched, A, w):
    A_batched, w_batched = in_batched
    m, n = A.shape[-2:]
    if A_batched or m * n * n > KHATRI_RAO_MAX:
        return jax.vmap(_scaled_gram, in_axes=(0 if A_batched else None, 0 if w_batched else None))(A, w), True
    outer = (A[:, :, None] * A[:, None, :]).reshape(m, n * n)
    return jnp.matmul(w, outer, precision=HIGHEST).reshape(axis_size, n, n), True


def _kkt_inverse(H, A, rho, sigma):
    n = H.shape[0]
    return spd_inverse(H + sigma * jnp.eye(n, dtype=H.dtype) + _weighted_gram(A, rho))


def _ruiz(H, A, iters):
    """Modified Ruiz equilibration of [[H, Aᵀ], [A, 0]] (OSQP §5.1)."""
    n, m = H.shape[0], A.shape[0]
    dtype = H.dtype
    tiny = 1e-4

    def body(_, carry):
        D, E, Hs, As = carry
        col = jnp.maximum(jnp.max(jnp.abs(Hs), axis=0), jnp.max(jnp.abs(As), axis=0, initial=0.0))
        row = jnp.max(jnp.abs(As), axis=1, initial=0.0)
        d = 1.0 / jnp.sqrt(jnp.clip(col, tiny, 1e4))
        e = 1.0 / jnp.sqrt(jnp.clip(row, tiny, 1e4))
        return D * d, E * e, d[:, None] * Hs * d[None, :], e[:, None] * As * d[None, :]

    init = (jnp.ones(n, dtype), jnp.ones(m, dtype), H, A)
    D, E, Hs, As = lax.fori_loop(0, iters, body, init)
    mean_col = jnp.mean(jnp.max(jnp.abs(Hs), axis=0))
    c = 1.0 / jnp.clip(mean_col, tiny, 1e4)
    return D, E, c, c * Hs, As


def _dual_data(H, A):
    """(H⁻¹, A H⁻¹, ‖a_i‖_{H⁻¹}) for the dual active-set phase; H⁻¹ = 0 unless H is
    positive definite (its inverse finite and H H⁻¹ = I to √eps)."""
    dtype = H.dtype
    H_inv = spd_inverse(H)
    eye = jnp.eye(H.shape[0], dtype=dtype)
    definite = (jnp.all(jnp.isfinite(H_inv))
                & (_inf_norm(jnp.matmul(H, H_inv, precision=HIGHEST) - eye) <= jnp.sqrt(jnp.finfo(dtype).eps)))
    H_inv = jnp.where(definite, H_inv, 0.0)
    AH = jnp.matmul(A, H_inv, precision=HIGHEST)
    return H_inv, AH, jnp.sqrt(jnp.maximum(jnp.sum(A * AH, axis=1), jnp.finfo(dtype).tiny))


def _setup(H, A, lower, upper, rho=RHO, sigma=SIGMA, scaling_iters=SCALING_ITERS):
    H = 0.5 * (H + H.T)
    D, E, c, Hs, As = _ruiz(H, A, scaling_iters)
    rho_vec = _row_rho(jnp.asarray(rho, H.dtype), lower, upper)
    sigma = jnp.asarray(sigma, H.dtype)
    return QPSetup(Hs, As, D, E, c, rho_vec, sigma, _kkt_inverse(Hs, As, rho_vec, sigma), *_dual_data(Hs, As))


class _State(NamedTuple):
    x: jax.Array
    z: jax.Array
    y: jax.Array
    dx: jax.Array
    dy: jax.Array
    rho: jax.Array
    K_inv: jax.Array


def _admm_step(s: QPSetup, f, lower, upper, st: _State) -> _State:
    rhs = s.sigma * st.x - f + s.A.T @ (st.rho * st.z - st.y)
    x_tilde = st.K_inv @ rhs
    z_tilde = s.A @ x_tilde
    x_new = ALPHA * x_tilde + (1.0 - ALPHA) * st.x
    z_relax = ALPHA * z_tilde + (1.0 - ALPHA) * st.z
    z_new = jnp.clip(z_relax + st.y / st.rho, lower, upper)
    y_new = st.y + st.rho * (z_relax - z_new)
    return _State(x_new, z_new, y_new, x_new - st.x, y_new - st.y, st.rho, st.K_inv)


def _residuals(s: QPSetup, f, x, z, y):
    """Unscaled ∞-norm residuals and their tolerance scales (OSQP §3.4):
    (r_prim, r_dual, prim_scale, dual_scale)."""
    Ax, E_inv = mv(s.A, x), 1.0 / s.E
    r_prim = _inf_norm(E_inv * (Ax - z))
    prim_scale = jnp.maximum(_inf_norm(E_inv * Ax), _inf_norm(E_inv * z))
    r_dual, dual_scale = _dual_residual(s, f, x, y)
    return r_prim, r_dual, prim_scale, dual_scale


def _dual_residual(s: QPSetup, f, x, y):
    """The unscaled ‖H x + f + Aᵀy‖∞ and its tolerance scale, the largest of ‖H x‖∞,
    ‖Aᵀy‖∞ and ‖f‖∞ (OSQP §3.4). The four norms are one reduction: as four, they took
    1.0 ms of a 1,000-member closed-loop step, 0.65 ms as one (CPU profile)."""
    Hx, ATy, D_inv = mv(s.H, x), mv(s.A.T, y), 1.0 / s.D
    norms = jnp.max(jnp.abs(D_inv * jnp.stack([Hx + f + ATy, Hx, ATy, f])), axis=-1) / s.cost_scale
    return norms[0], jnp.max(norms[1:])


def _primal_infeasible(s, lower, upper, dy, eps):
    """δy certifies infeasibility: Aᵀδy ≈ 0 and uᵀδy₊ + lᵀδy₋ < 0 (OSQP §3.3)."""
    dy_unscaled = s.E * dy
    norm = _inf_norm(dy_unscaled)
    support = jnp.sum(jnp.where(dy > 0, upper * dy, 0.0) + jnp.where(dy < 0, lower * dy, 0.0))
    support = jnp.where(jnp.isfinite(support), support, jnp.inf)
    return (norm > 0) & (_inf_norm((s.A.T @ dy) / s.D) <= eps * norm) & (support <= -eps * norm)


def _dual_infeasible(s, f, lower, upper, dx, eps):
    """δx certifies unboundedness: Hδx ≈ 0, fᵀδx < 0 and Aδx within the recession cone."""
    norm = _inf_norm(s.D * dx)
    Adx = s.A @ dx / s.E
    in_cone = jnp.all(jnp.where(jnp.isinf(upper), True, Adx <= eps * norm)
                      & jnp.where(jnp.isinf(lower), True, Adx >= -eps * norm))
    return ((norm > 0) & (_inf_norm((s.H @ dx) / s.D) <= s.cost_scale * eps * norm)
            & (f @ dx < -s.cost_scale * eps * norm) & in_cone)


def _equality_qp(H, g, A, b, active, x0, y0=None, iters=EQ_QP_ITERS):
    """min ½xᵀHx + gᵀx s.t. A_i x = b_i on ``active`` rows, by the proximal method of
    multipliers in correction form: with K = H + δI + Aᵀ M A/δ (M the active mask),

        x ← x − K⁻¹ (H x + g + Aᵀ (y + M (A x − b)/δ)),   y ← y + M (A x − b)/δ.

    The correction form keeps an explicit, inexact K⁻¹ harmless (it only scales the
    step), so each step is two mat-vecs. δ = 10·√eps balances the conditioning of K
    against the contraction per step. Returns (x, y), y zero on inactive rows; for an
    inconsistent active set the multipliers grow and the caller's residual test fails.
    The multipliers start from ``y0``: with dependent active rows (more than the
    variables, as when predicted outputs ride a bound) they are not unique, and the
    iteration stays near the start, so a start of the right signs keeps them so.
    """
    n = H.shape[0]
    delta = 10.0 * jnp.sqrt(jnp.finfo(H.dtype).eps)
    mask = active.astype(H.dtype)
    K_inv = spd_inverse(H + delta * jnp.eye(n, dtype=H.dtype) + _weighted_gram(A, mask / delta))

    def body(_, carry):
        x, y = carry
        x = x - K_inv @ (H @ x + g + A.T @ (y + mask * (A @ x - b) / delta))
        return x, y + mask * (A @ x - b) / delta

    y0 = jnp.zeros_like(b) if y0 is None else jnp.where(active, y0, 0.0)
    return lax.fori_loop(0, iters, body, (x0, y0))


def _active_sets(Ax, y, lower, upper):
    """Guessed active rows: lower if A x − l < −y, upper if u − A x < y, equalities always.

    Applied to an ADMM point this is OSQP's polish guess; applied to an equality-QP
    solution it is the primal-dual active-set update (violated rows enter, rows with
    a multiplier of the wrong sign leave).
    """
    equality = lower == upper
    return equality | (Ax - lower < -y), ~equality & (upper - Ax < y)


def _polish(s, f, lower, upper, x, z, y, rounds, iters=EQ_QP_ITERS):
    """Solve the equality QP on the guessed active set (``iters`` steps), re-guess and
    repeat ``rounds`` times; returns (x, z, y) with y projected on its sign cone."""
    def round_(_, carry):
        x, y, _, (lower_active, upper_active) = carry
        b = jnp.where(lower_active, lower, jnp.where(upper_active, upper, 0.0))
        x, y = _equality_qp(s.H, f, s.A, b, lower_active | upper_active, x, y, iters)
        return x, y, (lower_active, upper_active), _active_sets(s.A @ x, y, lower, upper)

    guess = _active_sets(z, y, lower, upper)
    x, y, (lower_used, upper_used), _ = lax.fori_loop(0, rounds, round_, (x, y, guess, guess))
    Ax = s.A @ x
    equality = lower == upper
    y = jnp.where(equality, y, jnp.where(lower_used, jnp.minimum(y, 0.0),
                                         jnp.where(upper_used, jnp.maximum(y, 0.0), 0.0)))
    # z holds the bound on the rows the multipliers were computed for, so the primal
    # residual ‖Ax − z‖ also measures complementarity there (a row left off its bound
    # with a multiplier fails the caller's test instead of passing as optimal).
    z = jnp.where(lower_used, lower, jnp.where(upper_used, upper, jnp.clip(Ax, lower, upper)))
    return x, z, y


def _scaled(s: QPSetup, f, lower, upper, x0, y0):
    """The scaled vectors f̃ = c D f, l̃ = E l, ũ = E u, x̃ = D⁻¹ x0, ỹ = c E⁻¹ y0."""
    return s.cost_scale * s.D * f, s.E * lower, s.E * upper, x0 / s.D, s.cost_scale * y0 / s.E


def _scaled_inputs(s: QPSetup, f, lower, upper, x0, y0, usable):
    """Whether the inputs are usable (``usable``, the caller's own test, and finite f,
    x0, y0 and NaN-free bounds), and the scaled vectors (:func:`_scaled`; zeros and
    open bounds where the inputs are not usable)."""
    ok = (usable & jnp.all(jnp.isfinite(f)) & ~jnp.any(jnp.isnan(lower)) & ~jnp.any(jnp.isnan(upper))
          & jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(y0)))
    fills = (0.0, -jnp.inf, jnp.inf, 0.0, 0.0)
    return ok, tuple(jnp.where(ok, v, fill) for v, fill in zip(_scaled(s, f, lower, upper, x0, y0), fills))


class _Loop(NamedTuple):
    k: jax.Array
    state: _State
    status: jax.Array


def _admm(setup: QPSetup, f, lower, upper, x0, y0, *, max_iter, check_every, eps_abs, eps_rel,
          eps_infeasible, adaptive_rho, polish):
    s = setup
    crossed = jnp.any(lower > upper)
    finite_in, (fs, ls, us, xs, ys) = _scaled_inputs(s, f, lower, upper, x0, y0,
                                                     jnp.all(jnp.isfinite(s.K_inv)))
    zs = jnp.clip(s.A @ xs, ls, us)
    zero_x, zero_y = jnp.zeros_like(xs), jnp.zeros_like(ys)
    state = _State(xs, zs, ys, zero_x, zero_y, s.rho, s.K_inv)
    base_rho = s.rho

    def check(st: _State):
        r_prim, r_dual, p_scale, d_scale = _residuals(s, fs, st.x, st.z, st.y)
        solved = (r_prim <= eps_abs + eps_rel * p_scale) & (r_dual <= eps_abs + eps_rel * d_scale)
        if polish:
            xp, zp, yp = _polish(s, fs, ls, us, st.x, st.z, st.y, POLISH_ROUNDS)
            rpp, rdp, pps, dps = _residuals(s, fs, xp, zp, yp)
            polished = (jnp.all(jnp.isfinite(xp)) & jnp.all(jnp.isfinite(yp))
                        & (rpp <= eps_abs + eps_rel * pps) & (rdp <= eps_abs + eps_rel * dps))
            keep = lambda new, old: jnp.where(polished, new, old)  # noqa: E731
            st = st._replace(x=keep(xp, st.x), z=keep(zp, st.z), y=keep(yp, st.y))
            solved = solved | polished
        p_inf = _primal_infeasible(s, ls, us, st.dy, eps_infeasible)
        d_inf = _dual_infeasible(s, fs, ls, us, st.dx, eps_infeasible)
        status = jnp.select([solved, p_inf, d_inf], [Status.SOLVED, Status.PRIMAL_INFEASIBLE,
                                                    Status.DUAL_INFEASIBLE], -1)
        if adaptive_rho:
            ratio = jnp.sqrt((r_prim / jnp.maximum(p_scale, 1e-30))
                             / jnp.maximum(r_dual / jnp.maximum(d_scale, 1e-30), 1e-30))
            ratio = jnp.clip(ratio, 1e-3, 1e3)
            move = (ratio > 5.0) | (ratio < 0.2)
            rho = jnp.clip(st.rho * jnp.where(move, ratio, 1.0), RHO_MIN, RHO_MAX)
            rho = jnp.where(base_rho == RHO_MIN, RHO_MIN, rho)
            K_inv = lax.cond(move, lambda: _kkt_inverse(s.H, s.A, rho, s.sigma), lambda: st.K_inv)
            st = st._replace(rho=rho, K_inv=jnp.where(jnp.all(jnp.isfinite(K_inv)), K_inv, st.K_inv))
        return st, status.astype(jnp.int32)

    def cond(loop: _Loop):
        return (loop.k < max_iter) & (loop.status < 0)

    def body(loop: _Loop):
        st = lax.fori_loop(0, check_every, lambda _, st: _admm_step(s, fs, ls, us, st), loop.state)
        st, status = check(st)
        return _Loop(loop.k + check_every, st, status)

    init_status = jnp.where(finite_in, jnp.where(crossed, Status.PRIMAL_INFEASIBLE, -1),
                            Status.NON_FINITE).astype(jnp.int32)
    loop = lax.while_loop(cond, body, _Loop(jnp.int32(0), state, init_status))
    st = loop.state
    return _finish(s, fs, st.x, st.z, st.y, loop.status, loop.k, eps_abs, eps_rel)


class _IPMState(NamedTuple):
    x: jax.Array
    s_u: jax.Array
    s_l: jax.Array
    lam_u: jax.Array
    lam_l: jax.Array
    nu: jax.Array
    dx: jax.Array
    dy: jax.Array


def _ipm(setup: QPSetup, f, lower, upper, x0, *, max_iter, eps_abs, eps_rel, eps_infeasible):
    """Mehrotra predictor–corrector interior point on the scaled QP (see the module
    docstring): rows with a finite upper (lower) bound get a slack s_u (s_l) and a
    multiplier λ_u (λ_l) ≥ 0; equality rows a free multiplier ν through the
    regularised KKT row A_i Δx − δ Δν_i = −(A_i x − b_i). Each step solves one n×n
    system (H + δI + Aᵀ diag(w) A) Δx = rhs, w = λ_u/s_u + λ_l/s_l (+ 1/δ on equality
    rows), twice (predictor and corrector)."""
    s = setup
    dtype = s.H.dtype
    crossed = jnp.any(lower > upper)
    finite_in, (fs, ls, us, x, _) = _scaled_inputs(s, f, lower, upper, x0, jnp.zeros_like(lower),
                                                   jnp.all(jnp.isfinite(s.H)) & jnp.all(jnp.isfinite(s.A)))
    equality = ls == us
    on_u = jnp.isfinite(us) & ~equality
    on_l = jnp.isfinite(ls) & ~equality
    u_fin = jnp.where(on_u, us, 0.0)
    l_fin = jnp.where(on_l, ls, 0.0)
    b_eq = jnp.where(equality, ls, 0.0)
    n_ineq = jnp.maximum(jnp.sum(on_u) + jnp.sum(on_l), 1).astype(dtype)
    delta = jnp.sqrt(jnp.finfo(dtype).eps)
    eye = jnp.eye(s.H.shape[0], dtype=dtype)

    Ax = s.A @ x
    s_u = jnp.where(on_u, jnp.maximum(u_fin - Ax, 1.0), 1.0)
    s_l = jnp.where(on_l, jnp.maximum(Ax - l_fin, 1.0), 1.0)
    lam_u, lam_l = jnp.where(on_u, 1.0, 0.0), jnp.where(on_l, 1.0, 0.0)
    zero_y = jnp.zeros_like(ls)
    state = _IPMState(x, s_u, s_l, lam_u, lam_l, zero_y, jnp.zeros_like(x), zero_y)

    def multipliers(st):
        return st.lam_u - st.lam_l + st.nu

    def residuals(st):
        Ax = s.A @ st.x
        r_d = s.H @ st.x + fs + s.A.T @ multipliers(st)
        r_u = jnp.where(on_u, Ax + st.s_u - u_fin, 0.0)
        r_l = jnp.where(on_l, -Ax + st.s_l + l_fin, 0.0)
        r_e = jnp.where(equality, Ax - b_eq, 0.0)
        return Ax, r_d, r_u, r_l, r_e

    def direction(st, K, K_inv, r_d, r_u, r_l, r_e, comp_u, comp_l):
        # comp = target complementarity minus current: σμ − s λ (− Δs_aff Δλ_aff).
        c_u = jnp.where(on_u, (comp_u + st.lam_u * r_u) / st.s_u, 0.0)
        c_l = jnp.where(on_l, (comp_l + st.lam_l * r_l) / st.s_l, 0.0)
        rhs = -r_d - s.A.T @ (c_u - c_l + jnp.where(equality, r_e / delta, 0.0))
        dx = K_inv @ rhs
        dx = dx + K_inv @ (rhs - K @ dx)
        Adx = s.A @ dx
        ds_u = jnp.where(on_u, -r_u - Adx, 0.0)
        ds_l = jnp.where(on_l, -r_l + Adx, 0.0)
        dlam_u = jnp.where(on_u, st.lam_u / st.s_u * Adx + c_u, 0.0)
        dlam_l = jnp.where(on_l, -st.lam_l / st.s_l * Adx + c_l, 0.0)
        dnu = jnp.where(equality, (Adx + r_e) / delta, 0.0)
        return dx, ds_u, ds_l, dlam_u, dlam_l, dnu

    def max_step(v, dv):
        ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
        return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))

    def step_length(st, d):
        _, ds_u, ds_l, dlam_u, dlam_l, _ = d
        return jnp.minimum(jnp.minimum(max_step(st.s_u, ds_u), max_step(st.s_l, ds_l)),
                           jnp.minimum(max_step(st.lam_u, dlam_u), max_step(st.lam_l, dlam_l)))

    def check(st):
        """(status, merit): merit ≤ 1 means solved (the largest residual over its tolerance)."""
        y = multipliers(st)
        z = jnp.clip(s.A @ st.x, ls, us)
        r_prim, r_dual, p_scale, d_scale = _residuals(s, fs, st.x, z, y)
        gap = (jnp.sum(st.s_u * st.lam_u) + jnp.sum(st.s_l * st.lam_l)) / s.cost_scale
        objective = jnp.abs(0.5 * st.x @ (s.H @ st.x) + fs @ st.x) / s.cost_scale
        merit = jnp.maximum(jnp.maximum(r_prim / (eps_abs + eps_rel * p_scale),
                                        r_dual / (eps_abs + eps_rel * d_scale)),
                            gap / (eps_abs + eps_rel * jnp.maximum(objective, 1.0)))
        merit = jnp.where(jnp.isnan(merit), jnp.inf, merit)
        p_inf = _primal_infeasible(s, ls, us, st.dy, eps_infeasible)
        d_inf = _dual_infeasible(s, fs, ls, us, st.dx, eps_infeasible)
        status = jnp.select([merit <= 1.0, p_inf, d_inf], [Status.SOLVED, Status.PRIMAL_INFEASIBLE,
                            Status.DUAL_INFEASIBLE], -1).astype(jnp.int32)
        return status, merit

    def body(loop):
        k, st, _, best, best_merit, stall = loop
        _, r_d, r_u, r_l, r_e = residuals(st)
        w = (jnp.where(on_u, st.lam_u / st.s_u, 0.0) + jnp.where(on_l, st.lam_l / st.s_l, 0.0)
             + jnp.where(equality, 1.0 / delta, 0.0))
        K = s.H + delta * eye + _weighted_gram(s.A, w)
        d = 1.0 / jnp.sqrt(jnp.diagonal(K))
        K_inv = d[:, None] * spd_inverse(d[:, None] * K * d[None, :]) * d[None, :]
        mu = (jnp.sum(st.s_u * st.lam_u) + jnp.sum(st.s_l * st.lam_l)) / n_ineq
        aff = direction(st, K, K_inv, r_d, r_u, r_l, r_e, -st.s_u * st.lam_u, -st.s_l * st.lam_l)
        a = step_length(st, aff)
        mu_aff = (jnp.sum((st.s_u + a * aff[1]) * (st.lam_u + a * aff[3]))
                  + jnp.sum((st.s_l + a * aff[2]) * (st.lam_l + a * aff[4]))) / n_ineq
        sigma = jnp.clip(mu_aff / jnp.maximum(mu, jnp.finfo(dtype).tiny), 0.0, 1.0) ** 3
        target = sigma * mu
        comp_u = jnp.where(on_u, target - st.s_u * st.lam_u - aff[1] * aff[3], 0.0)
        comp_l = jnp.where(on_l, target - st.s_l * st.lam_l - aff[2] * aff[4], 0.0)
        d = direction(st, K, K_inv, r_d, r_u, r_l, r_e, comp_u, comp_l)
        a = 0.99 * step_length(st, d)
        dx, ds_u, ds_l, dlam_u, dlam_l, dnu = (a * v for v in d)
        new = _IPMState(st.x + dx, jnp.where(on_u, st.s_u + ds_u, 1.0),
                        jnp.where(on_l, st.s_l + ds_l, 1.0), st.lam_u + dlam_u,
                        st.lam_l + dlam_l, st.nu + dnu, dx, dlam_u - dlam_l + dnu)
        status, merit = check(new)
        better = merit < best_merit
        best = jax.tree_util.tree_map(lambda a, b: jnp.where(better, a, b), new, best)
        # Near the solution rounding ends progress (w = λ/s spans many decades): stop
        # after IPM_STALL steps there without a better iterate, or at a non-finite one.
        stall = jnp.where(better | (best_merit > IPM_STALL_MERIT), 0, stall + 1)
        ended = (stall >= IPM_STALL) | ~jnp.all(jnp.isfinite(new.x))
        status = jnp.where((status < 0) & ended, STALLED, status)
        return k + 1, new, status, best, jnp.minimum(merit, best_merit), stall

    def cond(loop):
        k, _, status = loop[:3]
        return (k < max_iter) & (status < 0) & (status != STALLED)

    status0, merit0 = check(state)
    init_status = jnp.where(finite_in, jnp.where(crossed, Status.PRIMAL_INFEASIBLE, status0),
                            Status.NON_FINITE).astype(jnp.int32)
    k, _, status, st, _, _ = lax.while_loop(
        cond, body, (jnp.int32(0), state, init_status, state, merit0, jnp.int32(0)))
    x, y = st.x, multipliers(st)
    z = jnp.clip(s.A @ x, ls, us)
    # The interior point stops at the tolerances, strictly inside the active bounds;
    # the active-set polish on its (by then reliable) active set lands on them.
    xp, zp, yp = _polish(s, fs, ls, us, x, z, y, POLISH_ROUNDS, WARM_EQ_QP_ITERS)
    rpp, rdp, pps, dps = _residuals(s, fs, xp, zp, yp)
    polished = ((status == Status.SOLVED) & jnp.all(jnp.isfinite(xp)) & jnp.all(jnp.isfinite(yp))
                & (rpp <= eps_abs + eps_rel * pps) & (rdp <= eps_abs + eps_rel * dps))
    x, z, y = (jnp.where(polished, a, b) for a, b in ((xp, x), (zp, z), (yp, y)))
    return _finish(s, fs, x, z, y, jnp.where(status == STALLED, -1, status), k, eps_abs, eps_rel)


def _finish(s: QPSetup, fs, x, z, y, status, iterations, eps_abs, eps_rel) -> QPSolution:
    """Unscale (x, y, z); an undecided status (−1) becomes SOLVED_INACCURATE when the
    residuals are within 10× the tolerances, else MAX_ITERATIONS."""
    r_prim, r_dual, p_scale, d_scale = _residuals(s, fs, x, z, y)
    near = (r_prim <= 10 * (eps_abs + eps_rel * p_scale)) & (r_dual <= 10 * (eps_abs + eps_rel * d_scale))
    status = jnp.where(status >= 0, status, jnp.where(near, Status.SOLVED_INACCURATE, Status.MAX_ITERATIONS))
    return _solution(s, x, z, y, status, iterations, r_prim, r_dual)


def _solution(s: QPSetup, x, z, y, status, iterations, r_prim, r_dual) -> QPSolution:
    """The unscaled solution; zeros where the status is NON_FINITE."""
    ok = status != Status.NON_FINITE
    x_out, y_out, z_out = masked(ok, (s.D * x, s.E * y / s.cost_scale, z / s.E))
    return QPSolution(x_out, y_out, jnp.where(jnp.isfinite(z_out), z_out, 0.0),
                      status.astype(jnp.int32), iterations, r_prim, r_dual)


class _Dual(NamedTuple):
    """State of the dual active-set method: the point x and A x, the working set in n
    slots (the row of each, its side σ = ±1 or 0 for an empty slot, whether it is an
    inequality row (l < u, the rows that may leave), its multiplier λ ≥ 0),
    G⁻¹ = (N H⁻¹ Nᵀ)⁻¹ of the working rows N (the identity on empty slots), and the row
    being added (−1: first drop a row with λ < 0) with its side and multiplier."""

    k: jax.Array
    x: jax.Array
    Ax: jax.Array
    G_inv: jax.Array
    slot_row: jax.Array
    slot_side: jax.Array
    slot_inequality: jax.Array
    lam: jax.Array
    row: jax.Array
    row_side: jax.Array
    row_lam: jax.Array
    Ax_size: jax.Array  # ‖E⁻¹ A x‖∞ at the last row choice
    bound_gap: jax.Array  # ‖E⁻¹(σ N x − b)‖∞, the working rows' distances from their bounds, at the last point
    status: jax.Array  # 0 running, 1 optimal, 2 stuck (infeasible, no free slot or unusable)


def _slot_update(G_inv, slot, add, r, zz):
    """G⁻¹ after the working row in the one-hot ``slot`` s changes. A row entering
    (``add``; r = G⁻¹ N H⁻¹ n_p, zz = n_pᵀz) borders it: G⁻¹ + (r − e_s)(r − e_s)ᵀ/zz −
    e_s e_sᵀ; a row leaving takes the Schur complement: G⁻¹ − c cᵀ/c_s + e_s e_sᵀ with
    c = G⁻¹ e_s (row s of the symmetric G⁻¹). Empty slots keep the identity; no slot
    set leaves G⁻¹ as it is."""
    e = slot.astype(G_inv.dtype)
    index = jnp.argmax(slot)
    c = G_inv[index]
    c_s = c[index]
    w = jnp.where(add, r - e, c)
    scale = jnp.where(add, 1.0 / zz, -1.0 / jnp.where(c_s != 0, c_s, 1.0))
    return G_inv + jnp.where(jnp.any(slot), scale, 0.0) * jnp.outer(w, w) - jnp.where(add, 1.0, -1.0) * jnp.diag(e)


class _DualData(NamedTuple):
    """The scaled QP as the dual active-set steps use it (AH = A H⁻¹, ``row_norm`` the
    rows' H⁻¹ norms ‖a_i‖_{H⁻¹}): only what they read, so the work queue gathers no
    more of a batched set-up than that."""

    A: jax.Array
    AH: jax.Array
    E: jax.Array
    row_norm: jax.Array
    lower: jax.Array
    upper: jax.Array


class QPWorkingSet(NamedTuple):
    """The dual active-set phase's working set at a solution, to start the next solve of
    the same set-up from (:func:`qp_solve_working`): the row in each of the n slots,
    its side (+1 upper bound, −1 lower, 0 an empty slot) and G⁻¹ = (N H⁻¹ Nᵀ)⁻¹ of the
    working rows N of the scaled problem (the identity on empty slots). Empty (every
    side 0, when G⁻¹ is not read) when the dual phase did not solve the QP."""

    row: jax.Array
    side: jax.Array
    G_inv: jax.Array


def _empty_working_set(n, dtype) -> QPWorkingSet:
    return QPWorkingSet(jnp.zeros(n, jnp.int32), jnp.zeros(n, dtype), jnp.eye(n, dtype=dtype))


def _dual_running(d: _Dual, limit) -> jax.Array:
    return (d.k < limit) & (d.status == 0)


def _most_violated(Ax, q: _DualData, eps_abs, eps_rel, working):
    """(p, side, violated, size) at the scaled row values Ax: the row off the
    ``working`` rows (an m-mask) whose violation of its bound over its H⁻¹ norm is
    largest, the bound's side (±1), whether it is violated beyond the entry threshold
    (in unscaled terms, relative to the largest unscaled row value ``size`` =
    ‖E⁻¹ A x‖∞). Rows enter until the violations are well inside the tolerance (the
    rows off the working set keep what is left), but not down to rounding, where steps
    would cycle. A working row is never a candidate: where rounding has moved it off
    its bound (an equality row after many updates in float32), adding it again would
    be a dependent step that stops the method; its gap is tested instead."""
    eps = jnp.finfo(Ax.dtype).eps
    over = jnp.where(working, -jnp.inf, jnp.maximum(Ax - q.upper, q.lower - Ax))  # −inf: both sides open
    size = _inf_norm(Ax / q.E)
    violated = over / q.E > jnp.maximum(1e-3 * (eps_abs + eps_rel * size), 100 * eps * (1.0 + size))
    p = _first_max(jnp.where(violated, over / q.row_norm, -jnp.inf))
    side = jnp.where(Ax[p] - q.upper[p] >= q.lower[p] - Ax[p], 1.0, -1.0).astype(Ax.dtype)
    return p, side, violated[p], size


def _first_max(v):
    """The index of the first largest entry of ``v`` (0 when all are −inf), as two plain
    reductions: ``argmax``'s (value, index) reduction ran 3x slower than both together
    on CPU (batch of 1,000, 60 entries)."""
    index = jnp.min(jnp.where(v >= jnp.max(v), jnp.arange(v.shape[0], dtype=v.dtype), v.shape[0]))
    return jnp.minimum(index, v.shape[0] - 1).astype(jnp.int32)


def _slot_bounds(slot_side, slot_lower, slot_upper):
    """b = σ_i × (the bound of side σ_i of row i) per slot, from the slots' rows' bounds;
    zero on empty slots."""
    return jnp.where(slot_side > 0, slot_upper, jnp.where(slot_side < 0, -slot_lower, 0.0))


def _bound_gap(slot_side, slot_Ax, b, slot_E):
    """‖E⁻¹(σ N x − b)‖∞ over the slots, from their rows' values of A x, bounds b
    (:func:`_slot_bounds`) and scales E: how far the working rows lie from their
    bounds, in unscaled terms (zero on empty slots)."""
    return _inf_norm((slot_side * slot_Ax - b) / slot_E)


def _negative(d: _Dual) -> jax.Array:
    """Slots whose inequality row has λ < 0 beyond rounding (a start that is not dual
    feasible)."""
    tol = 100 * jnp.finfo(d.lam.dtype).eps * (1.0 + _inf_norm(d.lam))
    return d.slot_inequality & (d.lam < -tol)


def _next_row(d: _Dual, q: _DualData, eps_abs, eps_rel) -> _Dual:
    """After a row has entered (or at the start): the next step restores dual
    feasibility (row −1) while some λ < 0, else adds the most violated row; with
    neither, a running member is optimal."""
    working = jnp.any((jnp.arange(d.Ax.shape[0])[:, None] == d.slot_row) & (d.slot_side != 0), axis=1)
    p, p_side, violated, size = _most_violated(d.Ax, q, eps_abs, eps_rel, working)
    negative = jnp.any(_negative(d))
    optimal = (d.status == 0) & ~negative & ~violated
    return d._replace(row=jnp.where(negative, -1, p).astype(jnp.int32), row_side=p_side,
                      row_lam=jnp.zeros_like(d.row_lam), Ax_size=size,
                      status=jnp.where(optimal, 1, d.status).astype(jnp.int32))


def _dual_step(d: _Dual, q: _DualData, *, eps_abs, eps_rel) -> _Dual:
    """One dual active-set step on the row chosen by :func:`_next_row`: drop the
    inequality row with the most negative multiplier (row −1), or move towards adding
    the row, which either enters (then the next row is chosen) or makes a row with a
    multiplier reaching zero leave first. A member that is stuck keeps its state.

    Both moves are λ ← λ − t r, x ← x − t z. Adding row p: r = G⁻¹ N H⁻¹ n_p and
    z = H⁻¹ n_p − (N H⁻¹)ᵀ r (:func:`_dual_active_set`). Dropping slot j: r = G⁻¹ e_j,
    z = −(N H⁻¹)ᵀ r and t = λ_j / r_j, which zeroes λ_j and lands on the equality-QP
    point of the other rows (by the Schur complement of G on slot j). N H⁻¹ is the
    rows of A H⁻¹ at the slots times their sides (zero on empty slots)."""
    n = d.x.shape[0]
    dtype = d.x.dtype
    eps = jnp.finfo(dtype).eps
    slots = jnp.arange(n)
    restore = d.row < 0
    dropped = slots == jnp.argmin(jnp.where(_negative(d), d.lam, jnp.inf))
    row, side = jnp.maximum(d.row, 0), d.row_side
    n_p, Hn_p = side * q.A[row], side * q.AH[row]
    l_p, u_p = q.lower[row], q.upper[row]
    b_p = _slot_bounds(side, l_p, u_p)
    AH_slots = q.AH[d.slot_row]
    r = mv(d.G_inv, jnp.where(restore, dropped.astype(dtype), d.slot_side * mv(AH_slots, n_p)))
    z = jnp.where(restore, 0.0, Hn_p) - mv(AH_slots.T, d.slot_side * r)
    zz = jnp.sum(n_p * z)
    independent = zz > 1e3 * eps * jnp.sum(n_p * Hn_p)
    t_add = jnp.where(independent, (jnp.sum(n_p * d.x) - b_p) / jnp.where(independent, zz, 1.0), jnp.inf)
    empty = d.slot_side == 0
    droppable = d.slot_inequality & (r > 10 * eps * _inf_norm(r))
    ratios = jnp.where(droppable, d.lam / jnp.where(droppable, r, 1.0), jnp.inf)
    j = jnp.argmin(ratios)
    r_j = jnp.sum(jnp.where(dropped, r, 0.0))
    t = jnp.where(restore, jnp.sum(jnp.where(dropped, d.lam, 0.0)) / jnp.where(r_j != 0, r_j, 1.0),
                  jnp.minimum(ratios[j], t_add))
    add = ~restore & (t_add <= ratios[j])
    stuck = ~restore & (~jnp.isfinite(t) | (add & ~jnp.any(empty)))
    go = ~stuck  # a stuck member keeps its state: no step, no slot change
    t = jnp.where(go, t, 0.0)
    # The slot that changes, one-hot: the free slot a row enters, the blocking row, or
    # (restoring) the most negative multiplier's.
    at = go & jnp.where(restore, dropped, slots == jnp.where(add, jnp.argmax(empty), j))
    G_inv = _slot_update(d.G_inv, at, add, r, jnp.where(independent, zz, 1.0))
    slot_row = jnp.where(at & add, row, d.slot_row)
    slot_side = jnp.where(at, jnp.where(add, side, 0.0), d.slot_side)
    slot_inequality = jnp.where(at, add & (l_p < u_p), d.slot_inequality)
    lam = jnp.where(at, jnp.where(add, d.row_lam + t, 0.0), d.lam - t * r)
    x = d.x - t * z
    Ax = mv(q.A, x)
    b = _slot_bounds(slot_side, q.lower[slot_row], q.upper[slot_row])
    d = d._replace(k=d.k + go, x=x, Ax=Ax, G_inv=G_inv, slot_row=slot_row, slot_side=slot_side,
                   slot_inequality=slot_inequality, lam=lam, row_side=side, row_lam=d.row_lam + t,
                   bound_gap=_bound_gap(slot_side, Ax[slot_row], b, q.E[slot_row]),
                   status=jnp.where(stuck, 2, d.status).astype(jnp.int32))
    chosen = _next_row(d, q, eps_abs, eps_rel)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(go & (add | restore), a, b), chosen, d)


def _guessed_working_set(s: QPSetup, q: _DualData, xs, ys) -> QPWorkingSet:
    """The working set guessed at the warm start (x̃0, ỹ0): rows with a multiplier, or
    if none, rows on whose bound A x̃0 lies; empty if they are more than n. G⁻¹ is
    computed afresh."""
    n = s.A.shape[1]
    dtype = s.H.dtype
    eps = jnp.finfo(dtype).eps
    Ax = s.A @ xs
    near = jnp.sqrt(eps) * (1.0 + jnp.abs(Ax))
    side = jnp.where(ys != 0, jnp.sign(ys),
                     jnp.where(jnp.abs(q.upper - Ax) <= near, 1.0, jnp.where(jnp.abs(Ax - q.lower) <= near, -1.0, 0.0)))
    side = jnp.where(jnp.isfinite(jnp.where(side > 0, q.upper, q.lower)), side, 0.0)
    count = jnp.sum(side != 0)
    slot_row = jnp.nonzero(side != 0, size=n, fill_value=0)[0].astype(jnp.int32)
    slot_side = jnp.where((jnp.arange(n) < count) & (count <= n), side[slot_row], 0.0)
    N = slot_side[:, None] * s.A[slot_row]
    NH = slot_side[:, None] * q.AH[slot_row]
    G = mm(N, NH.T) + jnp.diag((slot_side == 0).astype(dtype))
    return QPWorkingSet(slot_row, slot_side, spd_inverse(G))


def _dual_start(s: QPSetup, q: _DualData, fs, working: QPWorkingSet, usable, *, eps_abs, eps_rel) -> _Dual:
    """The start at the equality-QP point of a working set: multipliers
    λ = −G⁻¹(b + N H⁻¹ f̃), with b the slots' bounds (zero on empty slots, so λ is too),
    and x = −H⁻¹(f̃ + Nᵀλ). A working set whose G⁻¹ is not finite or does not hold its
    rows on their bounds (dependent rows, an ill-conditioned G), or that has no row
    (its G⁻¹ is not read), is replaced by the empty one, whose point is the
    unconstrained minimum x = −H⁻¹f (the cold start). Rows with λ < 0 are dropped by
    the first steps; a start with none and no violated row is optimal
    (:func:`_next_row`). The products with the working rows are taken as A H⁻¹ f̃ and
    H⁻¹Aᵀ y (the multipliers scattered onto their rows): products with the set-up's
    matrices, which a batch shares, in place of gathering N H⁻¹ per member."""
    n, m = s.A.shape[1], s.A.shape[0]
    dtype = s.H.dtype
    eps = jnp.finfo(dtype).eps
    slot_row, slot_side, G_inv = working
    AHf = mv(q.AH, fs)
    l_slots, u_slots = q.lower[slot_row], q.upper[slot_row]
    b = _slot_bounds(slot_side, l_slots, u_slots)
    lam = -mv(G_inv, b + slot_side * AHf[slot_row])
    x_free = -mv(s.H_inv, fs)
    x = x_free - mv(q.AH.T, jnp.zeros(m, dtype).at[slot_row].add(slot_side * lam))
    Ax = mv(q.A, x)
    slot_Ax = Ax[slot_row]
    on_bound = _inf_norm(slot_side * slot_Ax - b) <= jnp.sqrt(eps) * (1.0 + _inf_norm(b))
    valid = jnp.all(jnp.isfinite(lam)) & on_bound & jnp.any(slot_side != 0)
    gap = jnp.where(valid, _bound_gap(slot_side, slot_Ax, b, q.E[slot_row]), 0.0)
    empty = _empty_working_set(n, dtype)
    slot_side, G_inv = jnp.where(valid, slot_side, empty.side), jnp.where(valid, G_inv, empty.G_inv)
    lam, x, Ax = jnp.where(valid, lam, 0.0), jnp.where(valid, x, x_free), jnp.where(valid, Ax, -AHf)
    zero = jnp.zeros((), dtype)
    inequality = (slot_side != 0) & (l_slots < u_slots)
    d = _Dual(jnp.int32(0), x, Ax, G_inv, slot_row, slot_side, inequality, lam, jnp.int32(-1), jnp.ones((), dtype),
              zero, zero, gap, jnp.where(usable, 0, 2).astype(jnp.int32))
    return _next_row(d, q, eps_abs, eps_rel)


def _dual_phase_residuals(s: QPSetup, q: _DualData, fs, d: _Dual, y):
    """:func:`_residuals` at the dual phase's last point: (r_prim, r_dual, prim_scale,
    dual_scale). r_prim = ‖E⁻¹(A x − z)‖∞ with z on the bounds of the working rows (as
    in the polish, it then also measures their complementarity) and the nearest point
    of [l, u] elsewhere, taken as the larger of the rows' distances outside [l, u] (one
    pass over the rows) and ``bound_gap``; the z returned puts only rows with a
    multiplier on their bounds, so r_prim is at least its residual. The primal scale is
    ‖E⁻¹ A x‖∞ of the last row choice (at the last point, for an optimal member),
    without OSQP's ‖E⁻¹ z‖∞: the tolerance is then no looser."""
    outside = jnp.max(jnp.maximum(d.Ax - q.upper, q.lower - d.Ax) / q.E)
    r_dual, dual_scale = _dual_residual(s, fs, d.x, y)
    return jnp.maximum(outside, d.bound_gap), r_dual, d.Ax_size, dual_scale


def _dual_ray_certifies(s: QPSetup, q: _DualData, d: _Dual, eps) -> jax.Array:
    """Whether a member that stopped stuck on adding row p (no multiplier blocks the
    step, and n_p depends on the working rows) is primal infeasible: the dual ray of
    that step, δy = σ_p e_p − Σ σ_i r_i e_(row i) with r = G⁻¹ N H⁻¹ n_p (the
    multipliers' rates as λ_p grows), passes OSQP's certificate test (§3.3, as
    :func:`_primal_infeasible`). Goldfarb and Idnani's infeasibility test, checked."""
    def certifies(s, q, d):
        row = jnp.maximum(d.row, 0)
        n_p = d.row_side * q.A[row]
        r = mv(d.G_inv, d.slot_side * mv(q.AH[d.slot_row], n_p))
        ray = jnp.zeros(q.A.shape[0], d.x.dtype).at[d.slot_row].add(-d.slot_side * r).at[row].add(d.row_side)
        return _primal_infeasible(s, q.lower, q.upper, ray, eps)

    stuck = (d.status == 2) & (d.row >= 0)
    # Under vmap only the stuck members (rare) form their ray.
    return stuck & unless(~stuck, certifies, jnp.zeros((), bool), s, q, d)


def _entry_within_tolerance(dtype, eps_abs, eps_rel) -> bool:
    """Whether :func:`_most_violated`'s entry threshold, max(10⁻³(ε_abs + ε_rel s),
    100 ε (1 + s)), is within the primal tolerance ε_abs + ε_rel s for every scale s,
    with a factor 2 to spare: true when both tolerances are at least 200 ε (the
    defaults are, in float64 and float32)."""
    return min(eps_abs, eps_rel) >= 200 * float(jnp.finfo(dtype).eps)


def _dual_active_set(s: QPSetup, f, lower, upper, x0, y0, working=None, *, eps_abs, eps_rel, max_steps=None,
                     eps_infeasible=None):
    """Dual active-set method of Goldfarb and Idnani (1983) for positive-definite H, in
    the explicit form of DAQP (Arnström, Bemporad and Axehill, 2022), on the scaled QP.

    From a dual-feasible start (:func:`_dual_start`) it adds the most violated row p
    (side σ, normal n_p = σ a_p, violation over the row's H⁻¹ norm), moving along
    z = H⁻¹(n_p − Nᵀ r), r = G⁻¹ N H⁻¹ n_p, which keeps the working rows N on their
    bounds and the multipliers dual feasible: λ ← λ − t r, λ_p ← λ_p + t. The full step
    t = (n_pᵀx − b_p)/(n_pᵀz) adds p; a shorter one, where a multiplier reaches zero,
    drops that row first. G⁻¹ is kept by rank-one updates (bordering when a row enters,
    the Schur complement when one leaves), so a step costs a few n×n mat-vecs. Every
    iterate is dual feasible and the first primal-feasible one is optimal. The start is
    ``working`` (a :class:`QPWorkingSet` of an earlier solve) or the working set
    guessed from (x0, y0) (:func:`_guessed_working_set`). A start with the right active
    set is optimal in zero steps; from cold the steps number about the active rows. The
    members that are not optimal at the start step in a work queue
    (:func:`~jaxmpc._batching.iterate`), up to ``DUAL_STEPS`` × n steps. The last
    point is accepted as it is when its residuals meet the tolerances (a step of
    iterative refinement on the working set's KKT system rescued 4 of 1,600 random QPs,
    n = 5–40, float64 and float32, which the interior point solves instead, and cost
    15–20% of a closed-loop solve). Returns (solution, solved, working set); a
    semi-definite H, a dependent violated row that no multiplier can make room for (an
    infeasible problem) or the step cap leave a member unsolved, with the empty working
    set.
    """
    n, m = s.A.shape[1], s.A.shape[0]
    dtype = s.H.dtype
    # Unmasked: a member with unusable inputs stops at the start (status 2), and the
    # interior point, which masks them, replaces its solution. l ≤ u fails for NaN and
    # crossed bounds alike; (x0, y0) are read only to guess a working set.
    finite_in = jnp.all(lower <= upper) & jnp.all(jnp.isfinite(f))
    fs, ls, us, xs, ys = _scaled(s, f, lower, upper, x0, y0)
    q = _DualData(s.A, s.AH, s.E, s.row_norm, ls, us)
    accuracy = dict(eps_abs=eps_abs, eps_rel=eps_rel)
    if working is None:
        finite_in &= jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(y0))
        working = _guessed_working_set(s, q, xs, ys)
    d = _dual_start(s, q, fs, working, finite_in & (s.H_inv[0, 0] > 0), **accuracy)
    limit = DUAL_STEPS * n if max_steps is None else max_steps
    d = iterate(partial(_dual_running, limit=limit), partial(_dual_step, **accuracy), d, q)
    d = d._replace(lam=jnp.where(d.slot_inequality, jnp.maximum(d.lam, 0.0), d.lam))
    y = jnp.zeros(m, dtype).at[d.slot_row].add(jnp.where(d.slot_side != 0, d.slot_side * d.lam, 0.0))
    r_prim, r_dual, p_scale, d_scale = _dual_phase_residuals(s, q, fs, d, y)
    primal = eps_abs + eps_rel * p_scale
    # An optimal member's rows are within the entry threshold outside their bounds:
    # where that is within the tolerance, only the working rows' gaps are tested, and
    # the rows' pass of r_prim runs only where r_prim is read.
    feasible = d.bound_gap <= primal if _entry_within_tolerance(dtype, eps_abs, eps_rel) else r_prim <= primal
    # z on the bound of the rows with a multiplier (a row sits in one slot at most,
    # except an equality row, whose two bounds are one).
    z = jnp.where(y > 0, us, jnp.where(y < 0, ls, jnp.clip(d.Ax, ls, us)))
    solved = ((d.status == 1) & jnp.all(jnp.isfinite(d.x)) & jnp.all(jnp.isfinite(d.lam)) & feasible
              & (r_dual <= eps_abs + eps_rel * d_scale))
    status = jnp.where(solved, Status.SOLVED, Status.MAX_ITERATIONS)
    if eps_infeasible is not None:
        status = jnp.where(~solved & _dual_ray_certifies(s, q, d, eps_infeasible), Status.PRIMAL_INFEASIBLE, status)
    # Members left unsolved go on to the interior point (method "ipm"), which replaces this solution.
    sol = _solution(s, d.x, z, y, status, d.k, r_prim, r_dual)
    # An unsolved member's working set is emptied by its sides alone (_dual_start does
    # not read the G⁻¹ of a set without rows).
    return sol, solved, QPWorkingSet(d.slot_row, jnp.where(solved, d.slot_side, 0.0), d.G_inv)


def _solve(setup, f, lower, upper, x0, y0, working=None, *, method, max_iter, check_every, eps_abs, eps_rel,
           eps_infeasible, adaptive_rho, polish):
    """(solution, working set): the method's solution and the dual phase's working set
    (:class:`QPWorkingSet`, empty where that phase did not solve the QP)."""
    tolerances = dict(eps_abs=eps_abs, eps_rel=eps_rel, eps_infeasible=eps_infeasible)
    admm = partial(_admm, check_every=check_every, adaptive_rho=adaptive_rho, polish=polish, **tolerances)
    if method == "admm":
        return admm(setup, f, lower, upper, x0, y0, max_iter=max_iter), _empty_working_set(f.shape[0], f.dtype)
    accuracy = dict(eps_abs=eps_abs, eps_rel=eps_rel)
    if method == "dual":
        sol, _, working = _dual_active_set(setup, f, lower, upper, x0, y0, working, max_steps=max_iter,
                                           eps_infeasible=eps_infeasible, **accuracy)
        return sol, working
    warm, warm_solved, working = _dual_active_set(setup, f, lower, upper, x0, y0, working, **accuracy)
    sol = unless(warm_solved, partial(_ipm, max_iter=max_iter, **tolerances), warm, setup, f, lower, upper, x0)
    sol = sol._replace(iterations=jnp.where(warm_solved, warm.iterations, warm.iterations + sol.iterations))
    # Members the interior point did not finish (no solution, no certificate) continue
    # in ADMM from its point.
    done = sol.status != Status.MAX_ITERATIONS
    rescue = unless(done, partial(admm, max_iter=METHODS["admm"]), sol, setup, f, lower, upper, sol.x, sol.y)
    return rescue._replace(iterations=jnp.where(done, sol.iterations, sol.iterations + rescue.iterations)), working


# ---------------------------------------------------------------------------------
# Box constraints: primal–dual active set


BOX_MAX_STEPS = 50  # active-set steps before a box QP goes to the general solver
BOX_BATCH_STEPS = 3  # steps a whole batch takes; members still changing then go on compacted


def _box_equality_qp(H, f, lower, upper, at_lower, at_upper):
    """(x, y) with x fixed at the bounds marked and H x + f + y = 0, y = 0 on the rest:
    the free block solves H_FF x_F = −f_F − H_FA x_A (Jacobi-scaled inverse, one
    refinement step)."""
    fixed = at_lower | at_upper
    x_fixed = jnp.where(at_upper, upper, jnp.where(at_lower, lower, 0.0))
    free = ~fixed
    K = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(fixed.astype(H.dtype))
    rhs = jnp.where(free, -f - H @ x_fixed, x_fixed)
    d = 1.0 / jnp.sqrt(jnp.diagonal(K))
    K_inv = d[:, None] * spd_inverse(d[:, None] * K * d[None, :]) * d[None, :]
    x = K_inv @ rhs
    x = jnp.where(fixed, x_fixed, x + K_inv @ (rhs - K @ x))
    return x, jnp.where(fixed, -(H @ x + f), 0.0)


class _Box(NamedTuple):
    """A box QP's data as the active-set steps use it (infinite bounds set to 0)."""

    H: jax.Array
    f: jax.Array
    lower: jax.Array
    upper: jax.Array
    has_lower: jax.Array
    has_upper: jax.Array
    equality: jax.Array

    def tolerances(self, x, y, eps_abs, eps_rel):
        """Primal and dual tolerances at (x, y), on OSQP's scales."""
        primal = eps_abs + eps_rel * _inf_norm(x)
        dual = eps_abs + eps_rel * jnp.maximum(jnp.maximum(_inf_norm(self.H @ x), _inf_norm(self.f)),
                                               _inf_norm(y))
        return primal, dual


def _box_steps(box: _Box, c, *, limit, eps_abs, eps_rel):
    """Active-set steps from the loop state c = (k, x, y, at_lower, at_upper, settled)
    until the guess settles or k reaches ``limit``."""
    def body(c):
        k, _, _, at_lower, at_upper, _ = c
        x, y = _box_equality_qp(box.H, box.f, box.lower, box.upper, at_lower, at_upper)
        primal, dual = box.tolerances(x, y, eps_abs, eps_rel)
        free = ~(at_lower | at_upper)
        up = box.has_upper & (box.equality | (free & (x > box.upper + primal)) | (at_upper & (y > -dual)))
        low = box.has_lower & (box.equality | (free & (x < box.lower - primal)) | (at_lower & (y < dual)))
        low = low & (box.equality | ~up)
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
        settled = ~finite | (jnp.all(low == at_lower) & jnp.all(up == at_upper))
        return k + 1, x, y, low, up, settled

    return lax.while_loop(lambda c: (c[0] < limit) & ~c[5], body, c)


def _box_active_set(H, f, lower, upper, x0, y0, *, eps_abs, eps_rel):
    """Primal–dual active-set method for lower ≤ x ≤ upper (Hintermüller, Ito and
    Kunisch, 2003; a semismooth Newton method on the KKT conditions).

    A step fixes the bounds guessed active, solves for the rest (one SPD system) and
    re-guesses: a free variable beyond a bound (by more than the primal tolerance)
    becomes active there, an active one whose multiplier has the wrong sign (by more
    than the dual tolerance) is freed. An unchanged guess is the solution. It starts
    from the bounds active at (x0, y0), so a warm start from the previous closed-loop
    solution mostly needs one step. Returns (solution, solved); a member that cycles,
    meets a singular free block, or has non-finite data or crossed bounds is not solved.
    """
    H = 0.5 * (H + H.T)
    has_lower, has_upper = jnp.isfinite(lower), jnp.isfinite(upper)
    box = _Box(H, f, jnp.where(has_lower, lower, 0.0), jnp.where(has_upper, upper, 0.0),
               has_lower, has_upper, lower == upper)
    x0 = jnp.where(jnp.isfinite(x0), x0, 0.0)
    y0 = jnp.where(jnp.isfinite(y0), y0, 0.0)
    at_upper0 = has_upper & (box.equality | (y0 > 0) | (x0 >= box.upper))
    at_lower0 = has_lower & (box.equality | (y0 < 0) | (x0 <= box.lower)) & (box.equality | ~at_upper0)
    steps = partial(_box_steps, eps_abs=eps_abs, eps_rel=eps_rel)
    c = (jnp.int32(0), x0, y0, at_lower0, at_upper0, jnp.array(False))
    c = steps(box, c, limit=min(BOX_BATCH_STEPS, BOX_MAX_STEPS))
    k, x, y, at_lower, at_upper, settled = unless(c[5] | (c[0] >= BOX_MAX_STEPS),
                                                  partial(steps, limit=BOX_MAX_STEPS), c, box, c)
    # Multipliers of the wrong sign (within the dual tolerance) are dropped, x is put on
    # its bounds (within the primal tolerance), and the residuals are measured there.
    r_prim = _inf_norm(x - jnp.clip(x, lower, upper))
    x = jnp.clip(x, lower, upper)
    y = jnp.where(box.equality, y, jnp.where(at_upper, jnp.maximum(y, 0.0),
                                             jnp.where(at_lower, jnp.minimum(y, 0.0), 0.0)))
    r_dual = _inf_norm(H @ x + f + y)
    primal, dual = box.tolerances(x, y, eps_abs, eps_rel)
    # NaN or crossed bounds (possible inside jit) are left to the general solver, which flags them.
    usable = (jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(H))
              & jnp.all(jnp.isfinite(f)) & ~jnp.any(jnp.isnan(lower) | jnp.isnan(upper) | (lower > upper)))
    solved = settled & usable & (r_prim <= primal) & (r_dual <= dual)
    sol = QPSolution(x, y, x, jnp.where(solved, Status.SOLVED, Status.MAX_ITERATIONS).astype(jnp.int32),
                     k, r_prim, r_dual)
    return sol, solved


def _solve_box(H, f, lower, upper, x0, y0, **options):
    """The active-set method, then the general solver (A = I) for members it leaves unsolved."""
    sol, solved = _box_active_set(H, f, lower, upper, x0, y0, eps_abs=options["eps_abs"],
                                  eps_rel=options["eps_rel"])

    def general(H, f, lower, upper, x0, y0):
        eye = jnp.eye(H.shape[0], dtype=H.dtype)
        sol = _solve(_setup(H, eye, lower, upper), f, lower, upper, x0, y0, **options)[0]
        # A solution within the tolerance of its bounds is put on them.
        solved = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
        return sol._replace(x=jnp.where(solved, jnp.clip(sol.x, lower, upper), sol.x))

    start = [jnp.where(jnp.isfinite(v), v, 0.0) for v in (sol.x, sol.y)]
    return unless(solved, general, sol, H, f, lower, upper, *start)


# ---------------------------------------------------------------------------------
# Implicit differentiation on the active set


def _kkt_vjp(H, A, lower, upper, sol: QPSolution, x_bar):
    """Cotangents of (H, f, A, lower, upper) for x̄, from the KKT system on the active set.

    With active rows 𝒜: H x + f + A_𝒜ᵀ y_𝒜 = 0, A_𝒜 x = b_𝒜. Solve
    H w + A_𝒜ᵀ v = x̄, A_𝒜 w = 0; then f̄ = −w, H̄ = −½(w xᵀ + x wᵀ),
    Ā = −(y wᵀ + v xᵀ), and b̄ = v goes to lower or upper by the sign of y.

    A row is active when its multiplier has the sign of its bound and exceeds the
    row's distance to that bound. That is exact at a polished point (zero multipliers
    off the active set, zero distance on it) and separates the interior point's rows
    (y s ≈ μ). A threshold relative to the largest multiplier would drop active rows
    with small multipliers next to a large one (an exact-penalty slack row).
    """
    x, y = sol.x, sol.y
    Ax = A @ x
    equality = lower == upper
    lower_active = (y < 0) & ((Ax - lower < -y) | equality)
    upper_active = (y > 0) & ((upper - Ax < y) | equality)
    active = lower_active | upper_active
    w, v = _equality_qp(H, -x_bar, A, jnp.zeros_like(y), active, jnp.zeros_like(x))
    H_bar = -0.5 * (jnp.outer(w, x) + jnp.outer(x, w))
    A_bar = -(jnp.outer(y, w) + jnp.outer(v, x))
    return H_bar, -w, A_bar, jnp.where(lower_active, v, 0.0), jnp.where(upper_active, v, 0.0)


def _validate_qp(H, f, A, lower, upper):
    dtype = _checks.common_dtype(H, f, A)
    H = _checks.as_array("H", H, dtype, ndim=2)
    n = _checks.check_square("H", H)
    _checks.check_symmetric("H", H)
    f = _checks.as_array("f", f, dtype, ndim=1)
    _checks.check_shape("f", f, (n,))
    A = _checks.as_array("A", A, dtype, ndim=2)
    if A.shape[1] != n:
        raise ValueError(f"A must have {n} columns (H is {n}x{n}), got shape {A.shape}")
    m = A.shape[0]
    lower = _bound("lower", lower, dtype, m, -jnp.inf)
    upper = _bound("upper", upper, dtype, m, jnp.inf)
    if _checks._is_concrete(lower) and _checks._is_concrete(upper) and bool(np.any(np.asarray(lower) > np.asarray(upper))):
        i = int(jnp.argmax(lower > upper))
        raise ValueError(f"lower must not exceed upper: lower[{i}] = {float(lower[i])} > "
                         f"upper[{i}] = {float(upper[i])}")
    return H, f, A, lower, upper


def _bound(name, value, dtype, m, default):
    if value is None:
        return jnp.full((m,), default, dtype)
    b = jnp.asarray(value, dtype)
    if b.ndim != 1 or b.shape[0] != m:
        raise ValueError(f"{name} must have shape ({m},), got {tuple(b.shape)}")
    if _checks._is_concrete(b) and bool(np.any(np.isnan(np.asarray(b)))):
        raise ValueError(f"{name} has NaN entries (use ±inf for absent bounds)")
    return b


def _warm_start(x0, y0, n, m, dtype):
    """(x0, y0) as arrays of shapes (n,) and (m,); zeros where not given."""
    x0 = jnp.zeros(n, dtype) if x0 is None else jnp.asarray(x0, dtype)
    y0 = jnp.zeros(m, dtype) if y0 is None else jnp.asarray(y0, dtype)
    _checks.check_shape("x0", x0, (n,))
    _checks.check_shape("y0", y0, (m,))
    return x0, y0


def _options(dtype, method, max_iter, check_every, eps_abs, eps_rel, eps_infeasible, adaptive_rho,
             polish):
    if method not in METHODS:
        raise ValueError(f"method must be one of {sorted(METHODS) + ['auto']}, got {method!r}")
    max_iter = METHODS[method] if max_iter is None else _checks.check_positive_int("max_iter", max_iter)
    f64 = jnp.dtype(dtype) == jnp.float64
    eps_abs = (1e-7 if f64 else 1e-4) if eps_abs is None else float(eps_abs)
    eps_rel = (1e-7 if f64 else 1e-4) if eps_rel is None else float(eps_rel)
    eps_infeasible = (1e-6 if f64 else 1e-4) if eps_infeasible is None else float(eps_infeasible)
    return dict(method=method, max_iter=max_iter,
                check_every=_checks.check_positive_int("check_every", check_every),
                eps_abs=eps_abs, eps_rel=eps_rel, eps_infeasible=eps_infeasible,
                adaptive_rho=bool(adaptive_rho), polish=bool(polish))


_setup_jit = jit(_setup, level=0, static_argnames=("scaling_iters",))


def qp_setup(H, A, lower=None, upper=None, *, rho=RHO, sigma=SIGMA, scaling_iters=SCALING_ITERS) -> QPSetup:
    """Factor-once data for :func:`qp_solve`: scalings, step sizes and the KKT inverse.

    ``lower``/``upper`` only set the row types (equality rows, free rows) for the step
    sizes; later solves may use any bounds.
    """
    H, f, A, lower, upper = _validate_qp(H, jnp.zeros(jnp.shape(H)[0], jnp.result_type(H)), A, lower, upper)
    return _setup_jit(H, A, lower, upper, rho, sigma, scaling_iters=scaling_iters)


def definite_setup(setup: QPSetup, eager: bool = False) -> bool:
    """Whether ``setup`` is concrete (not traced), its H positive definite (for every
    set-up of a stacked batch) and, unless the call is ``eager`` (its unsolved members
    then go to "ipm" afterwards), in float64: then ``method="auto"`` solves with the dual
    active-set method alone. (In float32 its rank-one updates drift enough that about
    2% of random dense QPs end off their tolerance, which the interior point behind it
    solves.)"""
    H_inv = setup.H_inv
    return (_checks._is_concrete(H_inv) and (eager or H_inv.dtype == np.float64)
            and bool(np.all(np.asarray(H_inv)[..., 0, 0] > 0)))


def _auto_method(method, definite: bool) -> str:
    """``method``, with "auto" read as "dual" for a positive-definite H known before
    tracing and "ipm" otherwise."""
    if method != "auto":
        return method
    return "dual" if definite else "ipm"


def _needs_ipm(status, method: str, requested: str) -> bool:
    """Whether an eager call that "auto" gave to the dual active-set method is left
    unsolved without a certificate: it is then solved again by the "ipm" pipeline
    (compiled only then), whose dual phase is the same, so the answer is that of "ipm"."""
    return (requested == "auto" and method == "dual" and _compile.top_level(status)
            and int(jnp.max(status)) == Status.MAX_ITERATIONS)


def _solve_inputs(setup, f, lower, upper, x0, y0, method="auto", max_iter=None, check_every=25, eps_abs=None,
                  eps_rel=None, eps_infeasible=None, adaptive_rho=True, polish=True):
    """:func:`qp_solve`'s arguments checked and as arrays, and its options as a static tuple."""
    chosen = _auto_method(method, definite_setup(setup, eager=_compile.top_level(())))
    max_iter = None if method == "auto" and chosen == "dual" else max_iter  # max_iter caps the ipm
    method = chosen
    n, m = setup.H.shape[0], setup.A.shape[0]
    dtype = setup.H.dtype
    f = _checks.as_array("f", f, dtype, ndim=1)
    _checks.check_shape("f", f, (n,))
    lower = _bound("lower", lower, dtype, m, -jnp.inf)
    upper = _bound("upper", upper, dtype, m, jnp.inf)
    x0, y0 = _warm_start(x0, y0, n, m, dtype)
    opts = _options(dtype, method, max_iter, check_every, eps_abs, eps_rel, eps_infeasible, adaptive_rho, polish)
    return (f, lower, upper, x0, y0), tuple(sorted(opts.items()))


def qp_solve(setup: QPSetup, f, lower, upper, x0=None, y0=None, *, method="auto", max_iter=None,
             check_every=25, eps_abs=None, eps_rel=None, eps_infeasible=None, adaptive_rho=True,
             polish=True) -> QPSolution:
    """Solve the QP of ``setup`` for new (f, lower, upper), warm-started from (x0, y0).

    ``method`` (module docstring) is ``"ipm"`` (the dual active-set method, then the
    interior point for the members it leaves), ``"dual"`` (the dual active-set method
    alone, for positive-definite H: members it leaves are MAX_ITERATIONS, or
    PRIMAL_INFEASIBLE where its dual ray certifies it; a far smaller program), ``"admm"``,
    or ``"auto"`` (the default): ``"dual"`` where the set-up is known before tracing
    (an eager call, or a closed loop whose design is a constant of the traced program)
    and H is positive definite, else ``"ipm"``; an eager call that the dual method
    leaves unsolved is solved again by ``"ipm"``. All use (x0, y0), the active-set
    methods to guess the active set. ``max_iter`` defaults to 50 (ipm), 4n dual steps
    (dual) or 4,000 (admm); ``check_every``, ``adaptive_rho`` and ``polish`` tune
    ADMM. Tolerances default to 1e-7 (float64) and 1e-4 (float32), absolute and
    relative, on the ∞-norm residuals of OSQP §3.4. Differentiable (implicitly, as
    :func:`solve_qp`) in f, lower, upper and the set-up, whose H and A carry the
    gradient back to what built them (e.g. MPC weights through the Hessian).
    """
    options = dict(max_iter=max_iter, check_every=check_every, eps_abs=eps_abs, eps_rel=eps_rel,
                   eps_infeasible=eps_infeasible, adaptive_rho=adaptive_rho, polish=polish)
    vectors, opts = _solve_inputs(setup, f, lower, upper, x0, y0, method, **options)
    sol = _qp_solve_jit(setup, *vectors, opts)
    if _needs_ipm(sol.status, dict(opts)["method"], method):
        return qp_solve(setup, f, lower, upper, x0, y0, method="ipm", **options)
    return sol


def qp_working_set(setup: QPSetup) -> QPWorkingSet:
    """The empty :class:`QPWorkingSet` of ``setup``: :func:`qp_solve_working` starts
    from it at the unconstrained minimum (the cold start)."""
    return _empty_working_set(setup.H.shape[0], setup.H.dtype)


def qp_solve_working(setup: QPSetup, f, lower, upper, working: QPWorkingSet, x0=None, y0=None,
                     **options) -> tuple[QPSolution, QPWorkingSet]:
    """:func:`qp_solve` started from the working set of an earlier solve of ``setup``:
    (solution, its working set). For a sequence of QPs that share a set-up and whose
    active sets mostly persist (a closed loop): the dual active-set phase then starts at
    the working set's point with its G⁻¹ as it is, where :func:`qp_solve` guesses the
    set from (x0, y0) and computes G⁻¹ afresh. Start a sequence from
    :func:`qp_working_set`. (x0, y0) only warm-start the later phases, for members the
    dual phase leaves unsolved; their working set is then empty. ``options`` are
    :func:`qp_solve`'s. The solution is differentiable as :func:`qp_solve`'s; the
    working sets carry no gradient (they change the path, not the solution).

    >>> import numpy as np
    >>> setup = qp_setup(np.eye(2), np.eye(2))
    >>> sol, ws = qp_solve_working(setup, np.array([-1.0, -1.0]), np.full(2, -np.inf), np.array([0.5, 2.0]),
    ...                            qp_working_set(setup))
    >>> again, _ = qp_solve_working(setup, np.array([-1.1, -1.0]), np.full(2, -np.inf), np.array([0.5, 2.0]), ws)
    >>> np.round(np.asarray(again.x), 6).tolist(), int(again.iterations)  # the same bound, no step
    ([0.5, 1.0], 0)
    """
    vectors, opts = _solve_inputs(setup, f, lower, upper, x0, y0, **options)
    n, dtype = setup.H.shape[0], setup.H.dtype

    def checked(name, value, value_dtype, shape):
        value = _checks.as_array(f"working.{name}", value, value_dtype, ndim=len(shape))
        _checks.check_shape(f"working.{name}", value, shape)
        return value

    working_set = QPWorkingSet(checked("row", working.row, jnp.int32, (n,)),
                               checked("side", working.side, dtype, (n,)), checked("G_inv", working.G_inv, dtype, (n, n)))
    sol, new_working = _qp_solve_working_jit(setup, *vectors, working_set, opts)
    if _needs_ipm(sol.status, dict(opts)["method"], options.get("method", "auto")):
        return qp_solve_working(setup, f, lower, upper, working, x0, y0, **dict(options, method="ipm"))
    return sol, new_working


@partial(jax.custom_vjp, nondiff_argnums=(7,))
def _qp_solve_diff(setup, f, lower, upper, x0, y0, working, options):
    return per_setup(partial(_solve, **dict(options)), setup, f, lower, upper, x0, y0, working)


def _qp_solve_fwd(setup, f, lower, upper, x0, y0, working, options):
    sol, working = _qp_solve_diff(setup, f, lower, upper, x0, y0, working, options)
    return (sol, working), (setup, lower, upper, sol)


def _unscaled(Hs, As, D, E, c):
    """(H, A) from the scaled set-up matrices: H = H̃ / (c D Dᵀ), A = Ã / (E Dᵀ)."""
    return Hs / (c * jnp.outer(D, D)), As / jnp.outer(E, D)


def _qp_solve_bwd(options, saved, cotangents):
    setup, lower, upper, sol = saved
    cotangents = cotangents[0]  # the working set's are dropped
    (H, A), pull = jax.vjp(_unscaled, setup.H, setup.A, setup.D, setup.E, setup.cost_scale)
    H_bar, f_bar, A_bar, l_bar, u_bar = _masked_kkt_vjp(H, A, lower, upper, sol, cotangents.x)
    derived = ("rho", "sigma", "K_inv", "H_inv", "AH", "row_norm")  # no gradient: built from H and A
    setup_bar = setup._replace(**dict(zip(("H", "A", "D", "E", "cost_scale"), pull((H_bar, A_bar)))),
                               **{k: jnp.zeros_like(getattr(setup, k)) for k in derived})
    return setup_bar, f_bar, l_bar, u_bar, jnp.zeros_like(sol.x), jnp.zeros_like(sol.y), None


_qp_solve_diff.defvjp(_qp_solve_fwd, _qp_solve_bwd)
_qp_solve_jit = jit(lambda setup, f, lower, upper, x0, y0, options:
                        _qp_solve_diff(setup, f, lower, upper, x0, y0, None, options)[0], level=0, static_argnums=(6,))
_qp_solve_working_jit = jit(_qp_solve_diff, level=0, static_argnums=(7,))


def _masked_kkt_vjp(H, A, lower, upper, sol, x_bar):
    """:func:`_kkt_vjp` for solved members; zeros (never NaN) for the others."""
    ok = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
    grads = masked(ok, _kkt_vjp(0.5 * (H + H.T), A, lower, upper, sol, jnp.where(ok, x_bar, 0.0)))
    return jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grads)


@partial(jax.custom_vjp, nondiff_argnums=(7,))
def _solve_qp_diff(H, f, A, lower, upper, x0, y0, options):
    setup = _setup(H, A, lower, upper)
    return _solve(setup, f, lower, upper, x0, y0, **dict(options))[0]


def _solve_qp_fwd(H, f, A, lower, upper, x0, y0, options):
    sol = _solve_qp_diff(H, f, A, lower, upper, x0, y0, options)
    return sol, (H, A, lower, upper, sol)


def _solve_qp_bwd(options, saved, cotangents):
    H, A, lower, upper, sol = saved
    grads = _masked_kkt_vjp(H, A, lower, upper, sol, cotangents.x)
    return (*grads, jnp.zeros_like(sol.x), jnp.zeros_like(sol.y))


_solve_qp_diff.defvjp(_solve_qp_fwd, _solve_qp_bwd)
_solve_qp_diff_jit = jit(_solve_qp_diff, level=0, static_argnums=(7,))


def _concrete_definite(H, eager: bool) -> bool:
    """Whether H is concrete (not traced) and positive definite (a Cholesky factor
    exists), and in float64 unless the call is ``eager``, as :func:`definite_setup`
    asks of a set-up."""
    if not _checks._is_concrete(H) or not (eager or H.dtype == np.float64):
        return False
    try:
        np.linalg.cholesky(np.asarray(H, np.float64))
    except np.linalg.LinAlgError:
        return False
    return True


def solve_qp(H, f, A, lower=None, upper=None, x0=None, y0=None, *, method="auto", max_iter=None,
             check_every=25, eps_abs=None, eps_rel=None, eps_infeasible=None, adaptive_rho=True,
             polish=True) -> QPSolution:
    """Solve min ½ xᵀHx + fᵀx s.t. lower ≤ A x ≤ upper (H positive semi-definite).

    Bounds may be ±inf (``None`` means no bound) and rows with lower = upper are
    equalities. Returns a :class:`QPSolution`; ``status`` says SOLVED,
    SOLVED_INACCURATE, MAX_ITERATIONS, PRIMAL_INFEASIBLE, DUAL_INFEASIBLE or
    NON_FINITE. Differentiable in H, f, A, lower and upper through the solution ``x``
    (implicit differentiation on the active set). Options as in :func:`qp_solve`; with
    ``method="auto"`` an eager call on a positive-definite H compiles the dual
    active-set method alone, and the interior point only when a QP needs it.

    >>> import numpy as np
    >>> sol = solve_qp(np.eye(2), np.array([-1.0, -1.0]), np.eye(2), upper=np.array([0.5, 2.0]))
    >>> np.round(np.asarray(sol.x), 6).tolist(), int(sol.status)
    ([0.5, 1.0], 0)
    """
    H, f, A, lower, upper = _validate_qp(H, f, A, lower, upper)
    x0, y0 = _warm_start(x0, y0, H.shape[0], A.shape[0], H.dtype)
    chosen = _auto_method(method, _concrete_definite(H, eager=_compile.top_level(())))
    cap = None if method == "auto" and chosen == "dual" else max_iter  # max_iter caps the ipm
    opts = _options(H.dtype, chosen, cap, check_every, eps_abs, eps_rel, eps_infeasible, adaptive_rho, polish)
    sol = _solve_qp_diff_jit(H, f, A, lower, upper, x0, y0, tuple(sorted(opts.items())))
    if _needs_ipm(sol.status, chosen, method):
        opts = _options(H.dtype, "ipm", max_iter, check_every, eps_abs, eps_rel, eps_infeasible, adaptive_rho, polish)
        return _solve_qp_diff_jit(H, f, A, lower, upper, x0, y0, tuple(sorted(opts.items())))
    return sol


def solve_box_qp(H, f, lower=None, upper=None, x0=None, y0=None, *, method="ipm", max_iter=None,
                 check_every=25, eps_abs=None, eps_rel=None, eps_infeasible=None, adaptive_rho=True,
                 polish=True) -> QPSolution:
    """min ½ xᵀHx + fᵀx s.t. lower ≤ x ≤ upper (bounds may be ±inf; lower = upper fixes x_i).

    The fast path for box constraints (input bounds of an MPC in the inputs): a
    primal–dual active-set method, one SPD solve per step, that ends when its guess of
    the active bounds stops changing, usually in one step from a warm start (x0, y0)
    and a few from cold. Members it leaves unsolved (a cycle, a singular free block of
    a semi-definite H, non-finite data) go to :func:`solve_qp` with A = I, whose
    options these are; under ``vmap`` only those members, compacted. The solution's x
    lies within the bounds and y is the bound multiplier (y < 0 at a lower bound).
    Differentiable in H, f, lower and upper (implicitly, on the active set).

    >>> import numpy as np
    >>> sol = solve_box_qp(np.array([[2.0, 1.0], [1.0, 2.0]]), np.array([-4.0, 1.0]), -np.ones(2), np.ones(2))
    >>> np.round(np.asarray(sol.x), 6).tolist(), int(sol.status)  # x₀ = 1 active, x₁ = −(1 + 1)/2
    ([1.0, -1.0], 0)
    """
    n = jnp.shape(f)[0] if jnp.ndim(f) == 1 else None
    if n is None:
        raise ValueError(f"f must have 1 dimension, got shape {tuple(jnp.shape(f))}")
    H, f, _, lower, upper = _validate_qp(H, f, np.eye(n, dtype=_checks.common_dtype(H, f)), lower, upper)
    x0, y0 = _warm_start(x0, y0, n, n, H.dtype)
    method = "ipm" if method == "auto" else method  # the general path behind it is traced: no dual-only shortcut
    opts = _options(H.dtype, method, max_iter, check_every, eps_abs, eps_rel, eps_infeasible, adaptive_rho, polish)
    return _solve_box_qp_diff_jit(H, f, lower, upper, x0, y0, tuple(sorted(opts.items())))


@partial(jax.custom_vjp, nondiff_argnums=(6,))
def _solve_box_qp_diff(H, f, lower, upper, x0, y0, options):
    return _solve_box(H, f, lower, upper, x0, y0, **dict(options))


def _solve_box_qp_fwd(H, f, lower, upper, x0, y0, options):
    sol = _solve_box_qp_diff(H, f, lower, upper, x0, y0, options)
    return sol, (H, lower, upper, sol)


def _solve_box_qp_bwd(options, saved, cotangents):
    H, lower, upper, sol = saved
    eye = jnp.eye(H.shape[0], dtype=H.dtype)
    H_bar, f_bar, _, l_bar, u_bar = _masked_kkt_vjp(H, eye, lower, upper, sol, cotangents.x)
    return H_bar, f_bar, l_bar, u_bar, jnp.zeros_like(sol.x), jnp.zeros_like(sol.y)


_solve_box_qp_diff.defvjp(_solve_box_qp_fwd, _solve_box_qp_bwd)
_solve_box_qp_diff_jit = jit(_solve_box_qp_diff, level=0, static_argnums=(6,))
