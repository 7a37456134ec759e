"""Batched QP throughput against OSQP looped from Python (a first, partial benchmark).

    python benchmarks/bench_qp.py [--batch 1000]

Problems: 10 variables and 60 two-sided rows (the size of the condensed MPC QP of the
QP issue), one shared (H, A) with many (f, lower, upper) — the closed-loop / Monte
Carlo case — with about a third of the rows active. jaxmpc: ``qp_setup`` once, then a
vmapped ``qp_solve`` (float64). OSQP: set up once, ``update(q, l, u)`` and solve per
problem, at eps 1e-4 and 1e-6, warm start on. Accuracy: max relative objective gap to
OSQP at eps 1e-9 with polishing. Compile time is reported apart.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import osqp  # noqa: E402
import scipy.sparse as sp  # noqa: E402

import jaxmpc as jm  # noqa: E402
from _util import time_compiled  # noqa: E402


def problems(rng, batch, n=10, m=60):
    M = rng.normal(size=(n, n))
    H = M @ M.T / n + 0.1 * np.eye(n)
    A = rng.normal(size=(m, n))
    F = 3.0 * rng.normal(size=(batch, n))
    centre = rng.normal(size=(batch, n)) @ A.T * 0.3
    width = rng.uniform(0.2, 1.0, size=(batch, m))
    return H, A, F, centre - width, centre + width


def osqp_loop(H, A, F, L, U, eps, polish=False):
    solver = osqp.OSQP()
    solver.setup(sp.csc_matrix(np.triu(H)), F[0], sp.csc_matrix(A), L[0], U[0], eps_abs=eps,
                 eps_rel=eps, verbose=False, polishing=polish, warm_starting=True)
    xs = []
    t0 = time.perf_counter()
    for f, lo, up in zip(F, L, U):
        solver.update(q=f, l=lo, u=up)
        xs.append(solver.solve().x)
    return (time.perf_counter() - t0) / len(F), np.array(xs)


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--batch", type=int, default=1000)
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    H, A, F, L, U = problems(rng, args.batch)
    objective = lambda X: 0.5 * np.einsum("bi,ij,bj->b", X, H, X) + np.einsum("bi,bi->b", F, X)  # noqa: E731
    _, X_ref = osqp_loop(H, A, F, L, U, 1e-9, polish=True)
    ref = objective(X_ref)

    setup = jm.qp_setup(H, A, L[0], U[0])
    solve = jax.jit(jax.vmap(lambda f, lo, up: jm.qp_solve(setup, f, lo, up)))
    compile_s, run_s = time_compiled(solve, F, L, U, repeats=3)
    sol = solve(F, L, U)
    gap = np.max(np.abs(objective(np.asarray(sol.x)) - ref) / np.maximum(1, np.abs(ref)))
    rows = [("jaxmpc qp_solve (vmap)", run_s / args.batch, gap,
             f"compile {compile_s:.1f} s, {int(np.sum(np.asarray(sol.status) == 0))} solved, "
             f"iterations median {np.median(sol.iterations):.0f} max {np.max(sol.iterations)}")]
    for eps in (1e-4, 1e-6):
        per, X = osqp_loop(H, A, F, L, U, eps)
        rows.append((f"OSQP loop eps {eps:g}", per, np.max(np.abs(objective(X) - ref) / np.maximum(1, np.abs(ref))), ""))
    base = rows[0][1]
    print(f"{'solver':<26}{'QPs/s':>10}{'us/QP':>9}{'vs jaxmpc':>11}{'max obj gap':>13}")
    for name, per, gap, note in rows:
        print(f"{name:<26}{1 / per:>10.0f}{per * 1e6:>9.1f}{per / base:>10.2f}x{gap:>13.1e}  {note}")


if __name__ == "__main__":
    main()
