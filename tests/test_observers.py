"""The observers besides the Kalman gains (notes §2.2, eqs. 10–16; eq. 65; eq. 66): pole
placement against scipy.signal.place_poles, a given gain (an identified innovations
model) and the open-loop observer in the LQG and MPC designs, against NumPy loops."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal
from conftest import TOL

import jaxmpc as jm
from jaxmpc import plants


def _siso(seed, n=3):
    rng = np.random.default_rng(seed)
    Phi = rng.normal(size=(n, n))
    Phi *= 1.1 / np.max(np.abs(np.linalg.eigvals(Phi)))  # unstable, as an observer must handle
    return Phi, rng.normal(size=(n, 1)), rng.normal(size=(1, n))


def test_pole_placement_of_one_output_is_scipys_gain(dtype):
    """One output: L is unique, scipy.signal.place_poles(Φᵀ, Cᵀ, poles).gain_matrixᵀ;
    batched over pole sets with vmap."""
    tol = TOL[dtype]["design"] * (1 if dtype == np.float64 else 10)
    poles = np.array([[0.2, 0.3, 0.4], [0.5, 0.1 + 0.2j, 0.1 - 0.2j], [-0.3, 0.0, 0.6]])
    for seed in range(3):
        Phi, _, C = _siso(seed)
        want = np.stack([scipy.signal.place_poles(Phi.T, C.T, p).gain_matrix.T for p in poles])
        sol = jm.solve_pole_placement(Phi.astype(dtype), C.astype(dtype), poles[1])
        assert int(sol.status) == jm.Status.SOLVED
        np.testing.assert_allclose(sol.L, want[1], rtol=tol, atol=tol)
        batched = jax.vmap(lambda p: jm.solve_pole_placement(Phi, C, p))(jnp.asarray(poles))
        np.testing.assert_allclose(batched.L, want, rtol=1e-8, atol=1e-10)


def test_pole_placement_with_several_outputs_places_the_poles():
    """Several outputs (the quadruple tank): the eigenvalues of Φ − L C are the poles
    (numpy.linalg.eigvals); a mode of one eigenvalue seen twice cannot be placed by a
    rank-one gain and is flagged; bad poles are refused."""
    model = plants.quadruple_tank()
    Phi, C = np.asarray(model.Phi), np.asarray(model.C)
    poles = np.array([0.3, 0.4 + 0.2j, 0.4 - 0.2j, 0.5])
    sol = jm.solve_pole_placement(Phi, C, poles)
    assert int(sol.status) == jm.Status.SOLVED
    np.testing.assert_allclose(np.sort_complex(np.linalg.eigvals(Phi - np.asarray(sol.L) @ C)),
                               np.sort_complex(poles), atol=1e-8)
    twin = jm.solve_pole_placement(0.9 * np.eye(2), np.eye(2), np.array([0.1, 0.2]))
    assert int(twin.status) == jm.Status.SINGULAR and np.all(np.asarray(twin.L) == 0)
    with pytest.raises(ValueError, match="conjugate pairs"):
        jm.solve_pole_placement(Phi, C, np.array([0.3, 0.4 + 0.2j, 0.4, 0.5]))
    with pytest.raises(ValueError, match="vector of 4 entries"):
        jm.solve_pole_placement(Phi, C, np.array([0.3, 0.5]))


def _numpy_lqg(Phi, Gamma, C, G, L, alpha, setpoint, steps, plant_Phi):
    """Eqs. 44–45, 95, 100–103 and 86 in NumPy with the targets of numpy.linalg.solve."""
    n, m = Gamma.shape
    x, x_hat, e_f, us = np.zeros(n), np.zeros(n), np.zeros(C.shape[0]), []
    for _ in range(steps):
        e = C @ x - C @ x_hat
        e_f = alpha * e_f + (1 - alpha) * e
        z = np.linalg.solve(np.block([[np.eye(n) - Phi, -Gamma], [C, np.zeros((C.shape[0], m))]]),
                            np.concatenate([L @ e_f, setpoint - e_f]))
        u = z[n:] - G @ (x_hat - z[:n])
        us.append(u)
        x_hat = Phi @ x_hat + Gamma @ u + L @ e
        x = plant_Phi @ x + Gamma @ u
    return np.array(us)


def test_lqg_with_a_given_gain_pole_placement_or_the_open_loop_observer_matches_numpy():
    """An identified innovations model (eqs. 10–16): the Kalman gain of its noise
    (noise_from_innovations) is its own L, and observer=L gives the same design. Pole
    placement gives scipy's gain; the open-loop observer L = 0 (eq. 66). Each loop, on a
    plant with 5% faster dynamics, against NumPy."""
    model = plants.quadruple_tank()
    Phi, Gamma, C = (np.asarray(M) for M in model[:3])
    kalman = jm.kalman_predictor(Phi, C, 0.01 * np.eye(4), 1e-3 * np.eye(2))[0]
    L_id = np.asarray(kalman)
    innovations = jm.noise_from_innovations(L_id, 1e-3 * np.eye(2))
    np.testing.assert_allclose(jm.kalman_predictor(Phi, C, *innovations)[0], L_id, rtol=1e-7, atol=1e-10)
    Wx, Wu, alpha, steps = C.T @ C, 0.1 * np.eye(2), 0.9, 60
    plant = model._replace(Phi=jnp.asarray(np.eye(4) + 1.05 * (Phi - np.eye(4))))
    setpoint = np.array([0.5, -0.3])
    poles = np.array([0.5, 0.55, 0.6, 0.65])
    for observer, L in ((L_id, L_id), (jm.Poles(poles), None), ("open_loop", np.zeros((4, 2)))):
        params = jm.lqg_design(model, None, Wx, Wu, alpha, observer=observer)
        assert int(params.status) == jm.Status.SOLVED
        if L is None:  # placed: its poles, and the loop with that L
            np.testing.assert_allclose(np.sort(np.linalg.eigvals(Phi - np.asarray(params.L) @ C).real), poles,
                                       atol=1e-8)
            L = np.asarray(params.L)
        np.testing.assert_allclose(params.L, L, rtol=1e-12, atol=1e-14)
        traj = jm.closed_loop(plant, jm.lqg_step, params, jm.lqg_init(params), jnp.zeros(4),
                              jnp.tile(setpoint, (steps, 1)))
        ref = _numpy_lqg(Phi, Gamma, C, np.asarray(params.G), L, alpha, setpoint, steps, np.asarray(plant.Phi))
        np.testing.assert_allclose(traj.u, ref, rtol=1e-7, atol=1e-9)


def test_observers_in_the_mpc_designs_and_their_checks():
    """mpc_design and state_space_mpc_design take the same observers (no noise needed);
    an unstable Φ − L C is flagged, as L = 0 on an unstable plant; bad observers and the
    filter form with one are refused before tracing."""
    model = plants.quadruple_tank()
    Phi, C = np.asarray(model.Phi), np.asarray(model.C)
    case = plants.quadruple_tank_case()
    L = jm.solve_pole_placement(Phi, C, np.array([0.5, 0.55, 0.6, 0.65])).L
    mpc = jm.mpc_design(model, None, 10, 2, np.eye(2), 0.1 * np.eye(2), None, 0.9, case.u_bounds, case.du_bounds,
                        case.y_bounds, observer=L)
    ss = jm.state_space_mpc_design(model, None, 10, 2, C.T @ C, 0.1 * np.eye(2), None, 0.9, case.u_bounds,
                                   case.du_bounds, observer=L)
    for params in (mpc, ss):
        assert int(params.status) == jm.Status.SOLVED
        np.testing.assert_allclose(params.L, L, rtol=1e-12, atol=1e-14)
    bad = jm.mpc_design(model, None, 10, 2, np.eye(2), 0.1 * np.eye(2), None, 0.9, case.u_bounds, case.du_bounds,
                        case.y_bounds, observer=-10.0 * np.ones((4, 2)))
    assert int(bad.status) == jm.Status.NOT_STABILIZABLE
    reactor = plants.cstr()
    lost = jm.lqg_design(reactor, None, np.eye(2), np.eye(1), 0.9, observer="open_loop")
    assert int(lost.status) == jm.Status.NOT_STABILIZABLE
    for observer, match in (("luenberger", "observer must be one of"), (np.ones((3, 2)), "observer must have shape"),
                            (jm.Poles(np.array([0.1, 0.2])), "vector of 4 entries")):
        with pytest.raises(ValueError, match=match):
            jm.lqg_design(model, None, C.T @ C, np.eye(2), 0.9, observer=observer)
    with pytest.raises(ValueError, match="estimator='filter' needs the Kalman filter"):
        jm.lqg_design(model, None, C.T @ C, np.eye(2), 0.9, observer=L, estimator="filter")
    with pytest.raises(ValueError, match="noise is required with a LinearModel and a Kalman observer"):
        jm.lqg_design(model, None, C.T @ C, np.eye(2), 0.9)
