"""Monte Carlo closed-loop studies as one compiled program.

A study runs every controller on every combination (``combine="product"``) or on
matched tuples (``combine="zip"``) of the axes

    plants (P) × initial states (X) × setpoint/disturbance scenarios (S) × noise seeds (K)

or, with ``combine="sweep"``, on the matched tuples of plants, initial states and seeds
(the runs) under every scenario (a :mod:`jaxmpc.sweep` of operating conditions: the
same runs at each value, so values compare run by run too)

and, per controller, over its tunings (T, a leading axis of its params). Each run is
:func:`~jaxmpc.simulate.closed_loop` followed by
:func:`~jaxmpc.simulate.closed_loop_metrics`; a chunk of runs is ``vmap`` of that,
compiled once per controller and shape (the last partial chunk is padded), so a study
larger than memory streams through the same executable and keeps only per-run metrics
(and trajectories when asked for). The run axis of each chunk is sharded over the
given devices (``jax.sharding``; every device by default); on one CPU device it is
split across the CPU's cores, one part per core run at once. For several hosts start
each process with ``jax.distributed.initialize()`` first and make the same call in
every process: ``jax.devices()`` then spans all hosts, each process runs its own
devices' runs, and every process receives all results (the progress bar shows on
process 0).
"""

from __future__ import annotations

import functools
import math
import time
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks, _programs
from ._linalg import rows
from ._checks import is_concrete
from ._compile import jit, stable
from .controllers import MPCParams, lqg_init, lqg_step, mpc_init, mpc_step
from .disturbances import RandomDisturbance, draw_for_seed
from .model import LinearModel, Noise, validate_model
from .plants import NonlinearPlants
from .qp import definite_setup
from .qp.pipeline import METHODS
from .results import AXES, StudyResults
from .summary import DIVERGED_ERROR, USABLE, Summary, diverged_runs, summarize  # noqa: F401  (jm.study's names)
from .simulate import closed_loop, closed_loop_metrics, covariance_sqrt
from .state_space_mpc import StateSpaceMPCParams, state_space_mpc_init, state_space_mpc_step

COMBINE = ("product", "zip", "sweep")


class Controller(NamedTuple):
    """A controller for a study: ``step(params, state, y, r) -> (u, state, info)``,
    ``init(params) -> state``, its ``params``, the number of tunings stacked on a
    leading axis of ``params`` (0 for a single design), ``preview`` (P > 0: ``r`` is
    the (P, r) array of the setpoints ahead, :func:`~jaxmpc.closed_loop`'s ``preview``)
    and ``measured`` (the step takes the disturbances, ``d=d(k)``: feedforward)."""

    step: Callable
    init: Callable
    params: object
    tunings: int = 0
    preview: int = 0
    measured: bool = False


def lqg_controller(params, tunings: int = 0) -> Controller:
    """The innovation-bias LQG of :func:`~jaxmpc.lqg_design` (params stacked over
    ``tunings`` designs if nonzero, e.g. from ``jax.vmap(lqg_design)``); a design with
    feedforward measures the study's disturbances."""
    return Controller(lqg_step, lqg_init, params, tunings, 0, params.Gamma_m is not None)


QP_METHODS = ("auto", *METHODS)


def mpc_controller(params, tunings: int = 0, qp_method: str = "auto", *, preview: bool = False) -> Controller:
    """The conventional MPC of :func:`~jaxmpc.mpc_design` or the state-space MPC of
    :func:`~jaxmpc.state_space_mpc_design` (params stacked over ``tunings`` designs if
    nonzero). ``qp_method`` is :func:`~jaxmpc.qp_solve`'s ``method``, decided here:
    "auto" is "dual" (the dual active-set method alone, a far smaller program) when
    every design's QP Hessian is positive definite, else "ipm". A design traced inside a
    tuning objective cannot be checked, so there "auto" is "ipm"; pass "dual" where the
    Hessian is positive definite for every knob value (a Δu weight w_Δu ≻ 0 makes it so,
    H ⪰ 2 Λᵀ W_Δu Λ with Λ invertible, eq. 183): the objective then compiles without
    the interior point and ADMM, in far less time. ``preview=True`` gives the
    conventional MPC the setpoints ahead over its horizon instead of r(k) alone
    (:func:`~jaxmpc.mpc_step`)."""
    if qp_method not in QP_METHODS:
        raise ValueError(f"qp_method must be one of {QP_METHODS}, got {qp_method!r}")
    if qp_method == "auto":
        qp_method = "dual" if definite_setup(params.qp) else "ipm"
    if isinstance(params, StateSpaceMPCParams):
        if preview:
            raise ValueError("preview is for the conventional MPC (mpc_design); the state-space MPC's targets "
                             "follow r(k)")
        return Controller(_with_qp_method(state_space_mpc_step, qp_method), state_space_mpc_init, params, tunings)
    horizon = params.prediction.S_x.shape[-2] // params.C.shape[-2]
    return Controller(_with_qp_method(mpc_step, qp_method), mpc_init, params, tunings, horizon if preview else 0,
                      params.Gamma_m is not None)


@stable
def _with_qp_method(step, qp_method):
    """``step`` with its QP method fixed; one function per pair, so that the study's
    compiled chunks are found again (the step is a static argument)."""
    return functools.partial(step, qp_method=qp_method)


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
    """The linear model that gives a study's plant sizes (a nonlinear family's ``model``)."""
    return plants.model if isinstance(plants, NonlinearPlants) else plants


def _validate_plants(plants):
    """(the plants as the runs read them, their count, the dtype): linear plants stacked
    on a leading axis, or nonlinear plants with their params cast and their functions
    traced abstractly against their model's sizes."""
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


def _check_controller(name, c: Controller, plants, setpoints, dtype):
    """Trace one step abstractly (no compilation) to check the controller against the
    plants' input and output sizes."""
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
            lambda: jax.eval_shape(lambda p, y, s, kw: c.step(p, c.init(p), y, s, **kw)[0], params, y, ref, signals))
    except (TypeError, ValueError, IndexError) as err:
        raise ValueError(f"controllers[{name!r}] does not fit the plants ({m} inputs, {r} outputs): "
                         f"{err}") from None
    if u.shape != (m,):
        raise ValueError(f"controllers[{name!r}] returns inputs of shape {u.shape}, the plants take ({m},)")


def _bounds(name, bounds, size, dtype):
    """A study's (low, high) pair of ``size`` entries (scalars broadcast; ±inf where none)."""
    if bounds is None:
        return (np.full(size, -np.inf, dtype), np.full(size, np.inf, dtype))
    _checks.check_bounds(name, bounds, size, scalars=True)
    return tuple((np if _checks.is_concrete(b) else jnp).broadcast_to(_checks.host_array(b, dtype), (size,))
                 for b in bounds)


def study_runs(sizes, combine) -> int:
    """The runs of a study of axis ``sizes`` (plant, x0, scenario, seed) combined so."""
    if combine == "product":
        return math.prod(sizes)
    if combine == "zip":
        return max(sizes)
    return sizes[2] * max(sizes[:2] + sizes[3:])


def _run_indices(flat, sizes, combine, tunings):
    """Decode flat run numbers into (tuning, plant, x0, scenario, seed) indices (a
    sweep's runs scenario-major)."""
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
    """A study's checked inputs as its runs read them (:func:`prepare_study`): the plants
    stacked on a leading axis, the noise covariances' square roots, the x0, setpoint and
    disturbance axes, the seeds, and the evaluation weights and bounds."""

    plants: LinearModel | NonlinearPlants
    noise_sqrt: tuple
    x0: jax.Array
    setpoints: jax.Array
    disturbances: jax.Array | RandomDisturbance | None
    seeds: jax.Array
    W_e: jax.Array
    W_du: jax.Array
    u_bounds: tuple
    y_bounds: tuple
    du_bounds: tuple | None


class StudyShape(NamedTuple):
    """The static side of a study: the sizes of its axes, how they combine, the runs
    they make, and the settling window of the offset."""

    sizes: tuple
    combine: str
    runs: int
    settle: int


def prepare_study(controllers: dict, plants, noise, setpoints, *, x0=None, disturbances=None, seeds=1,
                  combine="product", W_e=None, W_du=None, u_bounds=None, y_bounds=None, settle=None,
                  chunk_size=None, du_bounds=None) -> tuple[StudyInputs, StudyShape, str]:
    """The arguments of :func:`run_study` checked before any tracing (each controller
    traced abstractly against the plants), as (:class:`StudyInputs`,
    :class:`StudyShape`, the line naming the evaluation weights of
    :func:`evaluation_weights`); :func:`~jaxmpc.closed_loop_objective` shares it."""
    plants, noise, setpoints, disturbances, x0, seeds, sizes, dtype = _validate_study(
        controllers, plants, noise, setpoints, x0, disturbances, seeds, combine, chunk_size)
    r, m = _linear(plants).C.shape[-2], _linear(plants).Gamma.shape[-1]
    steps = setpoints.shape[1]
    settle = max(1, steps // 10) if settle is None else _checks.check_positive_int("settle", settle)
    if settle > steps:
        raise ValueError(f"settle must be at most the number of steps ({steps}), got {settle}")
    W_e, W_du, evaluation = evaluation_weights(controllers, W_e, W_du, r, m, dtype)
    inputs = StudyInputs(plants, (covariance_sqrt(noise.R1), covariance_sqrt(noise.R2)), x0, setpoints, disturbances,
                         np.asarray(seeds, np.uint32), W_e, W_du, _bounds("u_bounds", u_bounds, m, dtype),
                         _bounds("y_bounds", y_bounds, r, dtype),
                         None if du_bounds is None else _bounds("du_bounds", du_bounds, m, dtype))
    # Shaped on the host; a run indexes them with traced numbers, so they go to the device.
    inputs = jax.tree_util.tree_map(lambda a: jax.device_put(a) if isinstance(a, np.ndarray) else a, inputs)
    return inputs, StudyShape(sizes, combine, study_runs(sizes, combine), settle), evaluation


def evaluation_weights(controllers: dict, W_e, W_du, r: int, m: int, dtype):
    """The evaluation cost's weights (eq. 151) and a line that says where they came from.
    Each one not given is that of the first conventional MPC among ``controllers`` whose
    weights are the same in all its tunings (its w_e and w_Δu: the weights the user gave
    its design), else I for W_e and 0 for W_du."""
    source = None
    for name, c in controllers.items():
        params = design_params(c.params)
        if isinstance(params, MPCParams) and is_concrete(params.weights.W_E):
            W_E, W_U = np.asarray(params.weights.W_E), np.asarray(params.weights.W_U)
            if c.tunings:
                if not (np.all(W_E == W_E[:1]) and np.all(W_U == W_U[:1])):
                    continue
                W_E, W_U = W_E[0], W_U[0]
            source = name, W_E[:r, :r], W_U[:m, :m]
            break
    parts = []
    chosen = []
    for label, given, size, fallback, index in (("W_e", W_e, r, np.eye(r), 1), ("W_du", W_du, m, np.zeros((m, m)), 2)):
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


def run_chunk(flat, params, inputs: StudyInputs, *, step, init, shape: StudyShape, tunings, trajectories,
              mesh=None, preview=0, measured=False):
    """The runs numbered ``flat`` (tuning-major) of one controller: (metrics,), and the
    controlled outputs and inputs when ``trajectories``; ``vmap`` over the runs; the
    controller sees ``preview`` setpoints ahead and, if ``measured``, the disturbances
    (:func:`~jaxmpc.closed_loop`). With a
    ``mesh`` (one axis, "runs"), each device maps over its own part of ``flat``
    (``shard_map``): its solver loops then stop on its own runs' tests, with no
    communication between devices or hosts inside the chunk."""
    if mesh is not None:
        local = functools.partial(run_chunk, step=step, init=init, shape=shape, tunings=tunings,
                                  trajectories=trajectories, preview=preview, measured=measured)
        spec = jax.sharding.PartitionSpec
        return jax.shard_map(local, mesh=mesh, in_specs=(spec("runs"), spec(), spec()),
                             out_specs=spec("runs"), check_vma=False)(flat, params, inputs)
    noise_sqrt = inputs.noise_sqrt

    def one(i):
        t, p, x, s, k = _run_indices(i, shape.sizes, shape.combine, tunings)
        if isinstance(inputs.plants, NonlinearPlants):
            one = jax.tree_util.tree_map(lambda a: rows(a, p), inputs.plants.params)
            plant = inputs.plants.model
            dynamics = dict(plant_step=functools.partial(inputs.plants.step, one),
                            plant_output=functools.partial(inputs.plants.output, one))
        else:
            plant, dynamics = jax.tree_util.tree_map(lambda a: rows(a, p), inputs.plants), {}
        ctrl = jax.tree_util.tree_map(lambda a: rows(a, t), params) if tunings else params
        r = rows(inputs.setpoints, s)
        steps = r.shape[0]
        kw, kv = jax.random.split(jax.random.PRNGKey(rows(inputs.seeds, k)))
        w = jax.random.normal(kw, (steps, noise_sqrt[0].shape[0]), r.dtype) @ noise_sqrt[0].T
        v = jax.random.normal(kv, (steps, noise_sqrt[1].shape[0]), r.dtype) @ noise_sqrt[1].T
        if isinstance(inputs.disturbances, RandomDisturbance):
            d = draw_for_seed(inputs.disturbances, rows(inputs.seeds, k), steps)
        else:
            d = None if inputs.disturbances is None else rows(inputs.disturbances, s)
        traj = closed_loop(plant, step, ctrl, init(ctrl), rows(inputs.x0, x), r, w=w, v=v, disturbances=d,
                           preview=preview, measured=measured, **dynamics)
        Cr = plant.controlled
        metrics = closed_loop_metrics(traj, Cr, inputs.W_e, inputs.W_du, inputs.u_bounds, inputs.y_bounds,
                                      shape.settle, du_bounds=inputs.du_bounds)
        return (metrics, traj.x @ Cr.T, traj.u) if trajectories else (metrics,)

    return jax.vmap(one)(flat)


# A controller's chunks compile at LLVM level 1 (jaxmpc.jit: a shorter compile at XLA's
# run speed), or at level 0 (shorter again, slower to run) when all its
# runs together take at most QUICK_RUN_STEPS run-steps: there the compile saved outweighs
# the slower run even for the costliest step (soft-output MPC; benchmarks/RESULTS.md).
# On one CPU device a chunk's runs are split across the cores (jaxmpc.jit's split_batch).
QUICK_RUN_STEPS = 50_000
_CHUNK_STATIC = ("step", "init", "shape", "tunings", "trajectories", "mesh", "preview", "measured")
_chunk_jits = {level: jit(run_chunk, level=level, static_argnames=_CHUNK_STATIC, split_batch=(0,)) for level in (0, 1)}


def _chunk_jit(run_steps: int):
    """The compiled chunk for a controller whose runs take ``run_steps`` steps in all."""
    return _chunk_jits[0 if run_steps <= QUICK_RUN_STEPS else 1]


def run_study(controllers: dict, plants: LinearModel, noise: Noise, setpoints, *, x0=None,
              disturbances=None, seeds=1, combine: str = "product", W_e=None, W_du=None,
              u_bounds=None, y_bounds=None, settle: int | None = None,
              chunk_size: int | None = None, trajectories: bool = False, devices=None,
              progress: bool | None = None, du_bounds=None) -> StudyResults:
    """Run every controller over the study axes (module docstring) and return
    :class:`StudyResults`.

    ``plants`` is a :class:`~jaxmpc.LinearModel` (stacked on a leading axis for several)
    or a list of them, or :class:`~jaxmpc.plants.NonlinearPlants` (a nonlinear step and
    output with parameters per plant, e.g.
    :func:`~jaxmpc.plants.quadruple_tank_nonlinear_family`); they may differ from the
    controllers' models in parameters and order, with
    ``noise`` its process and measurement covariances (R1 plant-sized); ``setpoints``
    (steps, r) or (S, steps, r), with ``disturbances`` through the plants' Γd: fixed
    (steps, n_d) or (S, steps, n_d) sequences, or a
    :class:`~jaxmpc.disturbances.RandomDisturbance` from which each run draws its own
    from its seed (:func:`~jaxmpc.disturbances.draw_for_seed`);
    ``x0`` (n,) or (X, n) plant initial states; ``seeds`` a count or a list of ints
    (run noise comes from ``jax.random.PRNGKey(seed)``). The evaluation cost is eq. 151
    on the controlled outputs with ``W_e`` (r×r) and ``W_du`` (m×m); by default those
    of the first conventional MPC design among the controllers (the w_e and w_Δu given
    to it), else I and 0 (:func:`evaluation_weights`; the summary says which);
    ``u_bounds``/``y_bounds`` ((low, high) per sample) and ``du_bounds`` (on the moves
    Δu, none by default) are the limits whose violations are counted; ``settle``
    (default: the last tenth) the window of the offset. ``chunk_size`` runs go through
    one compiled call at a time (default: all), with a progress bar (tqdm, if
    installed) when there are several chunks, unless ``progress=False``. ``devices``
    (default ``jax.devices()``) shard the run axis of each chunk.
    """
    inputs, shape, evaluation = prepare_study(
        controllers, plants, noise, setpoints, x0=x0, disturbances=disturbances, seeds=seeds, combine=combine,
        W_e=W_e, W_du=W_du, u_bounds=u_bounds, y_bounds=y_bounds, settle=settle, chunk_size=chunk_size,
        du_bounds=du_bounds)
    devices = list(jax.devices() if devices is None else devices)
    runs = shape.runs
    study_axes = {"product": AXES, "zip": ("run",), "sweep": ("scenario", "run")}[combine]
    run_axes = {"product": shape.sizes, "zip": (runs,), "sweep": (shape.sizes[2], runs // shape.sizes[2])}[combine]

    metrics, axes, zs, us, seconds = {}, {}, {}, {}, {}
    for name, c in controllers.items():
        total = max(c.tunings, 1) * runs
        size = min(chunk_size or total, total)
        size = -(-size // len(devices)) * len(devices)
        chunks = -(-total // size)
        chunk_jit = _chunk_jit(total * inputs.setpoints.shape[1])
        mesh = sharding = None
        if len(devices) > 1:
            mesh = jax.sharding.Mesh(np.array(devices), ("runs",))
            sharding = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec("runs"))
        bar = progress_bar(chunks, f"study {name}", progress if jax.process_index() == 0 else False)
        outputs = []
        t0 = time.perf_counter()
        for j in range(chunks):
            flat = (np.arange(j * size, (j + 1) * size) % total).astype(np.int32)  # the last chunk wraps (padding)
            out = chunk_jit(run_numbers(flat, sharding), c.params, inputs, step=c.step, init=c.init, shape=shape,
                            tunings=c.tunings, trajectories=trajectories, mesh=mesh, preview=c.preview,
                            measured=c.measured)
            outputs.append(gather(out))
            if bar is not None:
                bar.update(1)
        if bar is not None:
            bar.close()
        seconds[name] = time.perf_counter() - t0
        lead = ((c.tunings,) if c.tunings else ()) + tuple(run_axes)
        joined = jax.tree_util.tree_map(
            lambda *a: np.concatenate(a)[:total].reshape(lead + a[0].shape[1:]), *outputs)
        metrics[name] = joined[0]
        axes[name] = (("tuning",) if c.tunings else ()) + study_axes
        if trajectories:
            zs[name], us[name] = joined[1], joined[2]
    statuses = {name: design_status(c.params) for name, c in controllers.items()}
    return StudyResults(metrics, axes, zs if trajectories else None, us if trajectories else None,
                        np.asarray(inputs.setpoints), tuple(map(np.asarray, inputs.u_bounds)),
                        tuple(map(np.asarray, inputs.y_bounds)), seconds,
                        None if inputs.du_bounds is None else tuple(map(np.asarray, inputs.du_bounds)),
                        {name: s for name, s in statuses.items() if s is not None}, shape.sizes,
                        np.asarray(inputs.seeds), evaluation)


def run_numbers(flat: np.ndarray, sharding):
    """The chunk's run numbers as the compiled chunk takes them: on one device, or split
    over ``sharding``'s devices, each process placing only its own devices' part (the
    same numbers on every process, so it needs no communication)."""
    if sharding is None:
        return jax.device_put(flat)
    return jax.make_array_from_callback(flat.shape, sharding, lambda index: flat[index])


def gather(tree):
    """A chunk's outputs as NumPy arrays on this process: an output spread over several
    processes' devices (``jax.distributed``) is gathered, so that every process
    receives every run's outputs."""
    def one(a):
        if getattr(a, "is_fully_addressable", True):
            return np.asarray(a)
        from jax.experimental import multihost_utils

        return multihost_utils.process_allgather(a, tiled=True)

    return jax.tree_util.tree_map(one, tree)


def design_params(params):
    """A controller's design: its params, or the design inside a wrapped controller's
    tuple (e.g. :func:`saturated`'s)."""
    while isinstance(params, tuple) and not hasattr(params, "status") and params:
        params = params[0]
    return params


def design_status(params):
    """The design status codes of a controller's params (:func:`design_params`), or None
    where there is none."""
    status = getattr(design_params(params), "status", None)
    return None if status is None else np.asarray(status)


def progress_bar(total, desc, progress, unit="chunk"):
    """A tqdm bar over ``total`` units, or None (one unit, ``progress=False``, no tqdm)."""
    if total < 2 or progress is False:
        return None
    try:
        from tqdm.auto import tqdm
    except ImportError:
        return None
    return tqdm(total=total, desc=desc, unit=unit)


OBSERVERS = ("applied", "commanded")


class Actuator(NamedTuple):
    """The limits of :func:`saturated`'s actuator: input bounds and move bounds (the
    moves' (−inf, inf) where none are given)."""

    low: jax.Array
    high: jax.Array
    du_low: jax.Array
    du_high: jax.Array


def _saturated_step(params, state, y, r, *, step, observer, **signals):
    """u(k) = clip(u_c(k), u(k−1) + Δu_low, u(k−1) + Δu_high), then clipped to the input
    bounds; with observer "applied" the controller's prediction x̂(k+1|k), formed with
    its command u_c, is moved to the applied u: + Γ (u − u_c) (eq. 45 is linear in u)."""
    inner, actuator = params
    inner_state, u_prev = state
    u_command, inner_state, info = step(inner, inner_state, y, r, **signals)
    u = jnp.clip(u_command, u_prev + actuator.du_low, u_prev + actuator.du_high)
    u = jnp.clip(u, actuator.low, actuator.high)
    if observer == "applied":
        inner_state = inner_state._replace(x_hat=inner_state.x_hat + inner.Gamma @ (u - u_command))
    return u, (inner_state, u), info


@stable
def _saturating(step, observer):
    return functools.partial(_saturated_step, step=step, observer=observer)


def saturated(controller: Controller, u_bounds, du_bounds=None, *, observer: str = "applied") -> Controller:
    """``controller`` behind an actuator that clips its inputs as a physical one would:
    each move to ``du_bounds`` (if given) from the input applied before (zero before the
    run, as the MPC's u(−1)), then the input to ``u_bounds``.

    ``observer="applied"`` (the default) feeds the applied input to the controller's
    estimator, the usual anti-windup: its prediction x̂(k+1|k) = Φ x̂ + Γ u + L e
    (eq. 45) is formed with the input the plant received. It needs a controller whose
    params carry Γ and whose state carries x̂ (the LQG and MPC of jaxmpc).
    ``observer="commanded"`` keeps the estimate on the commanded input, so an
    unconstrained design winds up (what a study of saturation without anti-windup
    shows)."""
    if observer not in OBSERVERS:
        raise ValueError(f"observer must be one of {OBSERVERS}, got {observer!r}")
    one = (lambda p: jax.tree_util.tree_map(lambda a: a[0], p)) if controller.tunings else (lambda p: p)
    if observer == "applied" and not (hasattr(controller.params, "Gamma") and hasattr(
            jax.eval_shape(lambda p: controller.init(one(p)), controller.params), "x_hat")):
        raise ValueError("observer='applied' needs a controller whose params have Gamma and whose state has "
                         "x_hat (lqg_controller, mpc_controller); pass observer='commanded' for others")
    Gamma = getattr(design_params(controller.params), "Gamma", None)
    if Gamma is not None:  # the controller's inputs
        m = np.shape(Gamma)[-1]
    else:
        m = np.shape(u_bounds[0])[-1] if isinstance(u_bounds, tuple | list) and len(u_bounds) == 2 else 0
    _checks.check_bounds("u_bounds", u_bounds, m)
    low, high = (_checks.host_array(b) for b in u_bounds)
    if du_bounds is not None:
        _checks.check_bounds("du_bounds", du_bounds, m)
    du = (np.full(m, -np.inf, low.dtype), np.full(m, np.inf, low.dtype)) if du_bounds is None else \
        tuple(_checks.host_array(b, low.dtype) for b in du_bounds)
    actuator = Actuator(low, high, *du)
    if controller.tunings:
        actuator = jax.tree_util.tree_map(
            lambda b: (np if _checks.is_concrete(b) else jnp).broadcast_to(b, (controller.tunings,) + b.shape),
            actuator)
    actuator = Actuator(*(jax.device_put(b) if isinstance(b, np.ndarray) else b for b in actuator))
    return Controller(_saturating(controller.step, observer), _init_inner(controller.init),
                      (controller.params, actuator), controller.tunings, controller.preview, controller.measured)


@stable
def _init_inner(init):
    """The wrapped controller's state, and the input applied before the run (zero)."""
    def init_with_input(params):
        inner, actuator = params
        return init(inner), jnp.zeros_like(actuator.low)

    return init_with_input
