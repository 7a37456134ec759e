"""The batching rules of ``jaxmpc._batching`` against plain Python loops: a Collatz
iteration, whose step counts vary from 0 to over 100 across a batch."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

from jaxmpc import _batching
from jaxmpc._batching import in_parts, iterate, per_setup, unless

STARTS = np.arange(1, 98, dtype=np.int32)  # 97 members: not a multiple of the lane count
LIMITS = np.where(STARTS % 5 == 0, 20, 200).astype(np.int32)  # some members stop at the limit


def collatz(x, limit, a=3):
    """(steps taken, value reached) in Python."""
    k = 0
    while x != 1 and k < limit:
        x, k = x // 2 if x % 2 == 0 else a * x + 1, k + 1
    return k, x


EXPECTED = np.array([collatz(int(x), int(limit)) for x, limit in zip(STARTS, LIMITS)])


def running(state):
    k, x, limit = state
    return (x != 1) & (k < limit)


def step(state, a):
    k, x, limit = state
    return k + 1, jnp.where(x % 2 == 0, x // 2, a * x + 1), limit


def _multiplier_phase(a, x, limit):
    return lax.while_loop(running, lambda s: step(s, a), (jnp.int32(0), x, limit))


@pytest.mark.parametrize("shared", [True, False], ids=["shared-operand", "batched-operand"])
def test_iterate_under_vmap_equals_one_at_a_time_loops(shared):
    a = np.int32(3) if shared else np.full(STARTS.shape, 3, np.int32)
    solve = jax.jit(jax.vmap(lambda x, limit, a: iterate(running, step, (jnp.int32(0), x, limit), a),
                             in_axes=(0, 0, None if shared else 0)))
    k, x, _ = solve(STARTS, LIMITS, a)
    np.testing.assert_array_equal(np.stack([k, x], axis=1), EXPECTED)


@pytest.mark.parametrize("nested_levels", [False, True], ids=["flat", "nested"])
def test_iterate_with_a_priority_equals_one_at_a_time_loops(nested_levels):
    """A priority (here the start value, a rough guess of the steps) changes the order in
    which the lanes take the members of a queue long enough to order (300 members), not
    what each member reaches."""
    starts = np.arange(1, 301, dtype=np.int32)
    limits = np.where(starts % 7 == 0, 30, 200).astype(np.int32)
    assert starts.size >= _batching.QUEUE_PARTS * _batching.MIN_LANES
    expected = np.array([collatz(int(x), int(limit)) for x, limit in zip(starts, limits)])
    solve = jax.vmap(lambda x, limit: iterate(running, step, (jnp.int32(0), x, limit), np.int32(3), priority=x))
    if nested_levels:  # one queue for the 3 × 100 members
        k, value, _ = jax.jit(jax.vmap(solve))(starts.reshape(3, 100), limits.reshape(3, 100))
    else:
        k, value, _ = jax.jit(solve)(starts, limits)
    np.testing.assert_array_equal(np.stack([k, value], axis=-1).reshape(-1, 2), expected)


def test_a_small_queue_with_no_member_running_is_skipped():
    """A queue below QUEUE_PARTS × MIN_LANES members sits in a conditional on any member
    running; a large one does not. With every member stopped at the start (x = 1), the
    state comes back as it went in; with some running, as the Python loops give."""
    solve = jax.jit(jax.vmap(lambda x, limit: iterate(running, step, (jnp.int32(0), x, limit), np.int32(3))))
    small, large = STARTS.size, _batching.QUEUE_PARTS * _batching.MIN_LANES
    assert small < large
    assert "cond" in _primitives(jax.make_jaxpr(solve)(STARTS, LIMITS).jaxpr)
    ones, limits = np.ones(large, np.int32), np.full(large, 200, np.int32)
    assert "cond" not in _primitives(jax.make_jaxpr(solve)(ones, limits).jaxpr)
    for size in (small, large):
        k, value, _ = solve(ones[:size], limits[:size])
        np.testing.assert_array_equal(k, 0)
        np.testing.assert_array_equal(value, 1)
    k, value, _ = solve(STARTS, LIMITS)
    np.testing.assert_array_equal(np.stack([k, value], axis=1), EXPECTED)


def test_queue_order_takes_the_members_above_the_mean_priority_first():
    """The queue's order against NumPy: the pending members whose priority is above the
    pending members' mean, then the other pending members, each in index order, then the
    batch size; without a priority, the pending members in index order."""
    rng = np.random.default_rng(5)
    for count in (1, 7, 50, 301):
        for _ in range(4):
            pending = rng.random(count) < rng.uniform(0.0, 1.0)
            priority = rng.integers(0, 12, count).astype(np.int32)
            ahead = pending & (priority > (priority[pending].mean() if pending.any() else 0.0))
            expected = np.concatenate([np.flatnonzero(ahead), np.flatnonzero(pending & ~ahead)])
            order = jax.jit(_batching._queue_order)(pending, priority)
            np.testing.assert_array_equal(order, np.pad(expected, (0, count - expected.size), constant_values=count))
            plain = jax.jit(lambda p: _batching._queue_order(p, None))(pending)
            np.testing.assert_array_equal(plain, np.pad(np.flatnonzero(pending), (0, count - pending.sum()),
                                                        constant_values=count))


def test_iterate_on_one_problem_is_its_while_loop():
    k, x, _ = jax.jit(lambda x: iterate(running, step, (jnp.int32(0), x, jnp.int32(200)), 3))(np.int32(27))
    assert (int(k), int(x)) == collatz(27, 200) == (111, 1)


def test_unless_runs_the_phase_only_where_not_done():
    done = STARTS % 3 == 0
    given = (np.zeros_like(STARTS), STARTS, LIMITS)

    def phase(x, limit):
        return lax.while_loop(running, lambda s: step(s, 3), (jnp.int32(0), x, limit))

    k, x, _ = jax.jit(jax.vmap(lambda d, g, x, limit: unless(d, phase, g, x, limit)))(done, given, STARTS, LIMITS)
    expected = np.where(done[:, None], np.stack([np.zeros_like(STARTS), STARTS], axis=1), EXPECTED)
    np.testing.assert_array_equal(np.stack([k, x], axis=1), expected)


# Three nested vmaps: 3 copies of 2 set-ups (the multiplier a) of 7 members each. A
# member's start is the same in every set-up, its limit varies with set-up and member.
NESTED_A = np.array([3, 1], np.int32)
NESTED_X = STARTS[20:27]
NESTED_LIMIT = np.stack([LIMITS[20:27], LIMITS[40:47]])


def nested(one):
    """``one(varying, a, limit, x)`` over copies × set-ups × members; only ``varying``
    (3, 2, 7) varies over the copies."""
    members = jax.vmap(one, in_axes=(0, None, 0, 0))
    setups = jax.vmap(members, in_axes=(0, 0, 0, None))
    return jax.jit(jax.vmap(setups, in_axes=(0, None, None, None)))


def nested_expected(start, skipped):
    return np.array([[[(-1, start[c, s, i]) if skipped[c, s, i]
                       else collatz(int(start[c, s, i]), int(NESTED_LIMIT[s, i]), int(NESTED_A[s]))
                       for i in range(7)] for s in range(2)] for c in range(3)])


def _nested(jaxpr):
    """``jaxpr`` and every jaxpr it holds (loop bodies, a conditional's branches)."""
    yield jaxpr
    for eqn in jaxpr.eqns:
        for param in eqn.params.values():
            for inner in param if isinstance(param, tuple) else (param,):
                inner = getattr(inner, "jaxpr", None)
                if inner is not None:
                    yield from _nested(getattr(inner, "jaxpr", inner))


def loop_shapes(jaxpr):
    """The shapes of the values carried by every while loop in ``jaxpr``."""
    return {v.aval.shape for j in _nested(jaxpr) for eqn in j.eqns if eqn.primitive.name == "while"
            for v in eqn.outvars}


def _primitives(jaxpr):
    """The names of the primitives in ``jaxpr`` and in every jaxpr it holds."""
    return {eqn.primitive.name for j in _nested(jaxpr) for eqn in j.eqns}


def test_unless_under_nested_vmap_equals_one_at_a_time_loops():
    copy, setup, member = np.ogrid[:3, :2, :7]
    done = (copy + setup + NESTED_X[member]) % 3 == 0
    run = nested(lambda d, a, limit, x: unless(d, _multiplier_phase, (jnp.int32(-1), x, limit), a, x, limit))
    k, value, _ = run(done, NESTED_A, NESTED_LIMIT, NESTED_X)
    expected = nested_expected(np.broadcast_to(NESTED_X, done.shape), done)
    # One compaction over the 42 members, in parts of ceil(42 / 8).
    assert {(42,), (6,)} <= loop_shapes(jax.make_jaxpr(run)(done, NESTED_A, NESTED_LIMIT, NESTED_X).jaxpr)
    np.testing.assert_array_equal(np.stack([k, value], axis=-1), expected)


def test_iterate_under_nested_vmap_equals_one_at_a_time_loops():
    offset = np.broadcast_to(4 * np.arange(3)[:, None, None], (3, 2, 7)).astype(np.int32)
    run = nested(lambda o, a, limit, x: iterate(running, step, (jnp.int32(0), x + o, limit), a))
    k, value, _ = run(offset, NESTED_A, NESTED_LIMIT, NESTED_X)
    expected = nested_expected(offset + NESTED_X, np.zeros(offset.shape, bool))
    # One queue for the 42 members, with max(ceil(42 / 32), MIN_LANES) lanes.
    assert (_batching.MIN_LANES,) in loop_shapes(jax.make_jaxpr(run)(offset, NESTED_A, NESTED_LIMIT, NESTED_X).jaxpr)
    np.testing.assert_array_equal(np.stack([k, value], axis=-1), expected)


def test_iterate_elsewhere_than_on_cpu_steps_the_whole_batch(monkeypatch):
    """Off CPU (a GPU, where a step over the whole batch costs about what one over a few
    members does) the queue has a lane per member: one loop over the 42 members, and the
    same results as the Python loops (run on CPU; the backend is only reported as "gpu"
    while the program is traced)."""
    offset = np.broadcast_to(4 * np.arange(3)[:, None, None], (3, 2, 7)).astype(np.int32)
    run = nested(lambda o, a, limit, x: iterate(running, step, (jnp.int32(0), x + o, limit), a))
    with monkeypatch.context() as patch:
        patch.setattr(jax, "default_backend", lambda: "gpu")
        jaxpr = jax.make_jaxpr(run)(offset, NESTED_A, NESTED_LIMIT, NESTED_X)
    assert (42,) in loop_shapes(jaxpr.jaxpr) and (_batching.MIN_LANES,) not in loop_shapes(jaxpr.jaxpr)
    k, value, _ = jax.core.eval_jaxpr(jaxpr.jaxpr, jaxpr.consts, offset, NESTED_A, NESTED_LIMIT, NESTED_X)
    expected = nested_expected(offset + NESTED_X, np.zeros(offset.shape, bool))
    np.testing.assert_array_equal(np.stack([k, value], axis=-1), expected)


@pytest.mark.parametrize("shared", [True, False], ids=["shared-operand", "batched-operand"])
def test_in_parts_under_vmap_equals_one_at_a_time_loops(monkeypatch, shared):
    # 97 members of 8 batched bytes (12 with a batched a) in parts of at most 100 bytes:
    # 8 (or 12) parts, the last padded.
    monkeypatch.setattr(_batching, "PARTS_ABOVE", 0)
    monkeypatch.setattr(_batching, "PART_BYTES", 100)
    a = np.int32(3) if shared else np.full(STARTS.shape, 3, np.int32)

    def phase(x, limit, a):
        return lax.while_loop(running, lambda s: step(s, a), (jnp.int32(0), x, limit))

    batched = jax.vmap(lambda x, limit, a: in_parts(phase, x, limit, a), in_axes=(0, 0, None if shared else 0))
    assert "scan" in str(jax.make_jaxpr(batched)(STARTS, LIMITS, a))  # it did run in parts
    k, x, _ = jax.jit(batched)(STARTS, LIMITS, a)
    np.testing.assert_array_equal(np.stack([k, x], axis=1), EXPECTED)
    k, x, _ = jax.jit(lambda x: in_parts(phase, x, jnp.int32(200), 3))(np.int32(27))
    assert (int(k), int(x)) == collatz(27, 200)


def test_in_parts_under_vmap_of_forward_mode():
    # vmap of a JVP whose tangent is not batched: the forward-mode rule asks in_parts
    # for the members' common part with no batched operand.
    xs = np.linspace(-1.0, 1.0, 5)
    f = lambda x: in_parts(lambda v: jnp.sin(v) * v, x)  # noqa: E731
    primal, tangent = jax.vmap(lambda x: jax.jvp(f, (x,), (np.ones((), xs.dtype),)))(xs)
    np.testing.assert_allclose(primal, np.sin(xs) * xs, rtol=1e-6)
    np.testing.assert_allclose(tangent, np.cos(xs) * xs + np.sin(xs), rtol=1e-6)


@pytest.mark.parametrize("members", [16, 8], ids=["in-sequence", "vmapped"])
def test_per_setup_over_setups_and_members_equals_one_at_a_time_loops(monkeypatch, members):
    # Two set-ups (the multiplier a = 3 and a = 1) with `members` members each; with at
    # least SEQUENCE_FROM members a set-up the set-ups run in sequence (a scan).
    monkeypatch.setattr(_batching, "SEQUENCE_FROM", 12)
    a = np.array([3, 1], np.int32)
    x, limit = STARTS[:members], LIMITS[:members]
    expected = np.array([[collatz(int(s), int(k), int(ai)) for s, k in zip(x, limit)] for ai in a])
    inner = lambda a, x, limit: jax.vmap(lambda x, k: per_setup(_multiplier_phase, a, x, k))(x, limit)  # noqa: E731
    nested = jax.vmap(inner, in_axes=(0, None, None))
    assert ("scan" in str(jax.make_jaxpr(nested)(a, x, limit))) == (members >= 12)
    k, value, _ = jax.jit(nested)(a, x, limit)
    np.testing.assert_array_equal(np.stack([k, value], axis=-1), expected)
    # One set-up for both levels (a batch of batches), and a set-up per member.
    k, value, _ = jax.jit(jax.vmap(lambda x, k: inner(a[0], x, k)))(np.stack([x, x]), np.stack([limit, limit]))
    np.testing.assert_array_equal(np.stack([k, value], axis=-1), np.stack([expected[0], expected[0]]))
    k, value, _ = jax.jit(jax.vmap(lambda a, x, k: per_setup(_multiplier_phase, a, x, k)))(
        np.repeat(a, members), np.tile(x, 2), np.tile(limit, 2))
    np.testing.assert_array_equal(np.stack([k, value], axis=-1), expected.reshape(-1, 2))


@pytest.mark.fast_path("vmap_rules")
def test_a_rule_under_vmap_runs_at_once_so_the_step_is_traced_batched_only():
    """``_batching.custom_vmap`` called with arguments that the ``vmap`` being traced
    batches runs its rule straight away: ``iterate``'s step is traced by the rule alone,
    once, for the queue's lanes (the program holds one copy of it), not first for one
    member as JAX's ``custom_vmap`` does, which it still is behind a nested ``jit`` (traced
    for one member, then batched). Outside ``vmap`` the step is traced once, in its
    ``while_loop``. Each against the Python loops."""
    traced = []

    def counted(state, a):
        traced.append(1)
        return step(state, a)

    def solve(x, limit):
        return iterate(running, counted, (jnp.int32(0), x, limit), np.int32(3))

    k, x, _ = jax.jit(jax.vmap(solve))(STARTS, LIMITS)
    np.testing.assert_array_equal(np.stack([k, x], axis=1), EXPECTED)
    assert len(traced) == 1
    traced.clear()
    k, x, _ = jax.jit(jax.vmap(jax.jit(solve)))(STARTS, LIMITS)
    np.testing.assert_array_equal(np.stack([k, x], axis=1), EXPECTED)
    assert len(traced) == 2
    traced.clear()
    k, x, _ = jax.jit(lambda x, limit: solve(x, limit))(np.int32(27), np.int32(200))  # not the jit above's cache
    assert (int(k), int(x)) == collatz(27, 200) and len(traced) == 1


def test_row_gather_and_scatter_equal_numpy_indexing_under_vmap():
    """``_linalg.rows`` and ``put_rows`` (the dual active-set method's and the queue's
    gathers and scatters) against NumPy's indexing, one member at a time: rows of any
    index shape, a scalar index, a set whose rows past the end are dropped, and an add
    that sums repeated rows."""
    from jaxmpc._linalg import put_rows, rows

    rng = np.random.default_rng(0)
    a = rng.normal(size=(5, 6, 3))
    index = rng.integers(0, 6, size=(5, 4))
    values = rng.normal(size=(5, 4, 3))
    np.testing.assert_array_equal(jax.vmap(rows)(a, index), [m[i] for m, i in zip(a, index)])
    np.testing.assert_array_equal(jax.vmap(rows)(a, index[:, 0]), [m[i] for m, i in zip(a, index[:, 0])])
    dropped = np.where(np.arange(4) % 2 == 0, 6, index)  # every other row past the end
    expected_set = a.copy()
    for m, i, v in zip(expected_set, dropped, values):
        for row, value in zip(i, v):
            if row < 6:
                m[row] = value
    np.testing.assert_array_equal(jax.vmap(put_rows)(a, dropped, values), expected_set)
    expected_add = a.copy()
    for m, i, v in zip(expected_add, index, values):
        np.add.at(m, i, v)
    np.testing.assert_allclose(jax.vmap(lambda a, i, v: put_rows(a, i, v, add=True))(a, index, values), expected_add,
                               rtol=1e-12)
    np.testing.assert_array_equal(put_rows(np.zeros(4, bool), np.array([1, 4, 1]), True), [False, True, False, False])


def test_first_true_equals_numpy_flatnonzero_under_vmap():
    """``_linalg.first_true`` (the warm start's working-set slots) against NumPy's
    ``flatnonzero``, padded with 0, one mask at a time: masks across the 32-bit words'
    boundaries, none and all true, more slots than true entries and fewer (40 slots of 33
    rows take ``nonzero``, the others the bit counts)."""
    from jaxmpc._linalg import first_true

    rng = np.random.default_rng(3)
    for m in (31, 32, 33, 65, 130):
        masks = rng.random((24, m)) < rng.uniform(0.0, 1.0, (24, 1))
        masks[0], masks[1] = False, True
        got = jax.jit(jax.vmap(lambda mask: (first_true(mask, 3), first_true(mask, 40))))(masks)
        for size, slots in zip((3, 40), got):
            expected = [np.pad(np.flatnonzero(mask)[:size], (0, max(0, size - mask.sum()))) for mask in masks]
            assert slots.dtype == np.int32
            np.testing.assert_array_equal(slots, expected, err_msg=f"m={m}, size={size}")
