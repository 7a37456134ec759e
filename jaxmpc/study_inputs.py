"""A study's arguments checked before any tracing and shaped as its runs read them.

Every controller is traced abstractly against the plants. :func:`prepare_study` gives the
:class:`StudyInputs` (arrays) and the :class:`StudyShape` (the static side) that
:func:`~jaxmpc.study.run_study` and :func:`~jaxmpc.closed_loop_objective` share, and
:func:`evaluation_weights` the weights of the evaluation cost.
"""

from __future__ import annotations

import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _programs
from .actuators import Controller, design_params
from .mpc import MPCParams
from .disturbances import RandomDisturbance
from .model import LinearModel, Noise, validate_model
from .plants import NonlinearPlants
from .results import AXES
from .simulate import covariance_sqrt

__all__ = ["COMBINE", "StudyInputs", "StudyShape", "evaluation_weights", "prepare_study", "run_indices", "study_runs"]

COMBINE = ("product", "zip", "sweep")


def _batched(model: LinearModel) -> bool:
    return np.ndim(model.Phi) == 3


def _validate_study(controllers, plants, noise, setpoints, x0, disturbances, seeds, combine,
                    chunk_size):
    if not isinstance(controllers, dict) or not controllers:
        raise ValueError("controllers must be a non-empty dict of name -> Controller")
    for name, c in controllers.items():
        if not isinstance(c, Controller):
            raise ValueError(f"controllers[{name!r}] must be a Controller (see lqg_controller, "
                             f"mpc_controller), got {type(c).__name__}")
        if not isinstance(c.tunings, int) or c.tunings < 0:
            raise ValueError(f"controllers[{name!r}].tunings must be a non-negative int, got {c.tunings!r}")
    if combine not in COMBINE:
        raise ValueError(f"combine must be one of {COMBINE}, got {combine!r}")
    plants, count, dtype = _validate_plants(plants)
    linear = _linear(plants)
    n, r = linear.Phi.shape[-1], linear.C.shape[-2]
    if not isinstance(noise, Noise):
        raise ValueError(f"noise must be a Noise for the plants, got {type(noise).__name__}")
    R1, R2 = _checks.host_array(noise.R1, dtype), _checks.host_array(noise.R2, dtype)
    if R1.shape != (n, n) or R2.shape != (r, r):
        raise ValueError(f"noise.R1 must be {n}x{n} and noise.R2 {r}x{r} (the plants' sizes), "
                         f"got {R1.shape} and {R2.shape}")
    R1, R2 = _checks.weight("noise.R1", R1, n, dtype), _checks.weight("noise.R2", R2, r, dtype)
    setpoints = _checks.host_array(setpoints, dtype)
    setpoints = setpoints[None] if setpoints.ndim == 2 else setpoints
    if setpoints.ndim != 3 or setpoints.shape[2] != r or 0 in setpoints.shape[:2]:
        raise ValueError(f"setpoints must have shape (steps, {r}) or (scenarios, steps, {r}) with "
                         f"steps >= 1, got {tuple(np.shape(setpoints))}")
    if not np.all(np.isfinite(setpoints)):
        raise ValueError("setpoints must be finite (NaN or inf found)")
    if disturbances is not None and linear.Gamma_d is None:
        raise ValueError("disturbances given but the plants have no Gamma_d")
    if isinstance(disturbances, RandomDisturbance):
        if disturbances.channels != linear.Gamma_d.shape[-1]:
            raise ValueError(f"disturbances has {disturbances.channels} channels, the plants' Gamma_d "
                             f"{linear.Gamma_d.shape[-1]} columns")
        disturbances = RandomDisturbance(*(_checks.host_array(a, dtype) for a in disturbances))
    elif disturbances is not None:
        disturbances = _checks.host_array(disturbances, dtype)
        disturbances = disturbances[None] if disturbances.ndim == 2 else disturbances
        if disturbances.shape[:2] != setpoints.shape[:2] or disturbances.shape[2] != linear.Gamma_d.shape[-1]:
            raise ValueError(f"disturbances must have shape {setpoints.shape[:2] + (linear.Gamma_d.shape[-1],)}, "
                             f"got {disturbances.shape}")
        if not np.all(np.isfinite(disturbances)):
            raise ValueError("disturbances must be finite (NaN or inf found)")
    x0 = np.zeros((1, n), dtype) if x0 is None else _checks.host_array(x0, dtype)
    x0 = x0[None] if x0.ndim == 1 else x0
    if x0.ndim != 2 or x0.shape[1] != n or x0.shape[0] == 0:
        raise ValueError(f"x0 must have shape ({n},) or (count, {n}), got {tuple(x0.shape)}")
    if not np.all(np.isfinite(x0)):
        raise ValueError("x0 must be finite (NaN or inf found)")
    if isinstance(seeds, (int, np.integer)):
        if seeds < 1:
            raise ValueError(f"seeds must be a positive count or a list of ints, got {seeds}")
        seeds = np.arange(int(seeds))
    seeds = np.asarray(seeds)
    if seeds.ndim != 1 or seeds.size == 0 or not np.issubdtype(seeds.dtype, np.integer):
        raise ValueError("seeds must be a positive count or a non-empty 1-D list of ints")
    if chunk_size is not None and (not isinstance(chunk_size, (int, np.integer)) or chunk_size < 1):
        raise ValueError(f"chunk_size must be a positive int, got {chunk_size!r}")
    sizes = (count, x0.shape[0], setpoints.shape[0], seeds.size)
    if combine != "product":
        zipped = sizes if combine == "zip" else sizes[:2] + sizes[3:]
        lengths = {s for s in zipped if s > 1}
        if len(lengths) > 1:
            kind = "axes" if combine == "zip" else "plant, x0 and seed axes"
            raise ValueError(f"combine={combine!r} needs {kind} of one length (or 1): "
                             f"{dict(zip(AXES, sizes))}")
    for name, c in controllers.items():
        if c.measured and disturbances is None:
            raise ValueError(f"controllers[{name!r}] measures the disturbances (feedforward): give disturbances")
        _check_controller(name, c, linear, setpoints, dtype)
    return plants, Noise(R1, R2), setpoints, disturbances, x0, seeds, sizes, dtype


def _linear(plants):
    """Return the linear model that gives a study's plant sizes (a nonlinear family's ``model``)."""
    return plants.model if isinstance(plants, NonlinearPlants) else plants


def _validate_plants(plants):
    """Return the plants as the runs read them, their count and the dtype.

    Linear plants stacked on a leading axis, or nonlinear plants with their params cast and
    their functions traced abstractly against their model's sizes.
    """
    if isinstance(plants, NonlinearPlants):
        return _validate_nonlinear(plants)
    if isinstance(plants, (list, tuple)) and not isinstance(plants, LinearModel):
        if not plants or not all(isinstance(p, LinearModel) for p in plants):
            raise ValueError("plants given as a list must be a non-empty list of LinearModel")
        if any((p.Gamma_d is None) != (plants[0].Gamma_d is None) or (p.Cr is None) != (plants[0].Cr is None)
               or np.shape(p.Phi) != np.shape(plants[0].Phi) for p in plants):
            raise ValueError("plants in a list must share their order and which of Gamma_d, Cr they have")
        plants = jax.tree_util.tree_map(lambda *a: np.stack(a), *plants)
    if not isinstance(plants, LinearModel):
        raise ValueError(f"plants must be a LinearModel (stacked on a leading axis for several), a list of "
                         f"them, or NonlinearPlants, got {type(plants).__name__}")
    dtype = _checks.common_dtype(plants.Phi, plants.Gamma, plants.C)
    stacked = _batched(plants)
    plants = jax.tree_util.tree_map(lambda a: _checks.host_array(a, dtype) if stacked else
                                    _checks.host_array(a, dtype)[None], plants)
    if plants.Phi.shape[0] == 0:
        raise ValueError("plants must not be empty")
    n = plants.Phi.shape[-1]
    if plants.Phi.shape[1:] != (n, n) or plants.Gamma.shape[1] != n or plants.C.shape[2] != n:
        raise ValueError(f"plants have inconsistent shapes: Phi {plants.Phi.shape[1:]}, Gamma "
                         f"{plants.Gamma.shape[1:]}, C {plants.C.shape[1:]}")
    return plants, plants.Phi.shape[0], dtype


def _validate_nonlinear(plants: NonlinearPlants):
    if not isinstance(plants.model, LinearModel) or _batched(plants.model):
        raise ValueError("plants.model must be one (unstacked) LinearModel giving the nonlinear plants' sizes")
    dtype = _checks.common_dtype(plants.model.Phi, plants.model.Gamma, plants.model.C)
    model = validate_model(jax.tree_util.tree_map(lambda a: _checks.host_array(a, dtype), plants.model))
    leaves = jax.tree_util.tree_leaves(plants.params)
    counts = {np.shape(a)[0] if np.ndim(a) else 0 for a in leaves}
    if not leaves or len(counts) != 1 or 0 in counts:
        raise ValueError("plants.params must be a pytree of arrays with one leading axis (the plants) of "
                         f"one positive length, got leading lengths {sorted(counts)}")
    cast = lambda a: _checks.host_array(a, dtype) if jnp.issubdtype(jnp.result_type(a), jnp.floating) else a  # noqa: E731
    plants = NonlinearPlants(plants.step, plants.output, jax.tree_util.tree_map(cast, plants.params), model)
    (n, m), r = model.Gamma.shape, model.C.shape[0]
    one = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a)[1:], jnp.result_type(a)), plants.params)
    x, u = jax.ShapeDtypeStruct((n,), dtype), jax.ShapeDtypeStruct((m,), dtype)
    d = None if model.Gamma_d is None else jax.ShapeDtypeStruct((model.Gamma_d.shape[1],), dtype)
    try:
        x_next = jax.eval_shape(plants.step, one, x, u, d)
        y = jax.eval_shape(plants.output, one, x)
    except (TypeError, ValueError, IndexError) as err:
        raise ValueError(f"plants.step and plants.output must take (params, x, u, d) and (params, x) for one "
                         f"plant of plants.model's sizes ({n} states, {m} inputs): {err}") from None
    if getattr(x_next, "shape", None) != (n,) or getattr(y, "shape", None) != (r,):
        raise ValueError(f"plants.step must return ({n},) and plants.output ({r},) (plants.model's sizes), got "
                         f"{getattr(x_next, 'shape', x_next)} and {getattr(y, 'shape', y)}")
    return plants, counts.pop(), dtype


def _first_input_of(step, init, params, y, ref, signals):
    return step(params, init(params), y, ref, **signals)[0]


# Jitted with the step and init static, so that a second check of the same controller on
# the same shapes finds its trace instead of tracing the step again at every study.
_first_input = jax.jit(_first_input_of, static_argnums=(0, 1))


def _first_input_shape(step, init, *args):
    """Return the shape of the controller's first input, traced once per (step, init) and argument shapes."""
    try:
        hash((step, init))
    except TypeError:  # an unhashable step (a callable object without __hash__): traced afresh
        return jax.eval_shape(functools.partial(_first_input_of, step, init), *args)
    return _first_input.eval_shape(step, init, *args)


def _check_controller(name, c: Controller, plants, setpoints, dtype):
    """Trace one step abstractly (no compilation) to check the controller against the plants' input and output sizes."""
    m, r = plants.Gamma.shape[-1], plants.C.shape[-2]
    params = jax.tree_util.tree_map(lambda a: jax.ShapeDtypeStruct(np.shape(a)[1:], jnp.result_type(a)),
                                    c.params) if c.tunings else c.params
    y = jax.ShapeDtypeStruct((r,), dtype)
    try:
        lead = {np.shape(a)[0] for a in jax.tree_util.tree_leaves(c.params)} if c.tunings else {c.tunings}
        if c.tunings and lead != {c.tunings}:
            raise ValueError(f"params must have a leading axis of {c.tunings} tunings, got {sorted(lead)}")
        ref = jax.ShapeDtypeStruct((c.preview, r) if c.preview else (r,), dtype)
        if c.measured and plants.Gamma_d is None:
            raise ValueError("it measures disturbances, but the plants have no Gamma_d")
        d = jax.ShapeDtypeStruct((plants.Gamma_d.shape[-1],), dtype) if c.measured else None
        signals = {"d": d} if c.measured else {}
        u = _programs.stored_shape(  # a later process in compilation_cache reads the shape, not the trace
            (c.step, c.init), (params, y, ref, signals),
            lambda: _first_input_shape(c.step, c.init, params, y, ref, signals))
    except (TypeError, ValueError, IndexError) as err:
        raise ValueError(f"controllers[{name!r}] does not fit the plants ({m} inputs, {r} outputs): "
                         f"{err}") from None
    if u.shape != (m,):
        raise ValueError(f"controllers[{name!r}] returns inputs of shape {u.shape}, the plants take ({m},)")


def _bounds(name, bounds, size, dtype):
    """Return a study's (low, high) pair of ``size`` entries (scalars broadcast; ±inf where none)."""
    if bounds is None:
        return (np.full(size, -np.inf, dtype), np.full(size, np.inf, dtype))
    _checks.check_bounds(name, bounds, size, scalars=True)
    return tuple((np if _checks.is_concrete(b) else jnp).broadcast_to(_checks.host_array(b, dtype), (size,))
                 for b in bounds)


def study_runs(sizes, combine) -> int:
    """Return the runs of a study of axis ``sizes`` (plant, x0, scenario, seed) combined so."""
    if combine == "product":
        return math.prod(sizes)
    if combine == "zip":
        return max(sizes)
    return sizes[2] * max(sizes[:2] + sizes[3:])


def run_indices(flat, sizes, combine, tunings):
    """Decode flat run numbers into (tuning, plant, x0, scenario, seed) indices (a sweep's runs scenario-major)."""
    runs = study_runs(sizes, combine)
    tuning, run = flat // runs, flat % runs
    if combine == "zip":
        return (tuning, *[jnp.where(s > 1, run, 0) for s in sizes])
    if combine == "sweep":
        zipped = max(sizes[:2] + sizes[3:])
        scenario, run = run // zipped, run % zipped
        plant, x0, seed = (jnp.where(s > 1, run, 0) for s in sizes[:2] + sizes[3:])
        return tuning, plant, x0, scenario, seed
    index = []
    for s in reversed(sizes):
        index.append(run % s)
        run = run // s
    return (tuning, *reversed(index))


class StudyInputs(NamedTuple):
    """A study's checked inputs as its runs read them (:func:`prepare_study`).

    The plants stacked on a leading axis, the noise covariances' square roots, the x0,
    setpoint and disturbance axes, the seeds, and the evaluation weights and bounds.
    """

    plants: LinearModel | NonlinearPlants
    noise_sqrt: tuple
    x0: jax.Array
    setpoints: jax.Array
    disturbances: jax.Array | RandomDisturbance | None
    seeds: jax.Array
    w_e: jax.Array
    w_du: jax.Array
    u_bounds: tuple
    y_bounds: tuple
    du_bounds: tuple | None


class StudyShape(NamedTuple):
    """The static side of a study.

    The sizes of its axes, how they combine, the runs they make, and the settling window of
    the offset.
    """

    sizes: tuple
    combine: str
    runs: int
    settle: int


def prepare_study(controllers: dict, plants, noise, setpoints, *, x0=None, disturbances=None, seeds=1,
                  combine="product", w_e=None, w_du=None, u_bounds=None, y_bounds=None, settle=None,
                  chunk_size=None, du_bounds=None) -> tuple[StudyInputs, StudyShape, str]:
    """Check the arguments of :func:`run_study` before any tracing.

    The arguments of :func:`run_study` checked before any tracing (each controller
    traced abstractly against the plants), as (:class:`StudyInputs`,
    :class:`StudyShape`, the line naming the evaluation weights of
    :func:`evaluation_weights`); :func:`~jaxmpc.closed_loop_objective` shares it.
    """
    plants, noise, setpoints, disturbances, x0, seeds, sizes, dtype = _validate_study(
        controllers, plants, noise, setpoints, x0, disturbances, seeds, combine, chunk_size)
    r, m = _linear(plants).C.shape[-2], _linear(plants).Gamma.shape[-1]
    steps = setpoints.shape[1]
    settle = max(1, steps // 10) if settle is None else _checks.check_positive_int("settle", settle)
    if settle > steps:
        raise ValueError(f"settle must be at most the number of steps ({steps}), got {settle}")
    w_e, w_du, evaluation = evaluation_weights(controllers, w_e, w_du, r, m, dtype)
    inputs = StudyInputs(plants, (covariance_sqrt(noise.R1), covariance_sqrt(noise.R2)), x0, setpoints, disturbances,
                         np.asarray(seeds, np.uint32), w_e, w_du, _bounds("u_bounds", u_bounds, m, dtype),
                         _bounds("y_bounds", y_bounds, r, dtype),
                         None if du_bounds is None else _bounds("du_bounds", du_bounds, m, dtype))
    # Shaped on the host; a run indexes them with traced numbers, so they go to the device.
    inputs = jax.tree_util.tree_map(lambda a: jax.device_put(a) if isinstance(a, np.ndarray) else a, inputs)
    return inputs, StudyShape(sizes, combine, study_runs(sizes, combine), settle), evaluation


def evaluation_weights(controllers: dict, w_e, w_du, r: int, m: int, dtype):
    """Return the evaluation cost's weights (eq. 151) and a line that says where they came from.

    Each one not given is that of the first conventional MPC among ``controllers`` whose
    weights are the same in all its tunings (its w_e and w_Δu: the weights the user gave its
    design), else I for w_e and 0 for w_du.
    """
    source = None
    for name, c in controllers.items():
        params = design_params(c.params)
        if isinstance(params, MPCParams) and _checks.is_concrete(params.weights.W_E):
            W_E, W_U = np.asarray(params.weights.W_E), np.asarray(params.weights.W_U)
            if c.tunings:
                if not (np.all(W_E == W_E[:1]) and np.all(W_U == W_U[:1])):
                    continue
                W_E, W_U = W_E[0], W_U[0]
            source = name, W_E[:r, :r], W_U[:m, :m]
            break
    parts = []
    chosen = []
    for label, given, size, fallback, index in (("w_e", w_e, r, np.eye(r), 1), ("w_du", w_du, m, np.zeros((m, m)), 2)):
        if given is not None:
            value, where = _checks.weight(label, given, size, dtype), "given"
        elif source is not None:
            value, where = np.asarray(source[index], dtype), f"{source[0]}'s design"
        else:
            value, where = np.asarray(fallback, dtype), "default"
        chosen.append(value)
        parts.append(f"{label} = {_matrix_text(value)} ({where})")
    return chosen[0], chosen[1], "evaluation cost (eq. 151): " + ", ".join(parts)


def _matrix_text(M) -> str:
    M = np.asarray(M, np.float64)
    if np.array_equal(M, np.diag(np.diag(M))):
        return "diag(" + ", ".join(f"{v:.4g}" for v in np.diag(M)) + ")"
    return np.array2string(M, precision=4, separator=", ").replace("\n", "")


