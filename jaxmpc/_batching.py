"""Running a phase of an iterative solver only on the batch members that still need it.

Under ``vmap`` a ``while_loop`` runs until its slowest member is done. A solver whose
members mostly finish early (the QP's dual active-set steps, the first doubling steps
of the DARE) hands the rest to :func:`unless`, whose ``vmap`` rule gathers the members
that are not done ``1/COMPACT_PARTS`` of the batch at a time and runs the phase on
those alone, so a few slow members no longer make the whole batch pay for it.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax import lax

COMPACT_PARTS = 8


def _one_pass(done, phase, given, *operands):
    """``phase(*operands)`` if not ``done``, else ``given``, as a loop of at most one
    pass. The operands ride in the loop state through an optimization barrier with the
    flag: otherwise XLA hoists a loop-invariant phase out of the loop and always runs it."""
    def body(carry):
        _, _, ops = carry
        flag, ops = lax.optimization_barrier((carry[0], ops))
        return jnp.ones_like(flag), phase(*ops), ops

    return lax.while_loop(lambda c: ~c[0], body, (done, given, operands))[1]


def unless(done, phase, given, *operands):
    """``given`` where ``done``, else ``phase(*operands)`` (same pytree as ``given``).

    On one problem the phase is skipped when ``done``. Under ``vmap`` the members not
    done are gathered ``ceil(B / COMPACT_PARTS)`` at a time and the phase is vmapped
    over those; operands without a batch axis (a set-up shared by the batch) are passed
    whole. A member's result does not depend on which others are pending. ``phase``
    must not close over traced values (``custom_vmap`` cannot lift them): pass them in
    ``operands``.
    """
    @jax.custom_batching.custom_vmap
    def run(done, given, *operands):
        return _one_pass(done, phase, given, *operands)

    @run.def_vmap
    def run_batch(axis_size, in_batched, done, given, *operands):
        def batched(value, is_batched):
            return value if is_batched else jnp.broadcast_to(value, (axis_size,) + jnp.shape(value))

        tree_map = jax.tree_util.tree_map
        done = batched(done, in_batched[0])
        given = tree_map(batched, given, in_batched[1])
        operand_batched = list(in_batched[2:])
        if not any(jax.tree_util.tree_leaves(operand_batched)):
            operands = tree_map(batched, operands, tuple(operand_batched))
            operand_batched = tree_map(lambda _: True, operand_batched)
        in_axes = tuple(tree_map(lambda b: 0 if b else None, operand_batched))
        size = max(1, -(-axis_size // COMPACT_PARTS))

        def body(carry):
            pending, out = carry
            index = jnp.nonzero(pending, size=size, fill_value=axis_size)[0]
            take = lambda v, b: jnp.take(v, index, axis=0, mode="clip") if b else v  # noqa: E731
            new = jax.vmap(phase, in_axes=in_axes)(*tree_map(take, operands, tuple(operand_batched)))
            out = tree_map(lambda o, v: o.at[index].set(v, mode="drop"), out, new)
            return pending.at[index].set(False, mode="drop"), out

        out = lax.while_loop(lambda c: jnp.any(c[0]), body, (~done, given))[1]
        return out, tree_map(lambda _: True, out)

    return run(done, given, *operands)
