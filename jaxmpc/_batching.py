"""Running a phase of an iterative solver only on the batch members that still need it.

Under ``vmap`` a ``while_loop`` runs until its slowest member is done. A solver whose
members mostly finish early hands the rest to :func:`unless`, whose ``vmap`` rule
gathers the members that are not done ``1/COMPACT_PARTS`` of the batch at a time and
runs the phase on those alone (the DARE's later doubling steps, the QP's interior
point), or, where the phase is a loop of cheap steps whose counts vary widely (the
QP's dual active-set steps), to :func:`iterate`, a work queue whose lanes take the
next pending member as soon as theirs stops. Either way a few slow members no longer
make the whole batch pay for them. :func:`in_parts` runs a batch too large for the
CPU's caches a part at a time. :func:`per_setup` runs many set-ups, each with many
members, one set-up at a time, so that each one's members share its matrices. Each
gives its ``vmap`` rule through :func:`custom_vmap`, which calls the rule at once on
arguments that the ``vmap`` being traced batches (:func:`jaxmpc._internals.call_rule`,
also the closed loop's), so a phase is traced once, batched, and not first for one
member; where that fast path is off, ``jax.custom_batching.custom_vmap`` calls it.
"""

from __future__ import annotations

from functools import partial, wraps

import jax
import jax.numpy as jnp
from jax import lax

from . import _internals, _linalg
from ._internals import call_rule, vmap_trace  # noqa: F401  (the closed loop's too)

COMPACT_PARTS = 8
QUEUE_PARTS = 32  # iterate's lanes on CPU: ceil(B / QUEUE_PARTS), but at least MIN_LANES (or B)
MIN_LANES = 8
PARTS_ABOVE = 8 * 2**20  # in_parts splits a batch whose batched operands exceed these bytes (CPU)
PART_BYTES = 4 * 2**20  # into parts of at most about these bytes of operands
# per_setup runs set-ups in sequence when each has at least this many members: with
# fewer, a vmap over both is faster (benchmarks/RESULTS.md).
SEQUENCE_FROM = 16


def axes(batched):
    return tuple(jax.tree_util.tree_map(lambda b: 0 if b else None, tuple(batched)))


def broadcast(tree, batched, axis_size):
    return jax.tree_util.tree_map(
        lambda v, b: v if b else jnp.broadcast_to(v, (axis_size,) + jnp.shape(v)), tree, batched)


def custom_vmap(fun, rule):
    """``fun`` with the ``vmap`` rule ``rule`` (``jax.custom_batching.custom_vmap``).

    Called with arguments that the ``vmap`` being traced batches, the rule runs at once (the
    ``vmap_rules`` fast path, :func:`jaxmpc._internals.call_rule`): the closed loop under
    ``vmap`` reaches the solvers' phases with batched values, and each phase is traced once,
    batched, not first for one member.
    """
    plain = jax.custom_batching.custom_vmap(fun)
    plain.def_vmap(rule)

    @wraps(fun)
    def call(*args):
        trace = vmap_trace(jax.tree_util.tree_leaves(args))
        if trace is None:
            return plain(*args)
        return _internals.guarded("vmap_rules", lambda: call_rule(trace, rule, args), lambda: plain(*args))

    return call


def _one_pass(done, phase, given, *operands):
    """``phase(*operands)`` if not ``done``, else ``given``, as a loop of at most one pass.

    The operands ride in the loop state through an optimization barrier with the flag:
    otherwise XLA hoists a loop-invariant phase out of the loop and always runs it.
    """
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
    whole. Under nested ``vmap`` B counts the members of all levels
    (:func:`_over_members`). A member's result does not depend on which others are
    pending. ``phase`` must not close over traced values (``custom_vmap`` cannot lift
    them): pass them in ``operands``.
    """
    def run(done, given, *operands):
        return _one_pass(done, phase, given, *operands)

    def compact(members, operands_at, in_axes):
        done, given = members
        count = done.shape[0]
        size = max(1, -(-count // COMPACT_PARTS))

        def body(carry):
            pending, out = carry
            index = jnp.nonzero(pending, size=size, fill_value=count)[0]
            new = jax.vmap(phase, in_axes=in_axes)(*operands_at(index))
            out = jax.tree_util.tree_map(lambda o, v: _linalg.put_rows(o, index, v), out, new)
            return _linalg.put_rows(pending, index, False), out

        return lax.while_loop(lambda c: jnp.any(c[0]), body, (~done, given))[1]

    def run_batch(axis_size, in_batched, done, given, *operands):
        done, given = broadcast((done, given), tuple(in_batched[:2]), axis_size)
        operand_batched = tuple(in_batched[2:])
        if not any(jax.tree_util.tree_leaves(operand_batched)):
            operands = broadcast(operands, operand_batched, axis_size)
            operand_batched = jax.tree_util.tree_map(lambda _: True, operand_batched)
        out = _over_members(compact, (done, given), operands, operand_batched)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return custom_vmap(run, run_batch)(done, given, *operands)


def batched_like(tree, *inputs):
    """``tree`` as it is, but batched under ``vmap`` wherever one of ``inputs`` is.

    Each leaf goes through a select with equal branches on a predicate of the inputs. A scan
    whose carry starts so is batched in one pass; otherwise ``vmap`` batches its body a
    second time on finding that the carry varies, re-tracing every batching rule in it.
    """
    mark = sum(jnp.sum(a) for a in jax.tree_util.tree_leaves(inputs)) == 0
    return jax.tree_util.tree_map(lambda a: jnp.where(mark, a, a), tree)


def steps_then_while(running, body, state, steps, taken):
    """Run ``body`` a fixed number of steps, then while any member is running.

    ``state ← body(state)`` for at least ``steps`` steps (``taken(state)`` counts them)
    and then while ``running(state)``. A member takes the fixed steps whether or not it
    is still running, so ``body`` must keep a stopped member's results as they are (by
    flags it carries).

    On one problem this is one ``while_loop``. Under ``vmap`` the ``steps`` are a loop of
    fixed length for the whole batch (a ``while_loop`` under ``vmap`` would select every
    carried array at every step), then the members still running go on alone
    (:func:`unless`): the same steps, so a member's result equals its solo run.
    ``running``, ``body`` and ``taken`` must not close over traced values.
    """
    def run(state):
        return lax.while_loop(lambda s: (taken(s) < steps) | running(s), body, state)

    def run_batch(axis_size, in_batched, state):
        state = broadcast(state, in_batched[0], axis_size)
        state = jax.vmap(lambda s: lax.fori_loop(0, steps, lambda _, c: body(c), s))(state)
        out = jax.vmap(lambda s: unless(~running(s), partial(lax.while_loop, running, body), s, s))(state)
        return out, jax.tree_util.tree_map(lambda _: True, out)

    return custom_vmap(run, run_batch)(state)


def iterate(running, step, state, *operands, priority=None):
    """``state ← step(state, *operands)`` while ``running(state)``.

    On one problem this is a ``while_loop``. Under ``vmap`` it is a work queue: the
    members running at the start are queued, and lanes step them; a lane whose member
    stops writes it back and takes the next from the queue. On CPU there are
    ``ceil(B / QUEUE_PARTS)`` lanes (at least ``MIN_LANES``, at most B); elsewhere, where
    a step over the whole batch costs about what one over a few members does, there are
    B, and the queue is a loop over the batch. ``step`` is traced once, for the lanes: a
    whole-batch loop ahead of the queue would put a second copy of it in the program,
    which compiles slower and runs no faster. Under nested ``vmap`` the queue holds the
    members of all levels (:func:`_over_members`). On CPU the batch then pays for the
    steps its members take (plus one member's tail), where a loop over the whole batch,
    or over fixed parts of it (:func:`unless`), pays for its slowest member's steps times
    the batch. ``priority`` (a number per member, larger for members expected to take
    more steps) orders a queue of at least ``QUEUE_PARTS`` × ``MIN_LANES`` members
    (:func:`_queue_order`); a smaller queue with no member running is skipped, its set-up
    too. ``step`` may see a finished member's state in an idle lane (its result is
    dropped) and must not close over traced values: pass them in ``operands``.
    """
    tree_map = jax.tree_util.tree_map

    def run(state, priority, *operands):
        return lax.while_loop(running, lambda s: step(s, *operands), state)

    def queue(members, operands_at, in_axes):
        state, priority = members
        count = jax.tree_util.tree_leaves(state)[0].shape[0]
        lanes = max(-(-count // QUEUE_PARTS), min(count, MIN_LANES)) if jax.default_backend() == "cpu" else count
        pending = jax.vmap(running)(state)
        waiting = jnp.sum(pending)

        # A queue of fewer than QUEUE_PARTS × MIN_LANES members is small: each of its
        # MIN_LANES lanes serves fewer than QUEUE_PARTS members, ordering them costs more
        # than it saves, and often none is running (a closed loop's part, at a sample
        # where no bound binds). A large one nearly always runs, and there a conditional
        # around it costs more than it saves (RESULTS.md).
        small = count < QUEUE_PARTS * MIN_LANES

        def serve(state):
            order = _queue_order(pending, None if small else priority)
            # Lanes are filled from the output, not from ``state``: a member's row there is its
            # start until it is written back, after its last step, and with ``state`` dead once
            # the loop begins XLA updates the output in place instead of copying every leaf.
            take = lambda out, index: tree_map(lambda v: _linalg.rows(v, index), out)  # noqa: E731

            def body(carry):
                out, index, lane_state, served = carry
                lane_state = jax.vmap(step, in_axes=(0,) + in_axes)(lane_state, *operands_at(index))
                stopped = (index < count) & ~jax.vmap(running)(lane_state)
                written = jnp.where(stopped, index, count)  # the rows of the members that stopped (others dropped)
                out = tree_map(lambda o, v: _linalg.put_rows(o, written, v), out, lane_state)
                place = served + jnp.cumsum(stopped) - 1
                refill = jnp.where(place < waiting, order[jnp.minimum(place, count - 1)], count)
                index = jnp.where(stopped, refill, index)
                lane_state = tree_map(lambda new, v: jnp.where(stopped.reshape((-1,) + (1,) * (v.ndim - 1)), new, v),
                                      take(out, index), lane_state)
                return out, index, lane_state, served + jnp.sum(stopped)

            index = order[:lanes]
            return lax.while_loop(lambda c: jnp.any(c[1] < count), body,
                                  (state, index, take(state, index), jnp.minimum(waiting, lanes)))[0]

        # A small queue with no member running skips its set-up as well as its loop.
        return lax.cond(waiting > 0, serve, lambda state: state, state) if small else serve(state)

    def run_batch(axis_size, in_batched, state, priority, *operands):
        state, priority = broadcast((state, priority), tuple(in_batched[:2]), axis_size)
        out = _over_members(queue, (state, priority), operands, tuple(in_batched[2:]))
        return out, tree_map(lambda _: True, out)

    return custom_vmap(run, run_batch)(state, priority, *operands)


def _queue_order(pending, priority):
    """Return the pending members' indices in queue order, then the batch size (none).

    In index order; with a ``priority``, the pending members whose priority is above
    the pending members' mean come first. Each lane takes the next member as its own
    stops, so the queue ends with the last member taken plus its steps: taking the
    longest members first (the longest-processing-time rule of scheduling) keeps them
    off that tail. Two groups by a rough estimate of the steps (the rows violated at the
    start, for the dual active-set method) capture most of what sorting by it would, and
    a sort costs more than it saves (benchmarks/RESULTS.md). Each member's place is its
    rank in its group (a cumulative sum), scattered.
    """
    count = pending.shape[0]
    if priority is None:
        return jnp.nonzero(pending, size=count, fill_value=count)[0]
    weight = priority.astype(jnp.float32)
    ahead = pending & (weight > jnp.sum(jnp.where(pending, weight, 0.0)) / jnp.maximum(jnp.sum(pending), 1))
    rank = jnp.cumsum(jnp.stack([ahead, pending & ~ahead], axis=1).astype(jnp.int32), axis=0)
    place = jnp.where(ahead, rank[:, 0], jnp.where(pending, rank[-1, 0] + rank[:, 1], count + 1)) - 1
    return _linalg.put_rows(jnp.full(count, count, jnp.int32), place, jnp.arange(count, dtype=jnp.int32))


def _over_members(kernel, members, operands, batched):
    """``kernel(members, operands_at, in_axes)`` on a flat batch.

    ``members`` is a pytree of arrays whose leading axis is the batch, ``operands`` the
    operands with ``batched`` flags, ``operands_at(index)`` the operands of the members
    ``index`` (batched leaves gathered, axis 0 of ``in_axes``; the others whole).

    Its ``vmap`` rule merges the level above into the flat batch: P set-ups of N
    members each become P·N members, a leaf batched over the set-ups gathered by the
    member's set-up. So under nested ``vmap`` the kernel's loop runs once over all
    members, not once per set-up in lockstep with the others' (which, with a few hard
    members in one set-up, made every set-up wait for them).
    """
    leaves, tree = jax.tree_util.tree_flatten(operands)
    gathered = tuple(jax.tree_util.tree_leaves(batched))
    count = jax.tree_util.tree_leaves(members)[0].shape[0]
    rows = tuple(jnp.arange(count) for g in gathered if g)
    return _flat_batch(kernel, tree, gathered, members, leaves, rows)


def _flat_batch(kernel, tree, gathered, members, leaves, rows):
    """:func:`_over_members` with the gathered leaves' rows given.

    Member i takes row ``rows[j][i]`` of the j-th gathered leaf.
    """
    tree_map = jax.tree_util.tree_map

    def flat(members, leaves, rows):
        def operands_at(index):
            member = jnp.minimum(index, jax.tree_util.tree_leaves(members)[0].shape[0] - 1)
            row = iter(rows)
            return tree.unflatten([_linalg.rows(v, _linalg.rows(next(row), member)) if g else v
                                   for v, g in zip(leaves, gathered)])

        return kernel(members, operands_at, tuple(tree.unflatten([0 if g else None for g in gathered])))

    def run_batch(outer, in_batched, members, leaves, rows):
        members = broadcast(members, in_batched[0], outer)
        count = jax.tree_util.tree_leaves(members)[0].shape[1]
        merge = lambda v: v.reshape((-1,) + v.shape[2:])  # noqa: E731
        row = iter(rows)
        flat_leaves, flat_rows = [], []
        for v, batched, g in zip(leaves, in_batched[1], gathered):
            inner = jnp.broadcast_to(next(row), (outer, count)) if g else None
            if batched:  # member (p, i) takes row p·R + rows[i] of the merged leaf (R rows a set-up)
                setup = jnp.arange(outer)[:, None]
                inner = setup * v.shape[1] + inner if g else jnp.broadcast_to(setup, (outer, count))
                v = merge(v) if g else v
            flat_leaves.append(v)
            if inner is not None:
                flat_rows.append(inner.reshape(-1))
        flat_gathered = tuple(g or b for g, b in zip(gathered, in_batched[1]))
        out = _flat_batch(kernel, tree, flat_gathered, tree_map(merge, members), flat_leaves, tuple(flat_rows))
        out = tree_map(lambda v: v.reshape((outer, count) + v.shape[1:]), out)
        return out, tree_map(lambda _: True, out)

    return custom_vmap(flat, run_batch)(members, leaves, rows)


def in_parts(phase, *operands, above: int | None = None):
    """Run ``phase`` on a large CPU batch a part at a time.

    ``phase(*operands)``; under ``vmap`` on CPU, a batch whose batched operands
    take more than ``above`` bytes (default ``PARTS_ABOVE``) runs ``PART_BYTES`` of
    them at a time (``lax.map`` over equal parts, the last padded with copies of the
    last member).

    A vmapped phase runs each operation over the whole batch before the next, so a
    batch larger than the caches streams from memory at every step; a part at a time
    stays in cache. Elsewhere than on CPU the batch runs whole. ``phase`` must not close
    over traced values.
    """
    def run(*operands):
        return phase(*operands)

    def run_batch(axis_size, in_batched, *operands):
        tree_map = jax.tree_util.tree_map
        leaves, tree = jax.tree_util.tree_flatten(operands)
        flags = jax.tree_util.tree_leaves(in_batched)
        in_axes = tree.unflatten([0 if b else None for b in flags])
        if not any(flags):  # the forward-mode rule can call for no batched operand
            out = phase(*operands)
            return out, tree_map(lambda _: False, out)
        whole = sum(v.size * v.dtype.itemsize for v, b in zip(leaves, flags) if b)
        if jax.default_backend() != "cpu" or whole <= (PARTS_ABOVE if above is None else above):
            out = jax.vmap(phase, in_axes=in_axes)(*operands)
            return out, tree_map(lambda _: True, out)
        parts = -(-whole // PART_BYTES)
        size = -(-axis_size // parts)
        pad = parts * size - axis_size

        def split(v):
            v = jnp.concatenate([v, jnp.broadcast_to(v[-1:], (pad,) + v.shape[1:])]) if pad else v
            return v.reshape((parts, size) + v.shape[1:])

        def part(batched):
            it = iter(batched)
            ops = tree.unflatten([next(it) if b else v for v, b in zip(leaves, flags)])
            return jax.vmap(phase, in_axes=in_axes)(*ops)

        out = lax.map(part, [split(v) for v, b in zip(leaves, flags) if b])
        out = tree_map(lambda v: v.reshape((parts * size,) + v.shape[2:])[:axis_size], out)
        return out, tree_map(lambda _: True, out)

    return custom_vmap(run, run_batch)(*operands)


def per_setup(phase, setup, *operands):
    """Run ``phase`` with a set-up shared by many calls and operands that vary.

    ``phase(setup, *operands)``, where ``setup`` is data shared by many calls (a QP's
    factored matrices) and the operands vary.

    Under ``vmap`` over the operands alone, ``setup`` is shared by the batch. Under a
    further ``vmap`` over set-ups (many plants, each with its batch of QPs) the set-ups
    run in sequence (``lax.map``), each one's members vmapped with its set-up shared,
    when each has at least ``SEQUENCE_FROM`` members: their products with the set-up's
    matrices are then matrix–matrix products, where a vmap over both axes makes them
    batches of mat-vecs. With fewer members, or with ``setup`` batched together with the
    operands (one set-up per member), it is a vmap over both. A member's result does
    not depend on the others. ``phase`` must not close over traced values.
    """
    def run(setup, *operands):
        return phase(setup, *operands)

    def run_batch(axis_size, in_batched, setup, *operands):
        tree_map = jax.tree_util.tree_map
        if any(jax.tree_util.tree_leaves(in_batched[0])):  # a set-up per member
            out = jax.vmap(phase, in_axes=axes(in_batched))(setup, *operands)
        else:
            out = _shared_setup(phase, setup, *broadcast(operands, tuple(in_batched[1:]), axis_size))
        return out, tree_map(lambda _: True, out)

    return custom_vmap(run, run_batch)(setup, *operands)


def _shared_setup(phase, setup, *operands):
    """``vmap`` of ``phase`` over the operands' leading axis with ``setup`` shared.

    Its own ``vmap`` rule is :func:`per_setup`'s outer level.
    """
    def members(setup, *operands):
        return jax.vmap(phase, in_axes=(None,) + (0,) * len(operands))(setup, *operands)

    def run_batch(axis_size, in_batched, setup, *operands):
        tree_map = jax.tree_util.tree_map
        operands = broadcast(operands, tuple(in_batched[1:]), axis_size)
        count = jax.tree_util.tree_leaves(operands)[0].shape[1]
        if not any(jax.tree_util.tree_leaves(in_batched[0])):  # one set-up for all: one batch
            flat = tree_map(lambda v: v.reshape((-1,) + v.shape[2:]), operands)
            out = jax.vmap(lambda *ops: per_setup(phase, setup, *ops))(*flat)
            out = tree_map(lambda v: v.reshape((axis_size, count) + v.shape[1:]), out)
        else:
            setup = broadcast(setup, in_batched[0], axis_size)
            if count >= SEQUENCE_FROM:
                out = lax.map(lambda a: members(*a), (setup, *operands))
            else:
                out = jax.vmap(members)(setup, *operands)
        return out, tree_map(lambda _: True, out)

    return custom_vmap(members, run_batch)(setup, *operands)
