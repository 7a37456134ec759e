"""Closed-loop simulation as one ``lax.scan`` (plant, noise, disturbances, setpoints).

The plant may differ from the controller's model in its parameters and its order
(eqs. 89–92) and may be driven by a disturbance sequence d(k) through its Γd
(eq. 93). Noise is passed as pre-drawn standard-normal sequences shaped by square
roots of the covariances, so a run is a pure function of its inputs and a PRNG key
draws them (:func:`draw_noise`).
"""

from __future__ import annotations

from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.custom_derivatives import SymbolicZero

from . import _batching, _checks
from ._checks import renamed_keywords
from ._batching import batched_like
from .qp.api import default_tolerance
from ._compile import jit
from ._internals import guarded
from ._programs import describe
from .model import LinearModel

__all__ = ["closed_loop", "closed_loop_metrics", "covariance_sqrt", "draw_noise", "Metrics", "Trajectory"]


class Trajectory(NamedTuple):
    """Per-step x(k), y(k), u(k), r(k) and the controller's ``info`` (stacked over time).

    Attributes
    ----------
    x : (steps, n) array
        Plant states.
    y : (steps, r) array
        Measurements.
    u : (steps, m) array
        Inputs.
    r : array
        Setpoints.
    info : pytree
        The controller's info, stacked over time.
    """

    x: jax.Array
    y: jax.Array
    u: jax.Array
    r: jax.Array
    info: object


@jit(level=0, one_problem=True)
def covariance_sqrt(R):
    """Return a square root S with S Sᵀ = R for symmetric PSD R (eigen-decomposition, so singular covariances work).

    Parameters
    ----------
    R : (n, n) array_like
        A symmetric positive semi-definite matrix.

    Returns
    -------
    (n, n) array
        S with S Sᵀ = R.
    """
    vals, vecs = jnp.linalg.eigh(0.5 * (R + R.T))
    return vecs * jnp.sqrt(jnp.clip(vals, 0.0, None))[None, :]


def draw_noise(key, steps: int, R1, R2):
    """Draw process and measurement noise sequences w and v.

    Process and measurement noise sequences w (steps, n), v (steps, r) with
    covariances R1 and R2 (square, symmetric, positive semi-definite).

    Parameters
    ----------
    key : jax.Array
        A PRNG key.
    steps : int
        Number of samples.
    R1 : (n, n) array_like
        Process noise covariance.
    R2 : (r, r) array_like
        Measurement noise covariance.

    Returns
    -------
    w : (steps, n) array
        Process noise.
    v : (steps, r) array
        Measurement noise.
    """
    dtype = _checks.common_dtype(R1, R2)
    R1, R2 = (_checks.weight(name, R, np.shape(R)[0] if np.ndim(R) else 0, dtype)
              for name, R in (("R1", R1), ("R2", R2)))
    return _draw_noise(key, R1, R2, steps=steps)


@partial(jit, level=0, static_argnames=("steps",))
def _draw_noise(key, R1, R2, steps):
    """:func:`draw_noise` after its checks, as one program.

    Called eagerly, each operation of the draw would otherwise compile a program of its own.
    """
    kw, kv = jax.random.split(key)
    w = jax.random.normal(kw, (steps, R1.shape[0]), R1.dtype) @ covariance_sqrt(R1).T
    v = jax.random.normal(kv, (steps, R2.shape[0]), R2.dtype) @ covariance_sqrt(R2).T
    return w, v


def _signal(name, value, steps, size) -> int:
    """Check that a signal has shape (steps, size) (either None: any); its steps."""
    shape = tuple(np.shape(value))
    if len(shape) != 2 or (steps is not None and shape[0] != steps) or (size is not None and shape[1] != size):
        want = f"({'steps' if steps is None else steps}, {'·' if size is None else size})"
        raise ValueError(f"{name} must have shape {want}, got {shape}")
    return shape[0]


def closed_loop(plant: LinearModel, step: Callable, params, state, x0, setpoints, *, w=None,
                v=None, disturbances=None, plant_step: Callable | None = None,
                plant_output: Callable | None = None, preview: int = 0, measured: bool = False) -> Trajectory:
    """Run plant and controller in closed loop for ``len(setpoints)`` samples.

    Each sample is:

    y(k) = C̃ x(k) + v(k);  u(k), state = step(params, state, y(k), r(k));
    x(k+1) = Φ̃ x(k) + Γ̃ u(k) + Γ̃d d(k) + w(k).

    ``w``, ``v`` and ``disturbances`` default to zero sequences. A nonlinear plant
    replaces the linear maps: ``plant_step(x, u, d) -> x(k+1)`` (before w(k) is added;
    d(k) is None without disturbances) and ``plant_output(x) -> y`` (before v(k)); both
    must be traceable JAX functions, and ``plant`` still gives the state size, dtype and
    the linear map where one is not replaced. With ``preview`` = P > 0 the controller
    receives, in place of r(k), the setpoints ahead, r(k+1…k+P) as a (P, r) array (the
    last setpoint repeated past the end): the setpoint preview of
    :func:`~jaxmpc.mpc_step`. With ``measured``, the controller measures the disturbances:
    it is called as ``step(params, state, y, r, d=d(k))`` (the feedforward of
    :func:`~jaxmpc.mpc_design`). Pure and traceable: ``vmap`` it over plants, initial
    states, parameters and noise.

    Parameters
    ----------
    plant : LinearModel
        The plant (Φ̃, Γ̃, C̃, Γ̃d).
    step : callable
        The controller's ``step(params, state, y, r)``.
    params : pytree
        The controller's design.
    state : pytree
        The controller's initial state.
    x0 : (n,) array_like
        The plant's initial state.
    setpoints : (steps, r) array_like
        The setpoint of each sample.
    w, v : array_like, optional
        Process and measurement noise sequences.
    disturbances : (steps, n_d) array_like, optional
        The disturbance sequence.
    plant_step, plant_output : callable, optional
        A nonlinear plant's step and output.
    preview : int
        Setpoints ahead the step takes.
    measured : bool
        Give the step the disturbance ``d=d(k)``.

    Returns
    -------
    Trajectory
        x, y, u, r and the controller's info per sample.
    """
    n, r = plant.Phi.shape[-1], plant.C.shape[0]
    steps = _signal("setpoints", setpoints, None, plant.controlled.shape[0])
    dtype = plant.Phi.dtype
    if np.shape(x0) != (n,):
        raise ValueError(f"x0 must have shape ({n},) (the plant's states), got {np.shape(x0)}")
    w = jnp.zeros((steps, n), dtype) if w is None else w
    v = jnp.zeros((steps, r), dtype) if v is None else v
    _signal("w", w, steps, n)
    _signal("v", v, steps, r)
    if disturbances is not None:
        _signal("disturbances", disturbances, steps, None if plant.Gamma_d is None else plant.Gamma_d.shape[1])
    elif measured:
        raise ValueError("measured=True feeds the disturbances to the controller: give disturbances")

    def advance(plant, x, u, d):
        if plant_step is not None:
            return plant_step(x, u, d)
        x_next = plant.Phi @ x + plant.Gamma @ u
        return x_next if d is None else x_next + plant.Gamma_d @ d

    def output(plant, x):
        return plant.C @ x if plant_output is None else plant_output(x)

    preview = _checks.check_positive_int("preview", preview) if preview else 0
    ahead = setpoints
    if preview:  # row k: r(k+1), ..., r(k+P)
        ahead = setpoints[np.minimum(np.arange(steps)[:, None] + 1 + np.arange(preview)[None, :], steps - 1)]

    def sample(fixed, carry, inputs):
        plant, params = fixed
        x, ctrl = carry
        r, w_k, v_k, d_k = inputs
        y = output(plant, x) + v_k
        u, ctrl, info = step(params, ctrl, y, r, d=d_k) if measured else step(params, ctrl, y, r)
        return (advance(plant, x, u, d_k) + w_k, ctrl), (x, y, u, info)

    inputs = (ahead, w, v, disturbances)
    carry = _with_tangents((jnp.asarray(x0, dtype), state), (plant, params, inputs))
    leaves = jax.tree_util.tree_leaves((plant, params, carry, inputs))
    trace = _batching.vmap_trace(leaves)

    def scan():
        # Under vmap over runs the carry varies once a step has seen the run's inputs.
        start = batched_like(carry, x0, setpoints, w, v, disturbances)
        return lax.scan(partial(sample, (plant, params)), start, inputs)[1]

    if (trace is not None and all(f is None or describe(f) is not None for f in (step, plant_step, plant_output))
            and all(isinstance(a, (jax.Array, np.ndarray, np.generic, int, float, bool)) for a in leaves)):
        x, y, u, info = guarded("vmap_rules", lambda: _batching.call_rule(
            trace, partial(_scan_of_vmap, sample), ((plant, params), carry, inputs)), scan)
    else:
        x, y, u, info = scan()
    return Trajectory(x, y, u, setpoints, info)


def _with_tangents(carry, sources):
    """Give the carry's floating leaves tangents wherever the sources have them.

    ``carry`` as it is; differentiated with respect to anything in ``sources`` (the
    plant, the controller's parameters, the inputs), each of its floating leaves carries
    a tangent from the start, zero where it has none (a given x0). JAX linearises a
    scan's body once per guess of which carried leaves have tangents, and a carry that
    starts without them gains them at the first step: the closed loop, with every solver
    in it, was then traced twice over for a gradient. (Integer leaves have none: the QP
    solvers' custom VJPs give their integer outputs none either.)
    """
    def inexact(a):  # an array of floats (any other leaf, a Python number or object, has no tangent)
        return jnp.issubdtype(getattr(a, "dtype", np.dtype(object)), jnp.inexact)

    leaves, tree = jax.tree_util.tree_flatten(carry)
    floating = [i for i, a in enumerate(leaves) if inexact(a)]
    known = [a for a in jax.tree_util.tree_leaves(sources) if inexact(a)]
    if not floating or not known:
        return carry
    for i, a in zip(floating, _instantiate_tangents([leaves[i] for i in floating], known)):
        leaves[i] = a
    return tree.unflatten(leaves)


@jax.custom_jvp
def _instantiate_tangents(values, sources):
    return values


def _instantiate_tangents_jvp(primals, tangents):
    """Differentiate :func:`_instantiate_tangents`.

    Each value's tangent, and where it has none a zero selected (by a constant
    predicate: linear, never NaN) from an entry of another value's or a source's
    tangent, which the linearisation takes for a tangent like any other.
    """
    values_dot, sources_dot = tangents
    live = [t for t in values_dot + sources_dot if not isinstance(t, SymbolicZero) and np.size(t)]
    entry = jnp.ravel(live[0])[0] if live else jnp.zeros(())
    zero = jnp.where(jnp.zeros((), bool), entry, jnp.zeros_like(entry))
    return primals[0], [jnp.broadcast_to(zero.astype(v.dtype), jnp.shape(v)) if isinstance(t, SymbolicZero) else t
                        for v, t in zip(primals[0], values_dot)]


_instantiate_tangents.defjvp(_instantiate_tangents_jvp, symbolic_zeros=True)


def _scan_of_vmap(sample, axis_size, in_batched, fixed, carry, inputs):
    """Return the closed loop's ``vmap`` rule (:func:`jaxmpc._internals.call_rule`).

    One scan over time of ``sample`` vmapped over the runs, where ``vmap`` of the scan would
    trace ``sample`` for one run and then batch it. Taken where the controller's and plant's
    functions close over no traced value (:func:`jaxmpc._programs.describe` describes them),
    since the rule runs above the ``vmap``, and the plant and parameters are arrays, which
    the rule passes to ``vmap``.
    """
    fixed_batched, carry_batched, inputs_batched = in_batched
    carry = _batching.broadcast(carry, carry_batched, axis_size)
    # Time leads each input; the runs' axis follows where an input has one (an input
    # shared by the runs, such as zero noise, is not copied per run).
    time_major = jax.tree_util.tree_map(lambda a, b: jnp.swapaxes(a, 0, 1) if b else a, inputs, inputs_batched)
    step = jax.vmap(sample, in_axes=(_batching.axes(fixed_batched), 0, _batching.axes(inputs_batched)))
    outputs = lax.scan(partial(step, fixed), carry, time_major)[1]
    outputs = jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), outputs)
    return outputs, jax.tree_util.tree_map(lambda _: True, outputs)


class Metrics(NamedTuple):
    """Per-run closed-loop measures.

    Shapes are for one run, with r outputs and m inputs:

    ``cost`` Σ_k e(k)ᵀ w_e e(k) + Δu(k)ᵀ w_Δu Δu(k) with e = z − r on the controlled
    outputs z = C_r x (eqs. 19, 151); ``iae``/``ise`` (r,) Σ|e| and Σe²; ``offset`` (r,)
    the mean e over the settling window (the last ``settle`` steps); ``u_violation`` and
    ``y_violation`` the largest bound excess of u and of z (0 if none) and
    ``u_violation_steps``/``y_violation_steps`` the number of samples with an excess;
    ``qp_failures`` and ``fallbacks`` the samples whose QP did not solve and that used
    the fallback plan, ``qp_iterations`` the solver iterations summed over the run (all
    0 for controllers without a QP); ``squared_excess`` Σ_k of the squared u, Δu and z
    bound excesses (a smooth violation measure for tuning); ``du_violation`` and
    ``du_violation_steps`` as for u, on the moves Δu(k) = u(k) − u(k−1); ``peak_error``
    max_k ‖e(k)‖∞ (a run that has run away has a large one).

    Attributes
    ----------
    cost : array
        The evaluation cost.
    iae, ise : (r,) array
        Σ|e| and Σe².
    offset : (r,) array
        Mean error over the settling window.
    u_violation, y_violation, du_violation : array
        Largest bound excess.
    u_violation_steps, y_violation_steps, du_violation_steps : array
        Samples with an excess.
    qp_failures, fallbacks, qp_iterations : array
        QP activity.
    squared_excess : array
        Σ squared bound excess.
    peak_error : array
        Largest tracking error.
    """

    cost: jax.Array
    iae: jax.Array
    ise: jax.Array
    offset: jax.Array
    u_violation: jax.Array
    u_violation_steps: jax.Array
    y_violation: jax.Array
    y_violation_steps: jax.Array
    qp_failures: jax.Array
    fallbacks: jax.Array
    qp_iterations: jax.Array
    squared_excess: jax.Array
    du_violation: jax.Array
    du_violation_steps: jax.Array
    peak_error: jax.Array


def _excess(v, bounds):
    """Per-component bound excess (0 inside the bounds)."""
    low, high = bounds
    return jnp.maximum(jnp.maximum(low - v, v - high), 0.0)


def _violation(excess, bounds):
    """Return the excesses counted as violations.

    Above ten times the QP solver's default tolerance
    (:func:`~jaxmpc.qp.api.default_tolerance`) times the bound's size (at least 1), so that
    a plan met to the solver's tolerance, or rounding at an active bound, is not counted.
    """
    low, high = bounds
    size = jnp.maximum(jnp.maximum(jnp.where(jnp.isfinite(low), jnp.abs(low), 0.0),
                                   jnp.where(jnp.isfinite(high), jnp.abs(high), 0.0)), 1.0)
    tol = 10.0 * default_tolerance(excess.dtype) * size
    return jnp.where(excess > tol, excess, 0.0)


@renamed_keywords(W_e="w_e", W_du="w_du")
def closed_loop_metrics(traj: Trajectory, Cr, w_e, w_du, u_bounds, y_bounds, settle: int,
                        u0=None, du_bounds=None) -> Metrics:
    """:class:`Metrics` of one run.

    ``Cr`` maps plant states to controlled outputs, bounds are (low, high) pairs per sample
    (±inf for none; ``du_bounds`` on the moves, none by default), ``u0`` is the input before
    the run (zeros by default) for the first Δu. Excesses within the QP solver's tolerance
    of a bound (:func:`_violation`) are not counted as violations; ``squared_excess`` keeps
    them all.

    Parameters
    ----------
    traj : Trajectory
        One run.
    Cr : (r, n) array_like
        The controlled outputs.
    w_e : (r, r) array_like
        Error weight of the cost.
    w_du : (m, m) array_like
        Move weight of the cost.
    u_bounds, y_bounds : tuple of array_like
        (low, high) per sample.
    settle : int
        Length of the settling window.
    u0 : (m,) array_like, optional
        The input before the run.
    du_bounds : tuple of array_like, optional
        (low, high) of the moves.

    Returns
    -------
    Metrics
        The run's measures.
    """
    z = traj.x @ Cr.T
    e = z - traj.r
    u0 = jnp.zeros_like(traj.u[0]) if u0 is None else u0
    du = jnp.diff(traj.u, axis=0, prepend=u0[None])
    cost = jnp.sum(jnp.einsum("ki,ij,kj->k", e, w_e, e) + jnp.einsum("ki,ij,kj->k", du, w_du, du))
    du_all = jnp.zeros_like(du) if du_bounds is None else _excess(du, du_bounds)
    u_all, y_all = _excess(traj.u, u_bounds), _excess(z, y_bounds)
    squared = jnp.sum(u_all**2) + jnp.sum(du_all**2) + jnp.sum(y_all**2)
    counted = [_violation(u_all, u_bounds), _violation(y_all, y_bounds)]
    counted.insert(1, du_all if du_bounds is None else _violation(du_all, du_bounds))
    u_exc, du_exc, y_exc = (jnp.max(a, axis=-1) for a in counted)
    status = getattr(traj.info, "qp_status", None)
    failures = (jnp.sum((status != 0) & (status != 1)) if status is not None else jnp.int32(0))
    fallback = getattr(traj.info, "fallback", None)
    iterations = getattr(traj.info, "qp_iterations", None)
    return Metrics(cost, jnp.sum(jnp.abs(e), axis=0), jnp.sum(e**2, axis=0),
                   jnp.mean(e[-settle:], axis=0), jnp.max(u_exc), jnp.sum(u_exc > 0),
                   jnp.max(y_exc), jnp.sum(y_exc > 0), failures.astype(jnp.int32),
                   (jnp.sum(fallback) if fallback is not None else jnp.int32(0)).astype(jnp.int32),
                   (jnp.sum(iterations) if iterations is not None else jnp.int32(0)).astype(jnp.int32),
                   squared, jnp.max(du_exc), jnp.sum(du_exc > 0), jnp.max(jnp.abs(e)))
