"""Gradient-based tuning of LQG and MPC on the quadruple tank under plant uncertainty.

    python examples/tune_quadruple_tank.py

Knobs: the input (LQG) or Δu (MPC) weight, the innovation-filter constant α and the
disturbance-model variance σ² of the Kalman design. The objective is the mean
closed-loop cost over 12 uncertain plants × 2 noise seeds plus a penalty on bound
violations; L-BFGS starts from a poor tuning. Prints the objective history and writes
before/after trajectory bands (``tuning-output/{lqg,mpc}_{before,after}.png``) from a
fresh 200-run study.
"""

import pathlib

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants, plots  # noqa: E402
from jaxmpc.tuning import Knob  # noqa: E402

case = plants.quadruple_tank_case()
C = np.asarray(case.model.C)
spec = {"w": Knob("positive"), "alpha": Knob("unit"), "sigma2": Knob("positive")}
poor = {"w": 5.0, "alpha": 0.98, "sigma2": 1e-4}
k = np.arange(60)[:, None]
setpoints = np.where(k >= 3, np.array([2.0, 1.6]), 0.0)
setpoints = np.where(k >= 30, np.array([-1.0, 0.5]), setpoints)


def noise(knobs):
    return jm.Noise(knobs["sigma2"] * jnp.eye(4), 1e-3 * jnp.eye(2))


designs = {
    "lqg": lambda kn: jm.saturated(jm.lqg_controller(jm.lqg_design(
        case.model, noise(kn), C.T @ C, kn["w"] * jnp.eye(2), kn["alpha"])), case.u_bounds),
    "mpc": lambda kn: jm.mpc_controller(jm.mpc_design(
        case.model, noise(kn), 15, 3, jnp.eye(2), kn["w"] * jnp.eye(2), jnp.eye(2), kn["alpha"],
        case.u_bounds, case.du_bounds, case.y_bounds)),
}
out = pathlib.Path("tuning-output")
out.mkdir(exist_ok=True)
common = dict(w_du=0.1 * np.eye(2), u_bounds=case.u_bounds, y_bounds=case.y_bounds)
for name, design in designs.items():
    objective = jm.closed_loop_objective(spec, design, plants.quadruple_tank_family(12, 0.05, seed=1),
                                         case.noise, setpoints, seeds=2, violation_weight=100.0, **common)
    result = jm.tune(spec, objective, [poor], steps=10)
    tuned = {n: float(v[0]) for n, v in result.knobs.items()}
    print(f"{name}: objective " + " -> ".join(f"{v:.3f}" for v in result.history[:, 0]))
    print(f"{name}: tuned knobs {tuned}")
    for label, knobs in (("before", poor), ("after", tuned)):
        res = jm.run_study({f"{name} {label}": design({n: jnp.asarray(v) for n, v in knobs.items()})},
                           plants.quadruple_tank_family(200, 0.05, seed=7), case.noise, setpoints,
                           seeds=200, combine="zip", trajectories=True, **common)
        path = plots.trajectory_bands(res, out / f"{name}_{label}.png")
        print(f"  {label}: mean cost {res.metrics[f'{name} {label}'].cost.mean():.3f}, figure {path}")
