"""jaxmpc: linear MPC and LQG in JAX — batched, jitted and differentiable.

Every function works on one problem (no batch axis) and is batched with ``jax.vmap``.
The library never changes global JAX configuration: for float64, turn on JAX's
64-bit mode yourself at start-up (the README and docs/index.md show how).
"""

from importlib.metadata import PackageNotFoundError, version

from . import plants, plots  # noqa: F401  (module namespaces, as jm.qp, jm.study, ... are)

from .status import Status, status_name
from ._compile import compilation_cache, jit
from ._internals import FastPathWarning
from .controllers import (LQGInfo, LQGParams, LQGState, MPCGains, MPCInfo, MPCParams, MPCState,
                          lqg_design, lqg_init, lqg_step, mpc_design, mpc_init, mpc_step,
                          mpc_unconstrained_gains, mpc_unconstrained_step, solve_move_plan)
from . import move_plan, mpc_unconstrained  # noqa: F401  (after .controllers: mpc imports them last)
from .disturbances import RandomDisturbance, random_disturbance
from .kalman import (KalmanFilterSolution, KalmanSolution, kalman_filter, kalman_predictor,
                     kalman_predictor_finite, lqg_closed_loop, solve_kalman_filter,
                     solve_kalman_predictor, spectral_radius)
from .model import (AugmentedModel, LinearModel, Noise, augment, c2d, disturbance_bias, disturbance_status,
                    from_system, to_system, input_bias, noise_from_disturbance, noise_from_innovations, output_bias)
from .observers import ObserverSolution, Poles, solve_pole_placement
from .prediction import (MPCWeights, Prediction, augmented_prediction, control_horizon_blocks,
                         innovation_bias_prediction, mpc_constraint_bounds, mpc_constraint_matrix,
                         mpc_hessian, mpc_linear_term, mpc_weights, reference_trajectory, state_prediction)
from .qp import (QPSetup, QPSolution, QPWorkingSet, qp_setup, qp_solve, qp_solve_working, qp_working_set,
                 solve_box_qp, solve_qp)
from .design_review import DesignReview, review
from .riccati import (LQRSolution, RiccatiSolution, dare, dlyap, lqr, lqr_finite, solve_dare,
                      solve_lqr)
from .simulate import Metrics, Trajectory, closed_loop, closed_loop_metrics, covariance_sqrt, draw_noise
from .state_space_mpc import (StateSpaceMPCInfo, StateSpaceMPCParams, state_space_mpc_design,
                              state_space_mpc_init, state_space_mpc_step)
from .actuators import Controller, lqg_controller, mpc_controller, saturated
from .study import StudyResults, run_study
from .summary import PairedDifference, Summary, diverged_runs, paired_difference, summarize
from .sweep import (Sweep, bound_distance_sweep, condition_sweep, disturbance_step_sweep, stack_sweeps,
                    sweep_summaries)
from .targets import (ConstrainedTarget, TargetDesign, augmented_target, constrained_target,
                      constrained_target_design, innovation_bias_target, steady_state_target, target_design)
from .tuning import Knob, TuneResult, closed_loop_objective, to_knobs, to_theta, tune

try:
    __version__ = version("jaxmpc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

__all__ = [
    "AugmentedModel", "ConstrainedTarget", "Controller", "DesignReview", "FastPathWarning", "KalmanFilterSolution",
    "KalmanSolution",
    "Knob", "LinearModel", "LQGInfo", "LQGParams", "LQGState", "LQRSolution", "Metrics", "MPCGains",
    "MPCInfo", "MPCParams", "MPCState", "MPCWeights", "Noise", "ObserverSolution", "PairedDifference", "Poles",
    "Prediction", "QPSetup",
    "RandomDisturbance",
    "QPSolution", "QPWorkingSet", "RiccatiSolution", "StateSpaceMPCInfo", "StateSpaceMPCParams", "Status",
    "StudyResults", "Summary", "Sweep", "TargetDesign", "Trajectory", "TuneResult", "augment",
    "augmented_prediction", "augmented_target", "bound_distance_sweep", "c2d", "condition_sweep", "closed_loop",
    "closed_loop_metrics",
    "closed_loop_objective", "constrained_target", "constrained_target_design",
    "control_horizon_blocks", "covariance_sqrt", "dare", "disturbance_bias", "disturbance_status", "diverged_runs",
    "dlyap",
    "disturbance_step_sweep", "draw_noise", "from_system",
    "compilation_cache",
    "innovation_bias_prediction", "innovation_bias_target", "input_bias", "jit", "kalman_filter",
    "kalman_predictor", "kalman_predictor_finite", "lqg_closed_loop", "lqg_controller",
    "lqg_design", "lqg_init", "lqg_step", "lqr", "lqr_finite", "mpc_constraint_bounds",
    "mpc_constraint_matrix", "mpc_controller", "mpc_design", "mpc_hessian", "mpc_init",
    "mpc_linear_term", "mpc_step", "mpc_unconstrained_gains", "mpc_unconstrained_step",
    "mpc_weights", "noise_from_disturbance", "noise_from_innovations", "output_bias", "paired_difference", "qp_setup",
    "qp_solve", "qp_solve_working", "qp_working_set", "random_disturbance", "reference_trajectory", "review",
    "run_study", "saturated", "solve_box_qp", "solve_dare",
    "solve_kalman_filter", "solve_kalman_predictor", "solve_lqr", "solve_move_plan", "solve_pole_placement",
    "solve_qp",
    "spectral_radius", "stack_sweeps", "state_prediction", "state_space_mpc_design", "state_space_mpc_init",
    "state_space_mpc_step", "status_name", "steady_state_target", "summarize", "sweep_summaries", "target_design",
    "to_system",
    "to_knobs", "to_theta", "tune",
]
