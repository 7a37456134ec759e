"""Implicit differentiation of the QP solutions on the active set at the solution.

Never through the iterations: custom VJPs of the solver entry points. Members that
did not solve get zero cotangents.
"""

from __future__ import annotations

import inspect
from functools import partial

import jax
import jax.numpy as jnp

from .._batching import in_parts, per_setup
from ..status import Status
from .._linalg import masked
from .box import solve_box
from .kkt import equality_qp
from .pipeline import solve
from .scaling import DUAL_SCALING_ITERS, build_setup
from .types import QPSolution

# A batch of one-shot solves runs in parts above these bytes of batched operands: below,
# parts cost their queues' tails and gain nothing; above, the set-ups' matrices no longer
# fit a server CPU's last-level cache and parts gain (benchmarks/RESULTS.md).
ONE_SHOT_PARTS_ABOVE = 32 * 2**20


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
    w, v = equality_qp(H, -x_bar, A, jnp.zeros_like(y), active, jnp.zeros_like(x))
    H_bar = -0.5 * (jnp.outer(w, x) + jnp.outer(x, w))
    A_bar = -(jnp.outer(y, w) + jnp.outer(v, x))
    return H_bar, -w, A_bar, jnp.where(lower_active, v, 0.0), jnp.where(upper_active, v, 0.0)



def _implicit(solve_fn, save, cotangents):
    """``solve_fn(*arrays, options)`` (``options`` static and last) with a VJP from its solution alone.

    The forward pass keeps ``save(*arrays, out)`` and the backward pass returns
    ``cotangents(*saved, out_bar)``, one per array (never through the iterations).
    """
    options_at = len(inspect.signature(solve_fn).parameters) - 1
    solve_diff = jax.custom_vjp(solve_fn, nondiff_argnums=(options_at,))

    def forward(*args):
        out = solve_fn(*args)
        return out, save(*args[:options_at], out)

    solve_diff.defvjp(forward, lambda options, saved, out_bar: cotangents(*saved, out_bar))
    return partial(_integer_outputs_constant, solve_diff)


def _integer_outputs_constant(solve_diff, *args):
    """``solve_diff(*args)`` with its integer outputs (statuses, counts, working rows) cut from differentiation.

    A custom VJP gives every output a tangent, an integer's a zero one, and an integer
    carried through a scan that gains one after a step makes JAX linearise the scan's body
    again (:func:`jaxmpc.simulate._with_tangents`).
    """
    # Under jit, vmap hands on an array that the caller closes over as a batched NumPy
    # value, which JAX 0.10's custom VJP under jit rejects ("non-canonical constant"):
    # device_put, an identity inside jit, stages it.
    args = jax.tree_util.tree_map(lambda a: jax.device_put(a) if isinstance(a, jax.core.Tracer) else a, args)
    return jax.tree_util.tree_map(lambda a: a if jnp.issubdtype(a.dtype, jnp.inexact) else jax.lax.stop_gradient(a),
                                  solve_diff(*args))


def _masked_kkt_vjp(H, A, lower, upper, sol, x_bar):
    """:func:`_kkt_vjp` for solved members; zeros (never NaN) for the others."""
    ok = (sol.status == Status.SOLVED) | (sol.status == Status.SOLVED_INACCURATE)
    grads = masked(ok, _kkt_vjp(0.5 * (H + H.T), A, lower, upper, sol, jnp.where(ok, x_bar, 0.0)))
    return jax.tree_util.tree_map(lambda g: jnp.where(jnp.isfinite(g), g, 0.0), grads)


def _unscaled(Hs, As, D, E, c):
    """(H, A) from the scaled set-up matrices: H = H̃ / (c D Dᵀ), A = Ã / (E Dᵀ)."""
    return Hs / (c * jnp.outer(D, D)), As / jnp.outer(E, D)


def _set_up_solve(setup, f, lower, upper, x0, y0, working, options):
    return per_setup(partial(solve, options=options), setup, f, lower, upper, x0, y0, working)


def _set_up_cotangents(setup, lower, upper, sol, out_bar):
    """Through the set-up's scaled H and A back to the unscaled ones; the working set's cotangents are dropped."""
    (H, A), pull = jax.vjp(_unscaled, setup.H, setup.A, setup.D, setup.E, setup.cost_scale)
    H_bar, f_bar, A_bar, l_bar, u_bar = _masked_kkt_vjp(H, A, lower, upper, sol, out_bar[0].x)
    derived = ("rho", "sigma", "K_inv", "H_inv", "AH", "row_norm")  # no gradient: built from H and A
    setup_bar = setup._replace(**dict(zip(("H", "A", "D", "E", "cost_scale"), pull((H_bar, A_bar)))),
                               **{k: jnp.zeros_like(getattr(setup, k)) for k in derived})
    return setup_bar, f_bar, l_bar, u_bar, jnp.zeros_like(sol.x), jnp.zeros_like(sol.y), None


def _one_shot_solve(H, f, A, lower, upper, x0, y0, options):
    """Solve one QP with its own set-up.

    Its dual phase works on a set-up of ``DUAL_SCALING_ITERS`` Ruiz passes, and only the
    members that it leaves to the interior point or ADMM get the full one
    (:func:`~jaxmpc.qp.pipeline.solve`). Under ``vmap`` over set-ups too large for the
    CPU's caches, a part of the batch at a time (:func:`~jaxmpc._batching.in_parts`), so
    that each part's matrices stay in cache from its set-up to its last step.
    """
    return in_parts(partial(_one_shot, options=options), H, f, A, lower, upper, x0, y0, above=ONE_SHOT_PARTS_ABOVE)


def _one_shot(H, f, A, lower, upper, x0, y0, options):
    if options.method == "admm":
        return solve(build_setup(H, A, lower, upper, factor=False), f, lower, upper, x0, y0, None, options)[0]
    dual_setup = build_setup(H, A, lower, upper, scaling_iters=DUAL_SCALING_ITERS, factor=False)
    return solve(dual_setup, f, lower, upper, x0, y0, None, options, raw=(H, A))[0]


def _one_shot_cotangents(H, A, lower, upper, sol, out_bar):
    return (*_masked_kkt_vjp(H, A, lower, upper, sol, out_bar.x), jnp.zeros_like(sol.x), jnp.zeros_like(sol.y))


def _box_cotangents(H, lower, upper, sol, out_bar):
    eye = jnp.eye(H.shape[0], dtype=H.dtype)
    H_bar, f_bar, _, l_bar, u_bar = _masked_kkt_vjp(H, eye, lower, upper, sol, out_bar.x)
    return H_bar, f_bar, l_bar, u_bar, jnp.zeros_like(sol.x), jnp.zeros_like(sol.y)


# qp_solve / qp_solve_working: (solution, working set) from a set-up shared by the solves.
qp_solve_diff = _implicit(_set_up_solve, lambda setup, f, lower, upper, x0, y0, working, out:
                          (setup, lower, upper, out[0]), _set_up_cotangents)
# solve_qp: the set-up formed inside.
solve_qp_diff = _implicit(_one_shot_solve, lambda H, f, A, lower, upper, x0, y0, sol: (H, A, lower, upper, sol),
                          _one_shot_cotangents)
# solve_box_qp: the box active set, the general solver behind it.
solve_box_qp_diff = _implicit(solve_box, lambda H, f, lower, upper, x0, y0, sol: (H, lower, upper, sol),
                              _box_cotangents)
