"""Command line: ``python -m jaxmpc demo`` (also installed as the ``jaxmpc`` script).

The demo designs LQG controllers (LQ gain + Kalman predictor) for the embedded
quadruple-tank plant and for a batch of perturbed plants in one vmapped call, prints
a table of the closed-loop properties and writes a figure of the closed-loop poles.
Float64 is used inside a scoped ``jax.enable_x64`` context, never set globally.
"""

from __future__ import annotations

import argparse
import pathlib
import time

import jax
import numpy as np


def _perturbed_plants(model, runs: int, spread: float, seed: int):
    rng = np.random.default_rng(seed)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    Phis = Phi * (1 + spread * rng.standard_normal((runs, *Phi.shape)))
    Gammas = Gamma * (1 + spread * rng.standard_normal((runs, *Gamma.shape)))
    return Phis, Gammas


def run_demo(runs: int, seed: int, out: pathlib.Path, spread: float) -> dict:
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


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(prog="jaxmpc", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    demo = sub.add_parser("demo", help="LQG design demo on the embedded quadruple-tank plant")
    demo.add_argument("--runs", type=int, default=1000, help="number of perturbed plants")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--spread", type=float, default=0.05, help="relative parameter spread")
    demo.add_argument("--out", type=pathlib.Path, default=pathlib.Path("jaxmpc-output"))
    demo.add_argument("--float32", action="store_true", help="run in float32 instead of float64")
    args = parser.parse_args(argv)
    if args.runs < 1:
        parser.error("--runs must be at least 1")
    with jax.enable_x64(not args.float32):
        run_demo(args.runs, args.seed, args.out, args.spread)


if __name__ == "__main__":
    main()
