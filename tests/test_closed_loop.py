"""Targets, the LQG controllers and the closed-loop scan: steady-state targets against
the steady-state equations, offset-free tracking under mismatch (innovation bias and
output, input and disturbance bias; predictor and filter forms), and the simulator
against NumPy loops of the same equations."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import controllers, plants, simulate, targets
from jaxmpc.plants import quadruple_tank
from conftest import TOL


def _design(model, alpha):
    C = np.asarray(model.C)
    noise = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
    return controllers.lqg_design(model, noise, C.T @ C, 0.1 * np.eye(2), alpha)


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


@pytest.mark.parametrize("m, r", [(3, 2), (1, 2)])
def test_targets_with_m_not_r_are_least_squares(m, r):
    """m ≠ r (eqs. 75–77 with the pseudo-inverse): u_s is numpy.linalg.lstsq's solution
    of K_u u_s = r − K_e e_f (the least-norm input for m > r, the least-squares one for
    m < r), and x_s the steady state it drives."""
    rng = np.random.default_rng(m)
    n = 4
    Phi = np.diag([0.9, 0.7, 0.5, 0.3]) + 0.05 * rng.normal(size=(n, n))
    Gamma, C, L = rng.normal(size=(n, m)), rng.normal(size=(r, n)), rng.normal(size=(n, r))
    design = targets.target_design(Phi, Gamma, C)
    setpoint, e_f = rng.normal(size=r), rng.normal(size=r)
    x_s, u_s = (np.asarray(v) for v in targets.innovation_bias_target(design, Gamma, C, L, setpoint, e_f))
    inv = np.linalg.inv(np.eye(n) - Phi)
    Ku = C @ inv @ Gamma
    want = np.linalg.lstsq(Ku, setpoint - e_f - C @ inv @ L @ e_f, rcond=None)[0]
    assert int(design.status) == jm.Status.SOLVED
    np.testing.assert_allclose(u_s, want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(x_s, inv @ (Gamma @ want + L @ e_f), rtol=1e-9, atol=1e-12)


INTEGRATING = {  # (Φ, Γ, C): a tank level and a double integrator
    "tank": (np.array([[1.0, 0.5], [0.0, 0.8]]), np.array([[0.0], [0.2]]), np.array([[1.0, 0.0]])),
    "double_integrator": (np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]]), np.array([[1.0, 0.0]])),
}


@pytest.mark.parametrize("plant", sorted(INTEGRATING))
def test_integrating_plants_have_the_kkt_targets(plant, dtype):
    """With a pole at 1, I − Φ has no inverse, yet the target equations (eqs. 100–101)
    have one solution: numpy's solve of the square system [I − Φ, −Γ; C, 0]."""
    Phi, Gamma, C = (M.astype(dtype) for M in INTEGRATING[plant])
    rng = np.random.default_rng(1)
    L = rng.normal(size=(2, 1)).astype(dtype)
    design = targets.target_design(Phi, Gamma, C)
    r, e_f = np.array([0.7], dtype), np.array([0.2], dtype)
    x_s, u_s = (np.asarray(v, np.float64) for v in targets.innovation_bias_target(design, Gamma, C, L, r, e_f))
    M = np.block([[np.eye(2) - Phi, -Gamma], [C, np.zeros((1, 1))]]).astype(np.float64)
    want = np.linalg.solve(M, np.concatenate([L @ e_f, r - e_f]).astype(np.float64))
    tol = 1e-10 if dtype == np.float64 else 2e-4
    assert int(design.status) == jm.Status.SOLVED
    np.testing.assert_allclose(np.concatenate([x_s, u_s]), want, atol=tol * 10, rtol=tol)


def test_targets_flag_a_pole_at_one_that_no_input_moves():
    Phi = np.diag([1.0, 0.5])
    design = targets.target_design(Phi, np.array([[0.0], [1.0]]), np.ones((1, 2)))
    assert int(design.status) == jm.Status.SINGULAR
    assert np.all(np.isfinite(design.solution))
    unmeasured = targets.target_design(np.diag([0.5, 0.3]), np.ones((2, 1)), np.zeros((1, 2)))
    assert int(unmeasured.status) == jm.Status.SINGULAR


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


def _numpy_lqg(params, alpha, steps, target, state_input=lambda k: 0.0):
    """The nominal loop of eqs. 44–45 and 86 in NumPy: ``target(e_f, k)`` gives
    (x_s, u_s), ``state_input(k)`` what else enters plant and estimator (Γd d(k))."""
    Phi, Gamma, C, L, G = (np.asarray(M) for M in (params.Phi, params.Gamma, params.C, params.L, params.G))
    x, x_hat, e_f, us = np.zeros(Phi.shape[0]), np.zeros(Phi.shape[0]), np.zeros(C.shape[0]), []
    for k in range(steps):
        e = C @ x - C @ x_hat
        e_f = alpha * e_f + (1 - alpha) * e
        x_s, u_s = target(e_f, k)
        u = u_s - G @ (x_hat - x_s)
        us.append(u)
        x_hat = Phi @ x_hat + Gamma @ u + state_input(k) + L @ e
        x = Phi @ x + Gamma @ u + state_input(k)
    return np.array(us)


def _steady_state(Phi, Gamma, C_z, w_s, r_z):
    """(x_s, u_s) of x_s = Φ x_s + Γ u_s + w_s, C_z x_s = r_z (m = rows of C_z)."""
    n, m = Gamma.shape
    return np.split(np.linalg.solve(np.block([[np.eye(n) - Phi, -Gamma], [C_z, np.zeros((m, m))]]),
                                    np.concatenate([w_s, r_z])), [n])


def test_lqg_tracks_controlled_outputs_that_are_not_measured():
    """Example 1 (the CSTR, temperature measured, concentration controlled): the LQG's
    targets put z = C_r x on r. Against a NumPy loop of eqs. 44–45 and 86 with targets
    from x_s = Φ x_s + Γ u_s + L e_f, r = C_r x_s, and the concentration settles on its
    setpoint on the nominal plant; a model whose C_r is its C runs as one without C_r
    (its controlled output is measured and keeps the innovation bias), under mismatch."""
    model = plants.cstr(measured="temperature")
    Cr = np.asarray(model.Cr)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    noise = jm.Noise(1e-3 * np.eye(2), 1e-2 * np.eye(1))
    lqg = controllers.lqg_design(model, noise, Cr.T @ Cr, 0.1 * np.eye(1), 0.8)
    steps = 400  # the stable pole of the reactor, 0.955, is left slow
    setpoints = np.where(np.arange(steps)[:, None] >= 5, -0.05, 0.0)
    traj = simulate.closed_loop(model, controllers.lqg_step, lqg, controllers.lqg_init(lqg), jnp.zeros(2),
                                jnp.asarray(setpoints))
    L = np.asarray(lqg.L)
    ref = _numpy_lqg(lqg, 0.8, steps, lambda e_f, k: _steady_state(Phi, Gamma, Cr, L @ e_f, setpoints[k]))
    np.testing.assert_allclose(traj.u, ref, rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(traj.x[-1] @ Cr.T, setpoints[-1], atol=1e-6)
    measured = plants.cstr(measured="concentration")  # C_r = C
    plant = measured._replace(Phi=measured.Phi * 1.02, Gamma=measured.Gamma * 0.9)
    runs = [simulate.closed_loop(plant, controllers.lqg_step, p, controllers.lqg_init(p), jnp.zeros(2),
                                 jnp.asarray(setpoints)).u
            for p in (controllers.lqg_design(m, noise, Cr.T @ Cr, 0.1 * np.eye(1), 0.8)
                      for m in (measured, measured._replace(Cr=None)))]
    np.testing.assert_allclose(runs[0], runs[1], rtol=1e-12, atol=1e-14)


def test_lqg_feedforward_of_a_measured_disturbance_matches_a_numpy_loop():
    """lqg_design(feedforward=True): the estimator adds Γd d(k) and the targets solve
    x_s = Φ x_s + Γ u_s + L e_f + Γd d, r = C x_s + e_f (NumPy loop); a study feeds the
    design its disturbances the same way (also behind the saturating actuator)."""
    model = quadruple_tank()
    Gamma_d = 0.7 * np.asarray(model.Gamma)[:, ::-1]
    plant = model._replace(Gamma_d=jnp.asarray(Gamma_d))
    C, Phi, Gamma = (np.asarray(M) for M in (model.C, model.Phi, model.Gamma))
    lqg = controllers.lqg_design(plant, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), C.T @ C, 0.1 * np.eye(2), 0.9,
                                 feedforward=True)
    steps = 40
    d = np.where(np.arange(steps)[:, None] >= 10, np.array([0.3, -0.2]), 0.0)
    setpoints = np.where(np.arange(steps)[:, None] >= 5, np.array([0.5, -0.3]), 0.0)
    traj = simulate.closed_loop(plant, controllers.lqg_step, lqg, controllers.lqg_init(lqg), jnp.zeros(4),
                                jnp.asarray(setpoints), disturbances=jnp.asarray(d), measured=True)
    L = np.asarray(lqg.L)
    ref = _numpy_lqg(lqg, 0.9, steps,
                     lambda e_f, k: _steady_state(Phi, Gamma, C, L @ e_f + Gamma_d @ d[k], setpoints[k] - e_f),
                     lambda k: Gamma_d @ d[k])
    np.testing.assert_allclose(traj.u, ref, rtol=1e-8, atol=1e-10)
    quiet = jm.Noise(np.zeros((4, 4)), np.zeros((2, 2)))
    wide = (-1e3 * np.ones(2), 1e3 * np.ones(2))
    res = jm.run_study({"lqg": jm.saturated(jm.lqg_controller(lqg), wide)}, plant, quiet, setpoints, disturbances=d,
                       trajectories=True)
    np.testing.assert_allclose(res.u["lqg"][0, 0, 0, 0], traj.u, rtol=1e-10, atol=1e-12)
    with pytest.raises(ValueError, match="takes the measured disturbance d"):
        controllers.lqg_step(lqg, controllers.lqg_init(lqg), jnp.zeros(2), jnp.zeros(2))


def test_mpc_weighs_and_tracks_controlled_outputs_that_are_not_measured():
    """Example 1 with conventional MPC: predictions, weights and setpoints on the
    concentration z = C_r x while the temperature is measured. Against a NumPy loop that
    minimises the same cost over moves held after q, its predictions simulated from the
    state model with L e_f at every step (the concentration, unmeasured, carries no
    output offset); the concentration settles on its setpoint on the nominal plant. With
    output_bounds="measured" the bounds hold on the measured temperature."""
    model = plants.cstr(measured="temperature")
    C, Cr = np.asarray(model.C), np.asarray(model.Cr)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    p, q, w_du = 10, 3, 1e-3
    free = (np.full(1, -np.inf), np.full(1, np.inf))
    params = controllers.mpc_design(model, jm.Noise(1e-3 * np.eye(2), 1e-2 * np.eye(1)), p, q, np.eye(1),
                                    w_du * np.eye(1), np.eye(1), 0.8, free, free, free)
    steps = 250
    setpoints = np.where(np.arange(steps)[:, None] >= 5, -0.05, 0.0)
    traj = simulate.closed_loop(model, controllers.mpc_step, params, controllers.mpc_init(params), jnp.zeros(2),
                                jnp.asarray(setpoints))
    L = np.asarray(params.L)

    def predicted(x_hat, e_f, U):  # z(k+1…k+p) for moves U (held from q on)
        x, zs = x_hat, []
        for j in range(p):
            x = Phi @ x + Gamma @ U[min(j, q - 1)] + L @ e_f
            zs.append(Cr @ x)
        return np.concatenate(zs)

    D = np.eye(q) - np.eye(q, k=-1)  # moves of U from u(k-1): D U - e1 u(k-1)
    x, x_hat, e_f, u_prev, us = np.zeros(2), np.zeros(2), np.zeros(1), np.zeros(1), []
    for k in range(steps):
        e = C @ x - C @ x_hat
        e_f = 0.8 * e_f + 0.2 * e
        z0 = predicted(x_hat, e_f, np.zeros((q, 1)))
        S = np.stack([predicted(x_hat, e_f, np.eye(q)[i][:, None]) - z0 for i in range(q)], axis=1)
        rhs = np.concatenate([np.full(p, setpoints[k, 0]) - z0, np.sqrt(w_du) * np.eye(q)[0] * u_prev])
        U = np.linalg.lstsq(np.vstack([S, np.sqrt(w_du) * D]), rhs, rcond=None)[0]
        u = U[:1]
        us.append(u)
        x_hat, x, u_prev = Phi @ x_hat + Gamma @ u + L @ e, Phi @ x + Gamma @ u, u
    np.testing.assert_allclose(traj.u, np.array(us), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(traj.x[-1] @ Cr.T, setpoints[-1], atol=1e-6)
    # Bounds on the measured temperature instead: the QP bounds the predictions of
    # eq. 172 on C, and the nominal loop keeps the temperature under its (hard) bound.
    hot = (np.full(1, -np.inf), np.full(1, 0.6))
    bounded = controllers.mpc_design(model, jm.Noise(1e-3 * np.eye(2), 1e-2 * np.eye(1)), p, q, np.eye(1),
                                     w_du * np.eye(1), np.eye(1), 0.8, free, free, hot, soft_outputs=False,
                                     output_bounds="measured")
    measured = jm.innovation_bias_prediction(Phi, Gamma, C, p, q, L=bounded.L)
    for a, b in zip(bounded.bounds_prediction[:3], measured[:3]):
        np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
    traj = simulate.closed_loop(model, controllers.mpc_step, bounded, controllers.mpc_init(bounded), jnp.zeros(2),
                                jnp.asarray(setpoints))
    assert np.max(np.asarray(traj.y)) <= 0.6 + 1e-6 < np.max(np.asarray(traj.y)) + 1e-3  # active
    assert not np.any(np.asarray(traj.info.fallback))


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


def test_augmented_targets_reduce_to_eqs_116_to_119():
    model = quadruple_tank()
    Phi, Gamma, C = (np.asarray(M) for M in model[:3])
    design = targets.target_design(Phi, Gamma, C)
    Ku = C @ np.linalg.solve(np.eye(4) - Phi, Gamma)
    r, d = np.array([0.3, -0.2]), np.array([0.05, 0.1])
    x_s, u_s = targets.augmented_target(design, Gamma, C, np.zeros((4, 0)), np.eye(2), r, np.zeros(0), d)
    np.testing.assert_allclose(u_s, np.linalg.solve(Ku, r - d), rtol=1e-10)  # eq. 116
    np.testing.assert_allclose(x_s, np.linalg.solve(np.eye(4) - Phi, Gamma @ np.linalg.solve(Ku, r - d)),
                               rtol=1e-10)  # eq. 117
    x_s, u_s = targets.augmented_target(design, Gamma, C, Gamma, np.zeros((2, 0)), r, d, np.zeros(0))
    np.testing.assert_allclose(u_s, np.linalg.solve(Ku, r) - d, rtol=1e-10)  # eq. 118
    np.testing.assert_allclose(x_s, np.linalg.solve(np.eye(4) - Phi, Gamma @ np.linalg.solve(Ku, r)),
                               rtol=1e-10)  # eq. 119


UPPER_TANKS = np.array([[0.0, 0.0], [0.0, 0.0], [0.05, 0.0], [0.0, 0.05]])


def _disturbance_model(scheme):
    """The tank model with Γd on the upper tanks, augmented by ``scheme`` (eqs. 104–109)."""
    model = quadruple_tank()._replace(Gamma_d=jnp.asarray(UPPER_TANKS))
    noise = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
    build = {"output": jm.output_bias, "input": jm.input_bias, "disturbance": jm.disturbance_bias}[scheme]
    return build(model, noise, 0.1)


def _offset_run(step, params, init, steps=500):
    """Noise-free run under mismatch (slower tanks, weaker pumps) and an unmeasured step
    disturbance into the upper tanks at k = 150."""
    model = quadruple_tank()
    plant = model._replace(Phi=jnp.eye(4) + 0.9 * (model.Phi - jnp.eye(4)), Gamma=0.85 * model.Gamma,
                           Gamma_d=jnp.asarray(UPPER_TANKS))
    setpoints = jnp.tile(jnp.array([0.5, -0.3]), (steps, 1))
    d = jnp.where(jnp.arange(steps)[:, None] >= 150, jnp.array([1.0, -2.0]), 0.0)
    return simulate.closed_loop(plant, step, params, init, jnp.zeros(4), setpoints, disturbances=d)


@pytest.mark.parametrize("estimator", ["predictor", "filter"])
@pytest.mark.parametrize("scheme", ["output", "input", "disturbance"])
def test_state_augmentation_lqg_is_offset_free(scheme, estimator):
    aug = _disturbance_model(scheme)
    C = np.asarray(aug.model.C[:, :4])
    params = controllers.lqg_design(aug, None, C.T @ C, 0.1 * np.eye(2), estimator=estimator)
    assert int(params.status) == jm.Status.SOLVED
    traj = _offset_run(controllers.lqg_step, params, controllers.lqg_init(params))
    assert np.max(np.abs(np.asarray(traj.y[-1] - traj.r[-1]))) <= 1e-6 * 0.5
    assert np.max(np.abs(np.asarray(traj.y[160] - traj.r[160]))) > 1e-3  # the step did disturb it


def test_filter_form_lqg_is_offset_free_with_the_innovation_bias():
    model = quadruple_tank()
    C = np.asarray(model.C)
    params = controllers.lqg_design(model, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), C.T @ C, 0.1 * np.eye(2),
                                    0.9, estimator="filter")
    Lc, _, _ = jm.kalman_filter(model.Phi, model.C, 0.01 * np.eye(4), 1e-3 * np.eye(2))
    np.testing.assert_allclose(params.Lc, Lc, rtol=1e-10)
    traj = _offset_run(controllers.lqg_step, params, controllers.lqg_init(params))
    assert np.max(np.abs(np.asarray(traj.y[-1] - traj.r[-1]))) <= 1e-6 * 0.5


def test_filter_form_lqg_matches_a_numpy_loop_of_eqs_53_and_86():
    model = quadruple_tank()
    C = np.asarray(model.C)
    noise = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
    params = controllers.lqg_design(model, noise, C.T @ C, 0.1 * np.eye(2), 0.8, estimator="filter")
    steps = 40
    w, v = simulate.draw_noise(jax.random.PRNGKey(3), steps, 1e-3 * jnp.eye(4), 1e-4 * jnp.eye(2))
    setpoints = jnp.tile(jnp.array([0.4, 0.2]), (steps, 1))
    traj = simulate.closed_loop(model, controllers.lqg_step, params, controllers.lqg_init(params),
                                jnp.zeros(4), setpoints, w=w, v=v)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    G, _ = jm.lqr(Phi, Gamma, C.T @ C, 0.1 * np.eye(2))
    Lc, _, _ = jm.kalman_filter(Phi, C, noise.R1, noise.R2)
    Lc, G = np.asarray(Lc), np.asarray(G)
    L = Phi @ Lc  # the predictor gain implied by the filter for R12 = 0
    inv = np.linalg.inv(np.eye(4) - Phi)
    Ku = C @ inv @ Gamma
    x, x_pred, e_f = np.zeros(4), np.zeros(4), np.zeros(2)
    for k in range(steps):
        y = C @ x + np.asarray(v[k])
        e = y - C @ x_pred
        e_f = 0.8 * e_f + 0.2 * e
        x_filt = x_pred + Lc @ e  # eq. 53
        u_s = np.linalg.solve(Ku, np.array([0.4, 0.2]) - (C @ inv @ L + np.eye(2)) @ e_f)
        x_s = inv @ (Gamma @ u_s + L @ e_f) + Lc @ e_f  # where x̂(k|k) settles
        u = u_s - G @ (x_filt - x_s)
        np.testing.assert_allclose(traj.u[k], u, rtol=1e-8, atol=1e-11)
        x_pred = Phi @ x_filt + Gamma @ u
        x = Phi @ x + Gamma @ u + np.asarray(w[k])


def test_an_augmented_model_takes_no_separate_noise_or_alpha():
    aug = _disturbance_model("output")
    with pytest.raises(ValueError, match="noise=None and alpha=None"):
        controllers.lqg_design(aug, aug.noise, np.eye(4), np.eye(2))
    with pytest.raises(ValueError, match="estimator"):
        controllers.lqg_design(aug, None, np.eye(4), np.eye(2), estimator="smoother")


@pytest.mark.parametrize("scheme, w_inf", [("output", np.eye(2)), ("input", np.eye(2)), ("disturbance", np.eye(2)),
                                           ("input", None)], ids=["output", "input", "disturbance", "input-eq155"])
def test_state_augmentation_mpc_is_offset_free_within_input_bounds(scheme, w_inf):
    """MPC on the augmented predictions (eqs. 142–145) with input and rate bounds; with
    w_inf=None its terminal state weight (eq. 155) aims at the target of the estimated
    disturbance states."""
    aug = _disturbance_model(scheme)
    box = (-3.0 * np.ones(2), 3.0 * np.ones(2))
    params = controllers.mpc_design(aug, None, 12, 3, np.eye(2), 0.1 * np.eye(2), w_inf, None, box,
                                    (-0.5 * np.ones(2), 0.5 * np.ones(2)), (np.full(2, -np.inf), np.full(2, np.inf)))
    assert params.prediction.S_x.shape == (24, 4 + 2)
    traj = _offset_run(controllers.mpc_step, params, controllers.mpc_init(params))
    assert not np.any(np.asarray(traj.info.fallback))
    assert np.max(np.abs(np.asarray(traj.y[-1] - traj.r[-1]))) <= 1e-6 * 0.5
    assert np.all(np.abs(np.asarray(traj.u)) <= 3 + 1e-9)


def _tank_rates_numpy(h, volts):
    """The quadruple-tank ODE (Johansson 2000), written out for the reference loop."""
    A, a, g, (k1, k2), (g1, g2) = [28.0, 32.0, 28.0, 32.0], [0.071, 0.057, 0.071, 0.057], 981.0, \
        (3.33, 3.35), (0.70, 0.60)
    q = [a[i] * np.sqrt(2 * g * max(h[i], 0.0)) for i in range(4)]
    return np.array([(-q[0] + q[2] + g1 * k1 * volts[0]) / A[0], (-q[1] + q[3] + g2 * k2 * volts[1]) / A[1],
                     (-q[2] + (1 - g2) * k2 * volts[1]) / A[2], (-q[3] + (1 - g1) * k1 * volts[0]) / A[3]])


def test_nonlinear_plant_step_matches_a_numpy_loop_and_innovation_bias_removes_the_offset():
    tank = plants.quadruple_tank_nonlinear()
    params = _design(quadruple_tank(), 0.9)
    steps = 300
    setpoints = jnp.tile(jnp.array([1.0, 0.6]), (steps, 1))
    traj = simulate.closed_loop(quadruple_tank(), controllers.lqg_step, params, controllers.lqg_init(params),
                                jnp.zeros(4), setpoints, plant_step=tank.step, plant_output=tank.output)
    h = np.asarray(tank.x_eq, float).copy()
    for k in range(20):
        np.testing.assert_allclose(traj.x[k], h - tank.x_eq, rtol=1e-9, atol=1e-12)
        volts = tank.u_eq + np.asarray(traj.u[k])
        for _ in range(10):  # RK4, ten steps per 5 s sample
            s1 = _tank_rates_numpy(h, volts)
            s2 = _tank_rates_numpy(h + 0.25 * s1, volts)
            s3 = _tank_rates_numpy(h + 0.25 * s2, volts)
            s4 = _tank_rates_numpy(h + 0.5 * s3, volts)
            h = h + 0.5 / 6 * (s1 + 2 * s2 + 2 * s3 + s4)
    np.testing.assert_allclose(traj.y[:20], 0.5 * np.asarray(traj.x[:20, :2]), rtol=1e-12)
    assert np.max(np.abs(np.asarray(traj.y[-1] - traj.r[-1]))) <= 1e-6


def test_vmapped_closed_loop_traces_a_batching_rule_once():
    """A controller state that starts shared by the runs (its init has no run axis) is
    batched from the first step, so vmap batches the loop's step once: a phase run by
    ``unless`` is traced twice (unbatched, then by its batching rule), not three times."""
    from jaxmpc._batching import unless

    traces = []

    def phase(y):
        traces.append(1)
        return -y

    def step(params, state, y, r):
        u = unless(jnp.all(jnp.abs(y) > 1e9), phase, jnp.zeros_like(y), y)
        return u, state + u, None

    plant = jm.LinearModel(0.5 * jnp.eye(1), jnp.eye(1), jnp.eye(1))
    noise = jax.random.normal(jax.random.PRNGKey(0), (4, 5, 1))

    def run(v):
        return simulate.closed_loop(plant, step, None, jnp.zeros(1), jnp.ones(1), jnp.zeros((5, 1)), v=v)

    traj = jax.vmap(run)(noise)
    assert len(traces) == 2
    # The loop itself, against a Python loop: u = -y, y = x + v, x ← 0.5 x + u.
    for i in range(4):
        x = 1.0
        for k in range(5):
            y = x + float(noise[i, k, 0])
            np.testing.assert_allclose(traj.u[i, k, 0], -y, rtol=1e-12)
            x = 0.5 * x - y


@pytest.mark.fast_path("vmap_rules")
def test_vmapped_closed_loop_of_a_jaxmpc_step_scans_the_vmapped_step(dtype, monkeypatch):
    """Under ``vmap`` over runs, ``closed_loop`` with one of jaxmpc's steps (a function
    that closes over no traced value) is one scan of the step vmapped over the runs: the
    MPC's dual active-set step is traced once, by its work queue, where ``vmap`` of the
    scan, taken for a step that closes over its design, traces the loop's body for one
    run first (a second trace). Both give the same trajectories. The
    QP method is "dual" in both dtypes ("auto" is "dual" for a float64 design; the
    float32 interior point behind it is tested in test_qp)."""
    from jaxmpc.qp import dual

    case = plants.quadruple_tank_case()
    model = jax.tree_util.tree_map(lambda a: np.asarray(a, dtype), case.model)
    params = jm.mpc_design(model, jm.Noise(0.01 * np.eye(4, dtype=dtype), 1e-3 * np.eye(2, dtype=dtype)), 6, 2,
                           np.eye(2, dtype=dtype), 0.1 * np.eye(2, dtype=dtype), np.eye(2, dtype=dtype), 0.9,
                           case.u_bounds, case.du_bounds, case.y_bounds)
    traced = []
    step = dual._dual_step
    monkeypatch.setattr(dual, "_dual_step", lambda *a, **k: traced.append(1) or step(*a, **k))
    v = 0.03 * jax.random.normal(jax.random.PRNGKey(2), (3, 8, 2), dtype)
    setpoints = np.tile(np.array([2.0, 1.6], dtype), (8, 1))

    def run(controller):
        return jax.jit(jax.vmap(lambda v: simulate.closed_loop(model, controller, params, jm.mpc_init(params),
                                                               np.zeros(4, dtype), setpoints, v=v)))

    fast = run(functools.partial(jm.mpc_step, qp_method="dual"))(v)
    assert len(traced) == 1
    traced.clear()
    plain = run(lambda p, s, y, r: jm.mpc_step(params, s, y, r, qp_method="dual"))(v)
    assert len(traced) == 2
    tol = 1e-10 if dtype == np.float64 else 1e-4
    for a, b in zip((fast.u, fast.y, fast.x), (plain.u, plain.y, plain.x)):
        np.testing.assert_allclose(a, b, rtol=tol, atol=tol)
    assert np.all(np.asarray(fast.info.qp_status) == 0) and not np.allclose(fast.u[:, -1], fast.u[:, 0])


def test_gradient_linearises_the_closed_loop_once_and_matches_differences(dtype):
    """The carry starts without tangents (a given x0, an integer state) and gains them at
    the first step; ``closed_loop`` gives it tangents from the start, so that JAX
    linearises the scan once: a custom VJP in the step has its forward pass traced once,
    not once more per linearisation. The gradient equals central differences."""
    forwards = []

    @jax.custom_vjp
    def feedback(k, e):
        return -k * e

    def forward(k, e):
        forwards.append(1)
        return -k * e, (k, e)

    feedback.defvjp(forward, lambda res, g: (-jnp.sum(g * res[1]), -res[0] * g))

    def step(k, count, y, r):
        return feedback(k, y - r), count + 1, None

    plant = jm.LinearModel(*(0.9 ** i * jnp.eye(1, dtype=dtype) for i in (1, 0, 0)))
    setpoints = jnp.ones((6, 1), dtype)

    def cost(k):
        traj = simulate.closed_loop(plant, step, k, jnp.int32(0), jnp.zeros(1, dtype), setpoints)
        return jnp.sum((traj.x - setpoints) ** 2)

    k = dtype(0.5)
    value, grad = jax.value_and_grad(cost)(k)
    assert len(forwards) == 1 and grad.dtype == dtype
    h = 1e-6 if dtype == np.float64 else 1e-2  # a central difference: O(h^2) truncation
    fd = (cost(k + dtype(h)) - cost(k - dtype(h))) / dtype(2 * h)
    np.testing.assert_allclose(grad, fd, rtol=1e-7 if dtype == np.float64 else TOL[dtype]["grad"])

    def plain(k):  # the same loop without the custom VJP, in forward mode
        traj = simulate.closed_loop(plant, lambda k, c, y, r: (-k * (y - r), c + 1, None), k, jnp.int32(0),
                                    jnp.zeros(1, dtype), setpoints)
        return jnp.sum((traj.x - setpoints) ** 2)

    np.testing.assert_allclose(jax.jvp(plain, (k,), (dtype(1),))[1], grad, rtol=1e-10 if dtype == np.float64 else 1e-5)


def test_gradient_with_respect_to_the_initial_state_alone(dtype):
    """Differentiated with respect to x0 alone (the plant, the gain and the setpoints
    constant: only the carry has tangents; the parameters hold a Python number and a
    name), the loop's gradient equals central differences, in reverse and forward mode."""
    plant = jm.LinearModel(*(np.asarray(0.9 ** i * np.eye(2), dtype) for i in (1, 0, 0)))
    setpoints = jnp.ones((6, 2), dtype)

    def step(params, count, y, r):
        return -params["k"] * (y - r), count + 1, None

    def cost(x0):
        traj = simulate.closed_loop(plant, step, {"k": 0.5, "name": "proportional"}, jnp.int32(0), x0, setpoints)
        return jnp.sum((traj.x - setpoints) ** 2)

    x0 = jnp.array([0.3, -0.2], dtype)
    grad = jax.grad(cost)(x0)
    h = 1e-6 if dtype == np.float64 else 1e-2  # quadratic in x0: the difference's error is rounding alone
    fd = [(cost(x0 + dtype(h) * e) - cost(x0 - dtype(h) * e)) / dtype(2 * h) for e in np.eye(2, dtype=dtype)]
    rtol = 1e-7 if dtype == np.float64 else TOL[dtype]["grad"]
    np.testing.assert_allclose(grad, fd, rtol=rtol)
    np.testing.assert_allclose(jax.jvp(cost, (x0,), (jnp.array([1.0, 0.0], dtype),))[1], grad[0], rtol=rtol)


@pytest.mark.fast_path("vmap_rules")
def test_gradient_of_a_vmapped_mpc_loop_traces_the_qp_forward_once():
    """The same for the scan of the vmapped step (jaxmpc's MPC, under ``vmap`` over
    runs): the dual active-set step is traced by the loop's work queue and once more in
    the QP's forward pass, 2 times; a second linearisation of the scan would trace the
    forward pass again. Traced only, not compiled."""
    from jaxmpc.qp import dual

    case = plants.quadruple_tank_case()
    params = jm.mpc_design(case.model, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), 6, 2, np.eye(2),
                           0.1 * np.eye(2), np.eye(2), 0.9, case.u_bounds, case.du_bounds, case.y_bounds)
    traced = []
    step = dual._dual_step
    v = 0.03 * jax.random.normal(jax.random.PRNGKey(2), (3, 8, 2))

    def cost(scale):
        def run(v):
            return simulate.closed_loop(case.model, jm.mpc_step, params, jm.mpc_init(params), np.zeros(4),
                                        scale * np.tile(np.array([2.0, 1.6]), (8, 1)), v=v).x
        return jnp.sum(jax.vmap(run)(v) ** 2)

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(dual, "_dual_step", lambda *a, **k: traced.append(1) or step(*a, **k))
        jax.make_jaxpr(jax.value_and_grad(cost))(1.0)
    assert len(traced) == 2


def test_vmapped_closed_loop_scans_shared_inputs_once():
    """Under ``vmap`` over initial states alone, the scan of the vmapped step takes the
    inputs the runs share (setpoints, zero noise) as they are, with no copy per run (a
    study of many runs and long horizons would hold one), and each run equals its own
    loop."""
    model = quadruple_tank()
    params = _design(model, 0.9)
    steps, runs = 12, 5
    setpoints = np.tile(np.array([0.3, 0.1]), (steps, 1))
    x0 = np.random.default_rng(3).normal(size=(runs, 4))

    def run(x):
        return simulate.closed_loop(model, controllers.lqg_step, params, controllers.lqg_init(params), x,
                                    setpoints).u

    jaxpr = jax.make_jaxpr(jax.vmap(run))(x0).jaxpr
    scans = [e for e in jaxpr.eqns if e.primitive.name == "scan"]
    assert len(scans) == 1
    scan = scans[0]
    xs = scan.invars[scan.params["num_consts"] + scan.params["num_carry"]:]
    assert xs and all(v.aval.shape[0] == steps and runs not in v.aval.shape[1:] for v in xs)
    batch = jax.jit(jax.vmap(run))(x0)
    for i in range(runs):
        np.testing.assert_allclose(batch[i], run(x0[i]), rtol=1e-10, atol=1e-12)


def test_draw_noise_has_the_given_covariances(dtype):
    """Sample covariances of a long draw against R1 (correlated) and R2 (singular: one
    direction without noise), within sampling error, in the requested dtype."""
    rng = np.random.default_rng(5)
    F = rng.normal(size=(3, 3))
    R1 = (F @ F.T + 0.1 * np.eye(3)).astype(dtype)
    R2 = (np.outer([1.0, 2.0], [1.0, 2.0])).astype(dtype)
    steps = 20_000
    w, v = simulate.draw_noise(jax.random.PRNGKey(7), steps, R1, R2)
    assert w.shape == (steps, 3) and v.shape == (steps, 2) and w.dtype == dtype and v.dtype == dtype
    scale = 5 / np.sqrt(steps)  # five standard errors of a sample covariance, relative to its size
    np.testing.assert_allclose(np.cov(np.asarray(w, np.float64).T), R1, atol=scale * np.max(np.abs(R1)))
    np.testing.assert_allclose(np.cov(np.asarray(v, np.float64).T), R2, atol=scale * np.max(np.abs(R2)))
    np.testing.assert_allclose(np.asarray(v) @ np.array([2.0, -1.0]), 0.0, atol=1e-3)  # the null direction
