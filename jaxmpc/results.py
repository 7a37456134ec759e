"""A study's results (:func:`~jaxmpc.run_study`), on disk and in the ecosystem.

:class:`StudyResults` holds per-run metrics (and trajectories when asked for) on the
study's run axes. ``save``/``load`` round-trip it exactly through one ``.npz`` file (the
arrays, and the names, axes and timings as JSON metadata; ``trajectories=False`` keeps a
million-run study to its metrics); ``to_xarray`` labels the axes (tuning, plant, x0,
scenario, seed or run; time, output, input) and ``to_dataframe`` gives one row per run.
xarray and pandas are optional.
"""

from __future__ import annotations

import contextlib
import json
import math
import zipfile
import zlib
from typing import NamedTuple

import numpy as np

from .simulate import Metrics

__all__ = ["StudyResults"]

FORMAT = "jaxmpc.StudyResults/1"
AXES = ("plant", "x0", "scenario", "seed")  # the study axes of a product, in order
PER_OUTPUT = ("iae", "ise", "offset")  # the Metrics fields with an output axis


class StudyResults(NamedTuple):
    """A study's metrics per controller, with the axes and bounds they were measured on.

    Per controller: :class:`~jaxmpc.simulate.Metrics` with leading run axes named by
    ``axes[name]`` (``("tuning",)`` first when the controller has tunings, then the
    study axes for a product, or ``("run",)`` for a zip), and when asked for, the
    trajectories ``z`` (controlled outputs) and ``u`` with a time axis after the run
    axes. ``setpoints`` and the bounds are kept for plots and tables; ``design_status``
    holds each controller's design status code (one per tuning), where its params carry
    one (:func:`~jaxmpc.study.design_status`); ``sizes`` the sizes of the four study
    axes (plant, x0, scenario, seed), ``seeds`` the seed of each seed index, and
    ``evaluation`` the line that names the evaluation cost's weights and their source
    (:func:`~jaxmpc.study_inputs.evaluation_weights`).

    Attributes
    ----------
    metrics : dict
        :class:`~jaxmpc.simulate.Metrics` per controller.
    axes : dict
        The names of each controller's run axes.
    z, u : dict or None
        Trajectories, when kept.
    setpoints : array
        The setpoint schedules.
    u_bounds, y_bounds, du_bounds : tuple
        The bounds.
    seconds : dict
        Wall time per controller.
    design_status : dict or None
        Each controller's design status.
    sizes : tuple or None
        The sizes of the study axes.
    seeds : array or None
        The seed of each seed index.
    evaluation : str or None
        The evaluation cost's weights and their source.
    trajectory_runs : dict or None
        Per controller whose trajectories are a sample (``run_study(trajectories=k)``),
        the flat run numbers (tuning-major) they belong to; its ``z`` and ``u`` are then
        (k, steps, ·). None where every kept trajectory is there.
    """

    metrics: dict
    axes: dict
    z: dict | None
    u: dict | None
    setpoints: np.ndarray
    u_bounds: tuple
    y_bounds: tuple
    seconds: dict
    du_bounds: tuple | None = None
    design_status: dict | None = None
    sizes: tuple | None = None
    seeds: np.ndarray | None = None
    evaluation: str | None = None
    trajectory_runs: dict | None = None

    def save(self, path, trajectories: bool = True):
        """Write the results to one ``.npz`` file at ``path`` (``trajectories=False``: the metrics alone).

        :meth:`load` reads it back.
        """
        names = list(self.metrics)
        keep = trajectories and self.z is not None
        arrays = {"setpoints": self.setpoints}
        for key, pair in (("u_bounds", self.u_bounds), ("y_bounds", self.y_bounds), ("du_bounds", self.du_bounds)):
            if pair is not None:
                arrays[f"{key}.low"], arrays[f"{key}.high"] = pair
        if self.seeds is not None:
            arrays["seeds"] = self.seeds
        for i, name in enumerate(names):
            for field, value in self.metrics[name]._asdict().items():
                arrays[f"metrics.{i}.{field}"] = value
            if keep:
                arrays[f"z.{i}"], arrays[f"u.{i}"] = self.z[name], self.u[name]
                if self.trajectory_runs and name in self.trajectory_runs:
                    arrays[f"trajectory_runs.{i}"] = self.trajectory_runs[name]
            if self.design_status and name in self.design_status:
                arrays[f"design_status.{i}"] = self.design_status[name]
        meta = {"format": FORMAT, "controllers": names, "axes": [list(self.axes[n]) for n in names],
                "seconds": [self.seconds[n] for n in names], "trajectories": keep,
                "sizes": None if self.sizes is None else list(self.sizes), "evaluation": self.evaluation}
        np.savez_compressed(path, meta=np.array(json.dumps(meta)), **{k: np.asarray(v) for k, v in arrays.items()})

    @classmethod
    def load(cls, path) -> StudyResults:
        """Read results written by :meth:`save`.

        A file that is not one (damaged, cut short, another kind) raises ValueError
        naming it.
        """
        unreadable = (zipfile.BadZipFile, EOFError, KeyError, ValueError, zlib.error)
        try:
            data = np.load(path, allow_pickle=False)
            meta = json.loads(str(data["meta"])) if isinstance(data, np.lib.npyio.NpzFile) else None
        except unreadable as err:
            raise ValueError(f"{path} is not a readable StudyResults file ({type(err).__name__}: {err})") from err
        with contextlib.closing(data) if hasattr(data, "close") else contextlib.nullcontext():
            if not isinstance(meta, dict) or meta.get("format") != FORMAT:
                raise ValueError(f"{path} is not a saved StudyResults (format "
                                 f"{meta.get('format') if isinstance(meta, dict) else None!r})")
            try:
                return cls._from_arrays(data, meta)
            except unreadable as err:
                raise ValueError(f"{path} is a damaged StudyResults file ({type(err).__name__}: {err})") from err

    @classmethod
    def _from_arrays(cls, data, meta) -> StudyResults:
        """Return the results from an open ``.npz`` file's arrays and metadata."""
        names = meta["controllers"]
        pair = lambda key: (data[f"{key}.low"], data[f"{key}.high"]) if f"{key}.low" in data else None  # noqa: E731
        metrics = {name: Metrics(*(data[f"metrics.{i}.{field}"] for field in Metrics._fields))
                   for i, name in enumerate(names)}
        trajectories = meta["trajectories"]
        return cls(metrics, {name: tuple(axes) for name, axes in zip(names, meta["axes"])},
                   {name: data[f"z.{i}"] for i, name in enumerate(names)} if trajectories else None,
                   {name: data[f"u.{i}"] for i, name in enumerate(names)} if trajectories else None,
                   data["setpoints"], pair("u_bounds"), pair("y_bounds"), dict(zip(names, meta["seconds"])),
                   pair("du_bounds"),
                   {name: data[f"design_status.{i}"] for i, name in enumerate(names)
                    if f"design_status.{i}" in data},
                   None if meta["sizes"] is None else tuple(meta["sizes"]),
                   data["seeds"] if "seeds" in data else None, meta.get("evaluation"),
                   {name: data[f"trajectory_runs.{i}"] for i, name in enumerate(names)
                    if f"trajectory_runs.{i}" in data} or None)

    def run_coordinates(self, name) -> dict:
        """Per run axis of controller ``name``, its coordinate.

        Indices, the seed values on the seed axis; for a zip study (and a sweep's runs), the
        run axis and each study axis's index (the seed) of every run.
        """
        axes = self.axes[name]
        shape = self.metrics[name].cost.shape
        coords = {axis: np.arange(size) for axis, size in zip(axes, shape)}
        seeds = self.seeds
        if "seed" in coords and seeds is not None:
            coords["seed"] = np.asarray(seeds)
        if "run" in coords and self.sizes is not None:
            run = coords["run"]
            for axis, size in zip(AXES, self.sizes):
                if axis in axes:  # a sweep's scenario axis is an axis of its own
                    continue
                index = run if size > 1 else np.zeros_like(run)
                coords[axis] = ("run", np.asarray(seeds)[index] if axis == "seed" and seeds is not None else index)
        return coords

    def paired_cost(self, name, reference) -> np.ndarray | None:
        """Return controller ``name``'s cost minus ``reference``'s, run by run.

        Controller ``name``'s cost minus ``reference``'s, run by run (the same plants,
        initial states, scenarios and seeds; a reference without tunings repeats over
        ``name``'s), on ``name``'s run axes; None where the two do not pair.
        """
        if reference not in self.metrics:
            raise ValueError(f"reference must be one of the study's controllers {list(self.metrics)}, "
                             f"got {reference!r}")
        cost, base = np.asarray(self.metrics[name].cost), np.asarray(self.metrics[reference].cost)
        if "tuning" in self.axes[reference] and cost.shape != base.shape:
            return None
        try:
            return cost - np.broadcast_to(base, cost.shape)
        except ValueError:
            return None

    def to_xarray(self, reference: str | None = None) -> dict:
        """One ``xarray.Dataset`` per controller.

        The metrics as variables over the run axes (and ``output`` for IAE, ISE and offset),
        the trajectories ``z`` and ``u`` over ``time`` and ``output``/``input`` when kept,
        with :meth:`run_coordinates`; with a ``reference`` controller, also
        ``cost_difference``, the paired difference of :meth:`paired_cost` (run-level data
        for :func:`~jaxmpc.summarize`'s paired rows).
        """
        import xarray as xr

        datasets = {}
        for name, met in self.metrics.items():
            axes = self.axes[name]
            variables = {}
            for field, value in met._asdict().items():
                extra = ("output",) if field in PER_OUTPUT else ()
                variables[field] = (axes + extra, np.asarray(value))
            difference = None if reference is None else self.paired_cost(name, reference)
            if difference is not None:
                variables["cost_difference"] = (axes, difference)
            if self.z is not None:
                lead = ("sampled_run",) if self.trajectory_runs and name in self.trajectory_runs else axes
                variables["z"] = (lead + ("time", "output"), np.asarray(self.z[name]))
                variables["u"] = (lead + ("time", "input"), np.asarray(self.u[name]))
            coords = self.run_coordinates(name)
            coords["output"] = np.arange(np.shape(met.iae)[-1])
            if self.z is not None:
                coords["time"] = np.arange(np.shape(self.z[name])[-2])
                if self.trajectory_runs and name in self.trajectory_runs:
                    coords["sampled_run"] = np.asarray(self.trajectory_runs[name])
                coords["input"] = np.arange(np.shape(self.u[name])[-1])
            datasets[name] = xr.Dataset(variables, coords=coords, attrs={"controller": name})
        return datasets

    def to_dataframe(self, reference: str | None = None):
        """Return a pandas DataFrame with one row per controller, tuning and run.

        The run's coordinates (:meth:`run_coordinates`) and its metrics (one column per
        output for IAE, ISE and offset, e.g. ``iae_y1``); with a ``reference`` controller,
        also ``cost_difference`` (:meth:`paired_cost`; NaN where the runs do not pair).
        """
        import pandas as pd

        frames = []
        for name, met in self.metrics.items():
            axes = self.axes[name]
            shape = met.cost.shape
            count = math.prod(shape)
            columns = {"controller": np.full(count, name, dtype=object)}
            grids = np.unravel_index(np.arange(count), shape)
            for axis, index in zip(axes, grids):
                columns[axis] = index
            for axis, coord in self.run_coordinates(name).items():
                if isinstance(coord, tuple):  # a zip study's per-run coordinate
                    columns[axis] = coord[1][columns["run"]]
                elif axis == "seed":
                    columns[axis] = coord[columns[axis]]
            for field, value in met._asdict().items():
                value = np.asarray(value).reshape(count, -1)
                if field in PER_OUTPUT:
                    columns.update({f"{field}_y{i + 1}": value[:, i] for i in range(value.shape[1])})
                else:
                    columns[field] = value[:, 0]
            if reference is not None:
                difference = self.paired_cost(name, reference)
                columns["cost_difference"] = np.full(count, np.nan) if difference is None else difference.reshape(-1)
            frames.append(pd.DataFrame(columns))
        return pd.concat(frames, ignore_index=True)
