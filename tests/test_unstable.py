"""Open-loop unstable plants: Example 1's reactor at its documented steady state (the
middle one, a saddle) and conventional MPC with the LQ terminal cost that stabilises it
under input bounds, against a cvxpy/Clarabel loop of the same finite-horizon problem."""

import cvxpy as cp
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.optimize
import scipy.signal

import jaxmpc as jm
from jaxmpc import plants

# Henson–Seborg CSTR: V, q, C_Af, T_f, k0, E/R, ΔH, ρC_p, UA, T_c
V, Q, CAF, TF, K0, ER, DH, RHOCP, UA, TC = 100.0, 100.0, 1.0, 350.0, 7.2e10, 8750.0, -5e4, 239.0, 5e4, 300.0


def _rates(x, Tc=TC):
    """dC_A/dt and dT/dt of the nonlinear reactor."""
    CA, T = x
    k = K0 * np.exp(-ER / T)
    return np.array([Q / V * (CAF - CA) - k * CA,
                     Q / V * (TF - T) + (-DH) / RHOCP * k * CA + UA / (V * RHOCP) * (Tc - T)])


@pytest.mark.parametrize("steady_state, T_ref", [("low", 324.5), ("middle", 350.0), ("high", 369.7)])
def test_cstr_is_linearised_at_each_steady_state(steady_state, T_ref):
    """The steady state found by scipy's fsolve near T_ref, its Jacobian by central
    differences and scipy.signal.cont2discrete give the model's Φ and Γ."""
    T0 = T_ref
    CA0 = Q * CAF / (Q + V * K0 * np.exp(-ER / T0))
    x_s = scipy.optimize.fsolve(_rates, [CA0, T0], xtol=1e-13)
    h = np.array([1e-7, 1e-5])
    A = np.stack([(_rates(x_s + h[i] * e) - _rates(x_s - h[i] * e)) / (2 * h[i]) for i, e in enumerate(np.eye(2))],
                 axis=1)
    B = ((_rates(x_s, TC + 1e-4) - _rates(x_s, TC - 1e-4)) / 2e-4)[:, None]
    Phi, Gamma = scipy.signal.cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), 0.1, method="zoh")[:2]
    model = plants.cstr(steady_state=steady_state)
    np.testing.assert_allclose(model.Phi, Phi, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(model.Gamma, Gamma, rtol=1e-5, atol=1e-9)
    assert abs(x_s[1] - T_ref) < 0.1
    radius = np.max(np.abs(np.linalg.eigvals(Phi)))
    assert (radius < 1.0) == (steady_state == "low")
    if steady_state == "middle":  # Example 1: C_A ≈ 0.5 mol/L at 350 K
        assert abs(x_s[0] - 0.5) < 1e-3


def test_mpc_with_the_terminal_cost_stabilises_the_unstable_cstr_under_bounds():
    """Eq. 151 with the LQ cost-to-go on [x̂(k+p|k) − x_s; u(k+p−1|k) − u_s] as terminal
    weight (P from scipy.linalg.solve_discrete_are), input and move bounds, predictions
    x̂(k+j+1|k) = Φ x̂ + Γ u + L e_f (concentration controlled, temperature measured),
    targets from numpy.linalg.solve: each move from cvxpy/Clarabel. The bounds bind while
    the setpoint step is taken, and the reactor settles on it."""
    model = plants.cstr(measured="temperature")
    C, Cr = np.asarray(model.C), np.asarray(model.Cr)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    p, q, w_e, w_du, alpha, u_max, du_max = 15, 3, 1.0, 1e-3, 0.8, 4.0, 2.0
    bounds = lambda v: (np.full(1, -v), np.full(1, v))  # noqa: E731
    params = jm.mpc_design(model, jm.Noise(np.diag([1e-6, 1e-2]), np.array([[1e-2]])), p, q, w_e * np.eye(1),
                           w_du * np.eye(1), None, alpha, bounds(u_max), bounds(du_max), bounds(np.inf))
    assert int(params.status) == jm.Status.SOLVED
    steps = 100
    setpoints = np.where(np.arange(steps)[:, None] >= 3, -0.1, 0.0)
    traj = jm.closed_loop(model, jm.mpc_step, params, jm.mpc_init(params), jnp.zeros(2), jnp.asarray(setpoints))

    L = np.asarray(params.L)
    A_xi = np.block([[Phi, Gamma], [np.zeros((1, 2)), np.eye(1)]])
    B_xi = np.vstack([Gamma, np.eye(1)])
    P = scipy.linalg.solve_discrete_are(A_xi, B_xi, scipy.linalg.block_diag(w_e * Cr.T @ Cr, np.zeros((1, 1))),
                                        w_du * np.eye(1))
    # One cvxpy problem, its data as parameters (x̂, L e_f, r, the target, u(k−1)), solved each step.
    x_hat_p, Le_p, r_p, s_p, u_prev_p = (cp.Parameter(k) for k in (2, 2, 1, 3, 1))
    U = cp.Variable(q)
    cost, state = 0, x_hat_p
    for j in range(p):
        state = Phi @ state + Gamma[:, 0] * U[min(j, q - 1)] + Le_p
        if j < p - 1:
            cost += w_e * cp.sum_squares(Cr @ state - r_p)
    moves = cp.hstack([U[0] - u_prev_p[0], U[1:] - U[:-1]])
    w, V = np.linalg.eigh(P)  # the terminal cost as ‖F v‖² with Fᵀ F = P, which keeps the problem DPP
    F = np.sqrt(np.clip(w, 0.0, None))[:, None] * V.T
    cost += w_du * cp.sum_squares(moves) + cp.sum_squares(F @ cp.hstack([state - s_p[:2], U[q - 1] - s_p[2]]))
    problem = cp.Problem(cp.Minimize(cost), [cp.abs(U) <= u_max, cp.abs(moves) <= du_max])
    x, x_hat, e_f, u_prev, us = np.zeros(2), np.zeros(2), np.zeros(1), np.zeros(1), []
    for k in range(steps):
        e = C @ x - C @ x_hat
        e_f = alpha * e_f + (1 - alpha) * e
        r = setpoints[k]
        s = np.linalg.solve(np.block([[np.eye(2) - Phi, -Gamma], [Cr, np.zeros((1, 1))]]),
                            np.concatenate([L @ e_f, r]))
        x_hat_p.value, Le_p.value, r_p.value, s_p.value, u_prev_p.value = x_hat, L @ e_f, r, s, u_prev
        problem.solve(solver=cp.CLARABEL)
        u = np.array([U.value[0]])
        us.append(u)
        x_hat, x, u_prev = Phi @ x_hat + Gamma @ u + L @ e, Phi @ x + Gamma @ u, u
    us = np.array(us)
    np.testing.assert_allclose(np.asarray(traj.u), us, atol=1e-4)  # the QP tolerances, through an unstable pole
    assert np.max(np.abs(us)) > u_max - 1e-6  # the input bound binds
    np.testing.assert_allclose(np.asarray(traj.x[-1]) @ Cr.T, setpoints[-1], atol=1e-4)
