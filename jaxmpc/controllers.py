"""Controllers as pure ``init``/``step`` functions over pytrees (notes §3.4–§3.5).

``step(params, state, y, r) -> (u, state, info)``, so a closed loop is one
``lax.scan`` and a study is ``vmap`` of that scan; ``params`` can be batched and
differentiated. The LQG lives in :mod:`jaxmpc.lqg`, conventional MPC in
:mod:`jaxmpc.mpc` and the estimator side they share in :mod:`jaxmpc.estimators`; this
module gathers their names.
"""

from .lqg import ESTIMATORS, LQGInfo, LQGParams, LQGState, lqg_design, lqg_init, lqg_step
from .mpc import (OUTPUT_BOUNDS, MPCGains, MPCInfo, MPCParams, MPCState, mpc_design, mpc_init, mpc_step,
                  mpc_unconstrained_gains, mpc_unconstrained_step, solve_move_plan)

__all__ = ["ESTIMATORS", "LQGInfo", "LQGParams", "LQGState", "MPCGains", "MPCInfo", "MPCParams", "MPCState",
           "OUTPUT_BOUNDS", "lqg_design", "lqg_init", "lqg_step", "mpc_design", "mpc_init", "mpc_step",
           "mpc_unconstrained_gains", "mpc_unconstrained_step", "solve_move_plan"]
