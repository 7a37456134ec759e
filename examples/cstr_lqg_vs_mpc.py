"""LQG against constrained MPC on the CSTR of Example 1, as one Monte Carlo study.

    python examples/cstr_lqg_vs_mpc.py

The reactor is linearised at C_A ≈ 0.5 mol/L, T ≈ 350 K (``jaxmpc.plants.cstr``); the
controllers measure and track the concentration here (the notes' y_r = y case). The
plants draw ±10% on the kinetic and heat-transfer entries of Φ and Γ; the coolant
temperature may move ±8 K from nominal and 1.5 K a sample, and the concentration must
stay within ±0.12 mol/L of nominal while the setpoint steps down by 0.1 mol/L (higher
conversion). Prints the table and writes the figures to ``cstr-output/``.
"""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants, plots  # noqa: E402

RUNS, STEPS = 500, 120
model = plants.cstr(dt=0.1, measured="concentration")
u_bounds, du_bounds, y_bounds = (np.array([-8.0]), np.array([8.0])), (np.array([-1.5]), np.array([1.5])), \
    (np.array([-0.12]), np.array([0.12]))
design_noise = jm.Noise(np.diag([1e-6, 1e-2]), np.array([[1e-6]]))
C = np.asarray(model.C)
lqg = jm.lqg_design(model, C.T @ C, 1e-5 * np.eye(1), design_noise, 0.8)
mpc = jm.mpc_design(model, design_noise, 30, 5, np.eye(1), 1e-4 * np.eye(1), np.eye(1), 0.8,
                    u_bounds, du_bounds, y_bounds)

rng = np.random.default_rng(0)
Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
family = jm.LinearModel(Phi * (1 + 0.1 * rng.standard_normal((RUNS, 2, 2))),
                        Gamma * (1 + 0.1 * rng.standard_normal((RUNS, 2, 1))),
                        np.broadcast_to(C, (RUNS, 1, 2)))
setpoints = np.where(np.arange(STEPS)[:, None] >= 10, -0.1, 0.0)
results = jm.run_study({"LQG (saturated)": jm.saturated(jm.lqg_controller(lqg), u_bounds),
                        "MPC": jm.mpc_controller(mpc)},
                       family, jm.Noise(np.diag([1e-8, 1e-4]), np.array([[1e-7]])), setpoints,
                       seeds=RUNS, combine="zip", W_du=1e-4 * np.eye(1), u_bounds=u_bounds,
                       y_bounds=y_bounds, trajectories=True)
print(jm.summarize(results).table())
print("figures:", ", ".join(map(str, plots.write_figures(results, "cstr-output"))))
