"""Bad input reaches the user as a ValueError naming the argument, raised before any
tracing: wrong shapes, NaN, asymmetric or indefinite weights, negative variances,
filter constants outside [0, 1], crossed or misshapen bounds and empty axes."""

import jax
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import plants, study

CASE = plants.quadruple_tank_case()
MODEL = CASE.model
NOISE = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
ASYMMETRIC = np.array([[1.0, 0.5], [0.0, 1.0]])


def mpc(**changes):
    args = dict(model=MODEL, noise=NOISE, p=10, q=3, w_e=np.eye(2), w_du=0.1 * np.eye(2), w_inf=np.eye(2),
                alpha=0.9, u_bounds=CASE.u_bounds, du_bounds=CASE.du_bounds, y_bounds=CASE.y_bounds)
    return jm.mpc_design(**{**args, **changes})


def state_space_mpc(**changes):
    args = dict(model=MODEL, noise=NOISE, p=10, q=3, w_x=np.eye(4), w_u=np.eye(2), w_inf=None, alpha=0.9,
                u_bounds=CASE.u_bounds, du_bounds=CASE.du_bounds)
    return jm.state_space_mpc_design(**{**args, **changes})


def lqg(**changes):
    args = dict(model=MODEL, noise=NOISE, w_x=np.eye(4), w_u=0.1 * np.eye(2), alpha=0.9)
    return jm.lqg_design(**{**args, **changes})


@pytest.fixture(scope="module")
def lqg_controller():
    return study.lqg_controller(lqg())


def run_study(controller, **changes):
    args = dict(plants=MODEL, noise=CASE.noise, setpoints=np.ones((10, 2)))
    return study.run_study({"lqg": controller}, **{**args, **changes})


DESIGN_CASES = {
    "u_bounds": lambda: mpc(u_bounds=(-np.ones(3), np.ones(3))),  # three entries for two inputs
    "y_bounds": lambda: mpc(y_bounds=(np.ones(2), -np.ones(2))),
    "du_bounds": lambda: mpc(du_bounds=(np.full(2, np.nan), np.ones(2))),
    "w_e": lambda: mpc(w_e=np.eye(3)),
    "w_du": lambda: mpc(w_du=-np.eye(2)),
    "w_inf": lambda: mpc(w_inf=ASYMMETRIC),
    "alpha": lambda: mpc(alpha=1.5),
    "gamma": lambda: mpc(gamma=np.full(3, 0.5)),
    "noise.R1": lambda: mpc(noise=jm.Noise(-0.01 * np.eye(4), 1e-3 * np.eye(2))),
    "noise.R2": lambda: lqg(noise=jm.Noise(0.01 * np.eye(4), np.eye(3))),
    "w_u of lqg_design": lambda: lqg(w_u=np.array([[1.0, 2.0], [0.0, 1.0]])),
    "w_x of lqg_design": lambda: lqg(w_x=np.full((4, 4), np.nan)),
    "p must": lambda: mpc(p=0),
    "w_x": lambda: state_space_mpc(w_x=np.eye(3)),
    "w_u": lambda: state_space_mpc(w_u=ASYMMETRIC),
    "x_bounds": lambda: state_space_mpc(x_bounds=(-np.ones(3), np.ones(3))),
    "R1": lambda: jm.kalman_predictor(MODEL.Phi, MODEL.C, -np.eye(4), np.eye(2)),
    "R2": lambda: jm.draw_noise(jax.random.PRNGKey(0), 10, np.eye(4), -np.eye(2)),
    "H": lambda: jm.solve_qp(ASYMMETRIC, np.zeros(2), np.eye(2)),
    "lower": lambda: jm.solve_qp(np.eye(2), np.zeros(2), np.eye(2), np.ones(2), -np.ones(2)),
    "dt": lambda: jm.c2d(np.eye(2), np.ones((2, 1)), np.ones((1, 2)), -1.0),
    "sigma2 of output_bias": lambda: jm.output_bias(MODEL, NOISE, -0.1),
    "sigma2 of input_bias": lambda: jm.input_bias(MODEL, NOISE, np.array([0.1, np.nan])),
    "sigma2 of disturbance_bias": lambda: jm.disturbance_bias(
        jm.LinearModel(MODEL.Phi, MODEL.Gamma, MODEL.C, Gamma_d=MODEL.Gamma), NOISE, np.array([0.1, -1.0])),
}


@pytest.mark.parametrize("argument", sorted(DESIGN_CASES))
def test_design_and_solver_arguments(argument):
    with pytest.raises(ValueError, match=argument.split()[0].replace(".", r"\.")):
        DESIGN_CASES[argument]()


SIMULATION_CASES = {
    "seeds": dict(seeds=[]),
    "noise.R1": dict(noise=jm.Noise(-np.eye(4), np.eye(2))),
    "setpoints": dict(setpoints=np.ones((10, 3))),
    "u_bounds": dict(u_bounds=(-np.ones(3), np.ones(3))),
    "du_bounds": dict(du_bounds=(np.ones(2), -np.ones(2))),
    "w_e": dict(w_e=ASYMMETRIC),
    "x0": dict(x0=np.zeros((0, 4))),
}


@pytest.mark.parametrize("argument", sorted(SIMULATION_CASES))
def test_study_arguments(lqg_controller, argument):
    with pytest.raises(ValueError, match=argument.replace(".", r"\.")):
        run_study(lqg_controller, **SIMULATION_CASES[argument])


@pytest.mark.parametrize("argument, changes", [("setpoints", dict(setpoints=np.ones((10, 3)))),
                                               ("x0", dict(x0=np.zeros(3))), ("w", dict(w=np.zeros((9, 4))))])
def test_closed_loop_arguments(lqg_controller, argument, changes):
    c = lqg_controller
    args = {"x0": np.zeros(4), "setpoints": np.ones((10, 2)), **changes}
    with pytest.raises(ValueError, match=argument):
        jm.closed_loop(MODEL, c.step, c.params, c.init(c.params), args.pop("x0"), args.pop("setpoints"), **args)


@pytest.mark.parametrize("design", ["mpc", "state_space_mpc"])
def test_horizons_are_checked_before_tracing(design):
    """q > p and bad blocks raise at the call, not from inside a traced design (no
    exception was being handled when they were raised: no fast-path fallback ran)."""
    case = plants.quadruple_tank_case()
    noise = jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2))
    bounds = (case.u_bounds, case.du_bounds)

    def build(p, q, blocks=None):
        if design == "mpc":
            return jm.mpc_design(case.model, noise, p, q, np.eye(2), 0.1 * np.eye(2), None, 0.9, *bounds,
                                 case.y_bounds, blocks=blocks)
        return jm.state_space_mpc_design(case.model, noise, p, q, np.eye(4), 0.1 * np.eye(2), None, 0.9, *bounds,
                                         blocks=blocks)

    for args, match in (((5, 8), "control horizon q = 8 may not exceed the prediction horizon p = 5"),
                        ((5, None, (2, 2)), "blocks must be positive integers summing to p = 5")):
        with pytest.raises(ValueError, match=match) as caught:
            build(*args)
        assert caught.value.__context__ is None


def test_old_weight_spellings_and_lqg_order_still_work_with_a_deprecation_warning(lqg_controller):
    """lqg_design(model, Wx, Wu, noise, alpha) and Wx=/Wu=/W_e=/W_du= keep working for a
    release: each warns and gives what the new spelling gives (to rounding: a design's
    first calls are evaluated by NumPy until their time budget is spent, later ones run
    compiled, and which call is which depends on the machine's load)."""
    new = lqg()
    w_x, w_u = np.eye(4), 0.1 * np.eye(2)
    old_calls = (lambda: jm.lqg_design(MODEL, w_x, w_u, NOISE, 0.9),
                 lambda: jm.lqg_design(MODEL, w_x, w_u, noise=NOISE, alpha=0.9),
                 lambda: jm.lqg_design(MODEL, Wx=w_x, Wu=w_u, noise=NOISE, alpha=0.9),
                 lambda: jm.lqg_design(MODEL, NOISE, Wx=w_x, Wu=w_u, alpha=0.9))
    for call in old_calls:
        with pytest.warns(DeprecationWarning, match=r"lqg_design\(model, noise, w_x, w_u, alpha\)"):
            old = call()
        for a, b in zip(jax.tree_util.tree_leaves(old), jax.tree_util.tree_leaves(new)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    with pytest.raises(TypeError, match="multiple values"):
        jm.lqg_design(MODEL, w_x, w_u, NOISE, w_x=w_x)

    w_e = np.diag([1.0, 2.0])
    with pytest.warns(DeprecationWarning, match=r"run_study\(W_e=...\) is deprecated; use w_e="):
        old = run_study(lqg_controller, W_e=w_e)
    np.testing.assert_array_equal(old.metrics["lqg"].cost, run_study(lqg_controller, w_e=w_e).metrics["lqg"].cost)
    with pytest.raises(TypeError, match="got both 'W_du' and its new name 'w_du'"):
        run_study(lqg_controller, W_du=w_e, w_du=w_e)
