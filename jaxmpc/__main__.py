"""Command line (``python -m jaxmpc``, also installed as the ``jaxmpc`` script).

``demo`` (the main job): LQG against constrained MPC on the embedded quadruple-tank
plant, as one Monte Carlo study: ``--runs`` plants drawn with parametric uncertainty
around the nominal one, each with its own noise seed, a setpoint schedule that drives
the inputs into their bounds. It prints the comparison table and writes the figures
and ``summary.csv`` to ``--out``; ``--save`` also writes the study's results
(``results.npz``, :meth:`~jaxmpc.StudyResults.load` reads it). ``--tune`` first tunes
both designs' knobs (the weight on u or Δu, α, σ²) by gradient (L-BFGS, ``--tune-steps``)
on one objective over training runs apart from the held-out ones, then compares the
tuned pair beside the demo's on the held-out runs and draws the objective histories
(``tuning.png``). ``--sweep`` runs instead the sweep of operating conditions
(:func:`sweep_study`): where MPC pays off over the clipped LQG, as the setpoint nears
the level bound and as a disturbance step grows, paired run by run, with
``sweep_*.png`` and ``sweep.csv``. ``--config FILE.json`` sets the same options
(``runs``, ``steps``, ``seed``, ``spread``, ``horizon``, ``out``, ``float32``, ``save``,
``tune``, ``tune_steps``, ``sweep``, ``sweep_runs``) from a file.

``design``: the batched LQG design demo (LQ gain + Kalman predictor for perturbed
plants) against scipy.

Float64 is used inside a scoped ``enable_x64`` context, never set globally. Both
commands keep JAX's persistent compilation cache in a per-user folder
(:func:`jaxmpc.compilation_cache`, for the command's run; JAXMPC_CACHE_DIR moves it), so a second run
loads its programs instead of compiling them; ``--no-cache`` or JAXMPC_CACHE=0 turns
it off.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import os
import pathlib
import sys
import time

import jax
import numpy as np

from ._internals import enable_x64

LQG_NAME = "LQG (clipped u, du)"
DEMO_DEFAULTS = dict(runs=1000, steps=100, seed=0, spread=0.05, horizon=20, out="jaxmpc-output",
                     float32=False, save=False, tune=False, tune_steps=10, sweep=False, sweep_runs=200)


# The knobs of both designs: the input (LQG) or move (MPC) weight w, the innovation
# filter α and the design's process-noise variance σ²; the demo's designs use these.
DEMO_KNOBS = {"w": 0.1, "alpha": 0.9, "sigma2": 0.01}
TUNE_TRAINING_RUNS = 32  # training runs of --tune (plants and seeds apart from the held-out ones)


def tuning_spec() -> dict:
    """Return the knobs of --tune and the ranges they stay in.

    The weight w and σ² within two decades either side of their start (DEMO_KNOBS), α within
    0.5–0.99.
    """
    from jaxmpc.tuning import Knob

    return {"w": Knob("positive", low=1e-3, high=10.0), "alpha": Knob("unit", low=0.5, high=0.99),
            "sigma2": Knob("positive", low=1e-4, high=1.0)}


def demo_designs(horizon: int):
    """Build the demo's two controllers as traceable functions of their knobs.

    (lqg, mpc): the demo's two controllers as functions of their knobs (DEMO_KNOBS),
    traceable, so that --tune differentiates through them. The LQG sits behind an
    actuator that clips its moves and inputs to MPC's bounds, its estimator fed the
    applied input (anti-windup): the same limits for both.
    """
    import jaxmpc as jm
    from jaxmpc import plants, study

    case = plants.quadruple_tank_case()
    # NumPy where the knobs are numbers (an eager JAX operation compiles a program), JAX where they are traced.
    C = np.asarray(case.model.C)
    eye = lambda n: np.eye(n, dtype=C.dtype)  # noqa: E731
    noise = lambda k: jm.Noise(k["sigma2"] * eye(4), 1e-3 * eye(2))  # noqa: E731

    def lqg(k):
        params = jm.lqg_design(case.model, noise(k), C.T @ C, k["w"] * eye(2), k["alpha"])
        return study.saturated(study.lqg_controller(params), case.u_bounds, case.du_bounds)

    def mpc(k):
        params = jm.mpc_design(case.model, noise(k), horizon, min(5, horizon), eye(2), k["w"] * eye(2),
                               eye(2), k["alpha"], case.u_bounds, case.du_bounds, case.y_bounds)
        return study.mpc_controller(params, qp_method="dual")  # w > 0: a positive-definite Hessian

    return lqg, mpc


def demo_setpoints(steps: int):
    """Return the demo's setpoint schedule: two steps, at a tenth and at half of ``steps``."""
    k = np.arange(steps)[:, None]
    setpoints = np.where(k >= steps // 10, np.array([2.0, 1.6]), 0.0)
    return np.where(k >= steps // 2, np.array([-1.0, 0.5]), setpoints)


# The demo's band figure reads the trajectories of at most this many runs, spread evenly
# over all of them, so that a large --runs keeps its memory to the metrics.
DEMO_TRAJECTORIES = 2_000


def demo_study(runs: int, steps: int, seed: int, spread: float, horizon: int, trajectories=DEMO_TRAJECTORIES,
               tuned=None):
    """Return the main job's study: returns (results, summary).

    ``tuned`` ({"LQG": knobs, "MPC": knobs}, from :func:`tune_demo`) adds the tuned pair
    beside the demo's.
    """
    from jaxmpc import plants, study

    case = plants.quadruple_tank_case()
    lqg, mpc = demo_designs(horizon)
    controllers = {LQG_NAME: lqg(DEMO_KNOBS), "MPC": mpc(DEMO_KNOBS)}
    if tuned is not None:
        controllers.update({"LQG tuned": lqg(tuned["LQG"]), "MPC tuned": mpc(tuned["MPC"])})
    family = plants.quadruple_tank_family(runs, spread, seed)
    # Every controller is costed by eq. 151 with MPC's weights (the study's default).
    results = study.run_study(controllers, family, case.noise, demo_setpoints(steps), seeds=np.arange(runs) + seed,
                              combine="zip", u_bounds=case.u_bounds,
                              du_bounds=case.du_bounds, y_bounds=case.y_bounds, trajectories=trajectories)
    return results, study.summarize(results)


SWEEP_DU = 0.15  # the sweep's actuator: at most 0.15 V a sample on each pump (the case allows 0.3)
SWEEP_DISTANCES = (1.5, 1.0, 0.6, 0.3, 0.15)  # setpoint of level 1 below its upper bound, V
SWEEP_STEPS = (0.0, 0.25, 0.5, 0.75, 1.0)  # disturbance steps on the pumps' inflows, V (opposite signs)


def sweep_study(runs: int, steps: int, seed: int, spread: float, horizon: int):
    """Return the demo's sweep of operating conditions, one compiled study.

    ``runs`` plants and seeds (zipped) under every value of two sweeps, the setpoint's
    distance to the level bound (level 1 stepping to 2.5 − d V, level 2 to 1 V) and the size
    of a disturbance step into the pumps' inflows half way (levels held at 1.5 V). Both
    controllers drive a slower actuator (Δu within ±SWEEP_DU): the LQG behind the clipping
    actuator, and MPC with the LQ terminal cost (``w_inf=None``) and those bounds in its QP.
    Returns (results, sweeps, summaries per sweep).
    """
    import jaxmpc as jm
    from jaxmpc import plants, study, sweep

    case = plants.quadruple_tank_case()
    C = np.asarray(case.model.C)
    eye = lambda n: np.eye(n, dtype=C.dtype)  # noqa: E731
    du_bounds = (-SWEEP_DU * np.ones(2), SWEEP_DU * np.ones(2))
    noise = jm.Noise(DEMO_KNOBS["sigma2"] * eye(4), 1e-3 * eye(2))
    lqg = jm.lqg_design(case.model, noise, C.T @ C, DEMO_KNOBS["w"] * eye(2), DEMO_KNOBS["alpha"])
    mpc = jm.mpc_design(case.model, noise, horizon, min(5, horizon), eye(2), DEMO_KNOBS["w"] * eye(2), None,
                        DEMO_KNOBS["alpha"], case.u_bounds, du_bounds, case.y_bounds)
    controllers = {LQG_NAME: study.saturated(study.lqg_controller(lqg), case.u_bounds, du_bounds),
                   "MPC": study.mpc_controller(mpc, qp_method="dual")}
    family = plants.quadruple_tank_family(runs, spread, seed)
    family = family._replace(Gamma_d=family.Gamma)  # disturbances enter as the pumps' inflows do
    distance = sweep.bound_distance_sweep(SWEEP_DISTANCES, case.y_bounds[1], steps, others=[1.0, 1.0])
    held = sweep.step_schedule(steps, steps // 10, [0.0, 0.0], [1.5, 1.5])
    step = sweep.disturbance_step_sweep(SWEEP_STEPS, [1.0, -1.0], held)
    sweeps, setpoints, disturbances = sweep.stack_sweeps(distance, step)
    results = study.run_study(controllers, family, case.noise, setpoints, disturbances=disturbances,
                              seeds=np.arange(runs) + seed, combine="sweep", u_bounds=case.u_bounds,
                              du_bounds=du_bounds, y_bounds=case.y_bounds)
    return results, sweeps, [sweep.sweep_summaries(results, s) for s in sweeps]


def write_csv(path: pathlib.Path, records: list[dict]) -> None:
    """Rows of dicts (one set of keys) as a CSV file with a header."""
    with open(path, "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(records[0]))
        writer.writeheader()
        writer.writerows(records)


def run_sweep_job(options: dict) -> dict:
    """Run ``demo --sweep``: the sweep study, its table, figures and CSV files."""
    from jaxmpc import sweep

    out = pathlib.Path(options["out"])
    t0 = time.perf_counter()
    results, sweeps, summaries = sweep_study(options["sweep_runs"], options["steps"], options["seed"],
                                             options["spread"], options["horizon"])
    seconds = time.perf_counter() - t0
    print(f"Where MPC pays off over the clipped LQG, quadruple tank: {options['sweep_runs']} runs (plants and seeds) "
          f"under each of {results.setpoints.shape[0]} conditions x {options['steps']} steps, "
          f"{options['spread']:.0%} parameter spread, moves within ±{SWEEP_DU} V a sample")
    for s, rows in zip(sweeps, summaries):
        print()
        print(sweep.sweep_table(rows, s))
    print(f"\nstudy time {seconds:.1f} s (compile included); negative differences: MPC cheaper")
    out.mkdir(parents=True, exist_ok=True)
    records = [{"sweep": s.name, "value": float(v), **record}
               for s, rows in zip(sweeps, summaries) for v, summary in zip(s.values, rows)
               for record in summary.paired_records()]
    write_csv(out / "sweep.csv", records)
    figures = []
    try:
        from jaxmpc import plots

        figures = [plots.sweep_figure(rows, s, out / f"sweep_{i + 1}.png")
                   for i, (s, rows) in enumerate(zip(sweeps, summaries))]
    except ImportError:
        print("matplotlib is not installed (pip install 'jaxmpc[plot]'): no figures written")
    print(f"written: {', '.join(str(p) for p in [out / 'sweep.csv', *figures])}")
    return {"summaries": summaries, "figures": figures}


def tune_demo(steps: int, seed: int, spread: float, horizon: int, tune_steps: int) -> dict:
    """Tune both demo designs' knobs by L-BFGS on one objective over the same training runs.

    --tune: both designs' knobs tuned by L-BFGS on one objective (eq. 151 with MPC's
    weights, plus squared bound excess) over the same training runs, whose plants and
    seeds are apart from the held-out study's. Returns {"LQG": result, "MPC": result}
    (:class:`~jaxmpc.TuneResult`).
    """
    from jaxmpc import plants, tuning

    case = plants.quadruple_tank_case()
    spec = tuning_spec()
    family = plants.quadruple_tank_family(TUNE_TRAINING_RUNS, spread, seed + 1)
    seeds = np.arange(TUNE_TRAINING_RUNS) + 10**6 + seed
    results = {}
    for name, design in zip(("LQG", "MPC"), demo_designs(horizon)):
        objective = tuning.closed_loop_objective(
            spec, design, family, case.noise, demo_setpoints(steps), seeds=seeds, combine="zip",
            w_e=np.eye(2), w_du=0.1 * np.eye(2), u_bounds=case.u_bounds, du_bounds=case.du_bounds,
            y_bounds=case.y_bounds, violation_weight=10.0, example_knobs=DEMO_KNOBS)
        results[name] = tuning.tune(spec, objective, [DEMO_KNOBS], steps=tune_steps, progress=False)
    return results


def at_bound(knob, value: float) -> bool:
    """Whether a tuned knob ended within 1% of its range's ends (log range for "positive")."""
    if not knob.bounded:
        return False
    scale = np.log if knob.kind == "positive" else (lambda v: v)
    low, high, v = scale(knob.low), scale(knob.high), scale(value)
    return bool(min(v - low, high - v) <= 0.01 * (high - low))


def held_out_gains(results) -> str:
    """Pair each tuned design against its untuned one on the held-out runs.

    Each tuned design against its own untuned one on the held-out runs (the paired
    rows of :func:`~jaxmpc.summarize`): what the tuning bought on runs it did not see.
    """
    from jaxmpc.summary import summarize

    lines = ["tuned against untuned on the held-out runs (paired, eq. 151 cost; negative: tuning helped):"]
    for base, tuned in ((LQG_NAME, "LQG tuned"), ("MPC", "MPC tuned")):
        p = summarize(results, reference=base).pair(tuned)
        lines.append(f"  {tuned} − {base}: mean {p.mean:.4g} [{p.mean_low:.4g}, {p.mean_high:.4g}], "
                     f"tuned cheaper in {p.better:.0%} of {p.runs} runs")
    return "\n".join(lines)


def run_main_job(options: dict) -> dict:
    """Run the main job: the default study (and ``--tune``), its table, figures and CSV files."""
    out = pathlib.Path(options["out"])
    tuned = histories = None
    if options["tune"]:
        t0 = time.perf_counter()
        runs = tune_demo(options["steps"], options["seed"], options["spread"], options["horizon"],
                         options["tune_steps"])
        tuned = {name: {k: float(v[0]) for k, v in r.knobs.items()} for name, r in runs.items()}
        histories = {name: r.history[:, 0] for name, r in runs.items()}
        print(f"tuned on {TUNE_TRAINING_RUNS} training runs (other plants and seeds), {options['tune_steps']} L-BFGS "
              f"steps, {time.perf_counter() - t0:.1f} s:")
        spec = tuning_spec()
        for name, knobs in tuned.items():
            text = ", ".join(f"{k} {DEMO_KNOBS[k]:.3g} -> {v:.3g}" + (" (at its bound)" if at_bound(spec[k], v) else "")
                             for k, v in knobs.items())
            print(f"  {name}: {text}; objective {histories[name][0]:.4g} -> {histories[name][-1]:.4g}")
    t0 = time.perf_counter()
    results, summary = demo_study(options["runs"], options["steps"], options["seed"],
                                  options["spread"], options["horizon"], tuned=tuned)
    seconds = time.perf_counter() - t0
    print(f"LQG vs MPC on the quadruple tank: {options['runs']} runs x {options['steps']} steps, "
          f"{options['spread']:.0%} parameter spread, noise, u/du/y bounds "
          f"({'float32' if options['float32'] else 'float64'})")
    print(f"{LQG_NAME}: the LQG of the same weights behind an actuator that clips its moves and inputs to "
          "MPC's bounds, its estimator fed the applied input")
    print(summary.table())
    if tuned is not None:
        print(held_out_gains(results))
    per = ", ".join(f"{n} {s:.1f} s" for n, s in results.seconds.items())
    print(f"study time {seconds:.1f} s (compile included; {per})")
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "summary.csv", summary.records())
    if summary.paired:
        write_csv(out / "paired.csv", summary.paired_records())
    try:
        from jaxmpc import plots

        figures = plots.write_figures(results, out)
        if histories is not None:
            figures.append(plots.tuning_history(histories, out / "tuning.png"))
    except ImportError:
        print("matplotlib is not installed (pip install 'jaxmpc[plot]'): no figures written")
        figures = []
    written = [out / "summary.csv", *([out / "paired.csv"] if summary.paired else []), *figures]
    if options["save"]:
        results.save(out / "results.npz")
        written.append(out / "results.npz")
    print(f"written: {', '.join(str(p) for p in written)}")
    return {"summary": summary, "figures": figures}


def _perturbed_plants(model, runs: int, spread: float, seed: int):
    rng = np.random.default_rng(seed)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    Phis = Phi * (1 + spread * rng.standard_normal((runs, *Phi.shape)))
    Gammas = Gamma * (1 + spread * rng.standard_normal((runs, *Gamma.shape)))
    return Phis, Gammas


def run_design_demo(runs: int, seed: int, out: pathlib.Path, spread: float) -> dict:
    """Run ``design``: batched LQR designs against a loop over scipy's ``solve_discrete_are``."""
    import scipy.linalg as sla

    import jaxmpc as jm
    from jaxmpc.plants import quadruple_tank

    model = quadruple_tank()
    n, m, r = model.n, model.m, model.r
    C = np.asarray(model.C)
    Wx, Wu = C.T @ C, 0.1 * np.eye(m)
    R1, R2 = 0.01 * np.eye(n), 0.001 * np.eye(r)

    Phis, Gammas = _perturbed_plants(model, runs, spread, seed)

    def design(Phi, Gamma):
        lq = jm.solve_lqr(Phi, Gamma, Wx, Wu)
        kf = jm.solve_kalman_predictor(Phi, C, R1, R2)
        loop = jm.spectral_radius(jm.lqg_closed_loop(Phi, Gamma, C, lq.G, kf.L))
        return lq.status, kf.status, lq.closed_loop_radius, kf.closed_loop_radius, loop

    batched = jax.jit(jax.vmap(design))
    t0 = time.perf_counter()
    jax.block_until_ready(batched(Phis, Gammas))
    compile_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    lq_status, kf_status, lq_rho, kf_rho, loop_rho = jax.block_until_ready(batched(Phis, Gammas))
    run_s = time.perf_counter() - t0

    loops = min(runs, 200)
    t0 = time.perf_counter()
    for i in range(loops):
        sla.solve_discrete_are(Phis[i], Gammas[i], Wx, Wu)
        sla.solve_discrete_are(Phis[i].T, C.T, R1, R2)
    scipy_us = (time.perf_counter() - t0) / loops * 1e6

    ok = (np.asarray(lq_status) == 0) & (np.asarray(kf_status) == 0)
    rows = [
        ("plants designed", f"{runs}"),
        ("designs solved", f"{int(ok.sum())}"),
        ("rho(Phi - Gamma G): median / max", f"{np.median(lq_rho):.4f} / {np.max(lq_rho):.4f}"),
        ("rho(Phi - L C): median / max", f"{np.median(kf_rho):.4f} / {np.max(kf_rho):.4f}"),
        ("rho(LQG closed loop, eq. 63): max", f"{np.max(loop_rho):.4f}"),
        ("jaxmpc: compile (s)", f"{compile_s:.2f}"),
        ("jaxmpc: LQ + Kalman per plant (us)", f"{run_s / runs * 1e6:.1f}"),
        ("scipy loop: LQ + Kalman per plant (us)", f"{scipy_us:.1f}"),
        ("speed-up", f"{scipy_us / (run_s / runs * 1e6):.1f}x"),
    ]
    width = max(len(k) for k, _ in rows)
    print(f"LQG design for {runs} quadruple-tank plants ({spread:.0%} parameter spread)")
    for key, value in rows:
        print(f"  {key:<{width}}  {value}")

    out.mkdir(parents=True, exist_ok=True)
    figure = out / "design_demo.png"
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is not installed (pip install 'jaxmpc[plot]'): no figure written")
        return dict(rows)
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.hist(np.asarray(lq_rho), bins=40, alpha=0.7, label="ρ(Φ − ΓG)")
    ax.hist(np.asarray(kf_rho), bins=40, alpha=0.7, label="ρ(Φ − LC)")
    ax.set_xlabel("closed-loop spectral radius")
    ax.set_ylabel("plants")
    ax.set_title("LQ regulator and Kalman predictor over perturbed plants")
    ax.legend()
    fig.tight_layout()
    fig.savefig(figure, dpi=120)
    plt.close(fig)
    print(f"figure written to {figure}")
    return dict(rows)


def _demo_options(args) -> dict:
    options = dict(DEMO_DEFAULTS)
    if args.config is not None:
        try:
            loaded = json.loads(pathlib.Path(args.config).read_text())
        except (OSError, json.JSONDecodeError) as err:
            raise SystemExit(f"jaxmpc demo: cannot read the config file {args.config}: {err}") from err
        if not isinstance(loaded, dict):
            raise SystemExit(f"jaxmpc demo: {args.config} must hold a JSON object of options")
        unknown = sorted(set(loaded) - set(DEMO_DEFAULTS))
        if unknown:
            raise SystemExit(f"jaxmpc demo: unknown option(s) in {args.config}: {', '.join(unknown)} "
                             f"(known: {', '.join(DEMO_DEFAULTS)})")
        options.update(loaded)
    for key in DEMO_DEFAULTS:
        value = getattr(args, key, None)
        if value is not None and value is not False:
            options[key] = value
    for key in ("runs", "steps", "horizon", "tune_steps", "sweep_runs"):
        if isinstance(options[key], bool) or not isinstance(options[key], int) or options[key] < 1:
            raise SystemExit(f"jaxmpc demo: {key} must be a positive integer, got {options[key]!r}")
    if options["steps"] < 10:
        raise SystemExit("jaxmpc demo: steps must be at least 10 (the setpoint schedule needs them)")
    if isinstance(options["seed"], bool) or not isinstance(options["seed"], int) or options["seed"] < 0:
        raise SystemExit(f"jaxmpc demo: seed must be a non-negative integer, got {options['seed']!r}")
    spread = options["spread"]
    if isinstance(spread, bool) or not isinstance(spread, int | float) or not 0 <= spread < 1:
        raise SystemExit(f"jaxmpc demo: spread must be a number in [0, 1), got {spread!r}")
    if not isinstance(options["out"], str) or not options["out"]:
        raise SystemExit(f"jaxmpc demo: out must be a folder name, got {options['out']!r}")
    for key in ("float32", "save", "tune", "sweep"):
        if not isinstance(options[key], bool):
            raise SystemExit(f"jaxmpc demo: {key} must be true or false, got {options[key]!r}")
    if options["sweep"] and options["tune"]:
        raise SystemExit("jaxmpc demo: --sweep and --tune are separate jobs; give one")
    return options


def cache_scope(no_cache: bool = False):
    """Open the command line's persistent compilation cache for the block.

    The command line's persistent compilation cache (every program, however quickly
    it compiled) for the block, unless ``no_cache`` or JAXMPC_CACHE=0: a context that
    yields the folder, or None.
    """
    if no_cache or os.environ.get("JAXMPC_CACHE", "1") == "0":
        return contextlib.nullcontext()
    from ._compile import compilation_cache

    return compilation_cache(min_compile_seconds=0.0)


def main(argv=None) -> None:
    """Parse the command line and run its command."""
    parser = argparse.ArgumentParser(prog="jaxmpc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="LQG vs MPC Monte Carlo study on the quadruple tank (main job)")
    demo.add_argument("--runs", type=int, help=f"Monte Carlo runs (default {DEMO_DEFAULTS['runs']})")
    demo.add_argument("--steps", type=int, help=f"samples per run (default {DEMO_DEFAULTS['steps']})")
    demo.add_argument("--seed", type=int, help="seed of the plant draws and noise (default 0)")
    demo.add_argument("--spread", type=float, help="relative parameter spread (default 0.05)")
    demo.add_argument("--horizon", type=int, help="MPC prediction horizon p (default 20)")
    demo.add_argument("--out", type=str, help="output folder (default jaxmpc-output)")
    demo.add_argument("--float32", action="store_true", default=None, help="float32 instead of float64")
    demo.add_argument("--save", action="store_true", default=None,
                      help="also write the study's results to results.npz (StudyResults.load reads it)")
    demo.add_argument("--tune", action="store_true", default=None,
                      help="first tune both designs' knobs by gradient on training runs, then compare the "
                           "tuned pair beside the demo's on the held-out runs")
    demo.add_argument("--tune-steps", type=int, dest="tune_steps",
                      help=f"L-BFGS steps of --tune (default {DEMO_DEFAULTS['tune_steps']})")
    demo.add_argument("--sweep", action="store_true", default=None,
                      help="run the sweep of operating conditions instead: where MPC pays off over the clipped "
                           "LQG as the setpoint nears the level bound and as a disturbance step grows")
    demo.add_argument("--sweep-runs", type=int, dest="sweep_runs",
                      help=f"runs under each condition of --sweep (default {DEMO_DEFAULTS['sweep_runs']})")
    demo.add_argument("--config", type=pathlib.Path, help="JSON file with any of the options above")
    demo.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    design = sub.add_parser("design", help="batched LQG design demo against scipy")
    design.add_argument("--runs", type=int, default=1000, help="number of perturbed plants")
    design.add_argument("--seed", type=int, default=0)
    design.add_argument("--spread", type=float, default=0.05, help="relative parameter spread")
    design.add_argument("--out", type=pathlib.Path, default=pathlib.Path("jaxmpc-output"))
    design.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    design.add_argument("--no-cache", action="store_true", help="no persistent compilation cache")
    args = parser.parse_args(argv)
    if args.command == "design":
        if args.runs < 1:
            parser.error("--runs must be at least 1")
        with cache_scope(args.no_cache), enable_x64(not args.float32):
            run_design_demo(args.runs, args.seed, args.out, args.spread)
        return
    options = _demo_options(args)
    # No XLA_FLAGS: jaxmpc's programs carry their own compile options, which a JAX that
    # does not know one drops, where XLA stops the process at a flag it does not know.
    with cache_scope(args.no_cache), enable_x64(not options["float32"]):
        (run_sweep_job if options["sweep"] else run_main_job)(options)


def cli() -> None:
    """``python -m jaxmpc`` and the ``jaxmpc`` script.

    :func:`main`, then the process ends without the interpreter's teardown (JAX's and every
    module's finalisation, a noticeable part of a second run's wall time). By then the
    command has written and closed every file (figures, CSV, results, the persistent cache's
    entries, which JAX and jaxmpc write as they compile); an error still exits as Python
    does.
    """
    main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    cli()
