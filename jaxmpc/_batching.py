"""Running a phase of an iterative solver only on the batch members that still need it.

Under ``vmap`` a ``while_loop`` runs until its slowest member is done. A solver whose
members mostly finish early hands the rest to :func:`unless`, whose ``vmap`` rule
gathers the members that are not done ``1/COMPACT_PARTS`` of the batch at a time and
runs the phase on those alone (the DARE's later doubling steps, the QP's interior
point), or, where the phase is a loop of cheap steps whose counts vary widely (the
QP's dual active-set steps), to :func:`iterate`, a work queue whose lanes take the
next pending member as soon as theirs stops. Either way a few slow members no longer
make the whole batch pay for them."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

COMPACT_PARTS = 8
QUEUE_PARTS = 32  # iterate's lanes: ceil(B / QUEUE_PARTS)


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


def iterate(running, step, state, *operands):
    """``state ← step(state, *operands)`` while ``running(state)``.

    On one problem this is a ``while_loop``. Under ``vmap`` it is a work queue: the
    members running at the start are queued, and ``ceil(B / QUEUE_PARTS)`` lanes step
    them; a lane whose member stops writes it back and takes the next from the queue.
    The batch then pays for the steps its members take (plus one member's tail), where
    a loop over the whole batch, or over fixed parts of it (:func:`unless`), pays for
    its slowest member's steps times the batch. ``step`` may see a finished member's
    state in an idle lane (its result is dropped) and must not close over traced
    values: pass them in ``operands``.
    """
    @jax.custom_batching.custom_vmap
    def run(state, *operands):
        return lax.while_loop(running, lambda s: step(s, *operands), state)

    @run.def_vmap
    def run_batch(axis_size, in_batched, state, *operands):
        tree_map = jax.tree_util.tree_map
        state = tree_map(lambda v, b: v if b else jnp.broadcast_to(v, (axis_size,) + jnp.shape(v)),
                         state, in_batched[0])
        operand_batched = tuple(in_batched[1:])
        in_axes = (0,) + tuple(tree_map(lambda b: 0 if b else None, operand_batched))
        lanes = max(1, -(-axis_size // QUEUE_PARTS))
        pending = jax.vmap(running)(state)
        count = jnp.sum(pending)
        queue = jnp.nonzero(pending, size=axis_size, fill_value=axis_size)[0]
        pack, unpack = _packing(state)
        packed = pack(state)

        def body(carry):
            out, index, lane_state, served = carry
            ops = tree_map(lambda v, b: jnp.take(v, index, axis=0, mode="clip") if b else v, operands,
                           operand_batched)
            lane_state = jax.vmap(step, in_axes=in_axes)(lane_state, *ops)
            stopped = (index < axis_size) & ~jax.vmap(running)(lane_state)
            out = [o.at[jnp.where(stopped, index, axis_size)].set(v, mode="drop") for o, v in zip(out, pack(lane_state))]
            place = served + jnp.cumsum(stopped) - 1
            refill = jnp.where(place < count, queue[jnp.minimum(place, axis_size - 1)], axis_size)
            index = jnp.where(stopped, refill, index)
            fresh = [jnp.where(stopped[:, None], jnp.take(p, index, axis=0, mode="clip"), v)
                     for p, v in zip(packed, pack(lane_state))]
            return out, index, unpack(fresh), served + jnp.sum(stopped)

        index = queue[:lanes]
        lane_state = unpack([jnp.take(p, index, axis=0, mode="clip") for p in packed])
        out = lax.while_loop(lambda c: jnp.any(c[1] < axis_size), body,
                             (packed, index, lane_state, jnp.minimum(count, lanes)))[0]
        out = unpack(out)
        return out, tree_map(lambda _: True, out)

    return run(state, *operands)


def _packing(batched):
    """(pack, unpack) between a pytree of batched arrays and one (batch, size) array per
    dtype, so that moving members between the queue and its lanes is a gather or a
    scatter per dtype, not per leaf."""
    leaves, treedef = jax.tree_util.tree_flatten(batched)
    dtypes = sorted({leaf.dtype for leaf in leaves}, key=str)
    shapes = [leaf.shape[1:] for leaf in leaves]

    def pack(tree):
        flat = [leaf.reshape(leaf.shape[0], -1) for leaf in jax.tree_util.tree_leaves(tree)]
        return [jnp.concatenate([v for v in flat if v.dtype == dtype], axis=1) for dtype in dtypes]

    def unpack(packed):
        columns = {dtype: 0 for dtype in dtypes}
        out = []
        for leaf, shape in zip(leaves, shapes):
            group, start = packed[dtypes.index(leaf.dtype)], columns[leaf.dtype]
            size = int(np.prod(shape))
            out.append(group[:, start:start + size].reshape((group.shape[0],) + shape))
            columns[leaf.dtype] = start + size
        return jax.tree_util.tree_unflatten(treedef, out)

    return pack, unpack
