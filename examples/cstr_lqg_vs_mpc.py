"""LQG against constrained MPC on the CSTR of Example 1 at its unstable operating point.

    python examples/cstr_lqg_vs_mpc.py

The reactor is linearised at Example 1's steady state, C_A ≈ 0.5 mol/L, T ≈ 350 K
(``jaxmpc.plants.cstr``), the middle of its three steady states and a saddle: one pole
of Φ is 1.33 a sample, so an input held at its bound lets the state run away. As in
Example 1 the temperature is measured and the concentration controlled (C = [0 1],
C_r = [1 0]); the setpoint steps the concentration down by 0.1 mol/L (higher
conversion) and it must stay within ±0.12 mol/L. The plants draw ±SPREAD on the entries
of Φ and Γ, with process and measurement noise. The coolant temperature may move
±U_MAX K from nominal and 3 K a sample; the study is repeated for each U_MAX.

Both controllers are offset-free designs on the same Kalman predictor: LQG with the
innovation bias (α = 0.8) behind an actuator that clips each move and input, and
conventional MPC whose terminal weight is the LQ cost-to-go (``w_inf=None``), with
the bounds in its QP. A run that diverges (the state running away) is counted apart;
cost and violations are compared on the runs where neither diverged, paired by plant
and noise seed. Prints one table row per U_MAX and writes the figures of the tightest
bound's study to ``cstr-output/``.
"""

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

import jaxmpc as jm  # noqa: E402
from jaxmpc import plants, plots  # noqa: E402

RUNS, STEPS, SPREAD = 300, 120, 0.02
U_MAX = (4.0, 6.0, 8.0, 12.0)  # coolant bounds, K from nominal
model = plants.cstr(dt=0.1, measured="temperature")
Cr = np.asarray(model.Cr)
design_noise = jm.Noise(np.diag([1e-6, 1e-2]), np.array([[1e-2]]))
du_bounds, y_bounds = (np.array([-3.0]), np.array([3.0])), (np.array([-0.12]), np.array([0.12]))
lqg = jm.lqg_design(model, design_noise, Cr.T @ Cr, 1e-4 * np.eye(1), 0.8)

rng = np.random.default_rng(0)
Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
family = jm.LinearModel(Phi * (1 + SPREAD * rng.standard_normal((RUNS, 2, 2))),
                        Gamma * (1 + SPREAD * rng.standard_normal((RUNS, 2, 1))),
                        np.broadcast_to(model.C, (RUNS, 1, 2)), None, np.broadcast_to(Cr, (RUNS, 1, 2)))
setpoints = np.where(np.arange(STEPS)[:, None] >= 10, -0.1, 0.0)
noise = jm.Noise(np.diag([1e-8, 1e-4]), np.array([[1e-4]]))

print(f"{RUNS} runs a bound, ±{SPREAD:.0%} on Φ and Γ; paired over the runs where neither diverged\n")
print(f"{'u bound':>8} | {'diverged LQG':>12} {'MPC':>6} | {'y violated LQG':>14} {'MPC':>6} | "
      f"{'mean cost LQG':>13} {'MPC':>8} {'MPC cheaper':>11}")
figures, rows = None, []
for u_max in U_MAX:
    u_bounds = (np.array([-u_max]), np.array([u_max]))
    mpc = jm.mpc_design(model, design_noise, 30, 5, np.eye(1), 1e-4 * np.eye(1), None, 0.8,
                        u_bounds, du_bounds, y_bounds)  # y_bounds on the concentration (controlled)
    results = jm.run_study({"LQG": jm.saturated(jm.lqg_controller(lqg), u_bounds, du_bounds),
                            "MPC": jm.mpc_controller(mpc)},
                           family, noise, setpoints, seeds=RUNS, combine="zip", u_bounds=u_bounds,
                           du_bounds=du_bounds, y_bounds=y_bounds, trajectories=figures is None)
    lost = jm.diverged_runs(results)
    both = ~lost["LQG"] & ~lost["MPC"]
    cost, violated = ({name: np.reshape(getattr(met, field), -1)[both] for name, met in results.metrics.items()}
                      for field in ("cost", "y_violation_steps"))
    row = dict(bound=u_max, lost={k: v.mean() for k, v in lost.items()},
               violated={k: (v > 0).mean() for k, v in violated.items()},
               cost={k: v.mean() for k, v in cost.items()}, cheaper=(cost["MPC"] < cost["LQG"]).mean())
    rows.append(row)
    print(f"{u_max:>6.0f} K | {row['lost']['LQG']:>12.1%} {row['lost']['MPC']:>6.1%} | "
          f"{row['violated']['LQG']:>14.1%} {row['violated']['MPC']:>6.1%} | "
          f"{row['cost']['LQG']:>13.4g} {row['cost']['MPC']:>8.4g} {row['cheaper']:>11.0%}")
    if figures is None:
        figures = plots.write_figures(results, "cstr-output")


def bounds_where(test):
    chosen = [f"±{row['bound']:g}" for row in rows if test(row)]
    return ", ".join(chosen) + " K" if chosen else "none of the bounds"


print(f"\nMPC diverged in fewer runs than the clipped LQG at "
      f"{bounds_where(lambda r: r['lost']['MPC'] < r['lost']['LQG'])}, and broke the concentration bound "
      f"in fewer of the runs both kept at "
      f"{bounds_where(lambda r: r['violated']['MPC'] < r['violated']['LQG'])}.")
print(f"On the runs both kept, the clipped LQG had the lower mean cost at "
      f"{bounds_where(lambda r: r['cost']['LQG'] < r['cost']['MPC'])} and MPC at "
      f"{bounds_where(lambda r: r['cost']['MPC'] < r['cost']['LQG'])}.")
print("figures (the tightest bound):", ", ".join(map(str, figures)))
