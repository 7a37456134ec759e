"""The benchmarks' operation counter (benchmarks/_flops.py) against counts by hand."""

import os
import sys

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

sys.path.insert(0, os.path.join(os.path.dirname(__file__), os.pardir, "benchmarks"))
from _flops import count_flops  # noqa: E402


def test_products_elementwise_and_reductions_count_by_hand():
    """A (m×n) x: 2mn; + b: m; the sum of the squares: m squares and m summed."""
    m, n = 5, 3
    fn = lambda A, x, b: jnp.sum(jnp.square(A @ x + b))  # noqa: E731
    problem = (np.ones((m, n)), np.ones(n), np.ones(m))
    assert count_flops(fn, [problem]) == [2 * m * n + m + 2 * m]


def test_loops_count_their_trips_and_branches_only_where_taken():
    """A while loop of x ← 2x until its first entry exceeds a bound counts n
    multiplications a trip, for the trips each problem takes (a comparison and the
    counter's integer add are not counted); a scan counts its length; a cond counts
    the branch taken."""
    n = 4

    def fn(x, bound):
        x = lax.while_loop(lambda v: v[0] <= bound, lambda v: 2.0 * v, x)
        x, _ = lax.scan(lambda c, _: (c + 1.0, None), x, None, length=3)
        return lax.cond(x[0] > 100.0, lambda v: v * v * v, lambda v: -v, x)

    problems = [(np.ones(n), np.float64(b)) for b in (0.5, 10.0, 1000.0)]
    trips = [0, 4, 10]  # doublings until 2^k > bound
    firsts = [2.0 ** k + 3.0 for k in trips]
    expected = [n * k + 3 * n + (2 * n if first > 100.0 else n) for k, first in zip(trips, firsts)]
    assert count_flops(jax.jit(fn), problems) == expected
