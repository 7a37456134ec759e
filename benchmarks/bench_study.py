"""Study throughput: closed-loop run-steps per second as the batch grows, against the
OSQP-in-a-Python-loop closed loop, and how the cost grows with p and n.

    python benchmarks/bench_study.py [--sizes 100,1000,10000] [--steps 100] [--float32]
    python benchmarks/bench_study.py --million      # 1,000,000 LQG runs x 200 steps, chunked
    python benchmarks/bench_study.py --million-mpc  # the demo's study (LQG and MPC) at 1,000,000 runs
    python benchmarks/bench_study.py --multihost [--runs 2000]   # 2 processes vs 1 (jax.distributed)
    python benchmarks/bench_study.py --chunks [--runs 10000]     # the demo's MPC study by chunk size

Quadruple tank (n = 4, m = 2, r = 2), MPC p = 20, q = 5 with soft output bounds and hard
u, Δu bounds (the main job's controller), Kalman predictor, noise, setpoint steps; and
the innovation-bias LQG. Each size runs ``run_study`` twice: the first call includes
compilation, the second is timed (compile = first − second). Peak memory is the process
high-water mark (ru_maxrss). The achieved floating-point rate counts the interior-point
work per QP (forming and inverting the n_u × n_u system, two solves and the mat-vecs)
over the measured iterations, against a large matrix product on this machine.

``--chunks`` runs the demo's soft-output MPC study (5 % spread, 100 steps) at ``--runs``
runs in chunks of several sizes (the default, ``study.chunk_runs``, and sizes that
divide the runs), ``CHUNK_ROUNDS`` rounds in turn after one that compiles, and reports
the median seconds of each and the largest difference of its run costs from the first
size's.

``--multihost`` runs the MPC study of ``--runs`` runs in fresh processes: one process on
one device, one process on two (forced host) devices, and two processes of one device
each under ``jax.distributed`` (a coordinator on 127.0.0.1), and reports compile and run
time and, for the two processes, the time to gather one chunk's metrics to every
process (``study._gather``).
"""

import argparse
import json
import os
import resource
import socket
import subprocess
import sys
import time

import jax

parser = argparse.ArgumentParser()
parser.add_argument("--sizes", default="100,1000,10000")
parser.add_argument("--steps", type=int, default=100)
parser.add_argument("--float32", action="store_true")
parser.add_argument("--million", action="store_true")
parser.add_argument("--million-mpc", action="store_true")
parser.add_argument("--multihost", action="store_true")
parser.add_argument("--chunks", action="store_true")
parser.add_argument("--runs", type=int, default=2000)
parser.add_argument("--worker", nargs=3, metavar=("PROCESS", "PROCESSES", "PORT"), help=argparse.SUPPRESS)
args = parser.parse_args()
if args.worker and int(args.worker[1]) > 1:
    jax.distributed.initialize(f"127.0.0.1:{args.worker[2]}", num_processes=int(args.worker[1]),
                               process_id=int(args.worker[0]))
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
    return jm.lqg_design(model, DESIGN_NOISE, C.T @ C, 0.1 * np.eye(model.m), 0.9)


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
    from _python_loops import python_loop
    from bench_closed_loop import scenario

    params = jm.mpc_design(CASE.model, DESIGN_NOISE, 20, 5, np.eye(2), 0.1 * np.eye(2), np.eye(2), 0.9,
                           CASE.u_bounds, CASE.du_bounds, CASE.y_bounds, soft_outputs=False)
    sp, w, v = scenario(runs, steps)
    per, *_ = python_loop(params, sp, w, v, "osqp")
    return per


def worker():
    """One configuration of --multihost: prints a JSON line (process 0)."""
    mpc = {"MPC": study.mpc_controller(mpc_for(CASE.model))}
    compile_s, run_s, res = timed_study(mpc, CASE.model, CASE.noise, args.runs, args.steps)
    gather_s = 0.0
    if jax.process_count() > 1:
        mesh = jax.sharding.Mesh(np.array(jax.devices()), ("runs",))
        sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))
        metrics = np.zeros((args.runs, len(res.metrics["MPC"])))
        spread = jax.make_array_from_callback(metrics.shape, sharding, lambda index: metrics[index])
        study._gather(spread)
        t0 = time.perf_counter()
        study._gather(spread)
        gather_s = time.perf_counter() - t0
    if jax.process_index() == 0:
        print(json.dumps({"devices": len(jax.devices()), "processes": jax.process_count(), "compile_s": compile_s,
                          "run_s": run_s, "gather_s": gather_s,
                          "mean_cost": float(np.mean(res.metrics["MPC"].cost))}), flush=True)


def multihost():
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = str(probe.getsockname()[1])
    base = [sys.executable, __file__, "--runs", str(args.runs), "--steps", str(args.steps)]
    base += ["--float32"] if args.float32 else []
    print(f"MPC study, {args.runs} runs x {args.steps} steps, fresh processes on this machine "
          f"({os.cpu_count()} cores):")
    print(f"{'configuration':<34}{'compile s':>10}{'run s':>8}{'us/run-step':>13}{'gather ms':>11}{'mean cost':>11}")
    for label, processes, devices in (("1 process x 1 device", 1, 1), ("1 process x 2 devices", 1, 2),
                                      ("2 processes x 1 device", 2, 1)):
        env = dict(os.environ, JAX_PLATFORMS="cpu",
                   XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}")
        procs = [subprocess.Popen(base + ["--worker", str(i), str(processes), port], env=env, text=True,
                                  stdout=subprocess.PIPE) for i in range(processes)]
        line = json.loads(procs[0].communicate(timeout=1200)[0].strip().splitlines()[-1])
        for p in procs[1:]:
            p.wait(timeout=600)
        per = line["run_s"] / (args.runs * args.steps) * 1e6
        print(f"{label:<34}{line['compile_s']:>10.1f}{line['run_s']:>8.2f}{per:>13.2f}"
              f"{line['gather_s'] * 1e3:>11.2f}{line['mean_cost']:>11.4f}")


CHUNK_ROUNDS = 4


def chunk_sizes(runs, steps, rounds=CHUNK_ROUNDS):
    """The demo's MPC study at ``runs`` runs by chunk size, timed in rounds in turn."""
    from jaxmpc.__main__ import DEMO_KNOBS, demo_designs, demo_setpoints

    mpc = demo_designs(20)[1](DEMO_KNOBS)
    family = plants.quadruple_tank_family(runs, 0.05, 0)
    options = dict(seeds=np.arange(runs), combine="zip", u_bounds=CASE.u_bounds, du_bounds=CASE.du_bounds,
                   y_bounds=CASE.y_bounds, progress=False)
    default = study.chunk_runs(runs, steps, jax.devices())
    sizes = [default] + [s for s in (1_000, 2_500, 5_000, 10_000) if s != default and s <= runs and runs % s == 0]
    seconds, costs = {s: [] for s in sizes}, {}
    for r in range(rounds + 1):  # round 0 compiles each size
        for size in sizes:
            res = study.run_study({"MPC": mpc}, family, CASE.noise, demo_setpoints(steps), chunk_size=size, **options)
            if r:
                seconds[size].append(res.seconds["MPC"])
            costs[size] = np.asarray(res.metrics["MPC"].cost)
    print(f"demo's MPC study, {runs:,} runs x {steps} steps, {rounds} rounds in turn (the default chunk: {default:,})")
    print(f"{'chunk':>8}{'median s':>10}{'us/run-step':>13}{'cost diff':>11}  rounds")
    for size in sizes:
        med = float(np.median(seconds[size]))
        print(f"{size:>8,}{med:>10.3f}{med / (runs * steps) * 1e6:>13.2f}"
              f"{np.max(np.abs(costs[size] - costs[sizes[0]])):>11.1e}  {', '.join(f'{t:.2f}' for t in seconds[size])}")


def million_mpc(runs=1_000_000, steps=100, small=2_000):
    """The demo's study (clipped LQG and soft-output MPC, 5% spread) at ``runs`` runs in
    its default chunks: wall time with compile, peak memory; then at ``small`` runs, the
    summary of chunks of 100 runs against one unchunked call."""
    from jaxmpc.__main__ import LQG_NAME, demo_study

    options = dict(steps=steps, seed=0, spread=0.05, horizon=20)
    t0 = time.perf_counter()
    res, summary = demo_study(runs, **options)
    wall = time.perf_counter() - t0
    mpc = res.metrics["MPC"]
    chunk = study.chunk_runs(runs, steps, jax.devices())
    print(f"{runs:,} runs x {steps} steps, LQG and MPC, chunks of {chunk:,} runs: "
          f"{wall:.1f} s with compile (LQG {res.seconds[LQG_NAME]:.1f} s, MPC {res.seconds['MPC']:.1f} s, "
          f"{res.seconds['MPC'] / (runs * steps) * 1e6:.2f} us/run-step), peak memory {peak_gb():.2f} GB, "
          f"MPC mean cost {float(np.mean(mpc.cost)):.4f}")
    whole, _ = demo_study(small, **options)
    saved = study.CHUNK_RUN_STEPS
    study.CHUNK_RUN_STEPS = 100 * steps
    try:
        chunked, _ = demo_study(small, **options)
    finally:
        study.CHUNK_RUN_STEPS = saved
    worst = max(float(np.max(np.abs(np.subtract(a[2:], b[2:]))))
                for a, b in zip(jm.summarize(chunked).rows, jm.summarize(whole).rows))
    print(f"{small:,} runs in chunks of 100 against one call: largest summary difference {worst:.2e}")


def main():
    if args.worker:
        return worker()
    if args.multihost:
        return multihost()
    dtype = jnp.float32 if args.float32 else jnp.float64
    model, noise = CASE.model, CASE.noise
    if args.million_mpc:
        return million_mpc()
    if args.chunks:
        return chunk_sizes(args.runs, args.steps)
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
