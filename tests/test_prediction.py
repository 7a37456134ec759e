"""Prediction matrices against direct simulation of the prediction recursions, and the
condensed MPC QP against the same problem posed directly in cvxpy."""

import cvxpy as cp
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import prediction as pr
from jaxmpc.plants import quadruple_tank

from conftest import TOL, rel_err


def _system(rng, n=4, m=2, r=2):
    Phi = rng.normal(size=(n, n))
    Phi *= 0.95 / np.max(np.abs(np.linalg.eigvals(Phi)))
    return Phi, rng.normal(size=(n, m)), rng.normal(size=(r, n)), rng.normal(size=(n, r))


def _per_step_inputs(U, blocks, m):
    moves = U.reshape(len(blocks), m)
    return np.repeat(moves, blocks, axis=0)


@pytest.mark.parametrize("p,q,blocks", [(6, 6, None), (8, 3, None), (7, None, (2, 3, 2)), (5, 1, None)])
def test_innovation_bias_prediction_matches_recursion(p, q, blocks, dtype):
    rng = np.random.default_rng(p)
    Phi, Gamma, C, L = _system(rng)
    pred = pr.innovation_bias_prediction(*(M.astype(dtype) for M in (Phi, Gamma, C)), p, q,
                                         blocks=blocks, L=L.astype(dtype))
    blocks = blocks or pr.control_horizon_blocks(p, q)
    n_moves = len(blocks)
    x_hat, e_f = rng.normal(size=4), rng.normal(size=2)
    U = rng.normal(size=n_moves * 2)
    u = _per_step_inputs(U, blocks, 2)
    z, Y = x_hat, []
    for j in range(p):  # eqs. 129 and 132
        z = Phi @ z + Gamma @ u[j] + L @ e_f
        Y.append(C @ z + e_f)
    predicted = np.asarray(pred.S_x) @ x_hat + np.asarray(pred.S_u) @ U + np.asarray(pred.S_d) @ e_f
    assert pred.S_u.shape == (2 * p, 2 * n_moves)
    assert rel_err(predicted, np.concatenate(Y)) <= TOL[dtype]["design"]


def test_open_loop_observer_prediction_is_remark_5():
    rng = np.random.default_rng(1)
    Phi, Gamma, C, _ = _system(rng)
    pred = pr.innovation_bias_prediction(Phi, Gamma, C, 4)
    np.testing.assert_allclose(pred.S_d, np.tile(np.eye(2), (4, 1)), atol=1e-14)


def test_augmented_prediction_matches_recursion():
    rng = np.random.default_rng(2)
    Phi, Gamma, C, L = _system(rng, n=6)
    pred = pr.augmented_prediction(Phi, Gamma, C, L, 5, 2)
    x_hat, e_a, U = rng.normal(size=6), rng.normal(size=2), rng.normal(size=4)
    u = _per_step_inputs(U, (1, 4), 2)
    x, Y = Phi @ x_hat + Gamma @ u[0] + L @ e_a, []  # eq. 142
    for j in range(5):
        Y.append(C @ x)
        if j < 4:
            x = Phi @ x + Gamma @ u[j + 1]  # eq. 143
    predicted = np.asarray(pred.S_x) @ x_hat + np.asarray(pred.S_u) @ U + np.asarray(pred.S_d) @ e_a
    assert rel_err(predicted, np.concatenate(Y)) < 1e-12


def _mpc_case(rng, p=10, q=3):
    model = quadruple_tank()
    Phi, Gamma, C = (np.asarray(M) for M in model[:3])
    L = np.asarray(jm.kalman_predictor(Phi, C, 0.01 * np.eye(4), 1e-3 * np.eye(2))[0])
    pred = pr.innovation_bias_prediction(Phi, Gamma, C, p, q, L=L)
    w_e, w_du, w_inf = np.diag([1.0, 2.0]), 0.1 * np.eye(2), 5.0 * np.eye(2)
    weights = pr.mpc_weights(w_e, w_du, w_inf, p, q)
    x_hat, e_f, u_prev = rng.normal(size=4), 0.1 * rng.normal(size=2), rng.normal(size=2)
    R = np.tile(np.array([1.0, -0.5]), p)
    return pred, weights, x_hat, e_f, u_prev, R


def _direct_objective(pred, weights, U, x_hat, e_f, u_prev, R):
    """Eq. 177/188 written from its definition (cvxpy expression)."""
    S_x, S_u, S_d, Lam, Lam0 = (np.asarray(M) for M in pred[:5])
    E = R - (S_x @ x_hat + S_u @ U + S_d @ e_f)
    dU = Lam @ U - Lam0 @ u_prev
    return cp.quad_form(E, np.asarray(weights.W_E)) + cp.quad_form(dU, np.asarray(weights.W_U))


def test_unconstrained_mpc_is_minus_h_inverse_f():
    rng = np.random.default_rng(3)
    pred, weights, x_hat, e_f, u_prev, R = _mpc_case(rng)
    H = np.asarray(pr.mpc_hessian(pred, weights))
    F = np.asarray(pr.mpc_linear_term(pred, weights, x_hat, e_f, u_prev, R))
    U = cp.Variable(6)
    cp.Problem(cp.Minimize(_direct_objective(pred, weights, U, x_hat, e_f, u_prev, R))).solve(
        solver="CLARABEL")
    assert rel_err(-np.linalg.solve(H, F), U.value) < 1e-6


def test_constrained_mpc_qp_matches_direct_formulation():
    rng = np.random.default_rng(4)
    pred, weights, x_hat, e_f, u_prev, R = _mpc_case(rng)
    u_b, du_b, y_b = (np.array([-0.5, -0.5]), np.array([0.5, 0.5])), (-0.2 * np.ones(2), 0.2 * np.ones(2)), \
        (np.array([-np.inf, -0.3]), np.array([0.8, np.inf]))
    H = pr.mpc_hessian(pred, weights)
    F = pr.mpc_linear_term(pred, weights, x_hat, e_f, u_prev, R)
    A = pr.mpc_constraint_matrix(pred)
    lower, upper = pr.mpc_constraint_bounds(pred, x_hat, e_f, u_prev, u_b, du_b, y_b)
    assert A.shape == (6 + 6 + 20, 6)
    sol = jm.solve_qp(H, F, A, lower, upper)
    assert int(sol.status) == jm.Status.SOLVED

    U = cp.Variable(6)
    S_x, S_u, S_d, Lam, Lam0 = (np.asarray(M) for M in pred[:5])
    Y = S_x @ x_hat + S_u @ U + S_d @ e_f
    dU = Lam @ U - Lam0 @ u_prev
    cons = [U >= np.tile(u_b[0], 3), U <= np.tile(u_b[1], 3), dU >= np.tile(du_b[0], 3),
            dU <= np.tile(du_b[1], 3), Y[0::2] <= 0.8, Y[1::2] >= -0.3]
    prob = cp.Problem(cp.Minimize(_direct_objective(pred, weights, U, x_hat, e_f, u_prev, R)), cons)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-11, tol_gap_rel=1e-11, tol_feas=1e-11)
    x = np.asarray(sol.x)
    ours = 0.5 * x @ np.asarray(H) @ x + np.asarray(F) @ x
    theirs = 0.5 * U.value @ np.asarray(H) @ U.value + np.asarray(F) @ U.value
    assert abs(ours - theirs) <= 1e-6 * max(1.0, abs(theirs))
    assert np.abs(np.asarray(sol.y)).max() > 1e-6  # constraints are active


@pytest.mark.parametrize("rows", [np.arange(6, 20), np.array([1, 4, 5, 9, 19]), [0, 2, 3]])
def test_output_rows_select_the_bounded_predictions(rows):
    """A window of consecutive rows (taken as a slice), scattered rows and a list
    (gathered) select the same rows of A and of the bounds as NumPy indexing."""
    rng = np.random.default_rng(5)
    pred, weights, x_hat, e_f, u_prev, R = _mpc_case(rng)
    bounds = [(-np.ones(2), np.ones(2))] * 3
    A_all = np.asarray(pr.mpc_constraint_matrix(pred))
    lo_all, up_all = (np.asarray(b) for b in pr.mpc_constraint_bounds(pred, x_hat, e_f, u_prev, *bounds))
    keep = np.concatenate([np.arange(12), 12 + np.asarray(rows)])
    np.testing.assert_array_equal(pr.mpc_constraint_matrix(pred, rows), A_all[keep])
    got_bounds = pr.mpc_constraint_bounds(pred, x_hat, e_f, u_prev, *bounds, output_rows=rows)
    for got, want in zip(got_bounds, (lo_all, up_all)):
        np.testing.assert_array_equal(got, want[keep])


def test_bad_horizons():
    with pytest.raises(ValueError, match="control horizon q = 5 may not exceed"):
        pr.control_horizon_blocks(3, 5)
    with pytest.raises(ValueError, match="blocks must be positive integers summing to p = 6"):
        pr.innovation_bias_prediction(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), 6, blocks=(2, 2))
    with pytest.raises(ValueError, match="either q"):
        pr.innovation_bias_prediction(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), 6, 2, blocks=(3, 3))


def test_affine_evaluation_equals_the_function_under_vmap(dtype):
    """_linalg.affine (the MPC step's QP vectors as one product) against evaluating the
    affine function itself: one and batched arguments, a batched closure, and constant
    ±inf entries kept as they are."""
    import jax
    import jax.numpy as jnp

    from jaxmpc._linalg import affine

    rng = np.random.default_rng(7)
    M1, M2, c = (rng.normal(size=s).astype(dtype) for s in ((5, 3), (5, 2), (5,)))
    bound = np.array([-np.inf, 0.5, np.inf], dtype)

    def fn(M1, a, b):
        return M1 @ a + M2 @ b + c, jnp.concatenate([bound, 2.0 * b])

    a, b = rng.normal(size=(6, 3)).astype(dtype), rng.normal(size=(6, 2)).astype(dtype)
    batch_M1 = np.stack([M1 * (1 + i) for i in range(6)])
    want = [fn(M1, a[i], b[i]) for i in range(6)]
    got_shared = jax.jit(jax.vmap(lambda a, b: affine(lambda *v: fn(M1, *v), a, b)))(a, b)
    got_batched = jax.jit(jax.vmap(lambda M, a, b: affine(lambda *v: fn(M, *v), a, b)))(batch_M1, a, b)
    want_batched = [fn(batch_M1[i], a[i], b[i]) for i in range(6)]
    tol = TOL[dtype]["design"]
    for got, ref in ((got_shared, want), (got_batched, want_batched)):
        for k in range(2):
            expected = np.stack([np.asarray(r[k]) for r in ref])
            np.testing.assert_allclose(np.asarray(got[k]), expected, rtol=tol, atol=tol)
    assert np.all(np.asarray(got_shared[1])[:, [0, 2]] == [-np.inf, np.inf])
