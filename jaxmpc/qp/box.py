"""Box-constrained QPs (lower ≤ x ≤ upper).

A primal–dual active-set method, with the general solver (A = I) behind it for the members
it leaves unsolved.
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
from jax import lax

from .._batching import unless
from ..status import Status
from .._linalg import inf_norm, jacobi_spd_inverse
from .pipeline import solve
from .scaling import build_setup
from .types import QPOptions, QPSolution

BOX_MAX_STEPS = 50  # active-set steps before a box QP goes to the general solver
BOX_BATCH_STEPS = 3  # steps a whole batch takes; members still changing then go on compacted


def _box_equality_qp(H, f, lower, upper, at_lower, at_upper):
    """(x, y) with x fixed at the bounds marked and H x + f + y = 0, y = 0 on the rest.

    the free block solves H_FF x_F = −f_F − H_FA x_A (Jacobi-scaled inverse, one refinement
    step).
    """
    fixed = at_lower | at_upper
    x_fixed = jnp.where(at_upper, upper, jnp.where(at_lower, lower, 0.0))
    free = ~fixed
    K = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(fixed.astype(H.dtype))
    rhs = jnp.where(free, -f - H @ x_fixed, x_fixed)
    K_inv = jacobi_spd_inverse(K)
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
        primal = eps_abs + eps_rel * inf_norm(x)
        dual = eps_abs + eps_rel * jnp.maximum(jnp.maximum(inf_norm(self.H @ x), inf_norm(self.f)),
                                               inf_norm(y))
        return primal, dual


class _BoxLoop(NamedTuple):
    """The active-set steps' state.

    Steps taken, the point and multipliers, the guessed active bounds, and whether the last
    step left the guess unchanged.
    """

    k: jax.Array
    x: jax.Array
    y: jax.Array
    at_lower: jax.Array
    at_upper: jax.Array
    settled: jax.Array


def _box_steps(box: _Box, c: _BoxLoop, *, limit, eps_abs, eps_rel) -> _BoxLoop:
    """Active-set steps from ``c`` until the guess settles or ``c.k`` reaches ``limit``."""
    def body(c: _BoxLoop):
        at_lower, at_upper = c.at_lower, c.at_upper
        x, y = _box_equality_qp(box.H, box.f, box.lower, box.upper, at_lower, at_upper)
        primal, dual = box.tolerances(x, y, eps_abs, eps_rel)
        free = ~(at_lower | at_upper)
        up = box.has_upper & (box.equality | (free & (x > box.upper + primal)) | (at_upper & (y > -dual)))
        low = box.has_lower & (box.equality | (free & (x < box.lower - primal)) | (at_lower & (y < dual)))
        low = low & (box.equality | ~up)
        finite = jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y))
        settled = ~finite | (jnp.all(low == at_lower) & jnp.all(up == at_upper))
        return _BoxLoop(c.k + 1, x, y, low, up, settled)

    return lax.while_loop(lambda c: (c.k < limit) & ~c.settled, body, c)


def _box_active_set(H, f, lower, upper, x0, y0, *, eps_abs, eps_rel):
    """Solve lower ≤ x ≤ upper by the primal–dual active-set method.

    Primal–dual active-set method for lower ≤ x ≤ upper (Hintermüller, Ito and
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
    c = steps(box, _BoxLoop(jnp.int32(0), x0, y0, at_lower0, at_upper0, jnp.array(False)),
              limit=min(BOX_BATCH_STEPS, BOX_MAX_STEPS))
    k, x, y, at_lower, at_upper, settled = unless(c.settled | (c.k >= BOX_MAX_STEPS),
                                                  partial(steps, limit=BOX_MAX_STEPS), c, box, c)
    # Multipliers of the wrong sign (within the dual tolerance) are dropped, x is put on
    # its bounds (within the primal tolerance), and the residuals are measured there.
    r_prim = inf_norm(x - jnp.clip(x, lower, upper))
    x = jnp.clip(x, lower, upper)
    y = jnp.where(box.equality, y, jnp.where(at_upper, jnp.maximum(y, 0.0),
                                             jnp.where(at_lower, jnp.minimum(y, 0.0), 0.0)))
    r_dual = inf_norm(H @ x + f + y)
    primal, dual = box.tolerances(x, y, eps_abs, eps_rel)
    # NaN or crossed bounds (possible inside jit) are left to the general solver, which flags them.
    usable = (jnp.all(jnp.isfinite(x)) & jnp.all(jnp.isfinite(y)) & jnp.all(jnp.isfinite(H))
              & jnp.all(jnp.isfinite(f)) & ~jnp.any(jnp.isnan(lower) | jnp.isnan(upper) | (lower > upper)))
    solved = settled & usable & (r_prim <= primal) & (r_dual <= dual)
    sol = QPSolution(x, y, x, jnp.where(solved, Status.SOLVED, Status.MAX_ITERATIONS).astype(jnp.int32),
                     k, r_prim, r_dual)
    return sol, solved


def solve_box_active_set(H, f, lower, upper, x0, y0, options: QPOptions) -> QPSolution:
    """Return the active-set method alone.

    A member it leaves unsolved has status MAX_ITERATIONS (an eager call then solves the
    problem again with :func:`solve_box`, compiling the general solver only where it is
    needed).
    """
    return _box_active_set(H, f, lower, upper, x0, y0, eps_abs=options.eps_abs, eps_rel=options.eps_rel)[0]


def solve_box(H, f, lower, upper, x0, y0, options: QPOptions):
    """Return the active-set method, then the general solver (A = I) for members it leaves unsolved."""
    sol, solved = _box_active_set(H, f, lower, upper, x0, y0, eps_abs=options.eps_abs, eps_rel=options.eps_rel)

    def general(H, f, lower, upper, x0, y0):
        eye = jnp.eye(H.shape[0], dtype=H.dtype)
        sol = solve(build_setup(H, eye, lower, upper, factor=False), f, lower, upper, x0, y0, None, options)[0]
        # A solution within the tolerance of its bounds is put on them.
        solved = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
        return sol._replace(x=jnp.where(solved, jnp.clip(sol.x, lower, upper), sol.x))

    start = [jnp.where(jnp.isfinite(v), v, 0.0) for v in (sol.x, sol.y)]
    return unless(solved, general, sol, H, f, lower, upper, *start)

