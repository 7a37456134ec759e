"""Figures of a study (matplotlib is optional: ``pip install 'jaxmpc[plot]'``), written as PNG files.

Trajectory bands, cost histograms, constraint and QP activity, and the objective history of
a tuning run.
"""

from __future__ import annotations

import pathlib

import numpy as np

from .study import StudyResults

__all__ = ["constraint_activity", "cost_histogram", "sweep_figure", "trajectory_bands", "tuning_history",
           "write_figures"]


def _pyplot():
    try:
        import matplotlib
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError("jaxmpc.plots needs matplotlib: pip install 'jaxmpc[plot]'") from err
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _runs(a, lead):
    return np.reshape(a, (-1,) + np.shape(a)[lead:])


def trajectory_bands(results: StudyResults, path) -> pathlib.Path:
    """Plot the median and 5–95% band of each output and input over the runs.

    Median and 5–95% band of each controlled output and input over the runs, per
    controller, against the first scenario's setpoints and the bounds (needs a study
    run with ``trajectories=True``).
    """
    if results.z is None:
        raise ValueError("results have no trajectories: run the study with trajectories=True")
    plt = _pyplot()
    names = list(results.z)
    r, m = results.z[names[0]].shape[-1], results.u[names[0]].shape[-1]
    fig, axes = plt.subplots(r + m, 1, figsize=(8, 2.2 * (r + m)), sharex=True, squeeze=False)
    for name, colour in zip(names, plt.rcParams["axes.prop_cycle"].by_key()["color"]):
        sampled = results.trajectory_runs and name in results.trajectory_runs
        lead = 1 if sampled else len(results.axes[name])
        for j, (series, label) in enumerate([(results.z[name], "z"), (results.u[name], "u")]):
            runs = _runs(series, lead)
            p5, p50, p95 = np.percentile(runs, [5, 50, 95], axis=0)
            for i in range(runs.shape[-1]):
                ax = axes[(0 if label == "z" else r) + i, 0]
                t = np.arange(runs.shape[1])
                ax.fill_between(t, p5[:, i], p95[:, i], color=colour, alpha=0.25)
                ax.plot(t, p50[:, i], color=colour, label=name)
                ax.set_ylabel(f"{label}{i + 1}")
    for i in range(r + m):
        ax = axes[i, 0]
        low, high = results.y_bounds if i < r else results.u_bounds
        k = i if i < r else i - r
        for b in (low[k], high[k]):
            if np.isfinite(b):
                ax.axhline(b, color="k", linestyle=":", linewidth=1)
        if i < r:
            ax.plot(results.setpoints[0, :, i], color="k", linestyle="--", linewidth=1, label="setpoint")
    axes[0, 0].legend(loc="best", fontsize=8)
    axes[-1, 0].set_xlabel("sample")
    fig.suptitle("closed loop over the runs: median and 5-95% band")
    return _save(fig, plt, path)


def cost_histogram(results: StudyResults, path) -> pathlib.Path:
    """Histogram of the closed-loop cost of each controller (log-spaced bins)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(7, 4))
    costs = {n: _runs(m.cost, len(results.axes[n])) for n, m in results.metrics.items()}
    positive = np.concatenate([c[c > 0] for c in costs.values()] + [np.ones(1)])
    bins = np.geomspace(positive.min(), positive.max() * 1.01, 50)
    for name, c in costs.items():
        ax.hist(np.clip(c, bins[0], None), bins=bins, alpha=0.6, label=name)
    ax.set_xscale("log")
    ax.set_xlabel("closed-loop cost")
    ax.set_ylabel("runs")
    ax.legend()
    return _save(fig, plt, path)


def constraint_activity(results: StudyResults, path) -> pathlib.Path:
    """Plot each controller's bound violations and QP failures.

    Per controller: fraction of runs that violate the u, Δu (where the study had
    ``du_bounds``) and y bounds, and fraction of samples whose QP failed or used the
    fallback plan.
    """
    plt = _pyplot()
    names = list(results.metrics)
    steps = results.setpoints.shape[1]
    measures = {"u bounds violated\n(runs)": lambda m: m.u_violation_steps > 0}
    if results.du_bounds is not None:
        measures["du bounds violated\n(runs)"] = lambda m: m.du_violation_steps > 0
    measures |= {"y bounds violated\n(runs)": lambda m: m.y_violation_steps > 0,
                 "QP not solved\n(samples)": lambda m: m.qp_failures / steps,
                 "fallback used\n(samples)": lambda m: m.fallbacks / steps}
    fig, ax = plt.subplots(figsize=(8, 4))
    width = 0.8 / len(names)
    x = np.arange(len(measures))
    for j, name in enumerate(names):
        m = results.metrics[name]
        values = [float(np.mean(f(m))) for f in measures.values()]
        ax.bar(x + j * width, values, width, label=name)
    ax.set_xticks(x + width * (len(names) - 1) / 2, list(measures))
    ax.set_ylabel("fraction")
    ax.legend()
    return _save(fig, plt, path)


def tuning_history(histories: dict, path) -> pathlib.Path:
    """Plot the objective over the L-BFGS steps of each tuned controller.

    The objective over the L-BFGS steps of each tuned controller (``histories``: name
    -> objective per step, e.g. one column of :attr:`~jaxmpc.TuneResult.history`).
    """
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5, 3.5))
    for name, history in histories.items():
        ax.plot(np.arange(len(history)), history, marker="o", label=name)
    ax.set_xlabel("L-BFGS step")
    ax.set_ylabel("objective (training runs)")
    ax.ticklabel_format(axis="y", useOffset=False)
    ax.legend()
    return _save(fig, plt, path)


def sweep_figure(summaries: list, sweep, path) -> pathlib.Path:
    """Return a sweep (:func:`~jaxmpc.sweep.sweep_summaries`) against its condition.

    Above, each controller's paired mean cost difference to the reference with its
    confidence band (below zero: cheaper than the reference); below, the fractions of runs
    that broke the y bounds and that diverged, per controller.
    """
    plt = _pyplot()
    first = summaries[0]
    values = np.asarray(sweep.values)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.5, 6), sharex=True)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for name, colour in zip(first.controllers, colours):
        rows = [s.pair(name) for s in summaries]
        if rows[0] is not None:
            mean = np.array([p.mean for p in rows])
            top.fill_between(values, [p.mean_low for p in rows], [p.mean_high for p in rows], color=colour,
                             alpha=0.25, label=f"{first.level:.0%} CI")
            top.plot(values, mean, color=colour, marker="o", label=f"{name} − {first.reference}")
        bottom.plot(values, [s.mean(name, "y violated (fraction of runs)") for s in summaries], color=colour,
                    marker="o", label=f"{name}: y bound broken")
        bottom.plot(values, [s.mean(name, "diverged (fraction of runs)") for s in summaries], color=colour,
                    marker="x", linestyle=":", label=f"{name}: diverged")
    top.axhline(0.0, color="k", linewidth=1)
    top.set_ylabel("paired cost difference")
    top.legend(fontsize=8)
    bottom.set_ylabel("fraction of runs")
    bottom.set_xlabel(sweep.name)
    bottom.legend(fontsize=8)
    return _save(fig, plt, path)


def write_figures(results: StudyResults, folder) -> list[pathlib.Path]:
    """Write all figures of a study into ``folder``.

    All figures of a study into ``folder``: ``bands.png`` (if trajectories were kept),
    ``cost.png`` and ``constraints.png``.
    """
    folder = pathlib.Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = [cost_histogram(results, folder / "cost.png"),
             constraint_activity(results, folder / "constraints.png")]
    if results.z is not None:
        paths.insert(0, trajectory_bands(results, folder / "bands.png"))
    return paths


def _save(fig, plt, path) -> pathlib.Path:
    path = pathlib.Path(path)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
