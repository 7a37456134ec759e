"""State-space MPC (eqs. 195–210) and its constrained targets (eqs. 197–203): the
unconstrained controller is the finite-horizon LQ move of eqs. 37–38; the targets
match bounded least squares (scipy) and an equality-constrained QP (cvxpy/Clarabel);
the closed loop matches OSQP solving the QP built from the definitions each step; the
terminal equality holds in the plan; the loop is offset-free under mismatch."""

import cvxpy as cp
import jax.numpy as jnp
import numpy as np
import osqp
import pytest
import scipy.optimize
import scipy.sparse as sp

import jaxmpc as jm
from jaxmpc import plants, targets
from jaxmpc.plants import quadruple_tank

NOISE = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
FREE = (np.full(2, -np.inf), np.full(2, np.inf))


def _design(model=None, p=10, q=3, **kwargs):
    model = quadruple_tank() if model is None else model
    C = np.asarray(model.C)
    options = dict(u_bounds=FREE, du_bounds=FREE, alpha=0.9)
    options.update(kwargs)
    return jm.state_space_mpc_design(model, NOISE, p, q, C.T @ C + 1e-3 * np.eye(4), 0.1 * np.eye(2), None,
                                     options.pop("alpha"), options.pop("u_bounds"), options.pop("du_bounds"),
                                     **options)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_unconstrained_state_space_mpc_is_the_finite_horizon_lq_move(seed):
    """p = q = N, no bounds, zero targets, w_x = Wx, w_u = Wu, w∞ = W_N: u = −G(0) x."""
    rng = np.random.default_rng(seed)
    plant = plants.random_plant(seed, 4, 2, 2)
    Phi, Gamma, C = (np.asarray(M) for M in plant[:3])
    F = rng.normal(size=(4, 4))
    Wx, Wu, WN, N = F @ F.T + 0.1 * np.eye(4), np.diag(rng.uniform(0.1, 1.0, 2)), 2.0 * np.eye(4), 6
    params = jm.state_space_mpc_design(plant, jm.Noise(np.eye(4), np.eye(2)), N, N, Wx, Wu, WN, 1.0, FREE, FREE)
    G, _ = jm.lqr_finite(Phi, Gamma, Wx, Wu, WN, N)
    x0 = rng.normal(size=4)
    u, _, info = jm.state_space_mpc_step(params, jm.state_space_mpc_init(params, x_hat0=x0), jnp.asarray(C @ x0),
                                         jnp.zeros(2))
    assert int(info.qp_status) == jm.Status.SOLVED and int(info.target_status) == jm.Status.SOLVED
    np.testing.assert_allclose(u, -np.asarray(G[0]) @ x0, rtol=1e-7, atol=1e-9)


def _stable_system(rng, n, m, r):
    Phi = rng.normal(size=(n, n))
    Phi *= 0.8 / np.max(np.abs(np.linalg.eigvals(Phi)))
    return Phi, rng.normal(size=(n, m)), rng.normal(size=(r, n)), 0.1 * rng.normal(size=(n, r))


@pytest.mark.parametrize("seed", range(5))
def test_target_with_more_outputs_is_bounded_least_squares(seed):
    """m ≤ r (eqs. 197–199) against scipy.optimize.lsq_linear."""
    rng = np.random.default_rng(seed)
    Phi, Gamma, C, L = _stable_system(rng, 4, 2, 3)
    F = rng.normal(size=(3, 3))
    W = F @ F.T + 0.1 * np.eye(3)
    bounds = (-0.3 * np.ones(2), 0.4 * np.ones(2))
    target = targets.constrained_target_design(Phi, Gamma, C, L, bounds, W)
    r, e_f = rng.normal(size=3), 0.1 * rng.normal(size=3)
    x_s, u_s, status = targets.constrained_target(target, Gamma, r, e_f)
    inv = np.linalg.inv(np.eye(4) - Phi)
    Ku, Ke = C @ inv @ Gamma, C @ inv @ L + np.eye(3)
    root = np.linalg.cholesky(W).T
    ref = scipy.optimize.lsq_linear(root @ Ku, root @ (r - Ke @ e_f), bounds=bounds, tol=1e-14).x
    assert int(status) == jm.Status.SOLVED
    np.testing.assert_allclose(u_s, ref, atol=1e-7)
    np.testing.assert_allclose(x_s, inv @ (Gamma @ ref + L @ e_f), atol=1e-6)  # eq. 197


@pytest.mark.parametrize("seed", range(3))
def test_target_with_more_inputs_is_the_least_input_meeting_the_setpoint(seed):
    """m > r (eqs. 200–203) against cvxpy/Clarabel; an unreachable setpoint is flagged."""
    rng = np.random.default_rng(seed)
    Phi, Gamma, C, L = _stable_system(rng, 4, 3, 2)
    W = np.diag(rng.uniform(0.5, 2.0, 3))
    inv = np.linalg.inv(np.eye(4) - Phi)
    Ku, Ke = C @ inv @ Gamma, C @ inv @ L + np.eye(2)
    r, e_f = 0.3 * rng.normal(size=2), 0.05 * rng.normal(size=2)
    b = r - Ke @ e_f
    free_target = np.linalg.pinv(Ku) @ b
    hi = 1.5 * np.max(np.abs(free_target)) * np.ones(3)
    target = targets.constrained_target_design(Phi, Gamma, C, L, (-hi, hi), W)
    _, u_s, status = targets.constrained_target(target, Gamma, r, e_f)
    u = cp.Variable(3)
    cp.Problem(cp.Minimize(cp.quad_form(u, W)), [Ku @ u == b, u >= -hi, u <= hi]).solve(solver=cp.CLARABEL)
    assert int(status) == jm.Status.SOLVED
    np.testing.assert_allclose(u_s, u.value, atol=1e-6)
    tight = targets.constrained_target_design(Phi, Gamma, C, L, (-0.01 * hi, 0.01 * hi), W)
    _, u_s, status = targets.constrained_target(tight, Gamma, r, e_f)
    assert int(status) == jm.Status.PRIMAL_INFEASIBLE
    np.testing.assert_allclose(u_s, np.clip(free_target, -0.01 * hi, 0.01 * hi), rtol=1e-8)


def _numpy_predictions(Phi, Gamma, L, p, q):
    """Ẑ = S_x x̂ + S_u U + S_d e_f by simulating eq. 195 (inputs held after move q)."""
    n, m = Gamma.shape
    S_x, S_u, S_d = [], [], []
    for j in range(1, p + 1):
        S_x.append(np.linalg.matrix_power(Phi, j))
        S_d.append(sum(np.linalg.matrix_power(Phi, i) for i in range(j)) @ L)
        row = np.zeros((n, q * m))
        for i in range(j):  # u(k+i) enters ẑ(k+j) through Φ^(j−1−i) Γ
            block = min(i, q - 1)
            row[:, block * m:(block + 1) * m] += np.linalg.matrix_power(Phi, j - 1 - i) @ Gamma
        S_u.append(row)
    return np.vstack(S_x), np.vstack(S_u), np.vstack(S_d)


def test_constrained_closed_loop_matches_osqp_on_the_qp_from_the_definitions():
    p, q = 10, 3
    u_b, du_b = (-0.5 * np.ones(2), 0.5 * np.ones(2)), (-0.15 * np.ones(2), 0.15 * np.ones(2))
    x_high = np.array([np.inf, np.inf, 0.35, np.inf])
    params = _design(p=p, q=q, u_bounds=u_b, du_bounds=du_b, x_bounds=(np.full(4, -np.inf), x_high), p1=2,
                     soft_states=False)
    model = quadruple_tank()
    Phi, Gamma, C = (np.asarray(M) for M in model[:3])
    Lk = np.asarray(params.L)
    S_x, S_u, S_d = _numpy_predictions(Phi, Gamma, Lk, p, q)
    Wx = np.asarray(C.T @ C + 1e-3 * np.eye(4))
    W_inf = np.asarray(jm.dlyap(Phi.T, Wx))  # eq. 206 (Φ is stable)
    W_E = np.kron(np.eye(p), Wx)
    W_E[-4:, -4:] = W_inf
    W_u = np.kron(np.eye(q), 0.1 * np.eye(2))
    H = 2 * (S_u.T @ W_E @ S_u + W_u)
    Lam = np.eye(2 * q) - np.eye(2 * q, k=-2)
    rows = np.arange(4, 4 * p)  # j = 2…p
    A = np.vstack([np.eye(2 * q), Lam, S_u[rows]])
    inv = np.linalg.inv(np.eye(4) - Phi)
    Ku, Ke = C @ inv @ Gamma, C @ inv @ Lk + np.eye(2)
    steps = 50
    setpoints = np.where(np.arange(steps)[:, None] >= 3, np.array([1.2, 0.8]), 0.0)
    traj = jm.closed_loop(model, jm.state_space_mpc_step, params, jm.state_space_mpc_init(params), jnp.zeros(4),
                          jnp.asarray(setpoints))
    x, x_hat, e_f, u_prev = np.zeros(4), np.zeros(4), np.zeros(2), np.zeros(2)
    state_bound_active = False
    for k in range(steps):
        e = C @ x - C @ x_hat
        e_f = 0.9 * e_f + 0.1 * e
        b = setpoints[k] - Ke @ e_f
        u_s = scipy.optimize.lsq_linear(Ku, b, bounds=u_b, tol=1e-14).x  # eqs. 197–199, w_e = I
        x_s = inv @ (Gamma @ u_s + Lk @ e_f)
        free = S_x @ x_hat + S_d @ e_f
        f = -2 * (S_u.T @ W_E @ (np.tile(x_s, p) - free) + W_u @ np.tile(u_s, q))
        shift = np.concatenate([u_prev, np.zeros(2 * q - 2)])
        lo = np.concatenate([np.tile(u_b[0], q), np.tile(du_b[0], q) + shift, np.full(rows.size, -np.inf)])
        hi = np.concatenate([np.tile(u_b[1], q), np.tile(du_b[1], q) + shift, np.tile(x_high, p)[rows] - free[rows]])
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix(np.triu(H)), f, sp.csc_matrix(A), lo, hi, eps_abs=1e-10, eps_rel=1e-10,
                     verbose=False, polishing=True, max_iter=100000)
        U = solver.solve(raise_error=False).x
        u = U[:2]
        state_bound_active |= bool(np.max(S_u[rows] @ U - hi[4 * q:]) > -1e-7)
        np.testing.assert_allclose(traj.u[k], u, atol=1e-6)
        np.testing.assert_allclose(traj.info.u_s[k], u_s, atol=1e-7)
        x_hat = Phi @ x_hat + Gamma @ u + Lk @ e
        x = Phi @ x + Gamma @ u
        u_prev = u
    assert np.any(np.isclose(np.abs(np.diff(np.asarray(traj.u), axis=0)), 0.15, atol=1e-9))  # rate bounds active
    assert state_bound_active
    assert not np.any(np.asarray(traj.info.fallback))


def test_terminal_equality_holds_in_the_plan():
    p, q, box = 20, 4, (-10 * np.ones(2), 10 * np.ones(2))
    params = _design(p=p, q=q, terminal_equality=True, u_bounds=box)
    assert params.terminal_equality and not params.soft
    model = quadruple_tank()
    x_hat = np.array([0.5, -0.4, 0.3, 0.2])
    state = jm.state_space_mpc_init(params, x_hat0=x_hat)
    _, state, info = jm.state_space_mpc_step(params, state, jnp.asarray(model.C @ x_hat), jnp.array([0.6, 0.3]))
    assert int(info.qp_status) == jm.Status.SOLVED
    S_x, S_u, S_d = _numpy_predictions(*(np.asarray(M) for M in (model.Phi, model.Gamma, params.L)), p, q)
    z_end = (S_x @ x_hat + S_u @ np.asarray(state.plan) + S_d @ np.asarray(state.e_f))[-4:]
    np.testing.assert_allclose(z_end, info.x_s, atol=1e-7)
    free = _design(p=p, q=q, u_bounds=box)
    _, free_state, _ = jm.state_space_mpc_step(free, jm.state_space_mpc_init(free, x_hat0=x_hat),
                                               jnp.asarray(model.C @ x_hat), jnp.array([0.6, 0.3]))
    assert np.max(np.abs((S_x @ x_hat + S_u @ np.asarray(free_state.plan))[-4:] - np.asarray(info.x_s))) > 1e-3


def test_unreachable_terminal_equality_falls_back_on_the_clipped_unconstrained_move():
    """The user guide's state-space MPC (docs/guide/more.md): with |Δu| ≤ 0.3 and
    |u| ≤ 1.5 the target cannot be
    reached in p = 20 steps from rest, so the first QPs are infeasible. With no plan of a
    solved QP yet, u(k) is the first move of the unconstrained minimiser (NumPy: −H⁻¹F
    of eqs. 204–205), clipped to the Δu bounds, then the u bounds; the plant moves, the
    QP becomes feasible and the loop settles on the setpoint."""
    model = quadruple_tank()
    C = np.asarray(model.C)
    u_b, du_b = (-1.5 * np.ones(2), 1.5 * np.ones(2)), (-0.3 * np.ones(2), 0.3 * np.ones(2))
    params = jm.state_space_mpc_design(model, NOISE, 20, 5, C.T @ C, 0.1 * np.eye(2), None, 0.9, u_b, du_b,
                                       terminal_equality=True)
    assert int(params.status) == jm.Status.SOLVED
    traj = jm.closed_loop(model, jm.state_space_mpc_step, params, jm.state_space_mpc_init(params), jnp.zeros(4),
                          jnp.tile(jnp.array([1.0, -0.5]), (100, 1)))
    info = traj.info
    assert int(info.qp_status[0]) == jm.Status.PRIMAL_INFEASIBLE and bool(info.unplanned[0])
    # The first sample: x̂ = 0, e_f = 0, u(−1) = 0, so F = −2 (S_uᵀ W_E Z_s + W_u U_s).
    S_u, W_E, W_u = (np.asarray(M) for M in (params.prediction.S_u, params.weights.W_E, params.W_u))
    Lam, W_dU = np.asarray(params.prediction.Lambda), np.asarray(params.weights.W_U)
    H = 2 * (S_u.T @ W_E @ S_u + Lam.T @ W_dU @ Lam + W_u)
    F = -2 * (S_u.T @ W_E @ np.tile(np.asarray(info.x_s[0]), 20) + W_u @ np.tile(np.asarray(info.u_s[0]), 5))
    move = np.linalg.solve(H, -F)[:2]
    np.testing.assert_allclose(traj.u[0], np.clip(np.clip(move, -0.3, 0.3), -1.5, 1.5), rtol=1e-9, atol=1e-12)
    solved = np.asarray(info.qp_status) == jm.Status.SOLVED
    first = int(np.argmax(solved))
    assert 0 < first < 100 and np.all(np.asarray(info.unplanned)[:first]) and not np.any(info.unplanned[first:])
    assert np.all(np.abs(np.diff(np.asarray(traj.u), axis=0)) <= 0.3 + 1e-9)
    np.testing.assert_allclose(traj.y[-1], [1.0, -0.5], atol=1e-6)


def test_terminal_equality_that_no_plan_can_meet_is_flagged_at_design():
    """One move of two inputs cannot put four states on an arbitrary target: the terminal
    rows of S_u have rank 2 < 4, and the design says so; two moves can."""
    assert int(_design(p=20, q=1, terminal_equality=True).status) == jm.Status.PRIMAL_INFEASIBLE
    assert int(_design(p=20, q=2, terminal_equality=True).status) == jm.Status.SOLVED


def test_state_space_mpc_is_offset_free_under_mismatch_and_runs_in_a_study():
    """In a study (the vmapped closed loop), noise-free, with a mismatched plant and an
    unmeasured step disturbance: the output settles on the setpoint."""
    model = quadruple_tank()
    plant = model._replace(Phi=jnp.eye(4) + 0.9 * (model.Phi - jnp.eye(4)), Gamma=0.85 * model.Gamma,
                           Gamma_d=model.Gamma)
    params = _design(u_bounds=(-3 * np.ones(2), 3 * np.ones(2)))
    steps = 400
    d = jnp.where(jnp.arange(steps)[:, None] >= 150, jnp.array([0.2, -0.1]), 0.0)
    setpoints = jnp.tile(jnp.array([0.5, -0.3]), (steps, 1))
    res = jm.run_study({"ss": jm.mpc_controller(params)}, plant, jm.Noise(np.zeros((4, 4)), np.zeros((2, 2))),
                       setpoints, disturbances=d, trajectories=True)
    z = np.asarray(res.z["ss"][0, 0, 0, 0])
    assert np.max(np.abs(z[150:170] - np.asarray(setpoints[150:170]))) > 1e-2  # the step moved the output
    assert np.max(np.abs(z[-1] - np.asarray(setpoints[-1]))) <= 1e-6 * 0.5


def test_float32_closed_loop_follows_float64():
    model = quadruple_tank()
    cast = jm.LinearModel(*(jnp.asarray(M, np.float32) for M in model[:3]))
    box = (-0.5 * np.ones(2, np.float32), 0.5 * np.ones(2, np.float32))
    setpoints = jnp.tile(jnp.array([0.8, 0.4], np.float32), (40, 1))
    params = _design(cast, u_bounds=box)
    traj = jm.closed_loop(cast, jm.state_space_mpc_step, params, jm.state_space_mpc_init(params),
                          jnp.zeros(4, np.float32), setpoints)
    assert traj.u.dtype == np.float32 and not np.any(np.asarray(traj.info.fallback))
    ref_params = _design(model, u_bounds=box)
    ref = jm.closed_loop(model, jm.state_space_mpc_step, ref_params, jm.state_space_mpc_init(ref_params),
                         jnp.zeros(4), jnp.asarray(setpoints, np.float64))
    np.testing.assert_allclose(traj.u, ref.u, atol=2e-3)


def test_targets_place_controlled_outputs_that_are_not_measured():
    """Example 1's CSTR (temperature measured, concentration controlled): the target QP
    solves x_s = Φ x_s + Γ u_s + L e_f, r = C_r x_s (the unmeasured concentration has no
    output offset; NumPy's solve), and the nominal loop settles on the concentration
    setpoint."""
    model = plants.cstr(measured="temperature")
    Cr = np.asarray(model.Cr)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    wide = (np.full(1, -1e3), np.full(1, 1e3))
    params = jm.state_space_mpc_design(model, jm.Noise(1e-3 * np.eye(2), 1e-2 * np.eye(1)), 10, 3,
                                       np.diag([1.0, 1e-4]), 1e-4 * np.eye(1), None, 0.8, wide, wide)
    e_f, r = np.array([0.3]), np.array([-0.05])
    x_s, u_s, status = targets.constrained_target(params.target, params.Gamma, jnp.asarray(r), jnp.asarray(e_f))
    L = np.asarray(params.L)
    ref = np.linalg.solve(np.block([[np.eye(2) - Phi, -Gamma], [Cr, np.zeros((1, 1))]]), np.concatenate([L @ e_f, r]))
    assert int(status) == 0
    np.testing.assert_allclose(np.concatenate([x_s, u_s]), ref, rtol=1e-8, atol=1e-12)
    setpoints = jnp.asarray(np.where(np.arange(250)[:, None] >= 5, -0.05, 0.0))
    traj = jm.closed_loop(model, jm.state_space_mpc_step, params, jm.state_space_mpc_init(params), jnp.zeros(2),
                          setpoints)
    np.testing.assert_allclose(traj.x[-1] @ Cr.T, [-0.05], atol=1e-6)
