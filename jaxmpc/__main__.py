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
(``tuning.png``). ``--config FILE.json`` sets the same options (``runs``, ``steps``,
``seed``, ``spread``, ``horizon``, ``out``, ``float32``, ``save``, ``tune``,
``tune_steps``) from a file.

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
                     float32=False, save=False, tune=False, tune_steps=10)


# The knobs of both designs: the input (LQG) or move (MPC) weight w, the innovation
# filter α and the design's process-noise variance σ²; the demo's designs use these.
DEMO_KNOBS = {"w": 0.1, "alpha": 0.9, "sigma2": 0.01}
TUNE_TRAINING_RUNS = 32  # training runs of --tune (plants and seeds apart from the held-out ones)


def demo_designs(horizon: int):
    """(lqg, mpc): the demo's two controllers as functions of their knobs (DEMO_KNOBS),
    traceable, so that --tune differentiates through them. The LQG sits behind an
    actuator that clips its moves and inputs to MPC's bounds, its estimator fed the
    applied input (anti-windup): the same limits for both."""
    import jaxmpc as jm
    from jaxmpc import plants, study

    case = plants.quadruple_tank_case()
    # NumPy where the knobs are numbers (an eager JAX operation compiles a program), JAX where they are traced.
    C = np.asarray(case.model.C)
    eye = lambda n: np.eye(n, dtype=C.dtype)  # noqa: E731
    noise = lambda k: jm.Noise(k["sigma2"] * eye(4), 1e-3 * eye(2))  # noqa: E731

    def lqg(k):
        params = jm.lqg_design(case.model, C.T @ C, k["w"] * eye(2), noise(k), k["alpha"])
        return study.saturated(study.lqg_controller(params), case.u_bounds, case.du_bounds)

    def mpc(k):
        params = jm.mpc_design(case.model, noise(k), horizon, min(5, horizon), eye(2), k["w"] * eye(2),
                               eye(2), k["alpha"], case.u_bounds, case.du_bounds, case.y_bounds)
        return study.mpc_controller(params, qp_method="dual")  # w > 0: a positive-definite Hessian

    return lqg, mpc


def demo_setpoints(steps: int):
    k = np.arange(steps)[:, None]
    setpoints = np.where(k >= steps // 10, np.array([2.0, 1.6]), 0.0)
    return np.where(k >= steps // 2, np.array([-1.0, 0.5]), setpoints)


def demo_study(runs: int, steps: int, seed: int, spread: float, horizon: int, trajectories=True, tuned=None):
    """The main job's study: returns (results, summary). ``tuned`` ({"LQG": knobs,
    "MPC": knobs}, from :func:`tune_demo`) adds the tuned pair beside the demo's."""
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


def tune_demo(steps: int, seed: int, spread: float, horizon: int, tune_steps: int) -> dict:
    """--tune: both designs' knobs tuned by L-BFGS on one objective (eq. 151 with MPC's
    weights, plus squared bound excess) over the same training runs, whose plants and
    seeds are apart from the held-out study's. Returns {"LQG": result, "MPC": result}
    (:class:`~jaxmpc.TuneResult`)."""
    from jaxmpc import plants, tuning
    from jaxmpc.tuning import Knob

    case = plants.quadruple_tank_case()
    spec = {"w": Knob("positive"), "alpha": Knob("unit"), "sigma2": Knob("positive")}
    family = plants.quadruple_tank_family(TUNE_TRAINING_RUNS, spread, seed + 1)
    seeds = np.arange(TUNE_TRAINING_RUNS) + 10**6 + seed
    results = {}
    for name, design in zip(("LQG", "MPC"), demo_designs(horizon)):
        objective = tuning.closed_loop_objective(
            spec, design, family, case.noise, demo_setpoints(steps), seeds=seeds, combine="zip",
            W_e=np.eye(2), W_du=0.1 * np.eye(2), u_bounds=case.u_bounds, du_bounds=case.du_bounds,
            y_bounds=case.y_bounds, violation_weight=10.0, example_knobs=DEMO_KNOBS)
        results[name] = tuning.tune(spec, objective, [DEMO_KNOBS], steps=tune_steps, progress=False)
    return results


def run_main_job(options: dict) -> dict:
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
        for name, knobs in tuned.items():
            text = ", ".join(f"{k} {DEMO_KNOBS[k]:.3g} -> {v:.3g}" for k, v in knobs.items())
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
    per = ", ".join(f"{n} {s:.1f} s" for n, s in results.seconds.items())
    print(f"study time {seconds:.1f} s (compile included; {per})")
    out.mkdir(parents=True, exist_ok=True)
    with open(out / "summary.csv", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=list(summary.records()[0]))
        writer.writeheader()
        writer.writerows(summary.records())
    try:
        from jaxmpc import plots

        figures = plots.write_figures(results, out)
        if histories is not None:
            figures.append(plots.tuning_history(histories, out / "tuning.png"))
    except ImportError:
        print("matplotlib is not installed (pip install 'jaxmpc[plot]'): no figures written")
        figures = []
    written = [out / "summary.csv", *figures]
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
        loaded = json.loads(pathlib.Path(args.config).read_text())
        unknown = sorted(set(loaded) - set(DEMO_DEFAULTS))
        if unknown:
            raise SystemExit(f"jaxmpc demo: unknown option(s) in {args.config}: {', '.join(unknown)} "
                             f"(known: {', '.join(DEMO_DEFAULTS)})")
        options.update(loaded)
    for key in DEMO_DEFAULTS:
        value = getattr(args, key, None)
        if value is not None and value is not False:
            options[key] = value
    for key in ("runs", "steps", "horizon", "tune_steps"):
        if not isinstance(options[key], int) or options[key] < 1:
            raise SystemExit(f"jaxmpc demo: {key} must be a positive integer, got {options[key]!r}")
    if options["steps"] < 10:
        raise SystemExit("jaxmpc demo: steps must be at least 10 (the setpoint schedule needs them)")
    return options


def cache_scope(no_cache: bool = False):
    """The command line's persistent compilation cache (every program, however quickly
    it compiled) for the block, unless ``no_cache`` or JAXMPC_CACHE=0: a context that
    yields the folder, or None."""
    if no_cache or os.environ.get("JAXMPC_CACHE", "1") == "0":
        return contextlib.nullcontext()
    from ._compile import compilation_cache

    return compilation_cache(min_compile_seconds=0.0)


def main(argv=None) -> None:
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
        run_main_job(options)


def cli() -> None:
    """``python -m jaxmpc`` and the ``jaxmpc`` script: :func:`main`, then the process ends
    without the interpreter's teardown (JAX's and every module's finalisation, a
    noticeable part of a second run's wall time). By then the command has written and
    closed every file (figures, CSV, results, the persistent cache's entries, which JAX
    and jaxmpc write as they compile); an error still exits as Python does."""
    main()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


if __name__ == "__main__":
    cli()
