"""Condensed MPC QPs taken from closed-loop runs (shared by the QP benchmarks).

Quadruple tank (n = 4, m = 2, r = 2), p = 20, q = 5, innovation-bias predictions with
the Kalman predictor gain, bounds on u, Δu and all predicted y: 10 variables and 60
two-sided rows. Each run steps the setpoints and adds process and measurement noise;
the controller in the loop is OSQP at eps 1e-8, and every step's (F, lower, upper) is
kept, so the set contains the states a closed loop actually visits, with constraints
active and inactive.
"""

import numpy as np
import osqp
import scipy.sparse as sp

import jaxmpc as jm
from jaxmpc import prediction as pr
from jaxmpc.plants import quadruple_tank

P, Q = 20, 5
U_BOUNDS = (-np.array([1.5, 1.5]), np.array([1.5, 1.5]))
DU_BOUNDS = (-np.array([0.3, 0.3]), np.array([0.3, 0.3]))
Y_BOUNDS = (-np.array([2.5, 2.5]), np.array([2.5, 2.5]))


def design(model=None, p=P, q=Q):
    model = model or quadruple_tank()
    Phi, Gamma, C = (np.asarray(M) for M in model[:3])
    L = np.asarray(jm.kalman_predictor(Phi, C, 0.01 * np.eye(4), 1e-3 * np.eye(2))[0])
    pred = pr.innovation_bias_prediction(Phi, Gamma, C, p, q, L=L)
    weights = pr.mpc_weights(np.eye(2), 0.1 * np.eye(2), np.eye(2), p, q)
    H = np.asarray(pr.mpc_hessian(pred, weights))
    A = np.asarray(pr.mpc_constraint_matrix(pred))
    return (Phi, Gamma, C, L), pred, weights, H, A


def closed_loop_qps(runs, steps, seed=0, model=None, p=P, q=Q, bounds=(U_BOUNDS, DU_BOUNDS, Y_BOUNDS)):
    """(H, A, F, lower, upper) with F, lower, upper of shape (runs·steps, ·), for the
    MPC of ``model`` (default the nominal quadruple tank) with horizons p and q and
    ``bounds`` on (u, Δu, y), each a (low, high) pair or None (unbounded)."""
    (Phi, Gamma, C, L), pred, weights, H, A = design(model, p, q)
    bounds = [b if b is not None else (-np.full(2, np.inf), np.full(2, np.inf)) for b in bounds]
    rng = np.random.default_rng(seed)
    solver = osqp.OSQP()
    F0 = np.zeros(H.shape[0])
    lo0, up0 = (np.asarray(b) for b in pr.mpc_constraint_bounds(
        pred, np.zeros(4), np.zeros(2), np.zeros(2), *bounds))
    solver.setup(sp.csc_matrix(np.triu(H)), F0, sp.csc_matrix(A), lo0, up0, eps_abs=1e-8,
                 eps_rel=1e-8, verbose=False, polishing=False, max_iter=20000)
    Fs, los, ups = [], [], []
    for _ in range(runs):
        x = rng.normal(scale=0.5, size=4)
        x_hat = np.zeros(4)
        e_f = np.zeros(2)
        u_prev = np.zeros(2)
        r = rng.uniform(-2.5, 2.5, size=2)
        for k in range(steps):
            if k % 50 == 49:
                r = rng.uniform(-2.5, 2.5, size=2)
            y = C @ x + rng.normal(scale=0.03, size=2)
            e = y - C @ x_hat
            e_f = 0.9 * e_f + 0.1 * e
            R = np.tile(r, p)
            F = np.asarray(pr.mpc_linear_term(pred, weights, x_hat, e_f, u_prev, R))
            lo, up = (np.asarray(b) for b in pr.mpc_constraint_bounds(
                pred, x_hat, e_f, u_prev, *bounds))
            Fs.append(F)
            los.append(lo)
            ups.append(up)
            solver.update(q=F, l=lo, u=up)
            res = solver.solve()
            u = res.x[:2] if res.info.status_val in (1, 2) else u_prev
            x_hat = Phi @ x_hat + Gamma @ u + L @ e
            x = Phi @ x + Gamma @ u + rng.normal(scale=0.02, size=4)
            u_prev = u
    return H, A, np.array(Fs), np.array(los), np.array(ups)
