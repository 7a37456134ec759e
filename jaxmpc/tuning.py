"""Differentiable tuning (notes §4.2.1).

Exact gradients of a Monte-Carlo-averaged closed-loop cost with respect to controller and
estimator knobs, and ``tune``.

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

import functools
from functools import partial
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax
from jax.flatten_util import ravel_pytree

from . import study as _study
from . import study_inputs as _study_inputs
from ._checks import renamed_keywords
from ._compile import jit, stable

__all__ = ["closed_loop_objective", "KINDS", "Knob", "to_knobs", "to_theta", "tune", "TuneResult"]

KINDS = ("positive", "unit", "pd", "real")


class Knob(NamedTuple):
    """One tuning knob: its kind, shape and range.

    Its ``kind`` is one of ``KINDS``, its shape ``(n, n)`` for
    ``"pd"``; the optional range ``(low, high)`` it must stay in makes tuning
    keeps it where an engineer would set it (e.g. a variance within two decades of its
    start): a bounded ``"positive"`` knob is exp(log low + (log high − log low) σ(θ)),
    a bounded ``"unit"`` or ``"real"`` one low + (high − low) σ(θ), σ the sigmoid.

    Attributes
    ----------
    kind : str
        One of ``KINDS``.
    shape : tuple
        The knob's shape.
    low, high : float or None
        The range it stays in.
    """

    kind: str
    shape: tuple = ()
    low: float | None = None
    high: float | None = None

    @property
    def bounded(self) -> bool:
        """Whether the knob has a range (low, high) to stay in."""
        return self.low is not None


def _check_knobs(spec: dict):
    if not isinstance(spec, dict) or not spec:
        raise ValueError("spec must be a non-empty dict of name -> Knob")
    for name, knob in spec.items():
        if not isinstance(knob, Knob) or knob.kind not in KINDS:
            raise ValueError(f"spec[{name!r}] must be a Knob with kind in {KINDS}, got {knob!r}")
        if knob.kind == "pd" and (len(knob.shape) != 2 or knob.shape[0] != knob.shape[1]):
            raise ValueError(f"spec[{name!r}]: a 'pd' knob needs a square shape, got {knob.shape}")
        if (knob.low is None) != (knob.high is None):
            raise ValueError(f"spec[{name!r}]: give both low and high, or neither")
        if knob.bounded:
            floor = {"positive": 0.0, "unit": 0.0, "real": -np.inf}.get(knob.kind)
            ceiling = 1.0 if knob.kind == "unit" else np.inf
            if floor is None:
                raise ValueError(f"spec[{name!r}]: a 'pd' knob takes no bounds")
            if not (np.isfinite(knob.low) and np.isfinite(knob.high) and floor < knob.low < knob.high
                    and knob.high <= ceiling and (knob.kind != "unit" or knob.high < 1.0)):
                raise ValueError(f"spec[{name!r}]: bounds must be finite with {floor:g} < low < high"
                                 f"{' < 1' if knob.kind == 'unit' else ''}, got ({knob.low}, {knob.high})")


def _interval(knob: Knob):
    """Return (a, b) of a bounded knob's affine map a + (b − a) σ(θ): logs for "positive"."""
    if knob.kind == "positive":
        return np.log(knob.low), np.log(knob.high)
    return knob.low, knob.high


def to_knobs(spec: dict, theta: dict) -> dict:
    """Knob values from unconstrained parameters θ (a dict like ``spec``).

    Parameters
    ----------
    spec : dict of str to Knob
        The knobs.
    theta : dict
        Unconstrained parameters.

    Returns
    -------
    dict
        The knob values.
    """
    out = {}
    for name, knob in spec.items():
        t = theta[name]
        if knob.bounded:
            a, b = _interval(knob)
            value = a + (b - a) * jax.nn.sigmoid(t)
            out[name] = jnp.exp(value) if knob.kind == "positive" else value
        elif knob.kind == "positive":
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
    """Return the inverse map: θ for given knob values (starting values for :func:`tune`).

    Parameters
    ----------
    spec : dict of str to Knob
        The knobs.
    knobs : dict
        Knob values.

    Returns
    -------
    dict
        θ.
    """
    _check_knobs(spec)
    out = {}
    for name, knob in spec.items():
        value = jnp.asarray(knobs[name])
        # A strong float type: a weakly typed θ from Python numbers would change type in
        # the first step and make the compiled step compile again.
        value = jnp.asarray(value, value.dtype if jnp.issubdtype(value.dtype, jnp.floating) else float)
        if value.shape != tuple(knob.shape):
            raise ValueError(f"knobs[{name!r}] must have shape {tuple(knob.shape)}, got {value.shape}")
        if knob.bounded:
            if np.any((np.asarray(value) <= knob.low) | (np.asarray(value) >= knob.high)):
                raise ValueError(f"knobs[{name!r}] must lie inside its bounds ({knob.low:g}, {knob.high:g})")
            a, b = _interval(knob)
            fraction = ((jnp.log(value) if knob.kind == "positive" else value) - a) / (b - a)
            out[name] = jnp.log(fraction) - jnp.log1p(-fraction)
        elif knob.kind == "positive":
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


@renamed_keywords(W_e="w_e", W_du="w_du")
def closed_loop_objective(spec: dict, design: Callable, plants, noise, setpoints, *, seeds=1,
                          x0=None, disturbances=None, combine="product", w_e=None, w_du=None,
                          u_bounds=None, y_bounds=None, violation_weight=0.0, settle=None, du_bounds=None,
                          checkpoint=False, example_knobs=None, devices=None) -> Callable:
    """Build the closed-loop tuning objective θ ↦ J(θ) and its gradient.

    θ ↦ J(θ) = mean over the runs of [cost + ``violation_weight`` · Σ_k (bound
    excess)²], the runs being those of :func:`~jaxmpc.run_study` with the same
    arguments. ``design(knobs)`` returns a :class:`~jaxmpc.Controller` (no tunings).
    The evaluation weights ``w_e`` and ``w_du`` of eq. 151 not given are those of the
    design at ``example_knobs`` when it is a conventional MPC (fixed while θ moves),
    else I and 0.
    ``checkpoint=True`` recomputes each sample in the backward pass (memory ∝ steps
    instead of steps × controller internals). The inputs are checked once here, before
    any tracing, with ``design(example_knobs)`` (default: every knob 1, identity for
    "pd", 0.5 for "unit"). The returned function is pure and jitted (and jittable);
    use ``jax.value_and_grad`` on it, ideally inside :func:`jaxmpc.jit`, which compiles
    the value and its gradient as one program. The runs are split over ``devices``
    (default ``jax.devices()``: all hosts' under ``jax.distributed``), as in a study.

    Parameters
    ----------
    spec : dict of str to Knob
        The knobs.
    design : callable
        ``design(knobs)`` → :class:`~jaxmpc.Controller`.
    plants, noise, setpoints
        As for :func:`~jaxmpc.run_study`.
    seeds, x0, disturbances, combine, w_e, w_du, u_bounds, y_bounds, settle, du_bounds, devices
        As for :func:`~jaxmpc.run_study`.
    violation_weight : float
        Weight of the squared bound excess.
    checkpoint : bool
        Recompute the loop in the backward pass (less memory).
    example_knobs : dict, optional
        Knobs at which to read the design's weights.

    Returns
    -------
    callable
        θ ↦ (J(θ), ∇J(θ)).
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
    inputs, shape, _ = _study_inputs.prepare_study({"design": example}, plants, noise, setpoints, x0=x0,
                                         disturbances=disturbances, seeds=seeds, combine=combine, w_e=w_e,
                                         w_du=w_du, u_bounds=u_bounds, y_bounds=y_bounds, settle=settle,
                                         du_bounds=du_bounds)
    devices = list(jax.devices() if devices is None else devices)
    count = -(-shape.runs // len(devices)) * len(devices)  # padded to whole devices; the padding wraps
    flat = np.arange(count, dtype=np.int32) % shape.runs
    mesh = jax.sharding.Mesh(np.array(devices), ("runs",)) if len(devices) > 1 else None
    padding = np.arange(count) >= shape.runs

    def objective(theta):
        c = design(to_knobs(spec, theta))
        step = _remat(c.step) if checkpoint else c.step
        metrics, = _study._run_chunk(flat, c.params, inputs, step=step, init=c.init, shape=shape, tunings=0,
                                    trajectories=False, mesh=mesh, preview=c.preview, measured=c.measured)
        value = metrics.cost + violation_weight * metrics.squared_excess
        valid = (metrics.fallbacks == 0) & jnp.isfinite(value) & ~padding
        return jnp.sum(jnp.where(valid, value, 0.0)) / jnp.maximum(jnp.sum(valid), 1)

    compiled = jit(objective)
    compiled.run_steps = shape.runs * inputs.setpoints.shape[1]  # per evaluation: what tune sizes its compile by
    return compiled


class TuneResult(NamedTuple):
    """The result of :func:`tune`, per start.

    Per start: the final θ and knobs, the objective history (steps + 1, starts),
    how many steps were rejected (non-finite objective or gradient), the number of
    objective-and-gradient evaluations (line-search trials included), the index of the
    best start, and the evaluations used up to each entry of ``history``.

    Attributes
    ----------
    theta, knobs : dict
        The final θ and knobs per start.
    history : (steps + 1, starts) array
        The objective.
    rejected : array
        Rejected steps per start.
    evaluations : array
        Objective-and-gradient evaluations.
    best : int
        The best start.
    evaluation_history : array
        Evaluations up to each entry of ``history``.
    """

    theta: dict
    knobs: dict
    history: np.ndarray
    rejected: np.ndarray
    evaluations: np.ndarray
    best: int
    evaluation_history: np.ndarray


MEMORY = 10  # L-BFGS curvature pairs kept
BACKTRACKS = 10  # halvings of the step a line search may take
ARMIJO = 1e-4  # sufficient decrease: f(x + t d) <= f(x) + ARMIJO t ∇fᵀd


class _LBFGS(NamedTuple):
    """One start's L-BFGS state.

    The point, its value and gradient, the search direction and trial step, the curvature
    pairs (a ring of MEMORY, ``stored`` of them, the newest at ``newest``), and counters.
    """

    x: jax.Array
    value: jax.Array
    grad: jax.Array
    direction: jax.Array
    step: jax.Array
    S: jax.Array
    Y: jax.Array
    stored: jax.Array
    newest: jax.Array
    started: jax.Array
    trials: jax.Array
    evaluations: jax.Array
    rejected: jax.Array


def _two_loop(state: _LBFGS, g):
    """−H g by the two-loop recursion over the stored pairs (H0 = sᵀy/yᵀy I)."""
    order = (state.newest - jnp.arange(MEMORY)) % MEMORY  # newest first
    valid = jnp.arange(MEMORY) < state.stored
    rho = 1.0 / jnp.where(valid, jnp.sum(state.S[order] * state.Y[order], axis=1), 1.0)

    def newest_first(i, carry):
        q, alphas = carry
        a = jnp.where(valid[i], rho[i] * state.S[order[i]] @ q, 0.0)
        return q - a * state.Y[order[i]], alphas.at[i].set(a)

    q, alphas = lax.fori_loop(0, MEMORY, newest_first, (g, jnp.zeros(MEMORY, g.dtype)))
    s, y = state.S[state.newest], state.Y[state.newest]
    r = q * jnp.where(state.stored > 0, (s @ y) / jnp.maximum(y @ y, jnp.finfo(g.dtype).tiny), 1.0)

    def oldest_first(j, r):
        i = MEMORY - 1 - j
        beta = rho[i] * state.Y[order[i]] @ r
        return r + jnp.where(valid[i], alphas[i] - beta, 0.0) * state.S[order[i]]

    return -lax.fori_loop(0, MEMORY, oldest_first, r)


def _trial(value_and_grad, s: _LBFGS, active):
    """One evaluation of an L-BFGS step (the first: the start's own), for a start that is ``active`` (else unchanged).

    (state, whether it is still active). A trial that is not finite or does not decrease
    enough halves the step; after BACKTRACKS halvings the step is given up (the point kept,
    the pairs dropped, the next direction the steepest descent) and, where the last trial
    was not finite, counted as rejected.
    """
    def trial(s: _LBFGS):
        z = jnp.where(s.started, s.x + s.step * s.direction, s.x)
        f, g = value_and_grad(z)
        finite = jnp.isfinite(f) & jnp.all(jnp.isfinite(g))
        decrease = finite & (f <= s.value + ARMIJO * s.step * (s.grad @ s.direction))
        accept = ~s.started | decrease
        give_up = s.started & ~decrease & (s.trials + 1 >= BACKTRACKS)
        # Accepted: store the pair (where its curvature is positive), move, new direction.
        pair_s, pair_y = z - s.x, g - s.grad
        curved = s.started & accept & (pair_s @ pair_y > 1e-10 * jnp.linalg.norm(pair_s) * jnp.linalg.norm(pair_y))
        newest = jnp.where(curved, (s.newest + 1) % MEMORY, s.newest)
        S = jnp.where(curved, s.S.at[newest].set(pair_s), s.S)
        Y = jnp.where(curved, s.Y.at[newest].set(pair_y), s.Y)
        stored = jnp.where(give_up, 0, jnp.minimum(s.stored + curved, MEMORY))
        x, f_new, g_new = (jnp.where(accept, a, b) for a, b in ((z, s.x), (f, s.value), (g, s.grad)))
        moved = s._replace(x=x, value=f_new, grad=g_new, S=S, Y=Y, stored=stored, newest=newest)
        fresh = ~s.started | give_up  # steepest descent, scaled to a unit first step
        direction = jnp.where(fresh, -g_new, _two_loop(moved, g_new))
        first = jnp.minimum(1.0, 1.0 / jnp.maximum(jnp.linalg.norm(g_new), jnp.finfo(g.dtype).tiny))
        done = accept | give_up
        return moved._replace(
            direction=jnp.where(done, direction, s.direction),
            step=jnp.where(done, jnp.where(fresh, first, 1.0), 0.5 * s.step),
            started=jnp.ones_like(s.started), trials=jnp.where(done, 0, s.trials + 1),
            evaluations=s.evaluations + 1, rejected=s.rejected + (give_up & ~finite)), done

    new, done = trial(s)
    return jax.tree_util.tree_map(lambda a, b: jnp.where(active, a, b), new, s), active & ~done


def _tune_level(objective, steps: int) -> int:
    """Return the LLVM level of tune's program.

    0 (a shorter compile, a slower run) where the objective's runs (its ``run_steps``, set
    by :func:`closed_loop_objective`) times the L-BFGS steps are at most
    ``study.QUICK_RUN_STEPS`` run-steps, as for a study; else 1.
    """
    run_steps = getattr(objective, "run_steps", None)
    return 0 if run_steps is not None and run_steps * steps <= _study.QUICK_RUN_STEPS else 1


def _trial_program(objective, tree, leaves, level):
    """Return tune's compiled trial for ``objective``, kept per objective.

    Tune's compiled trial (:func:`_trial` over the starts) for ``objective`` on knob
    sets of the pytree ``tree`` with ``leaves`` ((shape, dtype) each), kept per objective
    (:func:`_kept_trial_program`), so that tuning it again (other starts, more steps)
    compiles nothing; an objective that cannot be a key gets a fresh one.
    """
    try:
        return _kept_trial_program(objective, tree, leaves, level)
    except TypeError:  # an unhashable objective
        return _kept_trial_program.__wrapped__(objective, tree, leaves, level)


@functools.lru_cache(maxsize=16)
def _kept_trial_program(objective, tree, leaves, level):
    unravel = partial(_unravel, tree, leaves)
    value_and_grad = jax.value_and_grad(lambda z: objective(unravel(z)))
    return jit(jax.vmap(partial(_trial, value_and_grad)), level=level, split_batch=True)


def _unravel(tree, leaves, z):
    """Rebuild the knobs θ from their flat vector ``z``.

    The knobs θ (pytree ``tree``, ``leaves`` (shape, dtype) each) from their flat
    vector ``z``, in ``ravel_pytree``'s order (leaf by leaf).
    """
    ends = np.cumsum([int(np.prod(shape)) for shape, _ in leaves])
    parts = jnp.split(z, ends[:-1])
    return tree.unflatten([p.reshape(shape).astype(dtype) for p, (shape, dtype) in zip(parts, leaves)])


def tune(spec: dict, objective: Callable, starts: list[dict], *, steps: int = 20,
         progress: bool | None = None) -> TuneResult:
    """Minimise ``objective`` from each start with L-BFGS.

    Minimise ``objective`` (from :func:`closed_loop_objective`) from each knob set in
    ``starts`` with L-BFGS (two-loop recursion over the last MEMORY pairs, a
    backtracking Armijo line search), all starts vmapped in one compiled program (on a
    CPU, split across its cores: :func:`jaxmpc.jit`'s ``split_batch``), one
    evaluation of the objective and its gradient, called once per trial point. A step whose trials stay non-finite (or
    do not decrease) through BACKTRACKS halvings is given up: that start keeps its
    previous point, and a non-finite one is counted as rejected. ``best`` is the index
    of the start with the lowest final objective. The program is compiled by
    :func:`jaxmpc.jit`, at level 0 for an objective whose runs times ``steps`` are few
    (:func:`_tune_level`), and kept for the objective: tuning it again from as many
    starts compiles nothing.

    Parameters
    ----------
    spec : dict of str to Knob
        The knobs.
    objective : callable
        From :func:`closed_loop_objective`.
    starts : list of dict
        Knob values to start from.
    steps : int
        L-BFGS steps.
    progress : bool, optional
        Show a progress bar.

    Returns
    -------
    TuneResult
        The result per start.
    """
    if not starts:
        raise ValueError("starts must hold at least one dict of knob values")
    steps = int(steps)
    if steps < 1:
        raise ValueError(f"steps must be at least 1, got {steps}")
    thetas = [to_theta(spec, s) for s in starts]
    tree = jax.tree_util.tree_structure(thetas[0])
    leaves = tuple((np.shape(t), jnp.result_type(t)) for t in jax.tree_util.tree_leaves(thetas[0]))
    x = jnp.stack([ravel_pytree(t)[0] for t in thetas])
    count, size = x.shape
    zero, zeros = jnp.zeros(count, x.dtype), jnp.zeros((count, MEMORY, size), x.dtype)
    ints = jnp.zeros(count, jnp.int32)
    state = _LBFGS(x, zero, jnp.zeros_like(x), jnp.zeros_like(x), zero, zeros, zeros, ints, ints,
                   jnp.zeros(count, bool), ints, ints, ints)
    trial = _trial_program(objective, tree, leaves, _tune_level(objective, steps))

    def advance(state):  # until every start's step is done: one compiled evaluation a trial
        active = jnp.ones(count, bool)
        while np.any(active):
            state, active = trial(state, active)
        return state

    state = advance(state)
    history, evaluations = [np.asarray(state.value)], [np.asarray(state.evaluations)]
    bar = _study._progress_bar(steps, "tune", progress, unit="step")
    for _ in range(steps):
        state = advance(state)
        history.append(np.asarray(state.value))
        evaluations.append(np.asarray(state.evaluations))
        if bar is not None:
            bar.update(1)
            bar.set_postfix(objective=f"{float(np.min(history[-1])):.5g}")
    if bar is not None:
        bar.close()
    history, evaluations = np.stack(history), np.stack(evaluations)
    theta = jax.vmap(partial(_unravel, tree, leaves))(state.x)
    knobs = jax.vmap(lambda t: to_knobs(spec, t))(theta)
    return TuneResult(theta, knobs, history, np.asarray(state.rejected), evaluations[-1],
                      int(np.argmin(history[-1])), evaluations)
