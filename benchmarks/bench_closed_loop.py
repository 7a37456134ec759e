"""Constrained MPC closed loop: DAQP and OSQP in a Python loop against the jaxmpc batched loop.

    python benchmarks/bench_closed_loop.py [--runs 100] [--steps 100]

Quadruple tank, n = 4, m = 2, r = 2, p = 20, q = 5, bounds on u, Δu and y, Kalman
predictor, process and measurement noise, setpoint changes. The Python loops are what a
user would write: DAQP (dual active set in C) warm-started from the previous
multipliers, and one OSQP set-up with its vectors updated each step, warm start (eps 1e-6).
jaxmpc runs all runs at once as ``vmap`` of one ``lax.scan`` (float64), and the
unconstrained closed-form law (eq. 187) in the same loop gives the floor, and the
default soft-output controller is timed too; the three jaxmpc loops run in turn,
``REPEATS`` times each, so that their ratios compare runs under the same machine load.
Printed: median time per run-step, ratios, compile time apart, and the mean
closed-loop cost of each.
"""

import argparse
import time

import daqp
import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import osqp  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import controllers, simulate  # noqa: E402
from jaxmpc.plants import quadruple_tank  # noqa: E402
from _util import time_interleaved  # noqa: E402

P, Q = 20, 5
U_B = (-1.5 * np.ones(2), 1.5 * np.ones(2))
DU_B = (-0.3 * np.ones(2), 0.3 * np.ones(2))
Y_B = (-2.5 * np.ones(2), 2.5 * np.ones(2))
NOISE = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
REPEATS = 5  # timed runs of each jaxmpc loop, taken in turn (medians)


def scenario(runs, steps, seed=0):
    rng = np.random.default_rng(seed)
    change = np.arange(steps) // 50
    levels = rng.uniform(-2.0, 2.0, size=(runs, change.max() + 1, 2))
    setpoints = levels[:, change]
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    w, v = jax.vmap(lambda k: simulate.draw_noise(k, steps, 1e-4 * jnp.eye(4), 1e-4 * jnp.eye(2)))(keys)
    return setpoints, np.asarray(w), np.asarray(v)


def cost(y, u, r):
    return np.mean(np.sum((y - r) ** 2, axis=(-1, -2)) + 0.1 * np.sum(np.diff(u, axis=-2) ** 2, axis=(-1, -2)))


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


def design(soft):
    """The benchmark's MPC, with hard or soft output bounds."""
    return controllers.mpc_design(quadruple_tank(), NOISE, P, Q, np.eye(2), 0.1 * np.eye(2), np.eye(2), 0.9,
                                  U_B, DU_B, Y_B, soft_outputs=soft)


def batched(step, ctrl_params, init_params, jit=jax.jit):
    """The closed loop over runs, compiled by ``jit``: (setpoints, w, v) -> trajectories."""
    plant = quadruple_tank()

    def run(r, w_i, v_i):
        return simulate.closed_loop(plant, step, ctrl_params, controllers.mpc_init(init_params),
                                    jnp.zeros(4), r, w=w_i, v=v_i)
    return jit(jax.vmap(run))


def jaxmpc_loop(params, setpoints, w, v, jit=jax.jit):
    """The hard- (or soft-) output MPC loop over all runs, compiled by ``jit`` and run once."""
    return jax.block_until_ready(batched(controllers.mpc_step, params, params, jit)(setpoints, w, v))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=100)
    parser.add_argument("--steps", type=int, default=100)
    args = parser.parse_args()
    setpoints, w, v = scenario(args.runs, args.steps)
    params, soft_params = design(False), design(True)
    gains = controllers.mpc_unconstrained_gains(params)

    # The Python loops first: XLA's CPU threads keep spinning for a while after a batched
    # run and slow a loop timed right after it.
    peers = []
    for solver, note in (("daqp", "warm start (multipliers)"), ("osqp", "eps 1e-6, warm start")):
        per, Y, U, statuses = python_loop(params, setpoints, w, v, solver)
        peers.append((f"{solver.upper()} Python loop", per, cost(Y, U, setpoints), f"{note}, {statuses}"))
    rows = []
    n = args.runs * args.steps
    loops = [("jaxmpc hard outputs", controllers.mpc_step, params, params),
             ("jaxmpc unconstrained", controllers.mpc_unconstrained_step, (params, gains), params),
             ("jaxmpc soft outputs", controllers.mpc_step, soft_params, soft_params)]
    fns = [batched(step, ctrl, init) for _, step, ctrl, init in loops]
    times = time_interleaved(fns, setpoints, w, v, repeats=REPEATS)
    for (label, *_), fn, (compile_s, run_s) in zip(loops, fns, times):
        traj = fn(setpoints, w, v)
        fallbacks = int(np.sum(np.asarray(traj.info.fallback)))
        rows.append((label, run_s / n, cost(np.asarray(traj.y), np.asarray(traj.u), setpoints),
                     f"compile {compile_s:.1f} s, fallbacks {fallbacks}"))
    rows += peers
    daqp_t, osqp_t = peers[0][1], peers[1][1]
    print("DAQP, OSQP and 'hard outputs' solve the same QPs; 'soft outputs' (the jaxmpc default) adds a slack")
    print(f"{args.runs} runs x {args.steps} steps, float64")
    print(f"{'loop':<24}{'us/run-step':>13}{'DAQP / this':>13}{'OSQP / this':>13}{'mean cost':>12}")
    for label, t, c, note in rows:
        print(f"{label:<24}{t * 1e6:>13.2f}{daqp_t / t:>12.1f}x{osqp_t / t:>12.1f}x{c:>12.5f}  {note}")
    print(f"hard-output step / unconstrained step: {rows[0][1] / rows[1][1]:.0f}x; "
          f"cost gap jaxmpc (hard) vs DAQP: {abs(rows[0][2] - peers[0][2]) / peers[0][2]:.1e}, "
          f"vs OSQP: {abs(rows[0][2] - peers[1][2]) / peers[1][2]:.1e} relative")


if __name__ == "__main__":
    main()
