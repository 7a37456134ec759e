"""A designed controller's review, as MATLAB's ``review`` gives one.

Is the nominal loop stable, is the estimator, how well conditioned is the QP, can the
targets be formed, do the hard bounds hold at rest, what the design status means, and where
the tuning leaves the ranges the notes suggest (§4.2.1: p close to the open-loop settling
time, q between 1 and 5, α and γ between 0.8 and 0.99), as notes to read rather than errors.

The nominal closed loop is the controller's own step on its model, linearised at rest
(x = 0, r = 0) by reverse-mode differentiation: for the LQG that is its (linear) law
(eqs. 44–45, 86, 95); for the MPCs the QP at rest has no active bound but the slack's,
so its implicit derivative is the unconstrained law (eq. 187 for the conventional MPC).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax.flatten_util import ravel_pytree

from ._compile import jit
from .lqg import LQGParams, lqg_init, lqg_step
from .mpc import MPCParams, mpc_init, mpc_step
from .model import LinearModel
from .state_space_mpc import StateSpaceMPCParams, state_space_mpc_init, state_space_mpc_step
from .status import Status

__all__ = ["DesignReview", "review", "settling_samples", "tuning_notes"]


class DesignReview(NamedTuple):
    """What :func:`review` finds.

    The design ``status`` and its message, the spectral radius of the nominal closed loop
    (plant, estimator and the law at rest; below 1 is stable) and of the estimator, Φ − L C;
    the condition number of the QP Hessian (None for the LQG); whether the steady-state
    targets are singular (None where the design forms none); whether the hard bounds hold at
    rest, u = Δu = 0 and zero outputs or states (None for the LQG); and ``notes``, the
    tuning guidance of §4.2.1 that the design departs from (:func:`tuning_notes`).

    Attributes
    ----------
    status : int
        The design status.
    message : str
        What the status means.
    closed_loop_radius : float
        Spectral radius of the nominal closed loop.
    estimator_radius : float
        ρ(Φ − L C).
    hessian_condition : float or None
        Condition number of the QP Hessian.
    targets_singular : bool or None
        Whether the steady-state targets are singular.
    bounds_hold_at_rest : bool or None
        Whether the hard bounds hold at rest.
    notes : tuple of str
        The tuning guidance of §4.2.1 that applies.
    """

    status: int
    message: str
    closed_loop_radius: float
    estimator_radius: float
    hessian_condition: float | None
    targets_singular: bool | None
    bounds_hold_at_rest: bool | None
    notes: tuple[str, ...] = ()

    def report(self) -> str:
        """Return the review in words, one line a finding."""
        lines = [f"design status: {Status(self.status).name} ({self.message})",
                 f"nominal closed loop: spectral radius {self.closed_loop_radius:.4g} "
                 f"({'stable' if self.closed_loop_radius < 1 else 'NOT stable'})",
                 f"estimator: spectral radius of Phi - L C {self.estimator_radius:.4g} "
                 f"({'stable' if self.estimator_radius < 1 else 'NOT stable'})"]
        if self.hessian_condition is not None:
            lines.append(f"QP Hessian: condition number {self.hessian_condition:.3g}")
        if self.targets_singular is not None:
            lines.append("steady-state targets: " + ("SINGULAR (an integrating plant, or a gain of lower rank)"
                                                     if self.targets_singular else "regular"))
        if self.bounds_hold_at_rest is not None:
            lines.append("hard bounds at rest: " + ("hold" if self.bounds_hold_at_rest else "VIOLATED at u = 0"))
        lines += [f"note: {note}" for note in self.notes]
        return "\n".join(lines)


SETTLED = 0.02  # the open-loop settling time: samples until the slowest mode is within 2%
SUGGESTED_FILTER = (0.8, 0.99)  # α (eq. 95) and γ (eq. 163), §4.2.1
SUGGESTED_MOVES = (1, 5)  # q, §4.2.1


def settling_samples(Phi) -> float:
    """Count the samples until the slowest mode of a stable Φ has decayed to 2%, ln 0.02 / ln ρ(Φ).

    inf where ρ(Φ) ≥ 1 (an integrating or unstable plant settles on its own never).
    """
    radius = _radius(Phi)
    return float(np.ceil(np.log(SETTLED) / np.log(radius))) if radius < 1.0 else float("inf")


def tuning_notes(kind: str, params, plant: LinearModel) -> tuple[str, ...]:
    """Return the notes' tuning guidance (§4.2.1) that a design departs from.

    The prediction horizon p far from the open-loop settling time of ``plant`` (outside half
    to twice it), a control horizon q above 5, innovation-filter constants α (eq. 95) and
    reference- filter constants γ (eq. 163, where used) outside 0.8–0.99.
    """
    notes = []
    alpha = np.atleast_1d(np.asarray(params.alpha, np.float64))
    if kind == "lqg" and params.Gamma_beta.shape[1] + params.C_eta.shape[1] == 0 or kind != "lqg" and np.any(alpha):
        low, high = SUGGESTED_FILTER
        if np.all(alpha == 1.0):
            notes.append("alpha = 1 switches the innovation bias off: the loop keeps an offset under plant mismatch")
        elif np.any((alpha < low) | (alpha > high)):
            notes.append(f"alpha {np.round(alpha, 3).tolist()} lies outside the 0.8-0.99 the notes suggest "
                         "(eq. 95): lower filters the innovation less, for faster but noisier offset removal")
    if kind == "lqg":
        return tuple(notes)
    m = params.Gamma.shape[1]
    n = params.Phi.shape[0]
    if kind == "mpc":
        p = params.prediction.S_x.shape[0] // params.tracked
        q = params.prediction.S_u.shape[1] // m
        gamma = np.asarray(params.gamma, np.float64)
        if np.any((gamma > 0) & ((gamma < SUGGESTED_FILTER[0]) | (gamma > SUGGESTED_FILTER[1]))):
            notes.append(f"gamma {np.round(gamma, 3).tolist()} lies outside the 0.8-0.99 the notes suggest for the "
                         "reference filter (eq. 163; 0 follows the setpoint itself)")
    else:
        p, q = params.prediction.S_x.shape[0] // n, params.W_u.shape[0] // m
    if q > SUGGESTED_MOVES[1]:
        notes.append(f"q = {q} free moves: the notes suggest 1-5 (§4.2.1); each adds {m} variables to every QP")
    settle = settling_samples(np.asarray(plant.Phi))
    if not np.isfinite(settle):
        notes.append(f"the model does not settle on its own (spectral radius of Phi >= 1), so the guide p ≈ open-loop "
                     f"settling time does not apply: check that p = {p} covers the closed loop's settling")
    elif not 0.5 * settle <= p <= 2.0 * settle:
        notes.append(f"p = {p} is far from the open-loop settling time, {settle:.0f} samples (§4.2.1 suggests p "
                     "close to it)")
    return tuple(notes)


def _setpoints(params) -> int:
    """How many setpoints the design tracks.

    Its controlled outputs (``Cz``, ``Cr`` or the state-space MPC's targets) or its measured
    ones.
    """
    for tracked in (getattr(params, "Cz", None), getattr(params, "Cr", None)):
        if tracked is not None:
            return tracked.shape[0]
    target = getattr(params, "target", None)
    return params.C.shape[0] if target is None else target.K_e.shape[0]


def _loop(step, init, params, plant: LinearModel):
    """Return the closed loop's map from one state to the next, at r = 0.

    The loop map (x, controller state) ↦ next, at r = 0 (and a measured disturbance
    d = 0 for a design with feedforward), as a function of the floating-point leaves of
    the state (the integer working-set rows and flags stay).
    """
    state = init(params)
    n, r = plant.Phi.shape[0], _setpoints(params)
    Gamma_m = getattr(params, "Gamma_m", None)
    signals = {} if Gamma_m is None else {"d": jnp.zeros(Gamma_m.shape[1], Gamma_m.dtype)}
    start = (jnp.zeros(n, plant.Phi.dtype), state)
    leaves, tree = jax.tree_util.tree_flatten(start)
    floating = [jnp.issubdtype(leaf.dtype, jnp.floating) for leaf in leaves]
    vector, unravel = ravel_pytree([leaf for leaf, f in zip(leaves, floating) if f])

    def rebuild(values):
        values = iter(unravel(values))
        return tree.unflatten([next(values) if f else leaf for leaf, f in zip(leaves, floating)])

    def advance(values):
        x, ctrl = rebuild(values)
        u, ctrl, _ = step(params, ctrl, plant.C @ x, jnp.zeros(r, x.dtype), **signals)
        next_leaves = jax.tree_util.tree_leaves((plant.Phi @ x + plant.Gamma @ u, ctrl))
        return ravel_pytree([leaf for leaf, f in zip(next_leaves, floating) if f])[0]

    return advance, vector


_STEPS = {"lqg": (lqg_step, lqg_init), "mpc": (mpc_step, mpc_init),
          "state_space_mpc": (state_space_mpc_step, state_space_mpc_init)}


def _loop_matrix(kind, params, plant):
    """Return the nominal loop's matrix at rest.

    The design is a constant of the compiled program, so an MPC's QP compiles its dual
    active-set method alone (as a closed loop that closes over its design does).
    """
    step, init = _STEPS[kind]
    advance, vector = _loop(step, init, params, plant)
    return jit(jax.jacrev(advance), level=0)(vector)


def _radius(M) -> float:
    M = np.asarray(M, np.float64)
    return float(np.max(np.abs(np.linalg.eigvals(M)), initial=0.0)) if M.size else 0.0


def _at_rest(pairs) -> bool:
    return all(bool(np.all(np.asarray(low) <= 0.0) and np.all(np.asarray(high) >= 0.0)) for low, high in pairs)


def review(params, plant: LinearModel | None = None) -> DesignReview:
    """Review a design: its closed-loop poles, margins and the notes' guidance.

    Review a design of :func:`~jaxmpc.lqg_design`, :func:`~jaxmpc.mpc_design` or
    :func:`~jaxmpc.state_space_mpc_design` (one design, not a stacked batch).

    The nominal closed loop runs the controller on ``plant`` (default: the design's own
    model; an LQG on a disturbance-augmented model uses its plant states, while for an
    MPC on an augmented model pass the plant, as its integrating disturbance states are
    not the plant's).

    Parameters
    ----------
    params : LQGParams, MPCParams or StateSpaceMPCParams
        One design.
    plant : LinearModel, optional
        The plant of the nominal closed loop (default: the design's model).

    Returns
    -------
    DesignReview
        What the review finds.

    Examples
    --------
    >>> import numpy as np, jaxmpc as jm
    >>> from jaxmpc.plants import quadruple_tank
    >>> m = quadruple_tank()
    >>> lqg = jm.lqg_design(m, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), np.eye(4), 0.1 * np.eye(2), 0.9)
    >>> print(jm.review(lqg).report().splitlines()[0])
    design status: SOLVED (solved to the tolerances)
    """
    if isinstance(params, LQGParams):
        kind = "lqg"
    elif isinstance(params, StateSpaceMPCParams):
        kind = "state_space_mpc"
    elif isinstance(params, MPCParams):
        kind = "mpc"
    else:
        raise ValueError(f"params must be an LQGParams, MPCParams or StateSpaceMPCParams, got {type(params).__name__}")
    if np.ndim(params.status) != 0:
        raise ValueError("review takes one design: params are stacked (index one tuning first)")
    if plant is None:
        n = params.Gamma_beta.shape[0] if kind == "lqg" else params.Phi.shape[0]
        plant = LinearModel(params.Phi[:n, :n], params.Gamma[:n], params.C[:, :n])
    status = int(params.status)
    loop = _radius(_loop_matrix(kind, params, plant))
    estimator = _radius(np.asarray(params.Phi) - np.asarray(params.L) @ np.asarray(params.C))
    hessian = targets = at_rest = None
    if kind != "lqg":
        setup = params.qp
        D, c = np.asarray(setup.D), float(setup.cost_scale)
        H = np.asarray(setup.H) / (c * np.outer(D, D))
        eigenvalues = np.linalg.eigvalsh(0.5 * (H + H.T))
        hessian = float(eigenvalues[-1] / eigenvalues[0]) if eigenvalues[0] > 0 else float("inf")
        m = params.Gamma.shape[1]
        rows = [(b[0][:m], b[1][:m]) for b in (params.u_bounds, params.du_bounds)]
        rows.append(params.y_bounds if kind == "mpc" else params.x_bounds)
        at_rest = _at_rest(rows)
    if kind == "lqg":
        targets = int(params.targets.status) == Status.SINGULAR
    elif kind == "state_space_mpc":
        targets = int(params.target.design.status) == Status.SINGULAR
    return DesignReview(status, Status(status).message, loop, estimator, hessian, targets, at_rest,
                        tuning_notes(kind, params, plant))
