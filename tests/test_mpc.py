"""Conventional MPC in closed loop: with loose bounds it is the unconstrained law
U = −H⁻¹F; with active bounds its moves match OSQP solving the same QP at every step;
under mismatch and a step disturbance it is offset-free and never violates input bounds."""

import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.linalg
import scipy.sparse as sp
from conftest import TOL

import jaxmpc as jm
from jaxmpc import controllers, simulate
from jaxmpc.plants import quadruple_tank

P, Q = 12, 3
NOISE = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
W_E, W_DU, W_INF = np.eye(2), 0.1 * np.eye(2), np.eye(2)
INF = (np.full(2, -np.inf), np.full(2, np.inf))


def _params(u_bounds=INF, du_bounds=INF, y_bounds=INF, alpha=0.9, **options):
    return controllers.mpc_design(quadruple_tank(), NOISE, P, Q, W_E, W_DU, W_INF, alpha,
                                  u_bounds, du_bounds, y_bounds, **options)


def _run(params, plant=None, steps=80, setpoint=(0.5, -0.3), disturbances=None):
    plant = plant or quadruple_tank()
    setpoints = jnp.where(jnp.arange(steps)[:, None] >= 5, jnp.array(setpoint), 0.0)
    return simulate.closed_loop(plant, controllers.mpc_step, params, controllers.mpc_init(params),
                                jnp.zeros(4), setpoints, disturbances=disturbances)


def _reference_loop(params, steps, setpoint, solve, gamma=0.0, preview=False, Gamma_d=None, disturbances=None):
    """The same closed loop in NumPy: predictions from the definitions (eqs. 172–184),
    the setpoint trajectory from the recursion of eq. 163, or with ``preview`` the
    setpoints r(k+1…k+p) themselves (the last one held past the end); with ``Gamma_d``
    the measured ``disturbances`` d(k) enter plant, estimator and predictions (held over
    the horizon: block j of S_m is C Σ_{i<j} Φⁱ Γd)."""
    Phi, Gamma, C, L = (np.asarray(M) for M in (params.Phi, params.Gamma, params.C, params.L))
    S_x, S_u, S_d, Lam, Lam0 = (np.asarray(M) for M in params.prediction[:5])
    S_d = S_d[:, :C.shape[0]]  # S_η (a feedforward design keeps S_m beside it)
    n_d = 0 if Gamma_d is None else Gamma_d.shape[1]
    Gamma_d = np.zeros((Phi.shape[0], 0)) if Gamma_d is None else np.asarray(Gamma_d)
    S_m = np.vstack([C @ sum(np.linalg.matrix_power(Phi, i) for i in range(j)) @ Gamma_d for j in range(1, P + 1)])
    W_E_blk, W_U_blk = (np.asarray(M) for M in params.weights)
    H = 2 * (S_u.T @ W_E_blk @ S_u + Lam.T @ W_U_blk @ Lam)
    x, x_hat, e_f, u_prev = np.zeros(4), np.zeros(4), np.zeros(2), np.zeros(2)
    us = []
    for k in range(steps):
        r = np.array(setpoint) if k >= 5 else np.zeros(2)
        y = C @ x
        e = y - C @ x_hat
        e_f = 0.9 * e_f + 0.1 * e
        d = np.asarray(disturbances[k]) if n_d else np.zeros(0)
        free = S_x @ x_hat + S_d @ e_f + S_m @ d
        x_r, R = np.zeros(2), []
        for j in range(1, P + 1):  # eq. 163, x_r(k|k) = 0
            x_r = gamma * x_r + (1 - gamma) * (r - y)
            ahead = np.array(setpoint) if min(k + j, steps - 1) >= 5 else np.zeros(2)
            R.append(ahead if preview else y + x_r)
        F = -2 * (S_u.T @ W_E_blk @ (np.concatenate(R) - free) + Lam.T @ W_U_blk @ Lam0 @ u_prev)
        U = solve(H, F, free, u_prev)
        u = U[:2]
        us.append(u)
        x_hat = Phi @ x_hat + Gamma @ u + Gamma_d @ d + L @ e
        x = Phi @ x + Gamma @ u + Gamma_d @ d
        u_prev = u
    return np.array(us)


def test_loose_bounds_give_the_unconstrained_law():
    params = _params()
    traj = _run(params, steps=40)
    ref = _reference_loop(params, 40, (0.5, -0.3), lambda H, F, free, u_prev: -np.linalg.solve(H, F))
    np.testing.assert_allclose(traj.u, ref, rtol=1e-6, atol=1e-8)
    assert not np.any(np.asarray(traj.info.fallback))


@pytest.mark.parametrize("p1", [1, 4])
def test_constrained_moves_match_osqp_closed_loop(p1):
    """jaxmpc's default soft outputs against OSQP's hard QP: the hard problems are
    feasible here, so the exact penalty must give the same moves. Output bounds hold
    over j = p1…p (eq. 159)."""
    u_b, du_b, y_b = (-0.4 * np.ones(2), 0.4 * np.ones(2)), (-0.1 * np.ones(2), 0.1 * np.ones(2)), \
        (np.array([-np.inf, -0.35]), np.array([0.55, np.inf]))
    params = _params(u_b, du_b, y_b, p1=p1)
    steps = 60
    traj = _run(params, steps=steps)
    S_u, Lam, Lam0 = (np.asarray(params.prediction[i]) for i in (1, 3, 4))
    rows = np.arange(2 * (p1 - 1), 2 * P)
    A = np.vstack([np.eye(2 * Q), Lam, S_u[rows]])

    def osqp_solve(H, F, free, u_prev):
        lo = np.concatenate([np.tile(u_b[0], Q), np.tile(du_b[0], Q) + Lam0 @ u_prev,
                             (np.tile(y_b[0], P) - free)[rows]])
        hi = np.concatenate([np.tile(u_b[1], Q), np.tile(du_b[1], Q) + Lam0 @ u_prev,
                             (np.tile(y_b[1], P) - free)[rows]])
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix(np.triu(H)), F, sp.csc_matrix(A), lo, hi, eps_abs=1e-10,
                     eps_rel=1e-10, verbose=False, polishing=True, max_iter=100000)
        return solver.solve(raise_error=False).x

    ref = _reference_loop(params, steps, (0.5, -0.3), osqp_solve)
    np.testing.assert_allclose(traj.u, ref, atol=1e-6)
    u = np.asarray(traj.u)
    assert np.all(np.abs(u) <= 0.4 + 1e-9)
    assert np.any(np.isclose(np.abs(np.diff(u, axis=0)), 0.1, atol=1e-9))  # rate bounds active
    assert not np.any(np.asarray(traj.info.fallback))


def test_mpc_is_offset_free_under_mismatch_and_disturbance():
    model = quadruple_tank()
    plant = model._replace(Phi=jnp.eye(4) + 0.9 * (model.Phi - jnp.eye(4)), Gamma=0.85 * model.Gamma,
                           Gamma_d=model.Gamma)
    steps = 400
    d = jnp.where(jnp.arange(steps)[:, None] >= 150, jnp.array([0.2, -0.1]), 0.0)
    params = _params(u_bounds=(-3 * np.ones(2), 3 * np.ones(2)))
    traj = _run(params, plant=plant, steps=steps, disturbances=d)
    assert np.max(np.abs(np.asarray(traj.y[-1] - traj.r[-1]))) <= 1e-6 * 0.5
    assert np.all(np.abs(np.asarray(traj.u)) <= 3 + 1e-9)


def test_unconstrained_gains_reproduce_the_unconstrained_law():
    params = _params()
    gains = controllers.mpc_unconstrained_gains(params)
    assert gains.G_x.shape == (2, 4) and gains.G_r.shape == (2, 2 * P)
    setpoints = jnp.where(jnp.arange(40)[:, None] >= 5, jnp.array((0.5, -0.3)), 0.0)
    traj = simulate.closed_loop(quadruple_tank(), controllers.mpc_unconstrained_step, (params, gains),
                                controllers.mpc_init(params), jnp.zeros(4), setpoints)
    ref = _reference_loop(params, 40, (0.5, -0.3), lambda H, F, free, u_prev: -np.linalg.solve(H, F))
    np.testing.assert_allclose(traj.u, ref, rtol=1e-6, atol=1e-8)


def test_terminal_weight_of_eq_155_is_the_lyapunov_solution_and_sets_the_first_move():
    """terminal="lyapunov": w∞ = Cᵀ w_e C + Φᵀ w∞ Φ (scipy.linalg.solve_discrete_lyapunov
    with Φᵀ) on x̂(k+p|k) − x_s, nothing on the last input; with no bound active the first
    move minimises Σ_{j<p} ε_jᵀ w_e ε_j + Σ Δuᵀ w_Δu Δu + x̃_pᵀ w∞ x̃_p (NumPy least squares
    over predictions x̂(j+1) = Φ x̂(j) + Γ u(j) + L e_f). An unstable Φ is flagged."""
    model = quadruple_tank()
    Phi, Gamma, C = (np.asarray(M) for M in model[:3])
    n, m = Gamma.shape
    p = 4
    params = controllers.mpc_design(model, NOISE, p, p, W_E, W_DU, None, 0.0, INF, INF, INF, terminal="lyapunov")
    W_inf = scipy.linalg.solve_discrete_lyapunov(Phi.T, C.T @ W_E @ C)
    assert int(params.status) == jm.Status.SOLVED
    np.testing.assert_allclose(params.terminal.P, scipy.linalg.block_diag(W_inf, np.zeros((m, m))),
                               rtol=1e-9, atol=1e-10)
    rng = np.random.default_rng(5)
    x_hat, e_f, u_prev, r = rng.normal(size=n), rng.normal(size=2), rng.normal(size=m), rng.normal(size=2)
    L = np.asarray(params.L)
    s = np.linalg.solve(np.block([[np.eye(n) - Phi, -Gamma], [C, np.zeros((2, m))]]),
                        np.concatenate([L @ e_f, r - e_f]))

    def residuals(U):  # weighted residuals of the cost, affine in the moves U (p×m)
        x, out, u_last = x_hat, [], u_prev
        for j in range(p):
            x = Phi @ x + Gamma @ U[j] + L @ e_f
            if j < p - 1:
                out.append(np.linalg.cholesky(W_E).T @ (r - C @ x - e_f))
            out.append(np.linalg.cholesky(W_DU).T @ (U[j] - u_last))
            u_last = U[j]
        out.append(np.linalg.cholesky(W_inf).T @ (x - s[:n]))
        return np.concatenate(out)

    base = residuals(np.zeros((p, m)))
    J = np.stack([residuals(e.reshape(p, m)) - base for e in np.eye(p * m)], axis=1)
    U = np.linalg.lstsq(J, -base, rcond=None)[0]
    state = controllers.mpc_init(params, jnp.asarray(x_hat), jnp.asarray(u_prev))
    u, _, info = controllers.mpc_step(params, state, jnp.asarray(C @ x_hat + e_f), jnp.asarray(r))
    assert int(info.qp_status) == int(jm.Status.SOLVED)
    np.testing.assert_allclose(u, U[:m], rtol=1e-6, atol=1e-8)
    unstable = jm.plants.cstr()
    bounds = (np.full(1, -np.inf), np.full(1, np.inf))
    flagged = controllers.mpc_design(unstable, jm.Noise(np.eye(2), np.eye(1)), p, p, np.eye(1), np.eye(1), None, 0.0,
                                     bounds, bounds, bounds, terminal="lyapunov")
    assert int(flagged.status) == jm.Status.NOT_STABILIZABLE
    for terminal, w_inf, match in (("output", None, "takes an r×r w_inf"), ("lq", W_INF, "takes w_inf=None"),
                                   ("dare", None, "terminal must be one of")):
        with pytest.raises(ValueError, match=match):
            controllers.mpc_design(model, NOISE, p, p, W_E, W_DU, w_inf, 0.0, INF, INF, INF, terminal=terminal)


def test_lq_terminal_cost_gives_the_infinite_horizon_lq_law(dtype):
    """With w_inf=None (terminal="lq") and q = p, the first move at random (x̂, e_f, u(k−1), r) is that of
    the infinite-horizon LQ law on [x̃; ũ(k−1)] with input Δu (scipy's DARE), already at
    p = 3; the QP of mpc_step, with no bound active, gives it too; and so does the
    design with a measured disturbance fed forward (float64)."""
    tol = TOL[dtype]["design"]
    model = jm.LinearModel(*(jnp.asarray(M, dtype) for M in quadruple_tank()[:3]))
    n, m = model.Gamma.shape
    Phi, Gamma, C = (np.asarray(M, np.float64) for M in model[:3])
    A = np.block([[Phi, Gamma], [np.zeros((m, n)), np.eye(m)]])
    B = np.vstack([Gamma, np.eye(m)])
    X = scipy.linalg.solve_discrete_are(A, B, scipy.linalg.block_diag(C.T @ W_E @ C, np.zeros((m, m))), W_DU)
    K = np.linalg.solve(W_DU + B.T @ X @ B, B.T @ X @ A)
    rng = np.random.default_rng(3)
    x_hat, e_f, u_prev, r = rng.normal(size=n), rng.normal(size=2), rng.normal(size=m), rng.normal(size=2)
    params = controllers.mpc_design(model, NOISE, 3, 3, W_E, W_DU, None, 0.0, INF, INF, INF)
    assert int(params.status) == 0 and params.terminal.P.shape == (n + m, n + m)
    L = np.asarray(params.L, np.float64)
    target = np.linalg.solve(np.block([[np.eye(n) - Phi, -Gamma], [C, np.zeros((2, m))]]),
                             np.concatenate([L @ e_f, r - e_f]))  # x_s = Φx_s + Γu_s + Le_f, r = Cx_s + e_f
    u_lq = u_prev - K @ (np.concatenate([x_hat, u_prev]) - target)
    gains = controllers.mpc_unconstrained_gains(params)
    u = gains.G_u @ u_prev - gains.G_x @ x_hat + gains.G_eta @ e_f + gains.G_r @ np.tile(r, 3)
    np.testing.assert_allclose(u, u_lq, rtol=tol, atol=tol)
    state = controllers.mpc_init(params, jnp.asarray(x_hat, dtype), jnp.asarray(u_prev, dtype))
    y = jnp.asarray(C @ x_hat + e_f, dtype)  # α = 0: e_f(k) = e(k) = y − C x̂
    u, _, info = controllers.mpc_step(params, state, y, jnp.asarray(r, dtype))
    assert int(info.qp_status) == int(jm.Status.SOLVED)
    np.testing.assert_allclose(u, u_lq, rtol=10 * tol, atol=10 * tol)
    with pytest.raises(ValueError, match="w_du must be positive definite"):
        controllers.mpc_design(model, NOISE, 3, 3, W_E, np.zeros((2, 2)), None, 0.0, INF, INF, INF)
    if dtype == np.float64:  # with a measured disturbance fed forward, its target holds Γd d too
        Gamma_d = 0.7 * Gamma[:, ::-1]
        params = controllers.mpc_design(model._replace(Gamma_d=jnp.asarray(Gamma_d)), NOISE, 3, 3, W_E, W_DU, None,
                                        0.0, INF, INF, INF, feedforward=True)
        d = rng.normal(size=2)
        target = np.linalg.solve(np.block([[np.eye(n) - Phi, -Gamma], [C, np.zeros((2, m))]]),
                                 np.concatenate([L @ e_f + Gamma_d @ d, r - e_f]))
        u_lq = u_prev - K @ (np.concatenate([x_hat, u_prev]) - target)
        gains = controllers.mpc_unconstrained_gains(params)
        u = gains.G_u @ u_prev - gains.G_x @ x_hat + gains.G_eta @ e_f + gains.G_r @ np.tile(r, 3) + gains.G_m @ d
        np.testing.assert_allclose(u, u_lq, rtol=tol, atol=tol)


def test_soft_outputs_keep_the_qp_feasible_where_hard_bounds_cannot_be_met():
    """Start far above an output bound that tight rate bounds cannot reach in time: the
    hard QP is infeasible (fallbacks), the soft one solves with a positive slack."""
    u_b, du_b, y_b = (-2 * np.ones(2), 2 * np.ones(2)), (-0.02 * np.ones(2), 0.02 * np.ones(2)), \
        (np.full(2, -np.inf), np.full(2, 0.2))
    x0 = jnp.array([4.0, 4.0, 0.0, 0.0])
    setpoints = jnp.zeros((5, 2))
    runs = {}
    for soft in (True, False):
        params = controllers.mpc_design(quadruple_tank(), NOISE, P, Q, W_E, W_DU, W_INF, 0.9,
                                        u_b, du_b, y_b, soft_outputs=soft)
        runs[soft] = simulate.closed_loop(quadruple_tank(), controllers.mpc_step, params,
                                          controllers.mpc_init(params, x_hat0=x0), x0, setpoints)
    soft, hard = runs[True], runs[False]
    assert not np.any(np.asarray(soft.info.fallback))
    assert np.all(np.asarray(soft.info.qp_status) == jm.Status.SOLVED)
    assert np.all(np.asarray(soft.info.slack) > 1e-3)
    assert np.all(np.asarray(hard.info.qp_status) == jm.Status.PRIMAL_INFEASIBLE)
    assert np.all(np.asarray(hard.info.fallback))
    assert np.all(np.isfinite(np.asarray(hard.u))) and np.all(np.abs(np.asarray(hard.u)) <= 2)


def test_input_blocking_shrinks_the_plan_and_matches_osqp():
    """Blocks (2, 4, 6) over p = 12: three moves, u/Δu bounds on the block moves
    (Remark 7), against OSQP solving the same condensed QP each step."""
    u_b, du_b = (-0.4 * np.ones(2), 0.4 * np.ones(2)), (-0.1 * np.ones(2), 0.1 * np.ones(2))
    params = controllers.mpc_design(quadruple_tank(), NOISE, P, None, W_E, W_DU, W_INF, 0.9,
                                    u_b, du_b, INF, blocks=(2, 4, 6), soft_outputs=False)
    assert params.prediction.S_u.shape == (2 * P, 6)
    np.testing.assert_array_equal(np.asarray(params.prediction.expand).sum(axis=0), [2, 2, 4, 4, 6, 6])
    steps = 40
    traj = _run(params, steps=steps)
    Lam = np.asarray(params.prediction.Lambda)
    Lam0 = np.asarray(params.prediction.Lambda0)
    A = np.vstack([np.eye(6), Lam])

    def osqp_solve(H, F, free, u_prev):
        lo = np.concatenate([np.tile(u_b[0], 3), np.tile(du_b[0], 3) + Lam0 @ u_prev])
        hi = np.concatenate([np.tile(u_b[1], 3), np.tile(du_b[1], 3) + Lam0 @ u_prev])
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix(np.triu(H)), F, sp.csc_matrix(A), lo, hi, eps_abs=1e-10,
                     eps_rel=1e-10, verbose=False, polishing=True, max_iter=100000)
        return solver.solve(raise_error=False).x

    ref = _reference_loop(params, steps, (0.5, -0.3), osqp_solve)
    np.testing.assert_allclose(traj.u, ref, atol=1e-6)
    assert np.any(np.isclose(np.abs(np.asarray(traj.u)), 0.4, atol=1e-9))  # input bounds active


def test_setpoint_preview_matches_a_numpy_loop_and_acts_before_the_step():
    """closed_loop(preview=p) hands mpc_step r(k+1…k+p): the moves equal the NumPy loop
    whose R is those setpoints and start before the setpoint step (at k = 5; without
    preview the plant sits at rest until then), and a study of
    mpc_controller(preview=True) runs the same loop."""
    params = _params()
    steps = 30
    setpoints = jnp.where(jnp.arange(steps)[:, None] >= 5, jnp.array((0.5, -0.3)), 0.0)
    traj = simulate.closed_loop(quadruple_tank(), controllers.mpc_step, params, controllers.mpc_init(params),
                                jnp.zeros(4), setpoints, preview=P)
    ref = _reference_loop(params, steps, (0.5, -0.3), lambda H, F, free, u_prev: -np.linalg.solve(H, F),
                          preview=True)
    np.testing.assert_allclose(traj.u, ref, rtol=1e-6, atol=1e-8)
    assert np.all(np.abs(np.asarray(traj.u[:4])) > 1e-3)  # moving ahead of the step
    quiet = jm.Noise(np.zeros((4, 4)), np.zeros((2, 2)))
    res = jm.run_study({"mpc": jm.mpc_controller(params, preview=True)}, quadruple_tank(), quiet, setpoints,
                       trajectories=True)
    np.testing.assert_allclose(res.u["mpc"][0, 0, 0, 0], traj.u, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="a setpoint preview must have shape"):
        simulate.closed_loop(quadruple_tank(), controllers.mpc_step, params, controllers.mpc_init(params),
                             jnp.zeros(4), setpoints, preview=P - 1)


def test_measured_disturbance_feedforward_matches_a_numpy_loop():
    """feedforward=True on a model with Γd, the disturbance measured (closed_loop's
    measured=True): mpc_step with loose bounds and the gains of eq. 187 (with G_m) both
    equal the NumPy loop that adds Γd d(k) to plant, estimator and predictions, and a
    study of the design feeds its disturbances to it the same way."""
    model = quadruple_tank()
    Gamma_d = 0.7 * np.asarray(model.Gamma)[:, ::-1]
    plant = model._replace(Gamma_d=jnp.asarray(Gamma_d))
    steps = 40
    d = np.where(np.arange(steps)[:, None] >= 10, np.array([0.3, -0.2]), 0.0)
    d = np.where(np.arange(steps)[:, None] >= 25, np.array([-0.1, 0.25]), d)
    params = controllers.mpc_design(plant, NOISE, P, Q, W_E, W_DU, W_INF, 0.9, INF, INF, INF, feedforward=True)
    assert params.prediction.S_d.shape == (2 * P, 4)
    setpoints = jnp.where(jnp.arange(steps)[:, None] >= 5, jnp.array((0.5, -0.3)), 0.0)
    ref = _reference_loop(params, steps, (0.5, -0.3), lambda H, F, free, u_prev: -np.linalg.solve(H, F),
                          Gamma_d=Gamma_d, disturbances=d)
    gains = controllers.mpc_unconstrained_gains(params)
    for step, ctrl in ((controllers.mpc_unconstrained_step, (params, gains)), (controllers.mpc_step, params)):
        traj = simulate.closed_loop(plant, step, ctrl, controllers.mpc_init(params), jnp.zeros(4), setpoints,
                                    disturbances=jnp.asarray(d), measured=True)
        np.testing.assert_allclose(traj.u, ref, rtol=1e-6, atol=1e-8)
    res = jm.run_study({"mpc": jm.mpc_controller(params)}, plant, jm.Noise(np.zeros((4, 4)), np.zeros((2, 2))),
                       setpoints, disturbances=d, trajectories=True)  # the study measures them too
    np.testing.assert_allclose(res.u["mpc"][0, 0, 0, 0], traj.u, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="takes the measured disturbance d"):
        controllers.mpc_step(params, controllers.mpc_init(params), jnp.zeros(2), jnp.zeros(2))
    with pytest.raises(ValueError, match="feedforward=True needs a LinearModel with Gamma_d"):
        controllers.mpc_design(model, NOISE, P, Q, W_E, W_DU, W_INF, 0.9, INF, INF, INF, feedforward=True)


def test_reference_filter_of_eq_163_in_the_unconstrained_law():
    gamma = np.array([0.8, 0.6])
    params = _params(gamma=gamma)
    traj = _run(params, steps=40)
    ref = _reference_loop(params, 40, (0.5, -0.3), lambda H, F, free, u_prev: -np.linalg.solve(H, F), gamma)
    np.testing.assert_allclose(traj.u, ref, rtol=1e-6, atol=1e-8)
    unfiltered = _run(_params(), steps=40)
    assert np.max(np.abs(np.asarray(unfiltered.u - traj.u))) > 1e-2  # the filter slows the moves


def test_zone_control_keeps_an_unweighted_output_in_its_zone():
    """Remark 8: output 2 has no weight and bounds ±0.1; output 1 tracks its setpoint."""
    zone = (np.array([-np.inf, -0.1]), np.array([np.inf, 0.1]))
    w = np.diag([1.0, 0.0])
    params = controllers.mpc_design(quadruple_tank(), NOISE, P, Q, w, W_DU, w, 0.9, INF, INF, zone)
    traj = _run(params, steps=200, setpoint=(0.5, 0.0))
    y = np.asarray(traj.y)
    assert abs(y[-1, 0] - 0.5) <= 1e-6
    assert np.all(np.abs(y[20:, 1]) <= 0.1 + 1e-6)
    free = controllers.mpc_design(quadruple_tank(), NOISE, P, Q, w, W_DU, w, 0.9, INF, INF, INF)
    assert np.max(np.abs(np.asarray(_run(free, steps=200, setpoint=(0.5, 0.0)).y[20:, 1]))) > 0.12
