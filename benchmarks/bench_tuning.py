"""Gradient tuning against grid search, and the cost of one gradient.

    python benchmarks/bench_tuning.py [--plants 8] [--seeds 2] [--steps 60] [--grid 5] [--iters 12]

Quadruple tank with 5% parametric uncertainty and noise; MPC (p = 15, q = 3, soft
output bounds) with three knobs: the Δu weight w_Δu (log), the innovation-filter
constant α (sigmoid) and the disturbance-model variance σ² of the Kalman design (log).
Objective: the mean closed-loop cost (eq. 151 on the true outputs, Δu weight 0.1) plus
a penalty on bound violations, over all plants × seeds.

Printed (float64, compiled calls timed as medians, compile apart):
* one forward evaluation and one value-and-gradient evaluation of the objective, their
  ratio (goal ≤ 5x), and a central finite-difference gradient (2 × knobs forwards);
* grid search over grid³ points (batched with vmap) against L-BFGS from a poor start:
  best objective of each and the closed-loop evaluations each used, counting one
  gradient as its measured cost in forwards.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants, tuning  # noqa: E402
from jaxmpc.tuning import Knob  # noqa: E402
from _util import time_compiled  # noqa: E402

CASE = plants.quadruple_tank_case()
SPEC = {"w_du": Knob("positive"), "alpha": Knob("unit"), "sigma2": Knob("positive")}
POOR_START = {"w_du": 5.0, "alpha": 0.98, "sigma2": 1e-4}


def design(k):
    noise = jm.Noise(k["sigma2"] * jnp.eye(4), 1e-3 * jnp.eye(2))
    return jm.mpc_controller(jm.mpc_design(CASE.model, noise, 15, 3, jnp.eye(2), k["w_du"] * jnp.eye(2),
                                           jnp.eye(2), k["alpha"], CASE.u_bounds, CASE.du_bounds,
                                           CASE.y_bounds))


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("--plants", type=int, default=8)
    parser.add_argument("--seeds", type=int, default=2)
    parser.add_argument("--steps", type=int, default=60)
    parser.add_argument("--grid", type=int, default=5)
    parser.add_argument("--iters", type=int, default=12)
    args = parser.parse_args()
    k = np.arange(args.steps)[:, None]
    setpoints = np.where(k >= 3, np.array([2.0, 1.6]), 0.0)
    setpoints = np.where(k >= args.steps // 2, np.array([-1.0, 0.5]), setpoints)
    objective = tuning.closed_loop_objective(
        SPEC, design, plants.quadruple_tank_family(args.plants, 0.05, seed=1), CASE.noise, setpoints,
        seeds=args.seeds, w_du=0.1 * np.eye(2), u_bounds=CASE.u_bounds, y_bounds=CASE.y_bounds,
        violation_weight=100.0)
    runs = args.plants * args.seeds
    theta0 = tuning.to_theta(SPEC, POOR_START)

    forward = jax.jit(objective)
    both = jax.jit(jax.value_and_grad(objective))
    c_f, t_f = time_compiled(forward, theta0, repeats=3)
    c_g, t_g = time_compiled(both, theta0, repeats=3)
    ratio = t_g / t_f
    h = 1e-6

    def fd_gradient(theta):
        out = {}
        for name in SPEC:
            plus, minus = dict(theta), dict(theta)
            plus[name], minus[name] = theta[name] + h, theta[name] - h
            out[name] = (forward(plus) - forward(minus)) / (2 * h)
        return out

    t0 = time.perf_counter()
    fd = jax.block_until_ready(fd_gradient(theta0))
    t_fd = time.perf_counter() - t0
    _, grad = both(theta0)
    err = max(abs(float(grad[n] - fd[n])) / max(abs(float(fd[n])), 1e-12) for n in SPEC)
    print(f"{runs} closed-loop runs x {args.steps} steps per evaluation (MPC p = 15, q = 3, float64)")
    print(f"  forward {t_f * 1e3:.1f} ms (compile {c_f:.1f} s); value and gradient {t_g * 1e3:.1f} ms "
          f"(compile {c_g:.1f} s): {ratio:.2f}x a forward")
    print(f"  central finite-difference gradient ({2 * len(SPEC)} forwards): {t_fd * 1e3:.1f} ms = "
          f"{t_fd / t_g:.1f}x the exact gradient; max relative difference {err:.1e}")

    # Grid search: log-spaced w_du and sigma2, alpha in [0.5, 0.98].
    g = args.grid
    axes = {"w_du": np.geomspace(0.01, 5.0, g), "alpha": np.linspace(0.5, 0.98, g),
            "sigma2": np.geomspace(1e-4, 1.0, g)}
    mesh = np.meshgrid(*axes.values(), indexing="ij")
    points = {n: m.ravel() for n, m in zip(axes, mesh)}
    thetas = {"w_du": jnp.log(points["w_du"]), "alpha": jnp.log(points["alpha"]) - jnp.log1p(-points["alpha"]),
              "sigma2": jnp.log(points["sigma2"])}
    batched = jax.jit(jax.vmap(objective))
    t0 = time.perf_counter()
    values = np.asarray(batched(thetas))
    t_grid = time.perf_counter() - t0
    best = int(np.nanargmin(values))
    print(f"grid search, {g}^3 = {g**3} points: best {values[best]:.4f} at "
          + ", ".join(f"{n}={points[n][best]:.3g}" for n in axes) + f" ({t_grid:.1f} s with compile)")

    t0 = time.perf_counter()
    result = tuning.tune(SPEC, objective, [POOR_START], steps=args.iters, progress=False)
    t_tune = time.perf_counter() - t0
    tuned = float(result.history[-1][0])
    evals = int(result.evaluations[0])
    print(f"L-BFGS from {POOR_START}: {result.history[0][0]:.4f} -> {tuned:.4f} in {args.iters} steps, "
          f"{evals} value-and-gradient evaluations = {evals * ratio:.1f} forward-equivalents "
          f"({t_tune:.1f} s with compile); knobs "
          + ", ".join(f"{n}={float(result.knobs[n][0]):.3g}" for n in SPEC))
    print("  history: " + " ".join(f"{v:.4f}" for v in result.history[:, 0]))
    print("  evaluations: " + " ".join(str(e) for e in result.evaluation_history[:, 0]))
    reached = np.flatnonzero(result.history[:, 0] <= values[best])
    if reached.size:
        first = int(reached[0])
        used = int(result.evaluation_history[first, 0]) * ratio
        print(f"gradient tuning reaches the best grid point at step {first} after "
              f"{result.evaluation_history[first, 0]} value-and-gradient evaluations = {used:.1f} "
              f"forward-equivalents, {used / g**3:.1%} of the grid's {g**3} (goal <= 10%)")
    else:
        print("gradient tuning does not reach the best grid point")


if __name__ == "__main__":
    main()
