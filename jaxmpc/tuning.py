"""Differentiable tuning (notes §4.2.1): exact gradients of a Monte-Carlo-averaged
closed-loop cost with respect to controller and estimator knobs, and ``tune``.

The knobs (weights, variances, α, γ) are reached from unconstrained parameters θ by
:class:`Knob` maps: ``"positive"`` (exp, for diagonal weights and variances),
``"unit"`` (sigmoid onto (0, 1), for α and γ), ``"pd"`` (L Lᵀ with L lower triangular
with exp diagonal, for full positive-definite weights) and ``"real"``. A user's
``design(knobs) -> Controller`` builds the controller (e.g. with
:func:`~jaxmpc.lqg_design` or :func:`~jaxmpc.mpc_design`); :func:`closed_loop_objective`
turns it into θ ↦ mean over the runs of the closed-loop cost (plus a penalty on bound
violations), one compiled, vmapped program whose reverse-mode gradient goes through
the Riccati equations and Kalman gains (implicit), the targets, the QP (implicit, on its
active set) and the closed-loop scan. Runs whose QP failed (fallback used) or whose
cost is not finite are left out of the mean, so they add nothing to the gradient.
"""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import study as _study
from ._compile import jit, stable

KINDS = ("positive", "unit", "pd", "real")


class Knob(NamedTuple):
    """One tuning knob: its ``kind`` (one of ``KINDS``) and its shape (``(n, n)`` for
    ``"pd"``)."""

    kind: str
    shape: tuple = ()


def _check_knobs(spec: dict):
    if not isinstance(spec, dict) or not spec:
        raise ValueError("spec must be a non-empty dict of name -> Knob")
    for name, knob in spec.items():
        if not isinstance(knob, Knob) or knob.kind not in KINDS:
            raise ValueError(f"spec[{name!r}] must be a Knob with kind in {KINDS}, got {knob!r}")
        if knob.kind == "pd" and (len(knob.shape) != 2 or knob.shape[0] != knob.shape[1]):
            raise ValueError(f"spec[{name!r}]: a 'pd' knob needs a square shape, got {knob.shape}")


def to_knobs(spec: dict, theta: dict) -> dict:
    """Knob values from unconstrained parameters θ (a dict like ``spec``)."""
    out = {}
    for name, knob in spec.items():
        t = theta[name]
        if knob.kind == "positive":
            out[name] = jnp.exp(t)
        elif knob.kind == "unit":
            out[name] = jax.nn.sigmoid(t)
        elif knob.kind == "pd":
            L = jnp.tril(t, -1) + jnp.diag(jnp.exp(jnp.diagonal(t)))
            out[name] = L @ L.T
        else:
            out[name] = t
    return out


def to_theta(spec: dict, knobs: dict) -> dict:
    """The inverse map: θ for given knob values (starting values for :func:`tune`)."""
    _check_knobs(spec)
    out = {}
    for name, knob in spec.items():
        value = jnp.asarray(knobs[name])
        # A strong float type: a weakly typed θ from Python numbers would change type in
        # the first step and make the compiled step compile again.
        value = jnp.asarray(value, value.dtype if jnp.issubdtype(value.dtype, jnp.floating) else float)
        if value.shape != tuple(knob.shape):
            raise ValueError(f"knobs[{name!r}] must have shape {tuple(knob.shape)}, got {value.shape}")
        if knob.kind == "positive":
            if np.any(np.asarray(value) <= 0):
                raise ValueError(f"knobs[{name!r}] must be positive")
            out[name] = jnp.log(value)
        elif knob.kind == "unit":
            if np.any((np.asarray(value) <= 0) | (np.asarray(value) >= 1)):
                raise ValueError(f"knobs[{name!r}] must lie in (0, 1)")
            out[name] = jnp.log(value) - jnp.log1p(-value)
        elif knob.kind == "pd":
            L = jnp.linalg.cholesky(value)
            if not np.all(np.isfinite(np.asarray(L))):
                raise ValueError(f"knobs[{name!r}] must be symmetric positive definite")
            out[name] = jnp.tril(L, -1) + jnp.diag(jnp.log(jnp.diagonal(L)))
        else:
            out[name] = value
    return out


@stable
def _remat(step):
    return jax.checkpoint(step)


def closed_loop_objective(spec: dict, design: Callable, plants, noise, setpoints, *, seeds=1,
                          x0=None, disturbances=None, combine="product", W_e=None, W_du=None,
                          u_bounds=None, y_bounds=None, violation_weight=0.0, settle=None, du_bounds=None,
                          checkpoint=False, example_knobs=None, devices=None) -> Callable:
    """θ ↦ J(θ) = mean over the runs of [cost + ``violation_weight`` · Σ_k (bound
    excess)²], the runs being those of :func:`~jaxmpc.run_study` with the same
    arguments. ``design(knobs)`` returns a :class:`~jaxmpc.Controller` (no tunings).
    The evaluation weights ``W_e`` and ``W_du`` of eq. 151 not given are those of the
    design at ``example_knobs`` when it is a conventional MPC (fixed while θ moves),
    else I and 0.
    ``checkpoint=True`` recomputes each sample in the backward pass (memory ∝ steps
    instead of steps × controller internals). The inputs are checked once here, before
    any tracing, with ``design(example_knobs)`` (default: every knob 1, identity for
    "pd", 0.5 for "unit"). The returned function is pure and jitted (and jittable);
    use ``jax.value_and_grad`` on it, ideally inside :func:`jaxmpc.jit`, which compiles
    the value and its gradient as one program. The runs are split over ``devices``
    (default ``jax.devices()``: all hosts' under ``jax.distributed``), as in a study.
    """
    _check_knobs(spec)
    if example_knobs is None:
        example_knobs = {n: (jnp.eye(k.shape[0]) if k.kind == "pd" else
                             jnp.full(k.shape, 0.5 if k.kind == "unit" else 1.0)) for n, k in spec.items()}
    example = design(example_knobs)
    if not isinstance(example, _study.Controller) or example.tunings:
        raise ValueError("design must return a Controller without tunings")
    if violation_weight < 0:
        raise ValueError(f"violation_weight must be non-negative, got {violation_weight}")
    inputs, shape, _ = _study.prepare_study({"design": example}, plants, noise, setpoints, x0=x0,
                                         disturbances=disturbances, seeds=seeds, combine=combine, W_e=W_e,
                                         W_du=W_du, u_bounds=u_bounds, y_bounds=y_bounds, settle=settle,
                                         du_bounds=du_bounds)
    devices = list(jax.devices() if devices is None else devices)
    count = -(-shape.runs // len(devices)) * len(devices)  # padded to whole devices; the padding wraps
    flat = np.arange(count, dtype=np.int32) % shape.runs
    mesh = jax.sharding.Mesh(np.array(devices), ("runs",)) if len(devices) > 1 else None
    padding = np.arange(count) >= shape.runs

    def objective(theta):
        c = design(to_knobs(spec, theta))
        step = _remat(c.step) if checkpoint else c.step
        metrics, = _study.run_chunk(flat, c.params, inputs, step=step, init=c.init, shape=shape, tunings=0,
                                    trajectories=False, mesh=mesh)
        value = metrics.cost + violation_weight * metrics.squared_excess
        valid = (metrics.fallbacks == 0) & jnp.isfinite(value) & ~padding
        return jnp.sum(jnp.where(valid, value, 0.0)) / jnp.maximum(jnp.sum(valid), 1)

    return jit(objective)


class TuneResult(NamedTuple):
    """Per start: the final θ and knobs, the objective history (steps + 1, starts),
    how many steps were rejected (non-finite objective or gradient), the number of
    objective-and-gradient evaluations (line-search trials included), the index of the
    best start, and the evaluations used up to each entry of ``history``."""

    theta: dict
    knobs: dict
    history: np.ndarray
    rejected: np.ndarray
    evaluations: np.ndarray
    best: int
    evaluation_history: np.ndarray


def tune(spec: dict, objective: Callable, starts: list[dict], *, steps: int = 20,
         progress: bool | None = None) -> TuneResult:
    """Minimise ``objective`` (from :func:`closed_loop_objective`) from each knob set in
    ``starts`` with L-BFGS (jaxopt, behind this one function), all starts vmapped in one
    compiled step. A step whose objective or gradient is not finite is rejected: that
    start keeps its previous point and the rejection is counted. ``best`` is the index
    of the start with the lowest final objective.
    """
    import jaxopt

    if not starts:
        raise ValueError("starts must hold at least one dict of knob values")
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    thetas = [to_theta(spec, s) for s in starts]
    theta = jax.tree_util.tree_map(lambda *a: jnp.stack(a), *thetas)
    solver = jaxopt.LBFGS(fun=objective, maxiter=steps, linesearch="backtracking", maxls=10)
    state = jax.jit(jax.vmap(solver.init_state))(theta)

    @jax.jit
    @jax.vmap
    def update(theta, state):
        new_theta, new_state = solver.update(theta, state)
        finite = jnp.isfinite(new_state.value) & jnp.all(jnp.stack(
            [jnp.all(jnp.isfinite(g)) for g in jax.tree_util.tree_leaves(new_state.grad)]))
        keep = lambda new, old: jnp.where(finite, new, old)  # noqa: E731
        return (jax.tree_util.tree_map(keep, new_theta, theta),
                jax.tree_util.tree_map(keep, new_state, state), ~finite)

    history = [np.asarray(state.value)]
    rejected = np.zeros(len(starts), int)
    evaluations = [np.ones(len(starts), int)]
    bar = _study.progress_bar(steps, "tune", progress, unit="step")
    for _ in range(steps):
        theta, state, bad = update(theta, state)
        rejected += np.asarray(bad)
        history.append(np.asarray(state.value))
        evaluations.append(np.asarray(state.num_grad_eval) + 1)  # + the initial evaluation
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{float(np.min(history[-1])):.5g}")
    if bar is not None:
        bar.close()
    history, evaluations = np.stack(history), np.stack(evaluations)
    knobs = jax.vmap(lambda t: to_knobs(spec, t))(theta)
    return TuneResult(theta, knobs, history, rejected, evaluations[-1], int(np.argmin(history[-1])),
                      evaluations)
