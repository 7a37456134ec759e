"""Study throughput: closed-loop run-steps per second as the batch grows, against the
OSQP-in-a-Python-loop closed loop, and how the cost grows with p and n.

    python benchmarks/bench_study.py [--sizes 100,1000,10000] [--steps 100] [--float32]
    python benchmarks/bench_study.py --million      # 1,000,000 LQG runs x 200 steps, chunked

Quadruple tank (n = 4, m = 2, r = 2), MPC p = 20, q = 5 with soft output bounds and hard
u, Δu bounds (the main job's controller), Kalman predictor, noise, setpoint steps; and
the innovation-bias LQG. Each size runs ``run_study`` twice: the first call includes
compilation, the second is timed (compile = first − second). Peak memory is the process
high-water mark (ru_maxrss). The achieved floating-point rate counts the interior-point
work per QP (forming and inverting the n_u × n_u system, two solves and the mat-vecs)
over the measured iterations, against a large matrix product on this machine.
"""

import argparse
import resource
import time

import jax

parser = argparse.ArgumentParser()
parser.add_argument("--sizes", default="100,1000,10000")
parser.add_argument("--steps", type=int, default=100)
parser.add_argument("--float32", action="store_true")
parser.add_argument("--million", action="store_true")
args = parser.parse_args()
jax.config.update("jax_enable_x64", not args.float32)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants, study  # noqa: E402

CASE = plants.quadruple_tank_case()
DESIGN_NOISE = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))


def peak_gb():
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20


def setpoints(steps, r=2):
    k = np.arange(steps)[:, None]
    return np.where(k >= steps // 10, np.linspace(1.5, -1.0, r), 0.0)


def mpc_for(model, p=20, q=5, case=CASE, noise=DESIGN_NOISE):
    return jm.mpc_design(model, noise, p, min(q, p), np.eye(model.r), 0.1 * np.eye(model.m),
                         np.eye(model.r), 0.9, case.u_bounds, case.du_bounds, case.y_bounds)


def lqg_for(model):
    C = np.asarray(model.C)
    return jm.lqg_design(model, C.T @ C, 0.1 * np.eye(model.m), DESIGN_NOISE, 0.9)


def timed_study(controllers, plant, noise, runs, steps, chunk_size=None):
    t0 = time.perf_counter()
    study.run_study(controllers, plant, noise, setpoints(steps, plant.r), seeds=runs,
                    chunk_size=chunk_size, progress=False)
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    res = study.run_study(controllers, plant, noise, setpoints(steps, plant.r), seeds=runs,
                          chunk_size=chunk_size, progress=False)
    second = time.perf_counter() - t0
    return first - second, second, res


def matmul_gflops(dtype):
    a = jnp.ones((2000, 2000), dtype)
    f = jax.jit(lambda a: a @ a)
    f(a).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(5):
        f(a).block_until_ready()
    return 5 * 2 * 2000**3 / (time.perf_counter() - t0) / 1e9


def ipm_flops(n_u, rows):
    """Floating-point work of one interior-point iteration on one QP."""
    form = 2 * rows * n_u * n_u
    invert = 2 * n_u**3
    solves = 3 * (2 * n_u * n_u + 4 * rows * n_u)
    return form + invert + solves + 40 * rows


def osqp_reference(steps, runs=20):
    import sys

    sys.path.insert(0, __file__.rsplit("/", 1)[0])
    from bench_closed_loop import osqp_loop, scenario

    params = jm.mpc_design(CASE.model, DESIGN_NOISE, 20, 5, np.eye(2), 0.1 * np.eye(2), np.eye(2), 0.9,
                           CASE.u_bounds, CASE.du_bounds, CASE.y_bounds, soft_outputs=False)
    sp, w, v = scenario(runs, steps)
    per, *_ = osqp_loop(params, sp, w, v)
    return per


def main():
    dtype = jnp.float32 if args.float32 else jnp.float64
    model, noise = CASE.model, CASE.noise
    if args.million:
        ctrl = {"LQG": study.lqg_controller(lqg_for(model))}
        compile_s, run_s, res = timed_study(ctrl, model, noise, 1_000_000, 200, chunk_size=50_000)
        print(f"1,000,000 LQG runs x 200 steps in chunks of 50,000: {run_s:.1f} s "
              f"({run_s / 2e8 * 1e9:.1f} ns/run-step), compile {compile_s:.1f} s, "
              f"peak memory {peak_gb():.2f} GB, mean cost {res.metrics['LQG'].cost.mean():.4f}")
        return
    peak = matmul_gflops(dtype)
    osqp_us = osqp_reference(args.steps) * 1e6
    mpc = mpc_for(model)
    n_u, rows = mpc.qp.A.shape[1], mpc.qp.A.shape[0]
    print(f"device {jax.devices()[0].device_kind}, {dtype.__name__}; large matmul {peak:.0f} GFLOP/s; "
          f"OSQP Python loop (hard outputs, eps 1e-6, warm start): {osqp_us:.1f} us/run-step")
    print(f"{'controller':<6}{'runs':>8}{'us/run-step':>13}{'run-steps/s':>13}{'vs OSQP':>9}"
          f"{'compile s':>11}{'GFLOP/s':>9}{'peak GB':>9}")
    for runs in (int(s) for s in args.sizes.split(",")):
        for name, ctrl in (("LQG", study.lqg_controller(lqg_for(model))),
                           ("MPC", study.mpc_controller(mpc))):
            compile_s, run_s, res = timed_study({name: ctrl}, model, noise, runs, args.steps)
            per = run_s / (runs * args.steps)
            rate = ""
            if name == "MPC":
                # Useful work: the mean interior-point iterations per QP (the batch runs
                # as long as its slowest member, so the machine does more than this).
                iters = float(np.mean(res.metrics[name].qp_iterations)) / args.steps
                rate = f"{ipm_flops(n_u, rows) * iters / per / 1e9:.2f}"
            print(f"{name:<6}{runs:>8}{per * 1e6:>13.2f}{1 / per:>13.0f}{osqp_us / (per * 1e6):>8.1f}x"
                  f"{compile_s:>11.1f}{rate:>9}{peak_gb():>9.2f}")
    runs = 1000
    print(f"MPC scaling at {runs} runs x {args.steps} steps (us/run-step):")
    for p in (10, 20, 40):
        _, run_s, _ = timed_study({"MPC": study.mpc_controller(mpc_for(model, p=p))}, model, noise,
                                  runs, args.steps)
        print(f"  p = {p:>3} (q = 5): {run_s / (runs * args.steps) * 1e6:.2f}")
    for n in (4, 8, 16):
        plant = plants.random_plant(n, n, 2, 2, radius=0.9)
        case = plants.PlantCase(plant, CASE.u_bounds, CASE.du_bounds, CASE.y_bounds, None)
        ctrl = mpc_for(plant, case=case, noise=jm.Noise(0.01 * np.eye(n), 1e-3 * np.eye(2)))
        _, run_s, _ = timed_study({"MPC": study.mpc_controller(ctrl)}, plant,
                                  jm.Noise(1e-4 * np.eye(n), 1e-4 * np.eye(2)), runs, args.steps)
        print(f"  n = {n:>3} (random plant, p = 20): {run_s / (runs * args.steps) * 1e6:.2f}")


if __name__ == "__main__":
    main()
