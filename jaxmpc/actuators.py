"""Controllers as a study runs them.

The :class:`Controller` record (its ``step``, ``init`` and ``params``, and how many tunings
the params stack), its makers for jaxmpc's designs (:func:`lqg_controller`,
:func:`mpc_controller`), and :func:`saturated`, the actuator that clips what any controller
commands to the u and Δu bounds, as a physical one would.
"""

from __future__ import annotations

import functools
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import _checks
from ._compile import stable
from .lqg import lqg_init, lqg_step
from .mpc import mpc_init, mpc_step
from .qp import definite_setup
from .qp.pipeline import METHODS
from .state_space_mpc import StateSpaceMPCParams, state_space_mpc_init, state_space_mpc_step

__all__ = ["Actuator", "Controller", "OBSERVERS", "QP_METHODS", "design_params", "design_status", "lqg_controller",
           "mpc_controller", "saturated"]


class Controller(NamedTuple):
    """A controller for a study.

    ``step(params, state, y, r) -> (u, state, info)``, ``init(params) -> state``, its
    ``params``, the number of tunings stacked on a leading axis of ``params`` (0 for a
    single design), ``preview`` (P > 0: ``r`` is the (P, r) array of the setpoints ahead,
    :func:`~jaxmpc.closed_loop`'s ``preview``) and ``measured`` (the step takes the
    disturbances, ``d=d(k)``: feedforward).

    Attributes
    ----------
    step : callable
        ``step(params, state, y, r) -> (u, state, info)``.
    init : callable
        ``init(params) -> state``.
    params : pytree
        The design(s).
    tunings : int
        Designs stacked on a leading axis (0: one design).
    preview : int
        Setpoints ahead the step takes (0: none).
    measured : bool
        Whether the step takes the disturbances.
    """

    step: Callable
    init: Callable
    params: object
    tunings: int = 0
    preview: int = 0
    measured: bool = False


def lqg_controller(params, tunings: int = 0) -> Controller:
    """Wrap an LQG design as a study's controller.

    The innovation-bias LQG of :func:`~jaxmpc.lqg_design` (params stacked over
    ``tunings`` designs if nonzero, e.g. from ``jax.vmap(lqg_design)``); a design with
    feedforward measures the study's disturbances.

    Parameters
    ----------
    params : LQGParams
        The design, or designs stacked on a leading axis.
    tunings : int
        The number of stacked designs (0: one).

    Returns
    -------
    Controller
        The study's controller.
    """
    return Controller(lqg_step, lqg_init, params, tunings, 0, params.Gamma_m is not None)


QP_METHODS = ("auto", *METHODS)


def mpc_controller(params, tunings: int = 0, qp_method: str = "auto", *, preview: bool = False) -> Controller:
    """Wrap a conventional or state-space MPC design as a study's controller.

    The conventional MPC of :func:`~jaxmpc.mpc_design` or the state-space MPC of
    :func:`~jaxmpc.state_space_mpc_design` (params stacked over ``tunings`` designs if
    nonzero). ``qp_method`` is :func:`~jaxmpc.qp_solve`'s ``method``, decided here:
    "auto" is "dual" (the dual active-set method alone, a far smaller program) when
    every design's QP Hessian is positive definite, else "ipm". A design traced inside a
    tuning objective cannot be checked, so there "auto" is "ipm"; pass "dual" where the
    Hessian is positive definite for every knob value (a Δu weight w_Δu ≻ 0 makes it so,
    H ⪰ 2 Λᵀ W_Δu Λ with Λ invertible, eq. 183): the objective then compiles without
    the interior point and ADMM, in far less time. ``preview=True`` gives the
    conventional MPC the setpoints ahead over its horizon instead of r(k) alone
    (:func:`~jaxmpc.mpc_step`).

    Parameters
    ----------
    params : MPCParams or StateSpaceMPCParams
        The design, or designs stacked on a leading axis.
    tunings : int
        The number of stacked designs (0: one).
    qp_method : str
        :func:`~jaxmpc.qp_solve`'s ``method``.
    preview : bool
        Give the step the setpoints ahead.

    Returns
    -------
    Controller
        The study's controller.
    """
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
    """``step`` with its QP method fixed.

    One function per pair, so that the study's compiled chunks are found again (the step is
    a static argument).
    """
    return functools.partial(step, qp_method=qp_method)


def design_params(params):
    """Return a controller's design: its params, or the design inside a wrapped controller's tuple."""
    while isinstance(params, tuple) and not hasattr(params, "status") and params:
        params = params[0]
    return params


def design_status(params):
    """Return the design status codes of a controller's params (:func:`design_params`), or None where there is none."""
    status = getattr(design_params(params), "status", None)
    return None if status is None else np.asarray(status)


OBSERVERS = ("applied", "commanded")


class Actuator(NamedTuple):
    """The limits of :func:`saturated`'s actuator.

    Input bounds and move bounds (the moves' (−inf, inf) where none are given).
    """

    low: jax.Array
    high: jax.Array
    du_low: jax.Array
    du_high: jax.Array


def _saturated_step(params, state, y, r, *, step, observer, **signals):
    """u(k) = clip(u_c(k), u(k−1) + Δu_low, u(k−1) + Δu_high), then clipped to the input bounds.

    With observer "applied" the controller's prediction x̂(k+1|k), formed with its command
    u_c, is moved to the applied u: + Γ (u − u_c) (eq. 45 is linear in u).
    """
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
    """Put ``controller`` behind an actuator that clips its inputs as a physical one would.

    It clips each move to ``du_bounds`` (if given) from the input applied before (zero before the
    run, as the MPC's u(−1)), then the input to ``u_bounds``.

    ``observer="applied"`` (the default) feeds the applied input to the controller's
    estimator, the usual anti-windup: its prediction x̂(k+1|k) = Φ x̂ + Γ u + L e
    (eq. 45) is formed with the input the plant received. It needs a controller whose
    params carry Γ and whose state carries x̂ (the LQG and MPC of jaxmpc).
    ``observer="commanded"`` keeps the estimate on the commanded input, so an
    unconstrained design winds up (what a study of saturation without anti-windup
    shows).

    Parameters
    ----------
    controller : Controller
        The controller to wrap.
    u_bounds : tuple of array_like
        (low, high) of the inputs.
    du_bounds : tuple of array_like, optional
        (low, high) of the moves.
    observer : {"applied", "commanded"}
        Which input the controller's estimator is fed.

    Returns
    -------
    Controller
        The wrapped controller.
    """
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
    """Return the wrapped controller's state, and the input applied before the run (zero)."""
    def init_with_input(params):
        inner, actuator = params
        return init(inner), jnp.zeros_like(actuator.low)

    return init_with_input
