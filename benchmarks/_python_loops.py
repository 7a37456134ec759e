"""The benchmark's closed loop written in Python around DAQP or OSQP, as a user would
write it, with NumPy alone (no JAX): ``bench_closed_loop.py`` times it beside jaxmpc's
loop, and ``bench_compile.py``'s ``daqp_script`` runs it in a process that never imports
JAX. ``params`` holds the MPC design's arrays (``Phi``, ``Gamma``, ``C``, ``L``,
``prediction``, ``weights``), as jaxmpc's design or a NumPy copy of it."""

import time

import daqp
import numpy as np
import osqp
import scipy.sparse as sp

P, Q = 20, 5
U_B = (-1.5 * np.ones(2), 1.5 * np.ones(2))
DU_B = (-0.3 * np.ones(2), 0.3 * np.ones(2))
Y_B = (-2.5 * np.ones(2), 2.5 * np.ones(2))


def python_loop(params, setpoints, w, v, solver, repeats=3):
    """(median seconds per run-step over ``repeats`` passes, Y, U, statuses) of the
    closed loop a user would write around ``solver`` ("osqp" or "daqp"); each pass sets
    the solver up afresh."""
    times = []
    for _ in range(repeats):
        per, Y, U, statuses = _python_pass(params, setpoints, w, v, solver)
        times.append(per)
    return float(np.median(times)), Y, U, statuses


def _osqp_solver(H, A, lower, upper):
    """solve(F, lower, upper) -> (x or None where OSQP certified infeasibility, status):
    one OSQP set-up, vectors updated, warm start, eps 1e-6."""
    solver = osqp.OSQP()
    solver.setup(sp.csc_matrix(np.triu(H)), np.zeros(H.shape[0]), sp.csc_matrix(A), lower, upper,
                 eps_abs=1e-6, eps_rel=1e-6, verbose=False, polishing=False, warm_starting=True)

    def solve(F, lo, up):
        solver.update(q=F, l=lo, u=up)
        res = solver.solve(raise_error=False)
        # Use OSQP's iterate unless it certified infeasibility (as a user would).
        return (None if res.info.status_val in (-3, -4, 3, 4) else res.x), res.info.status

    return solve


def _daqp_solver(H, A, lower, upper):
    """solve(F, lower, upper) -> (x or None unless DAQP solved it, exit flag): DAQP, warm
    started from the previous solve's multipliers (its active set)."""
    last = {"lam": None}

    def solve(F, lo, up):
        x, _, flag, info = daqp.solve(H, F, A, up, lo, dual_start=last["lam"])
        last["lam"] = info["lam"] if flag > 0 else None
        return (x if flag > 0 else None), flag

    return solve


def _python_pass(params, setpoints, w, v, solver):
    Phi, Gamma, C, L = (np.asarray(M) for M in (params.Phi, params.Gamma, params.C, params.L))
    S_x, S_u, S_d, Lam, Lam0 = (np.asarray(M) for M in params.prediction[:5])
    W_E, W_U = (np.asarray(M) for M in params.weights)
    H = 2 * (S_u.T @ W_E @ S_u + Lam.T @ W_U @ Lam)
    A = np.vstack([np.eye(2 * Q), Lam, S_u])
    lo_u, hi_u = np.tile(U_B[0], Q), np.tile(U_B[1], Q)
    lo_du, hi_du = np.tile(DU_B[0], Q), np.tile(DU_B[1], Q)
    lo_y, hi_y = np.tile(Y_B[0], P), np.tile(Y_B[1], P)
    solve = {"osqp": _osqp_solver, "daqp": _daqp_solver}[solver](
        H, A, np.concatenate([lo_u, lo_du, lo_y]), np.concatenate([hi_u, hi_du, hi_y]))
    runs, steps = setpoints.shape[:2]
    Y, U = np.zeros((runs, steps, 2)), np.zeros((runs, steps, 2))
    statuses = {}
    t0 = time.perf_counter()
    for i in range(runs):
        x, x_hat, e_f, u_prev = np.zeros(4), np.zeros(4), np.zeros(2), np.zeros(2)
        for k in range(steps):
            y = C @ x + v[i, k]
            e = y - C @ x_hat
            e_f = 0.9 * e_f + 0.1 * e
            free = S_x @ x_hat + S_d @ e_f
            F = -2 * (S_u.T @ W_E @ (np.tile(setpoints[i, k], P) - free) + Lam.T @ W_U @ Lam0 @ u_prev)
            shift = Lam0 @ u_prev
            sol, status = solve(F, np.concatenate([lo_u, lo_du + shift, lo_y - free]),
                                np.concatenate([hi_u, hi_du + shift, hi_y - free]))
            statuses[status] = statuses.get(status, 0) + 1
            u = u_prev if sol is None else sol[:2]
            Y[i, k], U[i, k] = y, u
            x_hat = Phi @ x_hat + Gamma @ u + L @ e
            x = Phi @ x + Gamma @ u + w[i, k]
            u_prev = u
    return (time.perf_counter() - t0) / (runs * steps), Y, U, statuses
