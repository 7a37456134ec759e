"""Batched DARE / LQR / Kalman-predictor design against scipy and python-control loops.

    python benchmarks/bench_design.py [--batch 10000] [--loop 300]

Times, in one run and float64: jaxmpc's vmapped ``solve_dare``, ``solve_lqr`` and
``solve_kalman_predictor`` over B plants, against ``scipy.linalg.solve_discrete_are``
and ``control.dlqr`` called in a Python loop (on the first ``--loop`` plants, per-plant
time). Compile time is reported apart; run times are medians over repeats. Accuracy
is the largest relative error against scipy over the looped plants.
"""

import argparse

import jax

jax.config.update("jax_enable_x64", True)

import control  # noqa: E402
import numpy as np  # noqa: E402
import scipy.linalg as sla  # noqa: E402

import jaxmpc as jm  # noqa: E402
from _util import time_compiled, time_loop  # noqa: E402


def plants(rng, batch, n, m, r):
    A = rng.normal(size=(batch, n, n))
    A *= rng.uniform(0.5, 1.3, size=(batch, 1, 1)) / np.max(np.abs(np.linalg.eigvals(A)), axis=1)[:, None, None]
    B = rng.normal(size=(batch, n, m))
    C = rng.normal(size=(batch, r, n))
    return A, B, C


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=10000)
    parser.add_argument("--loop", type=int, default=300)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    print(f"{'case':<24}{'compile s':>10}{'jaxmpc us':>11}{'scipy us':>10}{'ratio':>8}"
          f"{'dlqr us':>9}{'ratio':>8}{'max rel err':>13}")
    for n, m in [(4, 2), (10, 3)]:
        r = m
        A, B, C = plants(rng, args.batch, n, m, r)
        Q, R = np.eye(n), np.eye(m)
        R1, R2 = np.eye(n), 0.1 * np.eye(r)
        loop = range(min(args.loop, args.batch))

        dare_b = jax.jit(jax.vmap(lambda A, B: jm.solve_dare(A, B, Q, R)))
        lqr_b = jax.jit(jax.vmap(lambda A, B: jm.solve_lqr(A, B, Q, R)))
        kf_b = jax.jit(jax.vmap(lambda A, C: jm.solve_kalman_predictor(A, C, R1, R2)))

        cases = [
            ("dare", dare_b, (A, B), lambda i: sla.solve_discrete_are(A[i], B[i], Q, R),
             lambda i: control.dlqr(A[i], B[i], Q, R), lambda sol, i: sol.X[i]),
            ("lqr", lqr_b, (A, B), lambda i: sla.solve_discrete_are(A[i], B[i], Q, R),
             lambda i: control.dlqr(A[i], B[i], Q, R), lambda sol, i: sol.S[i]),
            ("kalman_predictor", kf_b, (A, C), lambda i: sla.solve_discrete_are(A[i].T, C[i].T, R1, R2),
             lambda i: control.dlqe(A[i], np.eye(n), C[i], R1, R2), lambda sol, i: sol.P[i]),
        ]
        for name, fn, fargs, scipy_fn, ctrl_fn, pick in cases:
            # The Python loops first: XLA's CPU threads keep spinning for a while after a
            # batched run and slow a loop timed right after it (scipy at n = 10 read 2-3x slow).
            scipy_us = time_loop(scipy_fn, [(i,) for i in loop]) * 1e6
            ctrl_us = time_loop(ctrl_fn, [(i,) for i in loop]) * 1e6
            compile_s, run_s = time_compiled(fn, *fargs)
            sol = fn(*fargs)
            per_plant = run_s / args.batch * 1e6
            err = max(float(np.max(np.abs(pick(sol, i) - scipy_fn(i))) / np.max(np.abs(scipy_fn(i))))
                      for i in loop)
            solved = int(np.sum(np.asarray(sol.status) == 0))
            label = f"{name} n={n} m={m}"
            print(f"{label:<24}{compile_s:>10.2f}{per_plant:>11.2f}{scipy_us:>10.1f}"
                  f"{scipy_us / per_plant:>7.1f}x{ctrl_us:>9.1f}{ctrl_us / per_plant:>7.1f}x"
                  f"{err:>13.1e}   ({solved}/{args.batch} solved)")


if __name__ == "__main__":
    main()
