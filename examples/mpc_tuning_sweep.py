"""The horizon/move-suppression trade-off of MPC on the quadruple tank: a sweep of the
prediction horizon p and the Δu weight w_Δu, every tuning over the same 200 uncertain
plants and noise seeds.

    python examples/mpc_tuning_sweep.py

Tunings of one horizon share their shapes, so each horizon is one controller whose
params are stacked over the weights (``tunings=``): the study runs the whole grid of
weights as one vmapped program per horizon. Prints mean cost, IAE and the rate of
level-bound violations per tuning.
"""

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants  # noqa: E402

RUNS, STEPS = 200, 80
case = plants.quadruple_tank_case()
noise = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
weights = [0.01, 0.1, 1.0]
k = np.arange(STEPS)[:, None]
setpoints = np.where(k >= 5, np.array([2.2, 1.8]), 0.0)


def design(p, w_du):
    return jm.mpc_design(case.model, noise, p, 5, np.eye(2), w_du * np.eye(2), np.eye(2), 0.9,
                         case.u_bounds, case.du_bounds, case.y_bounds)


controllers = {}
for p in (10, 20, 40):
    stacked = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *[design(p, w) for w in weights])
    controllers[f"p={p}"] = jm.mpc_controller(stacked, tunings=len(weights))
results = jm.run_study(controllers, plants.quadruple_tank_family(RUNS, 0.05, seed=1), case.noise,
                       setpoints, seeds=RUNS, combine="zip", w_du=0.1 * np.eye(2),
                       u_bounds=case.u_bounds, y_bounds=case.y_bounds)
print(f"{'tuning':<22}{'mean cost':>10}{'IAE y1':>9}{'IAE y2':>9}{'y violated':>12}")
for name, met in results.metrics.items():
    for i, w in enumerate(weights):
        print(f"{name + f', w_du={w}':<22}{met.cost[i].mean():>10.3f}{met.iae[i, :, 0].mean():>9.2f}"
              f"{met.iae[i, :, 1].mean():>9.2f}{np.mean(met.y_violation_steps[i] > 0):>12.1%}")
