"""Constrained MPC closed loop: DAQP and OSQP in a Python loop against the jaxmpc batched loop.

    python benchmarks/bench_closed_loop.py [--runs 100] [--steps 100] [--peer-runs K]

Quadruple tank, n = 4, m = 2, r = 2, p = 20, q = 5, bounds on u, Δu and y, Kalman
predictor, process and measurement noise, setpoint changes. The Python loops are what a
user would write: DAQP (dual active set in C) warm-started from the previous
multipliers, and one OSQP set-up with its vectors updated each step, warm start (eps 1e-6).
jaxmpc runs all runs at once as ``vmap`` of one ``lax.scan`` (float64), and the
unconstrained closed-form law (eq. 187) in the same loop gives the floor, and the
default soft-output controller is timed too. Each is compiled by ``jax.jit``; the hard
and unconstrained loops also by ``jaxmpc.jit`` with ``split_batch``, as ``run_study``
compiles a study's chunks: the runs split into one part per core, run at once. "No bound
active" is the split hard loop with every bound 100 times wider: it forms and solves
its QPs but never takes a dual step, so it times the QP step's fixed path. The jaxmpc
loops run in turn, ``REPEATS`` times each, so that their ratios compare runs under the
same machine load. ``--peer-runs K`` runs the Python loops over the first K runs alone:
their time per run-step does not depend on the batch, which may then be as large as a
study's chunk (10,000 runs of 100 steps). Printed: median time per run-step, ratios,
compile time apart, and the mean closed-loop cost of each (over the Python loops'
runs); then DAQP's loop against each hard-output loop in ``PAIRS`` pairs timed in turn
(the median and range of their ratios), the hard loop's dual steps per QP, and the hard
step over the unconstrained one under each compilation.
"""

import argparse
import functools

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import controllers, simulate  # noqa: E402
from jaxmpc.plants import quadruple_tank  # noqa: E402
from _python_loops import DU_B, P, Q, U_B, Y_B, python_loop  # noqa: E402
from _util import paired_ratios, time_interleaved  # noqa: E402

NOISE = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
REPEATS = 5  # timed runs of each jaxmpc loop, taken in turn (medians)
PAIRS = 5  # DAQP loop / hard-output loop pairs timed in turn


def scenario(runs, steps, seed=0):
    rng = np.random.default_rng(seed)
    change = np.arange(steps) // 50
    levels = rng.uniform(-2.0, 2.0, size=(runs, change.max() + 1, 2))
    setpoints = levels[:, change]
    keys = jax.random.split(jax.random.PRNGKey(seed), runs)
    # Compiled once: eager under vmap, each operation of the draw would compile apart (seconds).
    draw = jm.jit(jax.vmap(lambda k: simulate.draw_noise(k, steps, 1e-4 * jnp.eye(4), 1e-4 * jnp.eye(2))), level=0)
    w, v = draw(keys)
    return setpoints, np.asarray(w), np.asarray(v)


def cost(y, u, r):
    return np.mean(np.sum((y - r) ** 2, axis=(-1, -2)) + 0.1 * np.sum(np.diff(u, axis=-2) ** 2, axis=(-1, -2)))


def design(soft, widen=1.0):
    """The benchmark's MPC, with hard or soft output bounds, all bounds ``widen`` times as wide."""
    u_b, du_b, y_b = ((widen * low, widen * high) for low, high in (U_B, DU_B, Y_B))
    return controllers.mpc_design(quadruple_tank(), NOISE, P, Q, np.eye(2), 0.1 * np.eye(2), np.eye(2), 0.9,
                                  u_b, du_b, y_b, soft_outputs=soft)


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
    parser.add_argument("--peer-runs", type=int, default=None,
                        help="run the Python loops over the first K runs alone (default: all)")
    args = parser.parse_args()
    setpoints, w, v = scenario(args.runs, args.steps)
    peer_runs = min(args.peer_runs or args.runs, args.runs)
    peer_args = (setpoints[:peer_runs], w[:peer_runs], v[:peer_runs])
    params, soft_params = design(False), design(True)
    wide = design(False, widen=100.0)  # the QPs of the hard loop's fixed path alone: no dual step
    gains = controllers.mpc_unconstrained_gains(params)

    # The Python loops first: XLA's CPU threads keep spinning for a while after a batched
    # run and slow a loop timed right after it.
    peers = []
    for solver, note in (("daqp", "warm start (multipliers)"), ("osqp", "eps 1e-6, warm start")):
        per, Y, U, statuses = python_loop(params, *peer_args, solver)
        peers.append((f"{solver.upper()} Python loop", per, cost(Y, U, peer_args[0]), f"{note}, {statuses}"))
    rows = []
    n = args.runs * args.steps
    split = functools.partial(jm.jit, split_batch=True)  # run_study's compilation of a chunk
    loops = [("jaxmpc hard outputs", controllers.mpc_step, params, params, jax.jit),
             ("jaxmpc unconstrained", controllers.mpc_unconstrained_step, (params, gains), params, jax.jit),
             ("jaxmpc soft outputs", controllers.mpc_step, soft_params, soft_params, jax.jit),
             ("hard, split by core", controllers.mpc_step, params, params, split),
             ("unconstrained, split", controllers.mpc_unconstrained_step, (params, gains), params, split),
             ("hard, no bound active", controllers.mpc_step, wide, wide, split)]
    fns = [batched(step, ctrl, init, jit) for _, step, ctrl, init, jit in loops]
    times = time_interleaved(fns, setpoints, w, v, repeats=REPEATS)
    for (label, *_), fn, (compile_s, run_s) in zip(loops, fns, times):
        traj = fn(setpoints, w, v)
        if fn is fns[0]:
            steps = np.asarray(traj.info.qp_iterations)  # the hard loop's dual steps per QP
        fallbacks = int(np.sum(np.asarray(traj.info.fallback)))
        rows.append((label, run_s / n, cost(*(np.asarray(a)[:peer_runs] for a in (traj.y, traj.u, setpoints))),
                     f"compile {compile_s:.1f} s, fallbacks {fallbacks}"))
    rows += peers
    daqp_t, osqp_t = peers[0][1], peers[1][1]
    print("DAQP, OSQP and 'hard outputs' solve the same QPs; 'soft outputs' (the jaxmpc default) adds a slack")
    print(f"{args.runs} runs x {args.steps} steps, float64; the Python loops and the mean costs over the first "
          f"{peer_runs} runs")
    print(f"{'loop':<24}{'us/run-step':>13}{'DAQP / this':>13}{'OSQP / this':>13}{'mean cost':>12}")
    for label, t, c, note in rows:
        print(f"{label:<24}{t * 1e6:>13.2f}{daqp_t / t:>12.1f}x{osqp_t / t:>12.1f}x{c:>12.5f}  {note}")
    daqp_pass = lambda: python_loop(params, *peer_args, "daqp", repeats=1)[0]  # noqa: E731
    for label, fn in (("jaxmpc hard outputs", fns[0]), ("hard, split by core", fns[3])):
        ratios = paired_ratios(daqp_pass, fn, (setpoints, w, v), n, repeats=PAIRS)
        print(f"DAQP loop / {label}, paired in turn ({PAIRS} pairs): median {np.median(ratios):.1f}x "
              f"(range {min(ratios):.1f}-{max(ratios):.1f})")
    print(f"dual steps per QP of the hard loop: none in {np.mean(steps == 0):.0%}, mean {steps.mean():.2f}, "
          f"largest {steps.max()}")
    print(f"hard-output step / unconstrained step: {rows[0][1] / rows[1][1]:.1f}x (jax.jit), "
          f"{rows[3][1] / rows[4][1]:.1f}x (split by core); "
          f"cost gap jaxmpc (hard) vs DAQP: {abs(rows[0][2] - peers[0][2]) / peers[0][2]:.1e}, "
          f"vs OSQP: {abs(rows[0][2] - peers[1][2]) / peers[1][2]:.1e} relative")


if __name__ == "__main__":
    main()
