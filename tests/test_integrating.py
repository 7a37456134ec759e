"""Integrating plants (a pole of Φ at 1): a tank level and a double integrator. Their
targets come from the equality system of the steady state, not from (I − Φ)⁻¹, so LQG
(both estimators, innovation and input bias), conventional MPC with the terminal cost
and the state-space MPC track and reject an input step without offset. Checked against
NumPy loops whose targets solve that square system with numpy.linalg.solve."""

import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc as jm

PLANTS = {  # (Φ, Γ, C), one input and one output
    "tank": (np.array([[1.0, 0.5], [0.0, 0.8]]), np.array([[0.0], [0.2]]), np.array([[1.0, 0.0]])),
    "double_integrator": (np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]]), np.array([[1.0, 0.0]])),
}
STEPS, STEP_AT, SETPOINT, INPUT_STEP = 300, 120, 1.0, -0.3
NOISE = jm.Noise(1e-3 * np.eye(2), 1e-2 * np.eye(1))
BOUNDS = (-5.0 * np.ones(1), 5.0 * np.ones(1))


def _model(name):
    Phi, Gamma, C = PLANTS[name]
    return jm.LinearModel(Phi, Gamma, C, Gamma_d=Gamma)  # the input step enters like u


def _kkt_target(Phi, Gamma, C, w_s, y_target):
    """(x_s, u_s) of (I − Φ) x_s − Γ u_s = w_s, C x_s = y_target, by numpy.linalg.solve."""
    n = Phi.shape[0]
    z = np.linalg.solve(np.block([[np.eye(n) - Phi, -Gamma], [C, np.zeros((1, 1))]]),
                        np.concatenate([w_s, y_target]))
    return z[:n], z[n:]


def _run(model, step, params, init):
    setpoints = np.full((STEPS, 1), SETPOINT)
    d = np.where(np.arange(STEPS)[:, None] >= STEP_AT, INPUT_STEP, 0.0)
    return jm.closed_loop(model, step, params, init, jnp.zeros(2), jnp.asarray(setpoints), disturbances=jnp.asarray(d))


def _assert_offset_free(traj, tol=1e-6):
    y = np.asarray(traj.y)[:, 0]
    assert abs(y[STEP_AT - 1] - SETPOINT) <= tol  # tracks the setpoint
    assert abs(y[STEP_AT + 10] - SETPOINT) > 1e-3  # the step did disturb it
    assert abs(y[-1] - SETPOINT) <= tol  # and is rejected


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_innovation_bias_lqg_on_an_integrating_plant_matches_a_numpy_loop(name):
    """Eqs. 44–45, 95, 100–103 and 86 with the KKT targets, in NumPy, under an input step."""
    model = _model(name)
    Phi, Gamma, C = PLANTS[name]
    alpha = 0.8
    params = jm.lqg_design(model, NOISE, C.T @ C, 0.1 * np.eye(1), alpha)
    assert int(params.status) == jm.Status.SOLVED
    traj = _run(model, jm.lqg_step, params, jm.lqg_init(params))
    G, L = np.asarray(params.G), np.asarray(params.L)
    x, x_hat, e_f, us = np.zeros(2), np.zeros(2), np.zeros(1), []
    for k in range(STEPS):
        e = C @ x - C @ x_hat
        e_f = alpha * e_f + (1 - alpha) * e
        x_s, u_s = _kkt_target(Phi, Gamma, C, L @ e_f, SETPOINT - e_f)
        u = u_s - G @ (x_hat - x_s)
        us.append(u)
        x_hat = Phi @ x_hat + Gamma @ u + L @ e
        x = Phi @ x + Gamma @ (u + (INPUT_STEP if k >= STEP_AT else 0.0))
    np.testing.assert_allclose(np.asarray(traj.u), np.array(us), rtol=1e-7, atol=1e-9)
    _assert_offset_free(traj)


@pytest.mark.parametrize("name", sorted(PLANTS))
@pytest.mark.parametrize("estimator", ["predictor", "filter"])
def test_lqg_with_an_input_bias_rejects_an_input_step(name, estimator):
    model = _model(name)
    C = PLANTS[name][2]
    weights = (C.T @ C, 0.1 * np.eye(1))
    for design in (jm.lqg_design(model, NOISE, *weights, 0.8, estimator=estimator),
                   jm.lqg_design(jm.input_bias(model, NOISE, 1e-3), None, *weights, estimator=estimator)):
        assert int(design.status) == jm.Status.SOLVED
        _assert_offset_free(_run(model, jm.lqg_step, design, jm.lqg_init(design)))


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_an_output_bias_on_an_integrating_plant_is_flagged(name):
    """The level and an output bias are indistinguishable at steady state (the augmented
    model is not detectable): the design says so instead of leaving an offset unnoticed."""
    model, C = _model(name), PLANTS[name][2]
    lqg = jm.lqg_design(jm.output_bias(model, NOISE, 1e-3), None, C.T @ C, 0.1 * np.eye(1))
    assert int(lqg.status) == jm.Status.NOT_STABILIZABLE
    mpc = jm.mpc_design(jm.output_bias(model, NOISE, 1e-3), None, 10, 2, np.eye(1), 0.1 * np.eye(1), np.eye(1),
                        None, BOUNDS, BOUNDS, BOUNDS)
    assert int(mpc.status) == jm.Status.NOT_STABILIZABLE
    assert int(jm.disturbance_status(jm.output_bias(jm.plants.quadruple_tank(), jm.Noise(np.eye(4), np.eye(2)),
                                                    1e-3))) == jm.Status.SOLVED


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_mpc_with_the_terminal_cost_on_an_integrating_plant_is_offset_free(name):
    model = _model(name)
    for w_inf in (None, np.eye(1)):
        params = jm.mpc_design(model, NOISE, 20, 3, np.eye(1), 0.1 * np.eye(1), w_inf, 0.8, BOUNDS, BOUNDS, BOUNDS)
        assert int(params.status) == jm.Status.SOLVED
        traj = _run(model, jm.mpc_step, params, jm.mpc_init(params))
        assert not np.any(np.asarray(traj.info.fallback))
        _assert_offset_free(traj, 1e-5)


@pytest.mark.parametrize("name", sorted(PLANTS))
def test_state_space_mpc_on_an_integrating_plant_has_the_kkt_targets(name):
    """Eqs. 197–199 with loose bounds: the target QP's (x_s, u_s) is the steady state of
    numpy.linalg.solve for each e_f of the loop, and the loop is offset-free."""
    model = _model(name)
    Phi, Gamma, C = PLANTS[name]
    params = jm.state_space_mpc_design(model, NOISE, 20, 3, C.T @ C + 1e-3 * np.eye(2), 0.1 * np.eye(1), None, 0.8,
                                       BOUNDS, BOUNDS)
    assert int(params.status) == jm.Status.SOLVED
    traj = _run(model, jm.state_space_mpc_step, params, jm.state_space_mpc_init(params))
    L = np.asarray(params.L)
    e_f = np.zeros(1)
    for k in range(0, STEPS, 37):  # e_f(k) from the innovations the loop saw
        e_f = np.zeros(1)
        for e in np.asarray(traj.info.e)[:k + 1]:
            e_f = 0.8 * e_f + 0.2 * e
        x_s, u_s = _kkt_target(Phi, Gamma, C, L @ e_f, SETPOINT - e_f)
        np.testing.assert_allclose(np.asarray(traj.info.x_s[k]), x_s, rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(np.asarray(traj.info.u_s[k]), u_s, rtol=1e-6, atol=1e-8)
    _assert_offset_free(traj, 1e-5)


TARGET_CASES = {  # (Φ, Γ, C, input bound) with a pole at 1: more inputs than outputs, and fewer
    "more_inputs": (PLANTS["tank"][0], np.array([[0.0, 0.1], [0.2, 0.0]]), np.array([[1.0, 0.0]]), 0.017),
    "fewer_inputs": (np.array([[1.0, 0.5, 0.3], [0.0, 0.8, 0.0], [0.0, 0.0, 0.6]]),
                     np.array([[0.0, 0.0], [0.2, 0.0], [0.0, 0.3]]), np.eye(3), 0.2),
}


@pytest.mark.parametrize("case", sorted(TARGET_CASES))
def test_constrained_targets_of_an_integrating_plant_against_cvxpy(case):
    """Eqs. 197–203 with binding input bounds, posed by cvxpy/Clarabel in (x_s, u_s) with
    the steady state as equalities: m > r, the least-weighted input that meets the
    setpoint; m < r, the bounded weighted least squares of the outputs."""
    import cvxpy as cp

    Phi, Gamma, C, bound = TARGET_CASES[case]
    (n, m), r = Gamma.shape, C.shape[0]
    rng = np.random.default_rng(m)
    L = 0.1 * rng.normal(size=(n, r))
    W = np.diag([1.0, 2.0, 0.5])[:max(m, r), :max(m, r)]
    setpoint, e_f = np.array([1.0, 0.4, -0.3])[:r], 0.2 * rng.normal(size=r)
    hi = np.full(m, bound)
    target = jm.constrained_target_design(Phi, Gamma, C, L, (-hi, hi), W)
    x_s, u_s, status = jm.constrained_target(target, Gamma, setpoint, e_f)
    x, u = cp.Variable(n), cp.Variable(m)
    steady = [(np.eye(n) - Phi) @ x - Gamma @ u == L @ e_f, u >= -hi, u <= hi]
    if m > r:
        problem = cp.Problem(cp.Minimize(cp.quad_form(u, W)), steady + [C @ x + e_f == setpoint])
    else:
        problem = cp.Problem(cp.Minimize(cp.quad_form(C @ x + e_f - setpoint, W)), steady)
    problem.solve(solver=cp.CLARABEL)
    assert int(status) == jm.Status.SOLVED
    np.testing.assert_allclose(u_s, u.value, atol=1e-6)
    np.testing.assert_allclose(x_s, x.value, atol=1e-5)
    assert np.max(np.abs(u.value)) > bound - 1e-6  # a bound binds
