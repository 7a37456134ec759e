"""The phases of a solve by method: the dual active-set method alone ("dual"), then the
interior point for the members it leaves and ADMM for those the interior point leaves
("ipm"), or ADMM alone ("admm")."""

from __future__ import annotations

from functools import partial

import jax.numpy as jnp

from .._batching import unless
from .._checks import Status
from .admm import admm
from .dual import dual_active_set
from .ipm import ipm
from .types import empty_working_set

METHODS = {"ipm": 50, "dual": None, "admm": 4000}  # method: default iteration cap ("dual": DUAL_STEPS × n)


def solve(setup, f, lower, upper, x0, y0, working=None, *, method, max_iter, check_every, eps_abs, eps_rel,
           eps_infeasible, adaptive_rho, polish):
    """(solution, working set): the method's solution and the dual phase's working set
    (:class:`QPWorkingSet`, empty where that phase did not solve the QP)."""
    tolerances = dict(eps_abs=eps_abs, eps_rel=eps_rel, eps_infeasible=eps_infeasible)
    admm_phase = partial(admm, check_every=check_every, adaptive_rho=adaptive_rho, polish=polish, **tolerances)
    if method == "admm":
        return admm_phase(setup, f, lower, upper, x0, y0, max_iter=max_iter), empty_working_set(f.shape[0], f.dtype)
    accuracy = dict(eps_abs=eps_abs, eps_rel=eps_rel)
    if method == "dual":
        sol, _, working = dual_active_set(setup, f, lower, upper, x0, y0, working, max_steps=max_iter,
                                           eps_infeasible=eps_infeasible, **accuracy)
        return sol, working
    warm, warm_solved, working = dual_active_set(setup, f, lower, upper, x0, y0, working, **accuracy)
    sol = unless(warm_solved, partial(ipm, max_iter=max_iter, **tolerances), warm, setup, f, lower, upper, x0)
    sol = sol._replace(iterations=jnp.where(warm_solved, warm.iterations, warm.iterations + sol.iterations))
    # Members the interior point did not finish (no solution, no certificate) continue
    # in ADMM from its point.
    done = sol.status != Status.MAX_ITERATIONS
    rescue = unless(done, partial(admm_phase, max_iter=METHODS["admm"]), sol, setup, f, lower, upper, sol.x, sol.y)
    return rescue._replace(iterations=jnp.where(done, sol.iterations, sol.iterations + rescue.iterations)), working

