"""The phases of a solve by method.

The dual active-set method alone ("dual"), then the interior point for the members it leaves
and ADMM for those the interior point leaves ("ipm"), or ADMM alone ("admm").
"""

from __future__ import annotations

from functools import partial

import jax.numpy as jnp

from .._batching import unless
from ..status import Status
from .admm import admm
from .dual import dual_active_set
from .ipm import ipm
from .scaling import build_setup
from .types import QPOptions, empty_working_set

METHODS = {"ipm": 50, "dual": None, "admm": 4000}  # method: default iteration cap ("dual": DUAL_STEPS × n)


def _equilibrated(phase, setup, f, lower, upper, *rest, raw):
    """``phase`` on ``setup``, or, with ``raw``, on the set-up formed from ``setup`` = (H, A) (:func:`build_setup`)."""
    if raw:
        setup = build_setup(*setup, lower, upper, factor=False)
    return phase(setup, f, lower, upper, *rest)


def solve(setup, f, lower, upper, x0, y0, working, options: QPOptions, raw=None):
    """(solution, working set).

    The solution of ``options.method`` and the dual phase's working set
    (:class:`QPWorkingSet`, empty where that phase did not solve the QP; ``working`` None
    starts it from the set guessed at (x0, y0)). With ``raw`` = (H, A), ``setup`` is the
    dual phase's alone, and the later phases form the full set-up
    (:func:`~jaxmpc.qp.scaling.build_setup`) for the members they run on.
    """
    o = options
    tolerances = dict(eps_abs=o.eps_abs, eps_rel=o.eps_rel, eps_infeasible=o.eps_infeasible)
    admm_phase = partial(admm, check_every=o.check_every, adaptive_rho=o.adaptive_rho, polish=o.polish,
                         **tolerances)
    if o.method == "admm":
        sol = admm_phase(setup, f, lower, upper, x0, y0, max_iter=o.max_iter, queued=True)
        return sol, empty_working_set(f.shape[0], f.dtype)
    accuracy = dict(eps_abs=o.eps_abs, eps_rel=o.eps_rel, guess=o.guess)
    if o.method == "dual":
        sol, _, working = dual_active_set(setup, f, lower, upper, x0, y0, working, max_steps=o.max_iter,
                                          eps_infeasible=o.eps_infeasible, **accuracy)
        return sol, working
    warm, warm_solved, working = dual_active_set(setup, f, lower, upper, x0, y0, working, **accuracy)
    later = setup if raw is None else raw  # the later phases' set-up, or what they form it from

    def on_later(phase):
        # With raw, each later phase forms the full set-up for its own members: ADMM,
        # after the interior point, forms it again for the few that it takes.
        return partial(_equilibrated, phase, raw=raw is not None)
    sol = unless(warm_solved, on_later(partial(ipm, max_iter=o.max_iter, **tolerances)), warm, later, f, lower, upper,
                 x0)
    sol = sol._replace(iterations=jnp.where(warm_solved, warm.iterations, warm.iterations + sol.iterations))
    # Members the interior point did not finish (no solution, no certificate) continue
    # in ADMM from its point.
    done = sol.status != Status.MAX_ITERATIONS
    rescue = unless(done, on_later(partial(admm_phase, max_iter=METHODS["admm"])), sol, later, f, lower, upper, sol.x,
                    sol.y)
    return rescue._replace(iterations=jnp.where(done, sol.iterations, sol.iterations + rescue.iterations)), working

