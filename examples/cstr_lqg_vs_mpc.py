"""LQG against constrained MPC on the CSTR of Example 1, as one Monte Carlo study.

    python examples/cstr_lqg_vs_mpc.py

The reactor is linearised at C_A ≈ 0.5 mol/L, T ≈ 350 K (``jaxmpc.plants.cstr``). As in
Example 1, the temperature is measured and the concentration is controlled (C = [0 1],
C_r = [1 0]): both controllers estimate the concentration from the temperature, track
its setpoint through targets on C_r, and MPC bounds the predicted concentration. The
plants draw ±SPREAD on the kinetic and heat-transfer entries of Φ and Γ; the coolant
temperature may move ±8 K from nominal and 1.5 K a sample, and the concentration must
stay within ±0.12 mol/L of nominal while the setpoint steps down by 0.1 mol/L (higher
conversion). An unmeasured output has no offset-free guarantee under mismatch: on the
nominal plant (SPREAD = 0) the concentration settles on its setpoint (|offset| at the
noise level, no bound broken), while with a 2% spread the inferred concentration is
off by about 0.01 mol/L at the end and the runs that settle past the -0.12 bound break
it, under MPC as under LQG, whose predictions share the estimate's bias. Prints the
table and writes the figures to ``cstr-output/``.
"""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants, plots  # noqa: E402

RUNS, STEPS, SPREAD = 500, 120, 0.02
model = plants.cstr(dt=0.1, measured="temperature")
u_bounds, du_bounds, y_bounds = (np.array([-8.0]), np.array([8.0])), (np.array([-1.5]), np.array([1.5])), \
    (np.array([-0.12]), np.array([0.12]))
design_noise = jm.Noise(np.diag([1e-6, 1e-2]), np.array([[1e-2]]))
Cr = np.asarray(model.Cr)
lqg = jm.lqg_design(model, Cr.T @ Cr, 1e-5 * np.eye(1), design_noise, 0.8)
mpc = jm.mpc_design(model, design_noise, 30, 5, np.eye(1), 1e-4 * np.eye(1), np.eye(1), 0.8,
                    u_bounds, du_bounds, y_bounds)   # y_bounds on the concentration (controlled)

rng = np.random.default_rng(0)
Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
family = jm.LinearModel(Phi * (1 + SPREAD * rng.standard_normal((RUNS, 2, 2))),
                        Gamma * (1 + SPREAD * rng.standard_normal((RUNS, 2, 1))),
                        np.broadcast_to(model.C, (RUNS, 1, 2)), None, np.broadcast_to(Cr, (RUNS, 1, 2)))
setpoints = np.where(np.arange(STEPS)[:, None] >= 10, -0.1, 0.0)
results = jm.run_study({"LQG (clipped u, du)": jm.saturated(jm.lqg_controller(lqg), u_bounds, du_bounds),
                        "MPC": jm.mpc_controller(mpc)},
                       family, jm.Noise(np.diag([1e-8, 1e-4]), np.array([[1e-4]])), setpoints,
                       seeds=RUNS, combine="zip", u_bounds=u_bounds, du_bounds=du_bounds,
                       y_bounds=y_bounds, trajectories=True)
print(jm.summarize(results).table())
print("figures:", ", ".join(map(str, plots.write_figures(results, "cstr-output"))))
