"""Summaries of a study's runs, and paired comparisons of its controllers.

Every controller of a study runs on the same plants, initial states, scenarios and noise
seeds, so its runs pair with the reference controller's run by run. A paired difference
d = (controller − reference) per run removes what the runs share (the plant, the noise)
and leaves what the controllers change: its mean comes with the t interval, its median
and 95th percentile with percentile-bootstrap intervals over the runs, and the fractions
of runs in which each controller did better say how often, not only how much.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import numpy as np

from .results import StudyResults
from .status import Status

__all__ = ["DIVERGED_ERROR", "diverged_runs", "paired_difference", "PairedDifference", "summarize", "Summary",
           "USABLE"]

USABLE = (Status.SOLVED, Status.SOLVED_INACCURATE)  # design status codes whose design may be used
# A run has diverged when its cost is not finite or its tracking error exceeded this many
# times the setpoints' scale (their largest magnitude, at least 1).
DIVERGED_ERROR = 100.0
BOOTSTRAP_ELEMENTS = 2 * 10**7  # resampled run values held at once by the bootstrap
VIOLATIONS = (("u", "u_violation_steps"), ("du", "du_violation_steps"), ("y", "y_violation_steps"))


class PairedDifference(NamedTuple):
    """Statistics of the paired differences d = a − b over ``runs`` runs.

    The mean with its t interval (``mean_low``, ``mean_high``), the median and the 95th
    percentile with percentile-bootstrap intervals, and the fractions of runs with a < b
    (``better``, for a cost or a violation) and a > b (``worse``).

    Attributes
    ----------
    mean, mean_low, mean_high : float
        The mean and its t interval.
    median, median_low, median_high : float
        The median and its bootstrap interval.
    p95, p95_low, p95_high : float
        The 95th percentile and its bootstrap interval.
    better, worse : float
        Fractions of runs with a < b and a > b.
    runs : int
        The number of paired runs.
    """

    mean: float
    mean_low: float
    mean_high: float
    median: float
    median_low: float
    median_high: float
    p95: float
    p95_low: float
    p95_high: float
    better: float
    worse: float
    runs: int


def paired_difference(a, b, *, level: float = 0.95, resamples: int = 1000, seed: int = 0) -> PairedDifference:
    """:class:`PairedDifference` of d = a − b, a and b the same runs' values under two controllers.

    The mean's interval is mean ± t_{n−1} s/√n at ``level``; the median's and the 95th
    percentile's are the (1 ± level)/2 quantiles of their values over ``resamples``
    resamplings of the runs with replacement (seeded, so reproducible; 0 resamples: NaN
    intervals). Fewer than two runs give NaN intervals.

    Parameters
    ----------
    a, b : array_like
        The same runs' values under two controllers.
    level : float
        The intervals' level.
    resamples : int
        Bootstrap resamples.
    seed : int
        The bootstrap's seed.

    Returns
    -------
    PairedDifference
        The statistics of a − b.
    """
    import scipy.stats

    a, b = np.asarray(a, np.float64).reshape(-1), np.asarray(b, np.float64).reshape(-1)
    if a.shape != b.shape:
        raise ValueError(f"a and b must hold the same runs, got {a.size} and {b.size} values")
    if not 0 < level < 1:
        raise ValueError(f"level must lie in (0, 1), got {level}")
    d = a - b
    n = d.size
    nan = float("nan")
    if n == 0:
        return PairedDifference(*[nan] * 11, 0)
    mean, median, p95 = float(np.mean(d)), float(np.median(d)), float(np.percentile(d, 95))
    mean_low = mean_high = nan
    quantile_intervals = [nan] * 4
    if n > 1:
        half = scipy.stats.t.ppf(0.5 + level / 2, n - 1) * np.std(d, ddof=1) / np.sqrt(n)
        mean_low, mean_high = mean - half, mean + half
        if resamples > 0:
            rng = np.random.default_rng(seed)
            block = max(1, BOOTSTRAP_ELEMENTS // n)
            stats = []
            for start in range(0, resamples, block):
                sample = d[rng.integers(0, n, (min(block, resamples - start), n))]
                stats.append(np.percentile(sample, [50, 95], axis=1).T)
            stats = np.concatenate(stats)
            tails = 100 * np.array([0.5 - level / 2, 0.5 + level / 2])
            quantile_intervals = [float(v) for v in np.percentile(stats, tails, axis=0).T.reshape(-1)]
    return PairedDifference(mean, float(mean_low), float(mean_high), median, quantile_intervals[0],
                            quantile_intervals[1], p95, quantile_intervals[2], quantile_intervals[3],
                            float(np.mean(d < 0)), float(np.mean(d > 0)), n)


class Summary(NamedTuple):
    """A study's summary: statistics per controller and paired comparisons.

    Rows ``(controller, measure, mean, p5, p50, p95)`` over the runs of a study, and
    the ``paired`` rows ``(controller, measure, PairedDifference)`` of each controller
    against ``reference`` (:func:`summarize`).

    ``table()`` formats the controllers side by side, then the paired comparisons;
    ``records()`` and ``paired_records()`` give dicts and ``to_dataframe()`` a pandas
    DataFrame of both (pandas is optional).

    Attributes
    ----------
    rows : list of tuple
        ``(controller, measure, mean, p5, p50, p95)``.
    controllers : list of str
        The controllers.
    evaluation : str or None
        The evaluation cost's weights.
    paired : list of tuple
        ``(controller, measure, PairedDifference)``.
    reference : str or None
        The reference controller.
    level : float
        The intervals' level.
    """

    rows: list
    controllers: tuple
    evaluation: str = ""
    paired: tuple = ()
    reference: str | None = None
    level: float = 0.95

    def mean(self, controller: str, measure: str) -> float:
        """Return the mean of ``measure`` over ``controller``'s runs (a row of :attr:`rows`)."""
        return next(row[2] for row in self.rows if row[0] == controller and row[1] == measure)

    def pair(self, controller: str, measure: str = "cost difference") -> PairedDifference | None:
        """Return ``controller``'s paired row ``measure`` against the reference, or None."""
        return next((p for c, m, p in self.paired if c == controller and m == measure), None)

    def records(self) -> list[dict]:
        """Return the rows as dicts keyed by controller, measure, mean, p5, p50 and p95."""
        keys = ("controller", "measure", "mean", "p5", "p50", "p95")
        return [dict(zip(keys, row)) for row in self.rows]

    def paired_records(self) -> list[dict]:
        """One dict a paired row: controller, reference, measure and the fields of :class:`PairedDifference`."""
        return [{"controller": c, "reference": self.reference, "measure": m, **p._asdict()}
                for c, m, p in self.paired]

    def to_dataframe(self):
        """Return the summary rows, then the paired rows (their columns beside; pandas)."""
        import pandas as pd

        return pd.concat([pd.DataFrame.from_records(self.records()),
                          pd.DataFrame.from_records(self.paired_records())], ignore_index=True)

    def table(self) -> str:
        """Format the summary as a text table, with the paired comparisons below it."""
        measures = list(dict.fromkeys(row[1] for row in self.rows))
        cell = {(row[0], row[1]): row for row in self.rows}
        width = max(len(m) for m in measures)
        head = f"{'':<{width}}" + "".join(f"{c:>30}" for c in self.controllers)
        lines = [head, f"{'':<{width}}" + f"{'mean [p5, p95]':>30}" * len(self.controllers)]
        for measure in measures:
            parts = []
            for c in self.controllers:
                _, _, mean, p5, _, p95 = cell[(c, measure)]
                parts.append(f"{_fmt(mean)} [{_fmt(p5)}, {_fmt(p95)}]".rjust(30))
            lines.append(f"{measure:<{width}}" + "".join(parts))
        if self.evaluation:
            lines.append(self.evaluation)
        if self.paired:
            lines += self._paired_table()
        return "\n".join(lines)

    def _paired_table(self) -> list[str]:
        ci = f"{self.level:.0%} CI"
        labels = [f"{c}: {m}" for c, m, _ in self.paired]
        # Cells of 36: "a [b, c]" with numbers of up to 10 characters, and a space before.
        width = max(len(label) for label in labels)
        lines = [f"paired with {self.reference} (controller − reference, run by run, on the runs where neither "
                 "diverged):",
                 f"{'':<{width}}{f'mean [{ci}]':>36}{f'median [{ci}]':>36}{f'p95 [{ci}]':>36}{'better':>8}"
                 f"{'worse':>8}"]
        for label, (_, measure, p) in zip(labels, self.paired):
            spread = ("", "") if "violated" in measure else (
                f"{_fmt(p.median)} [{_fmt(p.median_low)}, {_fmt(p.median_high)}]",
                f"{_fmt(p.p95)} [{_fmt(p.p95_low)}, {_fmt(p.p95_high)}]")
            lines.append(f"{label:<{width}}" + f"{_fmt(p.mean)} [{_fmt(p.mean_low)}, {_fmt(p.mean_high)}]".rjust(36)
                         + spread[0].rjust(36) + spread[1].rjust(36) + f"{p.better:>8.0%}{p.worse:>8.0%}")
        return lines


def _fmt(v) -> str:
    if not np.isfinite(v):
        return "nan"
    return f"{v:.4g}" if abs(v) >= 1e-3 or v == 0 else f"{v:.2e}"


def _runs(results: StudyResults, name: str, scenario: int | None):
    """Return controller ``name``'s metrics with one leading run axis.

    Controller ``name``'s metrics with one leading axis over its tunings and runs
    (tuning-major), restricted to scenario index ``scenario`` where given.
    """
    met, axes = results.metrics[name], results.axes[name]
    lead = len(axes)
    if scenario is not None:
        if "scenario" in axes:
            axis = axes.index("scenario")
            count = np.shape(met.cost)[axis]
            if not 0 <= scenario < count:
                raise ValueError(f"scenario must lie in [0, {count}), got {scenario}")
            met = jax.tree_util.tree_map(lambda a: np.take(a, [scenario], axis=axis), met)
        else:  # a zip study: each run its own scenario where there are several
            count = results.sizes[2] if results.sizes is not None else 1
            if not 0 <= scenario < count:
                raise ValueError(f"scenario must lie in [0, {count}), got {scenario}")
            met = jax.tree_util.tree_map(lambda a: np.take(a, [scenario] if count > 1 else [0], axis=lead - 1), met)
    return jax.tree_util.tree_map(lambda a: np.reshape(a, (-1,) + np.shape(a)[lead:]), met)


def _scale(results: StudyResults) -> float:
    return max(1.0, float(np.max(np.abs(results.setpoints), initial=0.0)))


def diverged_runs(results: StudyResults, scenario: int | None = None) -> dict:
    """Tell, for each controller, which runs diverged.

    For each controller, whether each run diverged (flattened over its tunings and
    runs, the order of :func:`summarize`; scenario index ``scenario`` alone where
    given): a cost that is not finite, or a tracking error beyond ``DIVERGED_ERROR``
    times the setpoints' scale (their largest magnitude, at least 1).

    Parameters
    ----------
    results : StudyResults
        A study.
    scenario : int, optional
        This scenario alone.

    Returns
    -------
    dict of str to bool array
        Whether each run diverged, per controller.
    """
    scale = _scale(results)
    flats = {name: _runs(results, name, scenario) for name in results.metrics}
    return {name: ~np.isfinite(flat.cost) | ~(flat.peak_error <= DIVERGED_ERROR * scale)
            for name, flat in flats.items()}


def summarize(results: StudyResults, reference: str | None = None, *, scenario: int | None = None,
              level: float = 0.95, resamples: int = 1000) -> Summary:
    """Mean and 5/50/95th percentiles over all runs (and tunings) of each controller.

    The measures are the cost, IAE and |offset| per output, the fraction of runs that violate the u, Δu (where
    the study was given ``du_bounds``) and y bounds and the mean worst excess, QP failures
    and fallbacks per run, and the fraction of the controller's designs whose status is
    usable (SOLVED or SOLVED_INACCURATE). Runs that diverged (a cost that is not finite, or
    a tracking error beyond ``DIVERGED_ERROR`` times the setpoints' scale) are counted first
    and kept out of the other measures, so that they do not set the means (NaN where every
    run diverged).

    Then each other controller against ``reference`` (a controller's name; default the
    first), on the runs where neither diverged (:func:`paired_difference` at ``level``,
    ``resamples`` bootstrap resamplings): the cost difference, and the difference in
    violation rate of each bound where the two controllers' violations differ in some
    run. A controller with tunings pairs each tuning with a reference of none (or of as
    many). ``scenario`` restricts the summary to one scenario index (a sweep's value,
    :func:`~jaxmpc.sweep.sweep_summaries`).

    Parameters
    ----------
    results : StudyResults
        A study.
    reference : str, optional
        The controller to pair the others against.
    scenario : int, optional
        Summarise this scenario alone.
    level : float
        The intervals' level.
    resamples : int
        Bootstrap resamples.

    Returns
    -------
    Summary
        The statistics and paired comparisons.
    """
    names = tuple(results.metrics)
    reference = names[0] if reference is None else reference
    if reference not in results.metrics:
        raise ValueError(f"reference must be one of the study's controllers {list(names)}, got {reference!r}")
    rows = []
    flats = {name: _runs(results, name, scenario) for name in names}
    lost = diverged_runs(results, scenario)
    for name in names:
        flat = jax.tree_util.tree_map(lambda a: a[~lost[name]], flats[name])
        measures = [("diverged (fraction of runs)", lost[name].astype(float)), ("cost", flat.cost)]
        for i in range(flat.iae.shape[1]):
            measures.append((f"IAE y{i + 1}", flat.iae[:, i]))
        for i in range(flat.offset.shape[1]):
            measures.append((f"|offset| y{i + 1}", np.abs(flat.offset[:, i])))
        measures += [("u violated (fraction of runs)", (flat.u_violation_steps > 0).astype(float)),
                     ("u worst excess", flat.u_violation)]
        if results.du_bounds is not None:
            measures += [("du violated (fraction of runs)", (flat.du_violation_steps > 0).astype(float)),
                         ("du worst excess", flat.du_violation)]
        measures += [("y violated (fraction of runs)", (flat.y_violation_steps > 0).astype(float)),
                     ("y worst excess", flat.y_violation),
                     ("QP failures per run", flat.qp_failures.astype(float)),
                     ("fallbacks per run", flat.fallbacks.astype(float))]
        status = (results.design_status or {}).get(name)
        if status is not None:  # over the designs (tunings), not the runs
            measures.append(("design usable (fraction)", np.isin(np.reshape(status, -1), USABLE).astype(float)))
        for measure, values in measures:
            if np.size(values) == 0:
                rows.append((name, measure, *[float("nan")] * 4))
                continue
            p5, p50, p95 = np.percentile(values, [5, 50, 95])
            rows.append((name, measure, float(np.mean(values)), float(p5), float(p50), float(p95)))
    paired = []
    for name in names:
        if name == reference:
            continue
        pair = _paired_runs(flats[name], flats[reference], lost[name], lost[reference],
                            "tuning" in results.axes[reference])
        if pair is None:  # run axes that do not pair (tunings of different counts)
            continue
        mine, theirs = pair
        paired.append((name, "cost difference", paired_difference(mine.cost, theirs.cost, level=level,
                                                                   resamples=resamples)))
        for bound, field in VIOLATIONS:
            if bound == "du" and results.du_bounds is None:
                continue
            a, b = (getattr(m, field) > 0 for m in (mine, theirs))
            if np.any(a != b):
                paired.append((name, f"{bound} violated (rate difference)",
                               paired_difference(a, b, level=level, resamples=0)))
    return Summary(rows, names, results.evaluation or "", tuple(paired), reference, level)


def _paired_runs(mine, theirs, lost_mine, lost_theirs, reference_tuned: bool):
    """(mine, theirs) on the same runs, neither diverged.

    A reference without tunings repeats over the controller's tunings; None where the two do
    not pair (a tuned reference of another count).
    """
    size, ref_size = lost_mine.size, lost_theirs.size
    if size != ref_size and (reference_tuned or size % ref_size):
        return None
    if size != ref_size:
        repeat = size // ref_size
        theirs = jax.tree_util.tree_map(lambda a: np.concatenate([a] * repeat), theirs)
        lost_theirs = np.concatenate([lost_theirs] * repeat)
    keep = ~lost_mine & ~lost_theirs
    return tuple(jax.tree_util.tree_map(lambda a: a[keep], m) for m in (mine, theirs))
