"""DARE, LQR, finite-horizon LQ and Lyapunov solvers against scipy, python-control, a
NumPy recursion, finite differences and closed-form failure cases."""

import control
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg as sla

import jaxmpc as jm
from jaxmpc import _batching, riccati

from conftest import TOL, central_fd, random_dare_problem, rel_err

SHAPES = [(1, 1), (2, 1), (3, 2), (4, 2), (6, 3), (8, 2), (10, 3), (12, 4)]
KINDS = [dict(), dict(unstable=True), dict(rank_q=1), dict(cross=True),
         dict(unstable=True, cross=True)]


def _stack(problems, n, m):
    A, B, Q, R, S = (np.stack([p[i] if p[i] is not None else np.zeros((n, m)) for p in problems])
                     for i in range(5))
    return A, B, Q, R, S


batched_dare = jax.jit(jax.vmap(lambda A, B, Q, R, S: jm.solve_dare(A, B, Q, R, S)))


@pytest.mark.parametrize("n,m", SHAPES)
def test_dare_matches_scipy_on_random_problems(n, m):
    rng = np.random.default_rng(100 * n + m)
    problems = [random_dare_problem(rng, n, m, **KINDS[i % len(KINDS)]) for i in range(40)]
    sol = batched_dare(*_stack(problems, n, m))
    assert np.all(np.asarray(sol.status) == jm.Status.SOLVED)
    for i, (A, B, Q, R, S) in enumerate(problems):
        X_ref = sla.solve_discrete_are(A, B, Q, R, s=S)
        assert rel_err(sol.X[i], X_ref) <= TOL[np.float64]["design"], (i, n, m)
        K_ref = np.linalg.solve(R + B.T @ X_ref @ B, B.T @ X_ref @ A + (0 if S is None else S.T))
        assert rel_err(sol.K[i], K_ref) <= TOL[np.float64]["design"] * 10
        radius = np.max(np.abs(np.linalg.eigvals(A - B @ K_ref)))
        assert abs(float(sol.closed_loop_radius[i]) - radius) <= 1e-4 * radius, (i, n, m)


def test_dare_float32_well_conditioned():
    rng = np.random.default_rng(7)
    for n, m in [(2, 1), (4, 2), (6, 3)]:
        for _ in range(10):
            A, B, Q, R, _ = random_dare_problem(rng, n, m)
            sol = jm.solve_dare(*(M.astype(np.float32) for M in (A, B, Q, R)))
            assert sol.X.dtype == jnp.float32
            assert int(sol.status) in (jm.Status.SOLVED, jm.Status.SOLVED_INACCURATE)
            assert rel_err(sol.X, sla.solve_discrete_are(A, B, Q, R)) <= TOL[np.float32]["design"]


def test_dare_is_drop_in_for_scipy():
    rng = np.random.default_rng(1)
    A, B, Q, R, S = random_dare_problem(rng, 5, 2, cross=True)
    assert rel_err(jm.dare(A, B, Q, R, S), sla.solve_discrete_are(A, B, Q, R, s=S)) < 1e-9
    assert rel_err(jm.dare(A, B, Q, R), sla.solve_discrete_are(A, B, Q, R)) < 1e-9


def test_lqr_matches_python_control(dtype):
    rng = np.random.default_rng(2)
    for n, m in [(3, 1), (4, 2), (7, 3)]:
        A, B, Q, R, _ = random_dare_problem(rng, n, m, unstable=True)
        K_ref, S_ref, _ = control.dlqr(A, B, Q, R)
        G, S = jm.lqr(*(M.astype(dtype) for M in (A, B, Q, R)))
        assert rel_err(S, S_ref) <= TOL[dtype]["design"] * 10
        assert rel_err(G, K_ref) <= TOL[dtype]["design"] * 10
        assert np.max(np.abs(np.linalg.eigvals(A - B @ np.asarray(G, np.float64)))) < 1


def _numpy_lqr_finite(Phi, Gamma, Wx, Wu, WN, N):
    S = [None] * (N + 1)
    G = [None] * N
    S[N] = WN
    for k in range(N - 1, -1, -1):
        G[k] = np.linalg.solve(Wu + Gamma.T @ S[k + 1] @ Gamma, Gamma.T @ S[k + 1] @ Phi)
        Acl = Phi - Gamma @ G[k]
        S[k] = Acl.T @ S[k + 1] @ Acl + Wx + G[k].T @ Wu @ G[k]
    return np.stack(G), np.stack(S)


def test_lqr_finite_matches_numpy_recursion_and_tends_to_dare(dtype):
    rng = np.random.default_rng(3)
    A, B, Q, R, _ = random_dare_problem(rng, 4, 2, unstable=True)
    WN = np.eye(4)
    G_ref, S_ref = _numpy_lqr_finite(A, B, Q, R, WN, 12)
    G, S = jm.lqr_finite(*(M.astype(dtype) for M in (A, B, Q, R, WN)), 12)
    assert G.shape == (12, 2, 4) and S.shape == (13, 4, 4)
    assert rel_err(G, G_ref) <= TOL[dtype]["design"] * 10
    assert rel_err(S, S_ref) <= TOL[dtype]["design"] * 10
    _, S_long = jm.lqr_finite(A, B, Q, R, WN, 300)
    assert rel_err(S_long[0], sla.solve_discrete_are(A, B, Q, R)) < 1e-9


def test_dlyap_matches_scipy(dtype):
    rng = np.random.default_rng(4)
    for n in [1, 3, 8]:
        for scale in [0.9, 1.5]:  # stable and unstable A (no reciprocal eigenvalue pairs)
            A = rng.normal(size=(n, n))
            A *= scale / np.max(np.abs(np.linalg.eigvals(A)))
            F = rng.normal(size=(n, n))
            Q = F @ F.T
            X = jm.dlyap(A.astype(dtype), Q.astype(dtype))
            assert rel_err(X, sla.solve_discrete_lyapunov(A, Q)) <= TOL[dtype]["design"]


# --- failures carry a status, never a hang or a silent answer -------------------------

def _critical_problem():
    """Mode at 1 that is uncontrollable and invisible to Q: no stabilising solution."""
    return np.diag([1.0, 0.5]), np.array([[0.0], [1.0]]), np.diag([0.0, 1.0]), np.eye(1)


def test_unit_circle_mode_invisible_to_q_is_flagged():
    sol = jm.solve_dare(*_critical_problem())
    assert int(sol.status) == jm.Status.NOT_STABILIZABLE
    assert float(sol.closed_loop_radius) >= 1 - 1e-6
    with pytest.raises(np.linalg.LinAlgError, match="NOT_STABILIZABLE") as raised:
        jm.dare(*_critical_problem())
    assert jm.Status.NOT_STABILIZABLE.message in str(raised.value)


def test_every_status_has_a_message_and_a_name():
    for code in jm.Status:
        assert code.message and jm.status_name(int(code)) == code.name


def test_unstable_uncontrollable_mode_is_flagged_and_finite():
    A, B, _, R = _critical_problem()
    sol = jm.solve_dare(np.diag([2.0, 0.5]), B, np.eye(2), R)
    assert int(sol.status) == jm.Status.NOT_STABILIZABLE
    assert np.all(np.isfinite(sol.X)) and np.all(np.isfinite(sol.K))


def test_batch_isolation_with_failed_and_nonfinite_members():
    rng = np.random.default_rng(5)
    good = [random_dare_problem(rng, 2, 1) for _ in range(4)]
    bad_nan = (np.full((2, 2), np.nan), *good[0][1:4], None)
    crit = (*_critical_problem(), None)
    problems = [good[0], bad_nan, good[1], crit, good[2], good[3]]
    batch = jax.jit(jax.vmap(jm.solve_dare))(*_stack(problems, 2, 1)[:4])
    expected = [0, jm.Status.NON_FINITE, 0, jm.Status.NOT_STABILIZABLE, 0, 0]
    assert list(np.asarray(batch.status)) == expected
    assert np.all(np.isfinite(batch.X))
    for i, p in enumerate(problems):
        if expected[i] == 0:
            solo = jm.solve_dare(*p[:4])
            np.testing.assert_allclose(batch.X[i], solo.X, rtol=1e-13, atol=1e-15)


def test_slow_members_of_a_batch_continue_alone_and_equal_their_solo_solves():
    """Members still doubling after BATCH_STEPS go on compacted; all equal their solo solves."""
    rng = np.random.default_rng(8)
    problems = [random_dare_problem(rng, 3, 1) for _ in range(12)]
    slow = [(np.diag([1.0, 0.999, 0.5]), np.ones((3, 1)), q * np.eye(3), np.eye(1), None)
            for q in (1e-6, 1e-7, 1e-8)]
    problems[2], problems[7], problems[11] = slow
    batch = batched_dare(*_stack(problems, 3, 1))
    iterations = np.asarray(batch.iterations)
    assert np.all(np.asarray(batch.status) == jm.Status.SOLVED)
    assert iterations.min() <= riccati.BATCH_STEPS < iterations.max()
    for i, (A, B, Q, R, S) in enumerate(problems):
        solo = jm.solve_dare(A, B, Q, R)
        assert int(solo.iterations) == iterations[i]
        np.testing.assert_allclose(batch.X[i], solo.X, rtol=1e-13, atol=1e-15)
        assert rel_err(batch.X[i], sla.solve_discrete_are(A, B, Q, R)) <= TOL[np.float64]["design"]


# Examples of the DAREX collection (Benner, Laub and Mehrmann, 1995; default parameters).
DAREX = {
    "3, R = 0": (np.array([[2.0, -1.0], [1.0, 0.0]]), np.array([[1.0], [0.0]]),
                 np.diag([0.0, 1.0]), np.zeros((1, 1))),
    "12, least accurate": (np.array([[0.0, 1e6], [0.0, 0.0]]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1)),
    "13, weights 1e6": (np.array([[16.0, 10.0, -2.0], [10.0, 13.0, -8.0], [-2.0, -8.0, 7.0]]) / 9.0,
                        np.eye(3), 1e6 * np.eye(3), 1e6 * np.eye(3)),
    "14, pole at 1 - 1e-8": (np.diag(np.ones(3), -1) + np.diag([1.0 - 1e-8, 0.0, 0.0, 0.0]),
                             np.array([[1e-8], [0.0], [0.0], [0.0]]), np.diag([0.0, 0.0, 0.0, 1.0]),
                             np.array([[0.25]])),
}


@pytest.mark.parametrize("name", DAREX)
def test_darex_examples(name):
    """Singular R (regularised), a loop slower than 1 − 1e-8 (stability read off the
    doubling's powers) and badly scaled data."""
    A, B, Q, R = DAREX[name]
    sol = jm.solve_dare(A, B, Q, R)
    assert int(sol.status) == jm.Status.SOLVED, jm.Status(int(sol.status)).name
    X = np.asarray(sol.X)
    residual = A.T @ X @ A - X - A.T @ X @ B @ np.linalg.solve(R + B.T @ X @ B, B.T @ X @ A) + Q
    assert np.max(np.abs(residual)) <= 1e-9 * max(np.max(np.abs(X)), 1.0)
    assert rel_err(X, sla.solve_discrete_are(A, B, Q, R)) <= 1e-6  # scipy's own accuracy on example 14
    assert float(sol.closed_loop_radius) < 1.0


def test_singular_r_member_of_a_batch_leaves_the_others_unchanged():
    A, B, Q, R = DAREX["3, R = 0"]
    rng = np.random.default_rng(9)
    good = random_dare_problem(rng, 2, 1)[:4]
    batch = jax.vmap(jm.solve_dare)(*(np.stack([a, b]) for a, b in zip((A, B, Q, R), good)))
    assert list(np.asarray(batch.status)) == [jm.Status.SOLVED, jm.Status.SOLVED]
    assert rel_err(batch.X[0], sla.solve_discrete_are(A, B, Q, R)) <= 1e-9
    np.testing.assert_allclose(batch.X[1], jm.solve_dare(*good).X, rtol=1e-13, atol=1e-15)


def test_max_iterations_is_reported():
    rng = np.random.default_rng(6)
    A, B, Q, R, _ = random_dare_problem(rng, 4, 2, unstable=True)
    assert int(jm.solve_dare(A, B, Q, R, max_iter=1).status) == jm.Status.MAX_ITERATIONS


# --- gradients ------------------------------------------------------------------------

def _loss_dare(A, B, Q, R, S, W):
    return jnp.sum(W * jm.solve_dare(A, B, Q, R, S).X)


@pytest.mark.parametrize("seed", range(4))
def test_dare_gradient_matches_finite_differences(seed):
    rng = np.random.default_rng(10 + seed)
    n, m = 3 + seed % 2, 1 + seed % 2
    A, B, Q, R, S = random_dare_problem(rng, n, m, cross=True, unstable=seed % 2 == 1)
    W = rng.normal(size=(n, n))
    args = (A, B, Q, R, S, W)
    grads = jax.grad(_loss_dare, argnums=(0, 1, 2, 3, 4))(*args)
    for i, g in enumerate(grads):
        D = rng.normal(size=args[i].shape)
        if i in (2, 3):
            D = D + D.T  # weights stay symmetric
        fd = float(central_fd(_loss_dare, args, i, D))
        assert abs(float(jnp.sum(g * D)) - fd) <= TOL[np.float64]["grad"] * max(abs(fd), 1.0), i


def test_implicit_gradient_matches_unrolled_doubling():
    """The custom VJP against forward-mode differentiation of the SDA iterations themselves."""
    rng = np.random.default_rng(20)
    A, B, Q, R, S = random_dare_problem(rng, 4, 2, cross=True)
    W = rng.normal(size=(4, 4))
    W = W + W.T
    dirs = [rng.normal(size=M.shape) for M in (A, B, Q, R, S)]
    dirs[2] = dirs[2] + dirs[2].T
    dirs[3] = dirs[3] + dirs[3].T
    unrolled = lambda *M: riccati._regularised_sda(*M, 60, 1e-14)[0]  # noqa: E731
    _, dX = jax.jvp(unrolled, (A, B, Q, R, S), tuple(dirs))
    grads = jax.grad(_loss_dare, argnums=(0, 1, 2, 3, 4))(A, B, Q, R, S, W)
    implicit = sum(float(jnp.sum(g * d)) for g, d in zip(grads, dirs))
    assert abs(implicit - float(jnp.sum(W * dX))) <= 1e-8 * max(1.0, abs(implicit))


def test_lqr_gain_gradient_matches_finite_differences():
    rng = np.random.default_rng(21)
    A, B, Q, R, _ = random_dare_problem(rng, 4, 2, unstable=True)
    W = rng.normal(size=(2, 4))

    def loss(Q, R):
        return jnp.sum(W * jm.solve_lqr(A, B, Q, R).G)

    gQ, gR = jax.grad(loss, argnums=(0, 1))(Q, R)
    for i, (g, M) in enumerate([(gQ, Q), (gR, R)]):
        D = rng.normal(size=M.shape)
        D = D + D.T
        fd = float(central_fd(loss, (Q, R), i, D))
        assert abs(float(jnp.sum(g * D)) - fd) <= 1e-6 * max(abs(fd), 1.0)


def test_gradient_of_failed_solve_is_finite():
    A, B, Q, R = _critical_problem()
    g = jax.grad(lambda Q: jnp.sum(jm.solve_dare(A, B, Q, R).X))(Q)
    assert np.all(np.isfinite(g))


def test_vmap_equals_loop_and_jit_does_not_recompile():
    rng = np.random.default_rng(22)
    problems = [random_dare_problem(rng, 3, 2) for _ in range(5)]
    A, B, Q, R, _ = _stack(problems, 3, 2)
    batch = jax.vmap(jm.solve_dare)(A, B, Q, R)
    for i in range(5):
        np.testing.assert_allclose(batch.X[i], jm.solve_dare(A[i], B[i], Q[i], R[i]).X,
                                   rtol=1e-12, atol=1e-14)
    jm.solve_dare(A[0], B[0], Q[0], R[0])
    size = riccati.solve_checked_dare._cache_size()
    jm.solve_dare(A[1], B[1], Q[1], R[1])
    assert riccati.solve_checked_dare._cache_size() == size


def test_vmap_in_parts_equals_loop_with_gradients(monkeypatch):
    # Force the doubling and its diagnostics to run the batch in parts of two to three
    # members (the last padded), as large batches do on CPU.
    monkeypatch.setattr(_batching, "PARTS_ABOVE", 0)
    monkeypatch.setattr(_batching, "PART_BYTES", 800)
    rng = np.random.default_rng(23)
    problems = [random_dare_problem(rng, 3, 2, unstable=i % 2 == 1) for i in range(7)]
    A, B, Q, R, _ = _stack(problems, 3, 2)
    A[4] = np.nan
    solve = jax.vmap(jm.solve_dare)
    assert "scan" in str(jax.make_jaxpr(solve)(A, B, Q, R))
    batch = jax.jit(solve)(A, B, Q, R)
    grad = jax.jit(jax.grad(lambda Q: jnp.sum(jnp.where(jnp.isfinite(A[:, :1, :1]), solve(A, B, Q, R).X, 0.0))))(Q)
    assert int(batch.status[4]) == jm.Status.NON_FINITE and np.all(np.isfinite(batch.X[4]))
    assert np.all(grad[4] == 0.0)
    for i in (0, 1, 2, 3, 5, 6):
        solo = jm.solve_dare(A[i], B[i], Q[i], R[i])
        assert int(batch.status[i]) == int(solo.status) == jm.Status.SOLVED
        np.testing.assert_allclose(batch.X[i], solo.X, rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(batch.closed_loop_radius[i], solo.closed_loop_radius, rtol=1e-12)
        assert rel_err(batch.X[i], sla.solve_discrete_are(A[i], B[i], Q[i], R[i])) <= TOL[np.float64]["design"]
        solo_grad = jax.grad(lambda Q: jnp.sum(jm.solve_dare(A[i], B[i], Q, R[i]).X))(Q[i])
        np.testing.assert_allclose(grad[i], solo_grad, rtol=1e-10, atol=1e-12)


# --- bad input ------------------------------------------------------------------------

@pytest.mark.parametrize("args,match", [
    ((np.ones((2, 3)), np.ones((2, 1)), np.eye(2), np.eye(1)), "A must be a square"),
    ((np.eye(2), np.ones((3, 1)), np.eye(2), np.eye(1)), "B must have 2 rows"),
    ((np.eye(2), np.ones((2, 1)), np.eye(3), np.eye(1)), r"Q must have shape \(2, 2\)"),
    ((np.eye(2), np.ones((2, 1)), np.array([[1.0, 2.0], [0.0, 1.0]]), np.eye(1)), "Q must be symmetric"),
    ((np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(2)), r"R must have shape \(1, 1\)"),
    ((np.eye(2) * np.nan, np.ones((2, 1)), np.eye(2), np.eye(1)), "A has non-finite"),
    ((np.eye(2), np.ones(2), np.eye(2), np.eye(1)), "B must have 2 dimensions"),
])
def test_bad_input_raises_value_error_naming_argument(args, match):
    with pytest.raises(ValueError, match=match):
        jm.solve_dare(*args)


def test_bad_lqr_finite_arguments():
    with pytest.raises(ValueError, match="N must be an integer"):
        jm.lqr_finite(np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(1), np.eye(2), 0)
    with pytest.raises(ValueError, match="WN must have shape"):
        jm.lqr_finite(np.eye(2), np.ones((2, 1)), np.eye(2), np.eye(1), np.eye(3), 5)
