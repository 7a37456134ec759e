"""jaxmpc: linear MPC and LQG in JAX — batched, jitted and differentiable.

Every function works on one problem (no batch axis) and is batched with ``jax.vmap``.
The library never changes global JAX configuration: for float64, turn on JAX's
64-bit mode yourself at start-up (the README shows how).
"""

from importlib.metadata import PackageNotFoundError, version

from ._checks import Status, status_name
from ._linalg import spectral_radius
from .controllers import (LQGInfo, LQGParams, LQGState, MPCGains, MPCInfo, MPCParams, MPCState,
                          lqg_design, lqg_init, lqg_step, mpc_design, mpc_init, mpc_step,
                          mpc_unconstrained_gains, mpc_unconstrained_step)
from .kalman import (KalmanFilterSolution, KalmanSolution, kalman_filter, kalman_predictor,
                     kalman_predictor_finite, lqg_closed_loop, solve_kalman_filter,
                     solve_kalman_predictor)
from .model import (AugmentedModel, LinearModel, Noise, augment, c2d, disturbance_bias,
                    input_bias, noise_from_disturbance, noise_from_innovations, output_bias)
from .prediction import (MPCWeights, Prediction, augmented_prediction, control_horizon_blocks,
                         innovation_bias_prediction, mpc_constraint_bounds, mpc_constraint_matrix,
                         mpc_hessian, mpc_linear_term, mpc_weights)
from .qp import QPSetup, QPSolution, qp_setup, qp_solve, solve_box_qp, solve_qp
from .riccati import (LQRSolution, RiccatiSolution, dare, dlyap, lqr, lqr_finite, solve_dare,
                      solve_lqr)
from .simulate import Metrics, Trajectory, closed_loop, closed_loop_metrics, covariance_sqrt, draw_noise
from .study import (Controller, StudyResults, Summary, lqg_controller, mpc_controller, run_study,
                    saturated, summarize)
from .tuning import Knob, TuneResult, closed_loop_objective, to_knobs, to_theta, tune
from .targets import TargetDesign, innovation_bias_target, steady_state_target, target_design

try:
    __version__ = version("jaxmpc")
except PackageNotFoundError:  # pragma: no cover - running from a source tree
    __version__ = "0.0.0+unknown"

__all__ = [
    "AugmentedModel", "Controller", "Metrics", "StudyResults", "Summary", "closed_loop_metrics",
    "lqg_controller", "mpc_controller", "run_study", "saturated", "summarize", "Knob", "TuneResult",
    "closed_loop_objective", "to_knobs", "to_theta", "tune", "KalmanFilterSolution", "LQGInfo", "LQGParams", "LQGState", "KalmanSolution", "LQRSolution", "LinearModel",
    "MPCGains", "MPCInfo", "MPCParams", "MPCState", "MPCWeights", "Noise", "Prediction", "QPSetup", "QPSolution", "RiccatiSolution", "Status",
    "TargetDesign", "Trajectory", "augment", "augmented_prediction", "c2d", "closed_loop",
    "control_horizon_blocks", "covariance_sqrt", "draw_noise", "dare", "disturbance_bias", "dlyap",
    "innovation_bias_prediction", "innovation_bias_target", "input_bias", "kalman_filter", "kalman_predictor", "kalman_predictor_finite",
    "lqg_closed_loop", "lqg_design", "lqg_init", "lqg_step", "lqr", "lqr_finite", "mpc_constraint_bounds", "mpc_design", "mpc_init", "mpc_step",
    "mpc_unconstrained_gains", "mpc_unconstrained_step", "mpc_constraint_matrix",
    "mpc_hessian", "mpc_linear_term", "mpc_weights", "noise_from_disturbance", "noise_from_innovations",
    "output_bias", "qp_setup", "qp_solve", "solve_box_qp", "solve_dare", "solve_kalman_filter", "solve_kalman_predictor", "solve_lqr",
    "solve_qp", "spectral_radius", "status_name", "steady_state_target",
    "target_design",
]
