"""tune's L-BFGS against optax's (`optax.lbfgs`, zoom line search), on the demo's tuning.

    python benchmarks/bench_lbfgs.py [--steps 10] [--runs 32]

The objective is `python -m jaxmpc demo --tune`'s for its MPC (quadruple tank, 5%
spread, the knobs w, α and σ² in their bounded ranges, eq. 151 plus the squared bound
excess), one start. jaxmpc's `tune` compiles one evaluation of the objective and its
gradient and calls it once per line-search trial from Python; optax's L-BFGS is
compiled as one step (its value and gradient and the zoom line search inside
`optax.lbfgs`'s update, as optax's documentation writes the loop), by `jax.jit` and by
`jm.jit` at LLVM levels 0 and 1 (tune picks level 0 for this size). Printed, in one
process: the first step (compile included), the median of the later steps, and the
objective reached.
"""

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import optax  # noqa: E402
from jax.flatten_util import ravel_pytree  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import __main__ as demo, plants, tuning  # noqa: E402

parser = argparse.ArgumentParser()
parser.add_argument("--steps", type=int, default=10)
parser.add_argument("--runs", type=int, default=32)
args = parser.parse_args()

case = plants.quadruple_tank_case()
spec = demo.tuning_spec()
design = demo.demo_designs(20)[1]
family = plants.quadruple_tank_family(args.runs, 0.05, 1)
objective = tuning.closed_loop_objective(
    spec, design, family, case.noise, demo.demo_setpoints(100), seeds=np.arange(args.runs) + 10**6, combine="zip",
    w_e=np.eye(2), w_du=0.1 * np.eye(2), u_bounds=case.u_bounds, du_bounds=case.du_bounds, y_bounds=case.y_bounds,
    violation_weight=10.0, example_knobs=demo.DEMO_KNOBS)

# jaxmpc's tune: its history holds the objective after each step.
t0 = time.perf_counter()
result = tuning.tune(spec, objective, [demo.DEMO_KNOBS], steps=1, progress=False)
first = time.perf_counter() - t0
t0 = time.perf_counter()
result = tuning.tune(spec, objective, [demo.DEMO_KNOBS], steps=args.steps, progress=False)
rest = (time.perf_counter() - t0) / args.steps  # the program is kept: no compile
print(f"jaxmpc tune : first step {first:6.2f} s (compile included), later steps {rest:6.3f} s each, "
      f"{int(result.evaluations[0])} evaluations, objective {result.history[0, 0]:.6g} -> {result.history[-1, 0]:.6g}")

# optax.lbfgs with its zoom line search, one compiled step.
theta0, unravel = ravel_pytree(tuning.to_theta(spec, demo.DEMO_KNOBS))
f = lambda z: objective(unravel(z))  # noqa: E731
opt = optax.lbfgs()
value_and_grad = optax.value_and_grad_from_state(f)


def step(z, state):
    value, grad = value_and_grad(z, state=state)
    updates, state = opt.update(grad, state, z, value=value, grad=grad, value_fn=f)
    return optax.apply_updates(z, updates), state, value


for label, compiled in (("jax.jit", jax.jit(step)), ("jm.jit level 0", jm.jit(step, level=0)),
                        ("jm.jit level 1", jm.jit(step, level=1))):
    z, state = theta0, opt.init(theta0)
    t0 = time.perf_counter()
    z, state, value0 = jax.block_until_ready(compiled(z, state))
    first = time.perf_counter() - t0
    times = []
    for _ in range(args.steps - 1):
        t0 = time.perf_counter()
        z, state, _ = jax.block_until_ready(compiled(z, state))
        times.append(time.perf_counter() - t0)
    print(f"optax lbfgs, {label:14s}: first step {first:6.2f} s (compile included), later steps "
          f"{np.median(times):6.3f} s each, objective {float(value0):.6g} -> {float(f(z)):.6g}")
