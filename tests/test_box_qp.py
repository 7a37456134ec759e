"""Box-constrained QPs (``solve_box_qp``): the active-set fast path and its fallback
against Clarabel, warm starts, batch isolation, float32 and gradients against finite
differences."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import qp
from jaxmpc.qp import box as qp_box

from conftest import TOL, central_fd
from test_qp import clarabel


def random_box_qp(rng, n, *, ill_conditioned=False, singular=False):
    Qm, _ = np.linalg.qr(rng.normal(size=(n, n)))
    spectrum = np.logspace(-3, 3, n) if ill_conditioned else rng.uniform(0.1, 2.0, n)
    if singular:
        spectrum[0] = 0.0
    H = (Qm * spectrum) @ Qm.T
    H = 0.5 * (H + H.T)
    f = 3.0 * rng.normal(size=n)
    lower, upper = -rng.uniform(0.1, 1.0, n), rng.uniform(0.1, 1.0, n)
    kind = rng.uniform(size=n)
    lower[kind < 0.15] = -np.inf
    upper[(kind >= 0.15) & (kind < 0.3)] = np.inf
    if not singular:  # a semi-definite H keeps every variable bounded
        lower[(kind >= 0.3) & (kind < 0.4)], upper[(kind >= 0.3) & (kind < 0.4)] = -np.inf, np.inf
        upper[kind >= 0.92] = lower[kind >= 0.92]  # fixed variables
    return H, f, lower, upper


batched_box = jax.jit(jax.vmap(lambda H, f, lo, up: qp.solve_box_qp(H, f, lo, up)))
active_set_only = jax.jit(jax.vmap(lambda H, f, lo, up: qp_box._box_active_set(
    H, f, lo, up, jnp.zeros_like(f), jnp.zeros_like(f), eps_abs=1e-7, eps_rel=1e-7)))


def _check_against_clarabel(sol, problems, tol_obj=1e-6, tol_bounds=1e-9):
    for i, (H, f, lower, upper) in enumerate(problems):
        x = np.asarray(sol.x[i], np.float64)
        ref = clarabel(H, f, np.eye(len(f)), lower, upper)
        value = 0.5 * x @ H @ x + f @ x
        assert abs(value - ref) <= tol_obj * max(1.0, abs(ref)), i
        assert np.all(x >= lower - tol_bounds) and np.all(x <= upper + tol_bounds), i


BATCH, N = 18, 6  # shapes shared by the tests, so they share compiled solvers


def _problems(rng, n, **kinds):
    problems = [random_box_qp(rng, n, **kinds) for _ in range(BATCH)]
    return problems, [np.stack(p) for p in zip(*problems)]


@pytest.mark.parametrize("n", [1, N, 12])
def test_random_box_qps_match_clarabel(n):
    rng = np.random.default_rng(40 + n)
    ill = np.arange(BATCH) % 3 == 2
    singular = np.arange(BATCH) % 6 == 5
    problems = [random_box_qp(rng, n, ill_conditioned=ill[i], singular=singular[i]) for i in range(BATCH)]
    stacked = [np.stack(p) for p in zip(*problems)]
    sol = batched_box(*stacked)
    assert np.all(np.asarray(sol.status) == jm.Status.SOLVED)
    _check_against_clarabel(sol, problems)
    # The active-set method alone solves the well-conditioned definite members (it may
    # cycle on ill-conditioned ones, which the fallback then solves).
    _, solved = active_set_only(*stacked)
    assert np.all(np.asarray(solved)[~ill & ~singular])


def test_warm_start_from_the_solution_takes_one_step_and_unbounded_goes_to_the_fallback():
    rng = np.random.default_rng(3)
    H, f, lower, upper = random_box_qp(rng, N)
    cold = qp.solve_box_qp(H, f, lower, upper)
    warm = qp.solve_box_qp(H, f, lower, upper, cold.x, cold.y)
    assert int(warm.iterations) == 1 and int(warm.status) == jm.Status.SOLVED
    np.testing.assert_allclose(warm.x, cold.x, rtol=1e-10, atol=1e-12)
    # A direction of zero curvature with no bound and a slope: unbounded below.
    H0 = np.diag([0.0] + [1.0] * (N - 1))
    f0 = np.eye(N)[0]
    sol = qp.solve_box_qp(H0, f0, np.r_[-np.inf, -np.ones(N - 1)], np.r_[np.inf, np.ones(N - 1)])
    assert int(sol.status) == jm.Status.DUAL_INFEASIBLE


def test_an_eager_solve_falls_back_only_where_the_active_set_method_fails():
    """An eager solve_box_qp runs the active-set method alone, and the whole path (the
    general solver behind it, compiled then) only where that leaves the QP unsolved:
    on well-conditioned, ill-conditioned and singular QPs it returns the status and x
    of the jitted whole path and Clarabel's optimum."""
    rng = np.random.default_rng(41)
    problems = [random_box_qp(rng, N, ill_conditioned=i % 3 == 2, singular=i % 6 == 5) for i in range(BATCH)]
    whole = batched_box(*[np.stack(p) for p in zip(*problems)])
    eager = [qp.solve_box_qp(*problem) for problem in problems]
    np.testing.assert_array_equal([int(sol.status) for sol in eager], np.asarray(whole.status))
    np.testing.assert_allclose(np.stack([sol.x for sol in eager]), whole.x, rtol=1e-6, atol=1e-7)  # solver tolerance
    _check_against_clarabel(jax.tree.map(lambda *v: np.stack(v), *eager), problems)
    _, solved = active_set_only(*[np.stack(p) for p in zip(*problems)])
    assert not np.all(solved)  # some went to the general solver


def test_batch_isolation_with_nan_and_crossed_members():
    """Inside jit nothing validates the data: NaN in f or a bound, and crossed bounds,
    get their status from the fallback without touching the other members."""
    problems, stacked = _problems(np.random.default_rng(4), N)
    stacked[1][3, 2] = np.nan
    stacked[2][4, 0] = np.nan
    stacked[2][6, 1], stacked[3][6, 1] = 1.0, -1.0  # lower > upper
    sol = batched_box(*stacked)
    status = np.asarray(sol.status)
    bad = {3: jm.Status.NON_FINITE, 4: jm.Status.NON_FINITE, 6: jm.Status.PRIMAL_INFEASIBLE}
    assert {i: status[i] for i in bad} == bad
    assert np.all(np.delete(status, list(bad)) == jm.Status.SOLVED)
    assert np.all(np.isfinite(sol.x))
    for i in (0, 5):
        np.testing.assert_allclose(sol.x[i], qp.solve_box_qp(*problems[i]).x, rtol=1e-12, atol=1e-14)


def test_float32():
    problems, stacked = _problems(np.random.default_rng(5), N)
    sol = batched_box(*(v.astype(np.float32) for v in stacked))
    assert sol.x.dtype == jnp.float32
    assert np.all(np.asarray(sol.status) <= jm.Status.SOLVED_INACCURATE)
    _check_against_clarabel(sol, problems, tol_obj=TOL[np.float32]["loose"], tol_bounds=1e-6)


def test_gradient_matches_finite_differences():
    rng = np.random.default_rng(6)
    H, f, lower, upper = random_box_qp(rng, N)
    lower, upper = np.maximum(lower, -0.8), np.minimum(upper, 0.8)  # no fixed or free variables
    lower = np.where(lower == upper, lower - 0.3, lower)
    w = rng.normal(size=N)

    def loss(H, f, lower, upper):
        return jnp.sum(w * qp.solve_box_qp(H, f, lower, upper).x)

    args = (H, f, lower, upper)
    grads = jax.grad(loss, argnums=(0, 1, 2, 3))(*args)
    for k, g in enumerate(grads):
        direction = rng.normal(size=args[k].shape)
        if k == 0:
            direction = 0.5 * (direction + direction.T)
        fd = central_fd(loss, args, k, direction)
        assert abs(float(jnp.sum(g * direction)) - fd) <= 1e-6 * max(1.0, abs(fd)), k
