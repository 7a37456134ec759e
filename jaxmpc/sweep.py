"""Sweeps of operating conditions, to find where constrained MPC pays off over LQG.

Whether bounds bind, and so whether MPC's constraint handling matters, depends on the
operating conditions: how close the setpoint sits to an output bound, how large a
disturbance step is. A :class:`Sweep` puts one condition on the study's scenario axis,
a scenario per value, and :func:`~jaxmpc.run_study` with ``combine="sweep"`` runs the
same runs (plants, initial states and seeds zipped) under every scenario as one
compiled study. :func:`sweep_summaries` then summarises it value by value, each with
the paired comparisons of :func:`~jaxmpc.summarize`, and
:func:`~jaxmpc.plots.sweep_figure` draws the paired cost difference with its interval
and the violation rates against the condition.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import numpy as np

from .results import StudyResults
from .summary import Summary, summarize

__all__ = ["bound_distance_sweep", "condition_sweep", "disturbance_step_sweep", "stack_sweeps", "step_schedule",
           "Sweep", "sweep_summaries", "sweep_table"]


class Sweep(NamedTuple):
    """A condition ``name`` over ``values`` (S of them) as a study's scenarios.

    Their ``setpoints`` (S, steps, r) and ``disturbances`` (S, steps, n_d), or None;
    ``first`` is the scenario index of the first value in the study (:func:`stack_sweeps`).

    Attributes
    ----------
    name : str
        The condition.
    values : array
        Its values.
    setpoints : (S, steps, r) array
        The setpoint schedules.
    disturbances : (S, steps, n_d) array or None
        The disturbance sequences.
    first : int
        The scenario index of the first value.
    """

    name: str
    values: np.ndarray
    setpoints: np.ndarray
    disturbances: np.ndarray | None = None
    first: int = 0


def condition_sweep(name: str, values, setpoints: Callable, disturbances: Callable | None = None) -> Sweep:
    """Build a :class:`Sweep` of the condition ``name`` from schedules of its value.

    A :class:`Sweep` of the condition ``name``: ``setpoints(value)`` gives the (steps, r)
    setpoint schedule and ``disturbances(value)`` (optional) the (steps, n_d) disturbance
    sequence of each value's scenario.

    Parameters
    ----------
    name : str
        The condition.
    values : sequence
        Its values.
    setpoints : callable
        ``setpoints(value)`` → (steps, r).
    disturbances : callable, optional
        ``disturbances(value)`` → (steps, n_d).

    Returns
    -------
    Sweep
        The sweep.
    """
    if not isinstance(name, str) or not name:
        raise ValueError(f"name must be a non-empty string, got {name!r}")
    values = np.asarray(values, np.float64)
    if values.ndim != 1 or values.size == 0 or not np.all(np.isfinite(values)):
        raise ValueError(f"values must be a non-empty vector of finite numbers, got shape {values.shape}")
    schedules = [np.asarray(setpoints(v), np.float64) for v in values]
    if any(s.ndim != 2 or s.shape != schedules[0].shape for s in schedules):
        raise ValueError(f"setpoints(value) must give one (steps, r) array for every value, got shapes "
                         f"{sorted({s.shape for s in schedules})}")
    sequences = None
    if disturbances is not None:
        sequences = [np.asarray(disturbances(v), np.float64) for v in values]
        if any(d.ndim != 2 or d.shape[0] != schedules[0].shape[0] or d.shape != sequences[0].shape
               for d in sequences):
            raise ValueError(f"disturbances(value) must give one (steps, n_d) array for every value, with the "
                             f"setpoints' {schedules[0].shape[0]} steps")
        sequences = np.stack(sequences)
    return Sweep(name, values, np.stack(schedules), sequences)


def step_schedule(steps: int, at: int, before, after) -> np.ndarray:
    """Return (steps, len(before)) rows equal to ``before`` up to sample ``at``, ``after`` from it."""
    before, after = np.broadcast_arrays(np.asarray(before, np.float64), np.asarray(after, np.float64))
    return np.where(np.arange(steps)[:, None] >= at, after, before)


def bound_distance_sweep(distances, high, steps: int, *, output: int = 0, at: int | None = None,
                         others=None) -> Sweep:
    """Build a sweep of setpoint steps to distances below an output's upper bound.

    The setpoint of output ``output`` steps at sample ``at`` (default steps // 10) to
    ``distances`` below its upper bound ``high`` (the r-vector of upper y bounds), the other
    outputs to ``others`` (default 0): the nearer the bound, the more MPC's predictions
    matter.

    Parameters
    ----------
    distances : sequence of float
        Distances below the bound.
    high : (r,) array_like
        The upper output bounds.
    steps : int
        Samples per run.
    output : int
        The output that steps.
    at : int, optional
        The sample of the step.
    others : array_like, optional
        The other outputs' setpoints.

    Returns
    -------
    Sweep
        The sweep.
    """
    high = np.asarray(high, np.float64)
    at = steps // 10 if at is None else at
    base = np.zeros_like(high) if others is None else np.asarray(others, np.float64)

    def setpoints(distance):
        target = base.copy()
        target[output] = high[output] - distance
        return step_schedule(steps, at, np.zeros_like(high), target)

    return condition_sweep(f"setpoint distance to y{output + 1}'s upper bound", distances, setpoints)


def disturbance_step_sweep(sizes, direction, setpoints, *, at: int | None = None) -> Sweep:
    """Build a sweep of disturbance steps of several sizes.

    A disturbance step of each size along ``direction`` (an n_d-vector) at sample ``at``
    (default half way), on the fixed (steps, r) ``setpoints`` schedule.

    Parameters
    ----------
    sizes : sequence of float
        The step sizes.
    direction : (n_d,) array_like
        The step's direction.
    setpoints : (steps, r) array_like
        The fixed setpoint schedule.
    at : int, optional
        The sample of the step.

    Returns
    -------
    Sweep
        The sweep.
    """
    setpoints = np.asarray(setpoints, np.float64)
    direction = np.asarray(direction, np.float64)
    steps = setpoints.shape[0]
    at = steps // 2 if at is None else at
    return condition_sweep("disturbance step size", sizes, lambda size: setpoints,
                 lambda size: step_schedule(steps, at, np.zeros_like(direction), size * direction))


def stack_sweeps(*sweeps: Sweep) -> tuple[tuple[Sweep, ...], np.ndarray, np.ndarray | None]:
    """Several sweeps as one study's scenarios, end to end.

    (the sweeps with ``first`` set, setpoints (ΣS, steps, r), disturbances (ΣS, steps, n_d),
    zeros for a sweep without, or None where none has any).

    Parameters
    ----------
    *sweeps : Sweep
        The sweeps.

    Returns
    -------
    sweeps : tuple of Sweep
        The sweeps with ``first`` set.
    setpoints : (ΣS, steps, r) array
        All setpoint schedules.
    disturbances : (ΣS, steps, n_d) array or None
        All disturbance sequences.
    """
    if not sweeps or not all(isinstance(s, Sweep) for s in sweeps):
        raise ValueError("stack_sweeps takes one or more Sweep")
    shapes = {s.setpoints.shape[1:] for s in sweeps}
    if len(shapes) > 1:
        raise ValueError(f"the sweeps' setpoints must share (steps, r), got {sorted(shapes)}")
    given = [s.disturbances for s in sweeps if s.disturbances is not None]
    if len({d.shape[1:] for d in given}) > 1:
        raise ValueError("the sweeps' disturbances must share (steps, n_d)")
    disturbances = None
    if given:
        disturbances = np.concatenate([np.zeros(s.setpoints.shape[:2] + given[0].shape[2:])
                                       if s.disturbances is None else s.disturbances for s in sweeps])
    placed, first = [], 0
    for s in sweeps:
        placed.append(s._replace(first=first))
        first += s.values.size
    return tuple(placed), np.concatenate([s.setpoints for s in sweeps]), disturbances


def sweep_summaries(results: StudyResults, sweep: Sweep, reference: str | None = None, **options) -> list[Summary]:
    """Summarise each of the sweep's values, paired against ``reference``.

    :func:`~jaxmpc.summarize` of each of the sweep's values (its scenario in
    ``results``), with the paired comparisons against ``reference``; ``options`` go to
    summarize (``level``, ``resamples``).

    Parameters
    ----------
    results : StudyResults
        The study.
    sweep : Sweep
        The sweep.
    reference : str, optional
        The reference controller.
    **options
        :func:`~jaxmpc.summarize`'s ``level`` and ``resamples``.

    Returns
    -------
    list of Summary
        One per value.
    """
    count = results.setpoints.shape[0]
    if sweep.first + sweep.values.size > count:
        raise ValueError(f"the sweep's scenarios {sweep.first}..{sweep.first + sweep.values.size - 1} are not all "
                         f"in the study's {count}")
    return [summarize(results, reference, scenario=sweep.first + i, **options) for i in range(sweep.values.size)]


def sweep_table(summaries: list[Summary], sweep: Sweep) -> str:
    """Format a sweep's summaries as a table, one line a value.

    One line a value: the paired mean cost difference with its interval, the runs each
    controller did better in, and the violation and divergence rates of the reference and
    the first other controller.
    """
    first = summaries[0]
    other = next((c for c in first.controllers if c != first.reference), None)
    if other is None:
        raise ValueError("a sweep table compares two controllers: the study has one")
    ci = f"{first.level:.0%} CI"
    short = [f"{c[:11]:>12}" for c in (first.reference, other)]
    lines = [f"{sweep.name}: {other} − {first.reference}, paired run by run",
             f"{'value':>10}{f'cost difference [{ci}]':>34}{'better':>8}{'worse':>8}{'y bound broken':>24}"
             f"{'diverged':>24}",
             f"{'':>50}" + "".join(short) * 2]
    for value, summary in zip(sweep.values, summaries):
        cost = summary.pair(other)
        violated = [summary.mean(c, "y violated (fraction of runs)") for c in (first.reference, other)]
        lost = [summary.mean(c, "diverged (fraction of runs)") for c in (first.reference, other)]
        interval = f"{cost.mean:.4g} [{cost.mean_low:.4g}, {cost.mean_high:.4g}]"
        lines.append(f"{value:>10.4g}{interval:>34}{cost.better:>8.0%}{cost.worse:>8.0%}"
                     + "".join(f"{v:>12.1%}" for v in violated + lost))
    return "\n".join(lines)
