"""Targets, the innovation-bias LQG controller and the closed-loop scan: steady-state
targets against the steady-state equations, offset-free tracking under mismatch, and
the simulator against a NumPy loop of the same equations."""

import jax
import jax.numpy as jnp
import numpy as np

import jaxmpc as jm
from jaxmpc import controllers, simulate, targets
from jaxmpc.plants import quadruple_tank


def _design(model, alpha):
    C = np.asarray(model.C)
    noise = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
    return controllers.lqg_design(model, C.T @ C, 0.1 * np.eye(2), noise, alpha)


def test_targets_solve_the_steady_state_equations(dtype):
    rng = np.random.default_rng(0)
    model = quadruple_tank()
    Phi, Gamma, C = (np.asarray(M, dtype) for M in model[:3])
    L = rng.normal(size=(4, 2)).astype(dtype)
    design = targets.target_design(Phi, Gamma, C)
    r, e_f = rng.normal(size=2).astype(dtype), rng.normal(size=2).astype(dtype)
    x_s, u_s = targets.innovation_bias_target(design, Gamma, C, L, r, e_f)
    x_s, u_s = np.asarray(x_s, np.float64), np.asarray(u_s, np.float64)
    tol = 1e-9 if dtype == np.float64 else 1e-3
    np.testing.assert_allclose(x_s, Phi @ x_s + Gamma @ u_s + L @ e_f, atol=tol * 100)  # eq. 100
    np.testing.assert_allclose(C @ x_s + e_f, r, atol=tol * 100)  # eq. 101


def test_targets_flag_an_integrating_plant():
    Phi = np.diag([1.0, 0.5])
    design = targets.target_design(Phi, np.ones((2, 1)), np.ones((1, 2)))
    assert int(design.status) == jm.Status.SINGULAR
    assert np.all(np.isfinite(design.Ku_pinv))


def _mismatched_run(alpha, steps=400):
    model = quadruple_tank()
    params = _design(model, alpha)
    assert int(params.status) == jm.Status.SOLVED
    # Plant: about 10% slower dynamics, 15% weaker pumps, and a step disturbance
    # entering like the inputs (eqs. 89-90 and 93).
    plant = model._replace(Phi=jnp.eye(4) + 0.9 * (model.Phi - jnp.eye(4)),
                           Gamma=0.85 * model.Gamma, Gamma_d=model.Gamma)
    setpoints = jnp.tile(jnp.array([0.5, -0.3]), (steps, 1))
    d = jnp.where(jnp.arange(steps)[:, None] >= 150, jnp.array([0.2, -0.1]), 0.0)
    traj = simulate.closed_loop(plant, controllers.lqg_step, params, controllers.lqg_init(params),
                                jnp.zeros(4), setpoints, disturbances=d)
    return traj


def test_innovation_bias_lqg_is_offset_free_and_plain_lqg_is_not():
    biased = _mismatched_run(alpha=0.9)
    error = np.asarray(biased.y[-1] - biased.r[-1])
    assert np.max(np.abs(error)) <= 1e-6 * 0.5
    plain = _mismatched_run(alpha=1.0)
    assert np.max(np.abs(np.asarray(plain.y[-1] - plain.r[-1]))) > 1e-2


def test_closed_loop_matches_numpy_loop_with_noise():
    model = quadruple_tank()
    params = _design(model, 0.8)
    steps = 60
    w, v = simulate.draw_noise(jax.random.PRNGKey(0), steps, 1e-3 * jnp.eye(4), 1e-4 * jnp.eye(2))
    setpoints = jnp.where(jnp.arange(steps)[:, None] >= 20, jnp.array([0.4, 0.2]), 0.0)
    x0 = jnp.array([0.1, -0.2, 0.05, 0.0])
    traj = simulate.closed_loop(model, controllers.lqg_step, params, controllers.lqg_init(params),
                                x0, setpoints, w=w, v=v)
    Phi, Gamma, C, G, L = (np.asarray(M) for M in (params.Phi, params.Gamma, params.C, params.G, params.L))
    Ku = C @ np.linalg.solve(np.eye(4) - Phi, Gamma)
    x, x_hat, e_f = np.asarray(x0), np.zeros(4), np.zeros(2)
    alpha = 0.8
    for k in range(steps):
        y = C @ x + np.asarray(v[k])
        e = y - C @ x_hat
        e_f = alpha * e_f + (1 - alpha) * e
        Ke = C @ np.linalg.solve(np.eye(4) - Phi, L) + np.eye(2)
        u_s = np.linalg.solve(Ku, np.asarray(setpoints[k]) - Ke @ e_f)  # eq. 102
        x_s = np.linalg.solve(np.eye(4) - Phi, Gamma @ u_s + L @ e_f)  # eq. 103
        u = u_s - G @ (x_hat - x_s)
        np.testing.assert_allclose(traj.u[k], u, rtol=1e-9, atol=1e-11)
        np.testing.assert_allclose(traj.y[k], y, rtol=1e-9, atol=1e-11)
        x_hat = Phi @ x_hat + Gamma @ u + L @ e
        x = Phi @ x + Gamma @ u + np.asarray(w[k])


def test_vmap_over_plants_and_noise_equals_one_at_a_time():
    model = quadruple_tank()
    params = _design(model, 0.9)
    steps = 30
    scales = jnp.array([0.9, 1.0, 1.1])
    keys = jax.random.split(jax.random.PRNGKey(1), 3)
    setpoints = jnp.tile(jnp.array([0.3, 0.1]), (steps, 1))

    def run(scale, key):
        plant = model._replace(Gamma=scale * model.Gamma)
        w, v = simulate.draw_noise(key, steps, 1e-3 * jnp.eye(4), 1e-4 * jnp.eye(2))
        return simulate.closed_loop(plant, controllers.lqg_step, params,
                                    controllers.lqg_init(params), jnp.zeros(4), setpoints, w=w, v=v).y

    batch = jax.jit(jax.vmap(run))(scales, keys)
    for i in range(3):
        np.testing.assert_allclose(batch[i], run(scales[i], keys[i]), rtol=1e-10, atol=1e-12)


def test_noise_square_root_reproduces_covariance():
    rng = np.random.default_rng(2)
    F = rng.normal(size=(3, 2))
    R = F @ F.T  # rank-deficient
    S = np.asarray(simulate.covariance_sqrt(jnp.asarray(R)))
    np.testing.assert_allclose(S @ S.T, R, atol=1e-12)


def test_plant_of_another_order_is_tracked_without_offset():
    """Eqs. 91–92: the plant has an extra fast actuator lag state the model lacks."""
    model = quadruple_tank()
    params = _design(model, 0.9)
    Phi = jnp.zeros((6, 6)).at[:4, :4].set(model.Phi).at[:4, 4:].set(model.Gamma).at[4:, 4:].set(
        0.3 * jnp.eye(2))
    Gamma = jnp.zeros((6, 2)).at[4:].set(0.7 * jnp.eye(2))
    plant = jm.LinearModel(Phi, Gamma, jnp.hstack([model.C, jnp.zeros((2, 2))]))
    setpoints = jnp.tile(jnp.array([0.4, 0.2]), (400, 1))
    traj = simulate.closed_loop(plant, controllers.lqg_step, params, controllers.lqg_init(params),
                                jnp.zeros(6), setpoints)
    assert traj.x.shape == (400, 6)
    assert np.max(np.abs(np.asarray(traj.y[-1] - traj.r[-1]))) <= 1e-6 * 0.4
