"""Batched QP throughput against DAQP and OSQP looped from Python and the JAX QP solvers.

    python benchmarks/bench_qp.py [--runs 5] [--steps 200] [--peer-tol 1e-6] [--skip-peers]
                                  [--plants 20]
    python benchmarks/bench_qp.py --scaling [--steps 200]
    python benchmarks/bench_qp.py --box [--runs 5] [--steps 200]
    python benchmarks/bench_qp.py --sweep [--steps 250]

Problems: condensed MPC QPs from closed-loop runs (``_mpc_problems``: quadruple tank,
p = 20, q = 5, u, Δu and y rows: 10 variables, 60 two-sided rows), one shared (H, A)
with many (F, lower, upper), runs × steps of them. jaxmpc: ``qp_setup`` once, then a
vmapped ``qp_solve`` (float64) at its default tolerance: "auto" (the default: the dual
active-set method alone, the set-up being known and H positive definite), "ipm" and
ADMM cold, the interior point warm-started from the previous step's solution
of the same run (the closed-loop case), and ``qp_solve_working`` started from the
working set of the run's previous solve (what ``mpc_step`` does). DAQP (the peer to
beat on small dense MPC QPs): ``daqp.solve`` per problem from Python, cold and
warm-started from the previous QP's multipliers (a run's first QP cold). OSQP: set up once,
``update(q, l, u)`` and solve per problem, at eps 1e-4 and 1e-6, warm start on
(median of 3 passes, each set up afresh). jaxopt's BoxOSQP and qpax, vmapped, at
``--peer-tol``. Accuracy: max relative objective gap to OSQP at eps 1e-10
with polishing. A batch of ``--plants`` different plants (perturbed tanks, ``--steps``
QPs each): jaxmpc with ``qp_setup`` once per plant (timed) and ``qp_solve`` vmapped
over the plants and their QPs (which runs the plants in sequence, each one's QPs
sharing its matrices), cold and warm-started from the previous QP of the plant; the
same with one batch axis, the set-up gathered per QP (each QP's own copy of its
plant's matrices, as a vmap over the QPs without a nesting makes it); and
``solve_qp`` with a set-up per QP;
against OSQP set up once per plant (its set-up not timed, warm start on).
``--scaling``: time per QP as q·m grows from 10 to 100, and the achieved GFLOP/s.
``--box``: the same loop with input bounds alone, a box on U, for ``solve_box_qp``.
``--sweep``: the ratio of DAQP's loop to jaxmpc's batch across sizes (6 to 40 variables,
32 to 200 rows), cold and from the previous working set, with one set-up shared by the
batch and with a set-up per QP (``solve_qp`` on each QP's own copy of H and A, as
DAQP's loop factors H at every call), on one core and split across the cores, each
ratio the median of pairs timed in turn.
Compile time is reported apart. After the table, the goals' ratios again: DAQP's loop
against the cold batch, the warm-started batch and the previous-working-set batch, in
``PAIRS`` pairs timed in turn (the median and range of their ratios).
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
from jaxmpc import _split  # noqa: E402
from jaxmpc.plants import quadruple_tank_family  # noqa: E402
from _flops import count_flops  # noqa: E402
from _mpc_problems import closed_loop_qps  # noqa: E402
from _util import paired_ratios, time_compiled  # noqa: E402

PAIRS = 9  # DAQP loop / batch pairs timed in turn for the goals' ratios


def osqp_loop(H, A, F, L, U, eps, polish=False, repeats=3):
    """(median seconds per QP over ``repeats`` passes, solutions of the last pass); each
    pass sets OSQP up afresh, so every pass warm-starts the same way."""
    times = []
    for _ in range(repeats):
        solver = osqp.OSQP()
        solver.setup(sp.csc_matrix(np.triu(H)), F[0], sp.csc_matrix(A), L[0], U[0], eps_abs=eps,
                     eps_rel=eps, verbose=False, polishing=polish, warm_starting=True)
        xs = []
        t0 = time.perf_counter()
        for f, lo, up in zip(F, L, U):
            solver.update(q=f, l=lo, u=up)
            xs.append(solver.solve().x)
        times.append((time.perf_counter() - t0) / len(F))
    return float(np.median(times)), np.array(xs)


def daqp_loop(H, A, F, L, U, run_starts=None, repeats=3):
    """(median seconds per QP over ``repeats`` passes, solutions of the last pass) of DAQP
    called per QP from Python; with ``run_starts`` (a mask of the QPs that begin a run)
    each other QP starts from the previous one's multipliers, as in a closed loop."""
    H, A, F, L, U = (np.array(v, dtype=np.float64) for v in (H, A, F, L, U))  # DAQP takes writable buffers
    times = []
    for _ in range(repeats):
        xs, lam = [], None
        t0 = time.perf_counter()
        for k, (f, lo, up) in enumerate(zip(F, L, U)):
            start = None if run_starts is None or run_starts[k] else lam
            x, _, flag, info = daqp.solve(H, f, A, up, lo, dual_start=start)
            lam = info["lam"] if flag > 0 else None
            xs.append(x)
        times.append((time.perf_counter() - t0) / len(F))
    return float(np.median(times)), np.array(xs)


def daqp_rows(H, A, F, L, U, gap_of, run_starts):
    """Table rows of the DAQP loop, cold and warm-started (call before any batched run)."""
    rows = []
    for label, starts in (("DAQP loop, cold", None), ("DAQP loop, warm start", run_starts)):
        per, X = daqp_loop(H, A, F, L, U, starts)
        rows.append((label, per, gap_of(X), "dual active set in C, from Python"))
    return rows


def osqp_rows(H, A, F, L, U, gap_of, note=""):
    """Table rows of the OSQP loop at eps 1e-4 and 1e-6. Call it before any batched run:
    XLA's CPU threads keep spinning for a while after one and slow a loop timed then."""
    rows = []
    for eps in (1e-4, 1e-6):
        per, X = osqp_loop(H, A, F, L, U, eps)
        rows.append((f"OSQP loop eps {eps:g}", per, gap_of(X), note))
    return rows


def jax_peers(H, A, tol):
    """jaxopt's BoxOSQP and qpax's interior point, vmapped over (F, lower, upper)."""
    from jaxopt import BoxOSQP
    import qpax

    box = BoxOSQP(tol=tol, maxiter=4000)
    box_solve = jax.jit(jax.vmap(lambda f, lo, up: box.run(params_obj=(H, f), params_eq=A,
                                                             params_ineq=(lo, up)).params.primal[0]))
    G = np.vstack([A, -A])
    none_A, none_b = np.zeros((0, H.shape[0])), np.zeros(0)
    qpax_solve = jax.jit(jax.vmap(lambda f, lo, up: qpax.solve_qp(H, f, none_A, none_b, G,
                                                                   jnp.concatenate([up, -lo]),
                                                                   solver_tol=tol)[0]))
    return [("jaxopt BoxOSQP (vmap)", box_solve, f"tol {tol:g}, maxiter 4000"),
            ("qpax (vmap)", qpax_solve, f"solver_tol {tol:g}")]


def many_plants(count, steps):
    """A batch of different plants: ``count`` perturbed quadruple tanks, one run of
    ``steps`` QPs each. jaxmpc sets up once per plant inside the timed function and
    shares the set-up among the plant's QPs, or sets up per QP (``solve_qp``); OSQP sets
    up once per plant and updates the vectors. The OSQP loops run here; returns (their
    row, a function that times jaxmpc and returns its rows), so the caller can time
    every Python loop before any batched run."""
    family = quadruple_tank_family(count, spread=0.1, seed=1)
    problems = [closed_loop_qps(1, steps, seed=i, model=jm.LinearModel(*(M[i] for M in family[:3])))
                for i in range(count)]
    H = np.concatenate([np.broadcast_to(p[0], (steps,) + p[0].shape) for p in problems])
    A = np.concatenate([np.broadcast_to(p[1], (steps,) + p[1].shape) for p in problems])
    F, L, U = (np.concatenate([p[k] for p in problems]) for k in (2, 3, 4))

    def osqp_plants(eps, repeats=3):
        loops = [osqp_loop(*p, eps, polish=eps < 1e-8, repeats=repeats) for p in problems]
        return sum(per for per, _ in loops) / count, np.concatenate([X for _, X in loops])

    value = lambda X: 0.5 * np.einsum("bi,bij,bj->b", X, H, X) + np.einsum("bi,bi->b", F, X)  # noqa: E731
    ref = value(osqp_plants(1e-10, repeats=1)[1])
    osqp_per, osqp_X = osqp_plants(1e-6)
    gap = lambda X: np.max(np.abs(value(X) - ref) / np.maximum(1, np.abs(ref)))  # noqa: E731

    def per_plant(solve):
        """Solve with the QPs grouped by plant: (count, steps, ...) in, flat solutions out."""
        group = lambda v: v.reshape((count, steps) + v.shape[1:])  # noqa: E731
        return lambda *arrays: jax.tree_util.tree_map(
            lambda v: v.reshape((count * steps,) + v.shape[2:]), solve(*map(group, arrays)))

    def one_setup(H, F, A, L, U, X0, Y0):  # a plant's set-up, shared by its QPs
        setup = jm.qp_setup(H[0], A[0], L[0], U[0])
        return jax.vmap(lambda f, lo, up, x0, y0: jm.qp_solve(setup, f, lo, up, x0, y0))(F, L, U, X0, Y0)

    def jaxmpc_rows():
        first = np.arange(len(F)) % steps == 0
        cold_start = (np.zeros_like(F), np.zeros_like(L))
        by_plant = jax.jit(per_plant(jax.vmap(one_setup)))
        plant_of = np.repeat(np.arange(count), steps)

        def gathered(H, F, A, L, U, X0, Y0):  # one batch axis: each QP carries its plant's set-up
            setups = jax.vmap(jm.qp_setup)(H[::steps], A[::steps], L[::steps], U[::steps])
            per_qp_setup = jax.tree_util.tree_map(lambda v: v[plant_of], setups)
            return jax.vmap(jm.qp_solve)(per_qp_setup, F, L, U, X0, Y0)

        flat = jax.jit(gathered)
        per_qp = jax.jit(jax.vmap(lambda H, f, A, lo, up, x0, y0: jm.solve_qp(H, f, A, lo, up, x0, y0)))
        t0 = time.perf_counter()
        cold = jax.block_until_ready(by_plant(H, F, A, L, U, *cold_start))
        compile_first = time.perf_counter() - t0  # compile and first run, as time_compiled reports
        warm_start = tuple(np.where(first[:, None], 0.0, np.roll(np.asarray(v), 1, axis=0)) for v in (cold.x, cold.y))
        rows, compiled = [], {by_plant: compile_first}
        for label, solve, start in [("set-up per plant (timed), vmap over plants and QPs", by_plant, cold_start),
                                    ("the same, warm-started from the previous QP of the plant", by_plant, warm_start),
                                    ("one vmap over the QPs, the plant's set-up gathered per QP", flat, cold_start),
                                    ("the same, warm-started", flat, warm_start),
                                    ("set-up per QP, solve_qp", per_qp, cold_start)]:
            compile_s, run_s = time_compiled(solve, H, F, A, L, U, *start, repeats=3)
            compile_s = compiled.setdefault(solve, compile_s)  # a function's first call compiled it
            sol = solve(H, F, A, L, U, *start)
            rows.append((f"jaxmpc, {count} plants", run_s / len(F), gap(np.asarray(sol.x)),
                         f"compile {compile_s:.1f} s, {label}, "
                         f"{int(np.sum(np.asarray(sol.status) == 0))}/{len(F)} solved"))
        return rows

    return (f"OSQP loop, {count} plants, 1e-6", osqp_per, gap(osqp_X), "set up once per plant"), jaxmpc_rows


def scaling(steps, sample=16):
    """µs/QP of jaxmpc (cold and warm) and the OSQP loop (eps 1e-6) as q·m grows from
    10 to 100 (p = max(20, q)), 2 runs of ``steps`` QPs each; and jaxmpc's achieved
    floating-point rate: the operations of one-at-a-time solves (``_flops``, the mean
    over ``sample`` of the QPs) over the batched time per QP."""
    print("scaling with the number of variables q·m (µs/QP: jaxmpc cold, warm, OSQP 1e-6; "
          "jaxmpc kFLOP/QP and GFLOP/s, cold and warm):")
    cases = []
    for q in (5, 10, 25, 50):  # every OSQP loop before any batched run
        H, A, F, L, U = closed_loop_qps(2, steps, p=max(20, q), q=q)
        cases.append(((H, A, F, L, U), osqp_loop(H, A, F, L, U, 1e-6)))
    for (H, A, F, L, U), (osqp_per, X) in cases:
        setup = jm.qp_setup(H, A, L[0], U[0])
        solve = jax.jit(jax.vmap(lambda f, lo, up, x0, y0: jm.qp_solve(setup, f, lo, up, x0, y0)))
        cold_solve = jax.jit(jax.vmap(lambda f, lo, up: jm.qp_solve(setup, f, lo, up)))  # from the empty set
        _, cold_s = time_compiled(cold_solve, F, L, U, repeats=3)
        cold = cold_solve(F, L, U)
        first = np.arange(len(F)) % steps == 0
        X0, Y0 = (np.where(first[:, None], 0.0, np.roll(np.asarray(v), 1, axis=0)) for v in (cold.x, cold.y))
        _, warm_s = time_compiled(solve, F, L, U, X0, Y0, repeats=3)
        value = lambda X: 0.5 * np.einsum("bi,ij,bj->b", X, H, X) + np.einsum("bi,bi->b", F, X)  # noqa: E731
        gap = np.max((value(np.asarray(cold.x)) - value(X)) / np.maximum(1, np.abs(value(X))))
        picked = np.linspace(0, len(F) - 1, sample).astype(int)
        one = lambda f, lo, up, x0=None, y0=None: jm.qp_solve(setup, f, lo, up, x0, y0)  # noqa: E731
        flops = [np.mean(count_flops(one, [tuple(v[i] for v in arrays) for i in picked]))
                 for arrays in ((F, L, U), (F, L, U, X0, Y0))]
        print(f"  q·m = {H.shape[0]:>3}, {A.shape[0]:>3} rows: {cold_s / len(F) * 1e6:8.1f} "
              f"{warm_s / len(F) * 1e6:8.1f} {osqp_per * 1e6:8.1f}   {flops[0] / 1e3:7.1f} {flops[1] / 1e3:7.1f} kFLOP"
              f" {flops[0] / (cold_s / len(F)) / 1e9:5.2f} {flops[1] / (warm_s / len(F)) / 1e9:5.2f} GFLOP/s"
              f"   objective - OSQP's: {gap:.1e} relative at most, "
              f"{int(np.sum(np.asarray(cold.status) == 0))}/{len(F)} solved")


def sweep(steps, runs=2, pairs=5):
    """Ratio of DAQP's loop to jaxmpc's batch as the QP grows (module docstring): each ratio
    the median of ``pairs`` pairs timed in turn (``paired_ratios``), cold DAQP against the
    cold batches and DAQP warm-started from the previous multipliers against the
    working-set batches."""
    cases = []
    for q, p in ((3, 10), (5, 20), (10, 30), (20, 60)):  # every DAQP loop before any batched run
        H, A, F, L, U = closed_loop_qps(runs, steps, p=p, q=q)
        first = np.arange(len(F)) % steps == 0
        cases.append(((H, A, F, L, U), first, daqp_loop(H, A, F, L, U)[0], daqp_loop(H, A, F, L, U, first)[0]))
    print(f"DAQP loop / jaxmpc batch ({runs * steps} closed-loop QPs a size, float64; medians of {pairs} pairs "
          "timed in turn; above 1: the batch is faster)")
    print(f"{'variables':>9}{'rows':>6}{'DAQP cold':>11}{'warm':>7}   shared set-up: cold, working set, "
          f"{_split.cores()} cores: cold, working set   set-up per QP: cold, {_split.cores()} cores")
    for (H, A, F, L, U), first, daqp_cold, daqp_warm in cases:
        setup = jm.qp_setup(H, A, L[0], U[0])
        runs_of = [v.reshape((runs, steps) + v.shape[1:]) for v in (F, L, U)]
        carried = jax.jit(jax.vmap(lambda f, lo, up, ws: jm.qp_solve_working(setup, f, lo, up, ws)))
        ws, incoming = jax.vmap(lambda _: jm.qp_working_set(setup))(np.arange(runs)), []
        for k in range(steps):
            incoming.append(ws)
            ws = carried(*(v[:, k] for v in runs_of), ws)[1]
        W = jax.tree_util.tree_map(lambda *v: np.stack(v, axis=1).reshape((len(F),) + v[0].shape[1:]), *incoming)
        cold = jax.vmap(lambda f, lo, up: jm.qp_solve(setup, f, lo, up))
        working = jax.vmap(lambda f, lo, up, w: jm.qp_solve_working(setup, f, lo, up, w)[0])
        own = jax.vmap(lambda H, f, A, lo, up: jm.solve_qp(H, f, A, lo, up))
        Hs, As = np.broadcast_to(H, (len(F),) + H.shape), np.broadcast_to(A, (len(F),) + A.shape)
        columns = [(jax.jit(cold), (F, L, U), None), (jax.jit(working), (F, L, U, W), first),
                   (jm.jit(cold, split_batch=True), (F, L, U), None),
                   (jm.jit(working, split_batch=True), (F, L, U, W), first),
                   (jax.jit(own), (Hs, F, As, L, U), None), (jm.jit(own, split_batch=True), (Hs, F, As, L, U), None)]
        ratios = []
        for fn, args, starts in columns:
            time_compiled(fn, *args)  # compiled before its pairs
            peer = lambda starts=starts: daqp_loop(H, A, F, L, U, starts, repeats=1)[0]  # noqa: E731
            ratios.append(np.median(paired_ratios(peer, fn, args, len(F), repeats=pairs)))
        print(f"{H.shape[0]:>9}{A.shape[0]:>6}{daqp_cold * 1e6:>9.1f}us{daqp_warm * 1e6:>5.1f}us   "
              + "   ".join(f"{r:5.2f}x" for r in ratios[:4]) + "   " + "   ".join(f"{r:5.2f}x" for r in ratios[4:]))


def box(runs, steps):
    """Input bounds only (|u| ≤ 0.5, no Δu or y rows): a box on U. ``solve_box_qp``
    (active set) against the general solver with A = I and the OSQP loop with A = I."""
    H, A, F, L, U = closed_loop_qps(runs, steps, bounds=((-0.5 * np.ones(2), 0.5 * np.ones(2)), None, None))
    n = H.shape[0]
    eye, L, U = np.eye(n), L[:, :n], U[:, :n]
    objective = lambda X: 0.5 * np.einsum("bi,ij,bj->b", X, H, X) + np.einsum("bi,bi->b", F, X)  # noqa: E731
    ref = objective(osqp_loop(H, eye, F, L, U, 1e-10, polish=True, repeats=1)[1])
    gap_of = lambda X: np.max(np.abs(objective(X) - ref) / np.maximum(1, np.abs(ref)))  # noqa: E731
    first = np.arange(len(F)) % steps == 0
    shifted = lambda v: np.where(first[:, None], 0.0, np.roll(np.asarray(v), 1, axis=0))  # noqa: E731
    osqp = osqp_rows(H, eye, F, L, U, gap_of, "A = I, warm start")
    setup = jm.qp_setup(H, eye, L[0], U[0])
    box = jax.vmap(lambda f, lo, up, x0, y0: jm.solve_box_qp(H, f, lo, up, x0, y0))
    general = jax.vmap(lambda f, lo, up, x0, y0: jm.qp_solve(setup, f, lo, up, x0, y0))
    solvers = [("jaxmpc solve_box_qp", jax.jit(box)), ("jaxmpc qp_solve, A = I", jax.jit(general))]
    rows = []
    for label, solve in solvers:
        zeros = np.zeros_like(F)
        compile_s, cold_s = time_compiled(solve, F, L, U, zeros, zeros, repeats=3)
        cold = solve(F, L, U, zeros, zeros)
        X0, Y0 = shifted(cold.x), shifted(cold.y)
        _, warm_s = time_compiled(solve, F, L, U, X0, Y0, repeats=3)
        warm = solve(F, L, U, X0, Y0)
        for case, run_s, sol in [("cold", cold_s, cold), ("warm", warm_s, warm)]:
            rows.append((f"{label}, {case}", run_s / len(F), gap_of(np.asarray(sol.x)),
                         f"compile {compile_s:.1f} s, {int(np.sum(np.asarray(sol.status) == 0))}/{len(F)} solved, "
                         f"iterations median {np.median(sol.iterations):.0f} max {np.max(sol.iterations)}"))
    rows += osqp
    active = np.mean(np.any((np.asarray(cold.x) <= L + 1e-9) | (np.asarray(cold.x) >= U - 1e-9), axis=1))
    print(f"{len(F)} box QPs (input bounds only), {n} variables, float64; {active:.0%} with an active bound")
    print(f"{'solver':<32}{'QPs/s':>10}{'us/QP':>9}{'vs first':>10}{'max obj gap':>13}")
    for name, per, gap, note in rows:
        print(f"{name:<32}{1 / per:>10.0f}{per * 1e6:>9.1f}{per / rows[0][1]:>9.2f}x{gap:>13.1e}  {note}")


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--peer-tol", type=float, default=1e-6, help="tolerance of jaxopt and qpax")
    parser.add_argument("--skip-peers", action="store_true", help="leave out jaxopt and qpax")
    parser.add_argument("--plants", type=int, default=20, help="plants in the many-plants batch (0: skip)")
    parser.add_argument("--scaling", action="store_true", help="only the q·m scaling")
    parser.add_argument("--box", action="store_true", help="only the box QPs (input bounds alone)")
    parser.add_argument("--sweep", action="store_true", help="only the size sweep against DAQP")
    args = parser.parse_args()
    if args.scaling:
        return scaling(args.steps)
    if args.box:
        return box(args.runs, args.steps)
    if args.sweep:
        return sweep(args.steps if args.steps != 200 else 250)
    H, A, F, L, U = closed_loop_qps(args.runs, args.steps)
    batch = len(F)
    objective = lambda X: 0.5 * np.einsum("bi,ij,bj->b", X, H, X) + np.einsum("bi,bi->b", F, X)  # noqa: E731
    _, X_ref = osqp_loop(H, A, F, L, U, 1e-10, polish=True, repeats=1)
    ref = objective(X_ref)
    gap_of = lambda X: np.max(np.abs(objective(X) - ref) / np.maximum(1, np.abs(ref)))  # noqa: E731

    first = np.arange(batch) % args.steps == 0
    osqp = daqp_rows(H, A, F, L, U, gap_of, first) + osqp_rows(H, A, F, L, U, gap_of)
    plants = many_plants(args.plants, args.steps) if args.plants else None
    setup = jm.qp_setup(H, A, L[0], U[0])
    rows, solves = [], []
    for label, options in [("jaxmpc auto (default)", {}), ("jaxmpc ipm", dict(method="ipm")),
                           ("jaxmpc admm", dict(method="admm"))]:
        solve = jax.jit(jax.vmap(lambda f, lo, up: jm.qp_solve(setup, f, lo, up, **options)))
        solves.append(solve)
        compile_s, run_s = time_compiled(solve, F, L, U, repeats=3)
        sol = solve(F, L, U)
        rows.append((label, run_s / batch, gap_of(np.asarray(sol.x)),
                     f"compile {compile_s:.1f} s, {int(np.sum(np.asarray(sol.status) == 0))}/{batch} "
                     f"solved, iterations median {np.median(sol.iterations):.0f} max "
                     f"{np.max(sol.iterations)}"))
    # The same cold solves split across the CPU's cores (DAQP's loop above runs on one).
    split = jm.jit(jax.vmap(lambda f, lo, up: jm.qp_solve(setup, f, lo, up)), split_batch=True)
    compile_s, run_s = time_compiled(split, F, L, U, repeats=3)
    rows.append((f"jaxmpc auto, {_split.cores()} cores", run_s / batch, gap_of(np.asarray(split(F, L, U).x)),
                 f"compile {compile_s:.1f} s, jm.jit(..., split_batch=True)"))
    # The closed-loop case: each QP warm-started from the previous step's solution of its
    # run (as OSQP's warm start does in its loop), the first step of a run cold.
    cold = jax.jit(jax.vmap(lambda f, lo, up: jm.qp_solve(setup, f, lo, up)))(F, L, U)
    X0 = np.where(first[:, None], 0.0, np.roll(np.asarray(cold.x), 1, axis=0))
    Y0 = np.where(first[:, None], 0.0, np.roll(np.asarray(cold.y), 1, axis=0))
    warm = jax.jit(jax.vmap(lambda f, lo, up, x0, y0: jm.qp_solve(setup, f, lo, up, x0, y0)))
    compile_s, run_s = time_compiled(warm, F, L, U, X0, Y0, repeats=3)
    sol = warm(F, L, U, X0, Y0)
    rows.append(("jaxmpc auto, warm start", run_s / batch, gap_of(np.asarray(sol.x)),
                 f"compile {compile_s:.1f} s, {int(np.sum(np.asarray(sol.iterations) == 0))}/{batch} "
                 f"solved at the warm start (zero dual active-set steps)"))
    warm_split = jm.jit(jax.vmap(lambda f, lo, up, x0, y0: jm.qp_solve(setup, f, lo, up, x0, y0)), split_batch=True)
    compile_s, run_s = time_compiled(warm_split, F, L, U, X0, Y0, repeats=3)
    rows.append((f"jaxmpc warm, {_split.cores()} cores", run_s / batch,
                 gap_of(np.asarray(warm_split(F, L, U, X0, Y0).x)), f"compile {compile_s:.1f} s"))
    # The controllers' case (mpc_step): each QP started from the working set that its
    # run's previous solve left, the first of a run from the empty set.
    runs = batch // args.steps
    by_run = [v.reshape((runs, args.steps) + v.shape[1:]) for v in (F, L, U)]
    carried = jax.jit(jax.vmap(lambda f, lo, up, ws: jm.qp_solve_working(setup, f, lo, up, ws)))
    ws = jax.vmap(lambda _: jm.qp_working_set(setup))(np.arange(runs))
    incoming = []
    for k in range(args.steps):
        incoming.append(ws)
        ws = carried(*(v[:, k] for v in by_run), ws)[1]
    W = jax.tree_util.tree_map(lambda *v: np.stack(v, axis=1).reshape((batch,) + v[0].shape[1:]), *incoming)
    compile_s, run_s = time_compiled(carried, F, L, U, W, repeats=3)
    sol = carried(F, L, U, W)[0]
    rows.append(("jaxmpc, previous working set", run_s / batch, gap_of(np.asarray(sol.x)),
                 f"compile {compile_s:.1f} s, {int(np.sum(np.asarray(sol.iterations) == 0))}/{batch} "
                 f"solved at the start, qp_solve_working (as mpc_step)"))
    carried_split = jm.jit(jax.vmap(lambda f, lo, up, ws: jm.qp_solve_working(setup, f, lo, up, ws)[0]),
                           split_batch=True)
    compile_s, run_s = time_compiled(carried_split, F, L, U, W, repeats=3)
    rows.append((f"jaxmpc working set, {_split.cores()} cores", run_s / batch,
                 gap_of(np.asarray(carried_split(F, L, U, W).x)), f"compile {compile_s:.1f} s"))
    rows += osqp
    for label, solve, note in [] if args.skip_peers else jax_peers(H, A, args.peer_tol):
        compile_s, run_s = time_compiled(solve, F, L, U, repeats=3)
        rows.append((label, run_s / batch, gap_of(np.asarray(solve(F, L, U))), f"compile {compile_s:.1f} s, {note}"))
    if plants:
        osqp_plants_row, jaxmpc_plants_rows = plants
        rows += [*jaxmpc_plants_rows(), osqp_plants_row]
    base = rows[0][1]
    print(f"{batch} closed-loop MPC QPs, {H.shape[0]} variables, {A.shape[0]} rows, float64")
    print(f"{'solver':<26}{'QPs/s':>10}{'us/QP':>9}{'vs jaxmpc':>11}{'max obj gap':>13}")
    for name, per, gap, note in rows:
        print(f"{name:<26}{1 / per:>10.0f}{per * 1e6:>9.1f}{per / base:>10.2f}x{gap:>13.1e}  {note}")
    # The goals' ratios again, DAQP's loop and the batch timed in turn, pair by pair.
    daqp_pass = lambda starts: lambda: daqp_loop(H, A, F, L, U, starts, repeats=1)[0]  # noqa: E731
    pairs = [("auto, cold", daqp_pass(None), solves[0], (F, L, U)),
             ("auto, warm start (x0, y0)", daqp_pass(first), warm, (F, L, U, X0, Y0)),
             ("previous working set", daqp_pass(first), carried, (F, L, U, W))]
    print(f"DAQP's loop (cold, or warm against the warm starts) / jaxmpc, paired in turn "
          f"({PAIRS} pairs: median, range):")
    for label, peer, fn, fn_args in pairs:
        ratios = paired_ratios(peer, fn, fn_args, batch, repeats=PAIRS)
        print(f"  {label:<28}{np.median(ratios):6.2f}x  ({min(ratios):.2f}-{max(ratios):.2f})")


if __name__ == "__main__":
    main()
