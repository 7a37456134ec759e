"""Differentiable tuning: the knob maps, gradients of the closed-loop objective against
central finite differences (LQG, and MPC with active input and output constraints),
implicit against unrolled Riccati gradients, masking of failed runs, and ``tune``."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import plants, study, tuning
from jaxmpc.tuning import Knob

CASE = plants.quadruple_tank_case()
MODEL = CASE.model
C = np.asarray(MODEL.C)
SPEC = {"wu": Knob("positive"), "alpha": Knob("unit"), "q": Knob("positive")}
STEPS = 30
SETPOINTS = np.where(np.arange(STEPS)[:, None] >= 3, np.array([2.2, 1.8]), 0.0)


def lqg(k):
    noise = jm.Noise(k["q"] * jnp.eye(4), 1e-3 * jnp.eye(2))
    return jm.lqg_controller(jm.lqg_design(MODEL, noise, C.T @ C, k["wu"] * jnp.eye(2), k["alpha"]))


def mpc(k, soft=True, qp_method="auto"):
    noise = jm.Noise(k["q"] * jnp.eye(4), 1e-3 * jnp.eye(2))
    return jm.mpc_controller(jm.mpc_design(MODEL, noise, 8, 3, jnp.eye(2), k["wu"] * jnp.eye(2), jnp.eye(2),
                                           k["alpha"], CASE.u_bounds, CASE.du_bounds,
                                           (-2.3 * np.ones(2), 2.3 * np.ones(2)), soft_outputs=soft),
                             qp_method=qp_method)


def objective(design, family=None, **kw):
    args = dict(seeds=2, w_du=0.1 * np.eye(2), u_bounds=CASE.u_bounds, y_bounds=CASE.y_bounds,
                violation_weight=10.0)
    args.update(kw)
    family = plants.quadruple_tank_family(2, 0.05) if family is None else family
    return tuning.closed_loop_objective(SPEC, design, family, CASE.noise, SETPOINTS, **args)


def test_knob_maps_round_trip():
    rng = np.random.default_rng(0)
    M = rng.normal(size=(3, 3))
    spec = {"w": Knob("positive", (2,)), "a": Knob("unit", (2,)), "P": Knob("pd", (3, 3)), "b": Knob("real")}
    knobs = {"w": np.array([0.1, 30.0]), "a": np.array([0.2, 0.95]), "P": M @ M.T + np.eye(3), "b": np.array(-1.5)}
    back = tuning.to_knobs(spec, tuning.to_theta(spec, knobs))
    for name in spec:
        np.testing.assert_allclose(back[name], knobs[name], rtol=1e-12)
    # Python numbers give strongly typed θ (a weak type changes in the first step of
    # tune, whose compiled step would then compile twice).
    theta = tuning.to_theta(SPEC, {"wu": 0.5, "alpha": 0.5, "q": 1})
    assert all(not jax.typeof(t).weak_type and jnp.issubdtype(t.dtype, jnp.floating) for t in theta.values())
    with pytest.raises(ValueError, match=r"knobs\['a'\] must lie in \(0, 1\)"):
        tuning.to_theta(spec, dict(knobs, a=np.array([0.2, 1.0])))
    with pytest.raises(ValueError, match="must be a Knob"):
        tuning.to_theta({"w": ("positive", ())}, knobs)


@pytest.mark.parametrize("design", [lqg, partial(mpc, qp_method="dual")], ids=["lqg", "mpc-constrained"])
def test_objective_gradients_match_finite_differences(design):
    """Ten random tuning points and directions per controller, all in one vmapped call
    (the MPC's QPs by the dual method: w_Δu > 0 keeps their Hessians positive definite;
    the QP's implicit gradient does not depend on the method that found the solution)."""
    obj = objective(design)
    rng = np.random.default_rng(1)
    count = 10
    theta = {"wu": jnp.asarray(np.log(rng.uniform(0.03, 1.0, count))),
             "alpha": jnp.asarray(rng.uniform(-1.0, 2.5, count)),
             "q": jnp.asarray(np.log(rng.uniform(0.003, 0.1, count)))}
    direction = {k: jnp.asarray(rng.normal(size=count)) for k in theta}
    value_and_grad = jax.jit(jax.vmap(jax.value_and_grad(obj)))  # one compile serves the differences too
    values, grads = value_and_grad(theta)
    h = 1e-5
    plus = value_and_grad({k: theta[k] + h * direction[k] for k in theta})[0]
    minus = value_and_grad({k: theta[k] - h * direction[k] for k in theta})[0]
    fd = np.asarray((plus - minus) / (2 * h))
    ad = np.asarray(sum(grads[k] * direction[k] for k in theta))
    assert np.all(np.isfinite(values)) and np.all(np.isfinite(ad))
    np.testing.assert_array_less(np.abs(ad - fd), 1e-4 * np.maximum(np.abs(fd), 1e-2))


def test_mpc_tuning_problem_has_active_input_and_output_constraints():
    """... and its study, given no evaluation weights, costs the runs by eq. 151 with the
    MPC design's w_e = I and w_Δu = 0.1 I (checked against the trajectories)."""
    controller = mpc({"wu": 0.1, "alpha": 0.8, "q": 0.01}, soft=False)
    res = jm.run_study({"mpc": controller}, plants.quadruple_tank_family(2, 0.05), CASE.noise, SETPOINTS, seeds=2,
                       trajectories=True)
    u, z = res.u["mpc"], res.z["mpc"]
    assert np.max(np.abs(u)) >= 1.5 - 1e-6  # an input at its bound
    assert np.max(z) >= 2.3 - 1e-3  # an output at its (hard) bound
    e = z - SETPOINTS
    du = np.diff(u, axis=-2, prepend=0.0)
    cost = np.sum(e**2, axis=(-2, -1)) + 0.1 * np.sum(du**2, axis=(-2, -1))
    np.testing.assert_allclose(res.metrics["mpc"].cost, cost, rtol=1e-10)
    assert "w_e = diag(1, 1) (mpc's design), w_du = diag(0.1, 0.1) (mpc's design)" in jm.summarize(res).table()
    # Given weights win; tunings with different weights are no source, nor is an LQG.
    _, w_du, line = jm.study_inputs.evaluation_weights({"mpc": controller}, None, 0.5 * np.eye(2), 2, 2, np.float64)
    np.testing.assert_array_equal(w_du, 0.5 * np.eye(2))
    assert line.endswith("w_du = diag(0.5, 0.5) (given)")
    other = mpc({"wu": 0.2, "alpha": 0.8, "q": 0.01}, soft=False)
    tunings = jax.tree_util.tree_map(lambda *a: jnp.stack(a), controller.params, other.params)
    controllers = {"lqg": lqg({"wu": 0.1, "alpha": 0.8, "q": 0.01}), "tuned": jm.mpc_controller(tunings, tunings=2)}
    w_e, w_du, line = jm.study_inputs.evaluation_weights(controllers, None, None, 2, 2, np.float64)
    np.testing.assert_array_equal(w_du, np.zeros((2, 2)))
    assert "(default)" in line and "design" not in line


def test_implicit_riccati_gradient_equals_unrolled_recursion():
    """d/dwu of the LQ gain: the DARE's implicit gradient against reverse mode through
    300 steps of the finite-horizon recursion (eqs. 37-38), which converges to it."""
    Phi, Gamma = np.asarray(MODEL.Phi), np.asarray(MODEL.Gamma)
    W = np.random.default_rng(2).normal(size=(2, 4))
    implicit = jax.grad(lambda wu: jnp.sum(W * jm.solve_lqr(Phi, Gamma, C.T @ C, wu * jnp.eye(2)).G))(0.1)
    unrolled = jax.grad(lambda wu: jnp.sum(W * jm.lqr_finite(Phi, Gamma, C.T @ C, wu * jnp.eye(2),
                                                             C.T @ C, 300)[0][0]))(0.1)
    np.testing.assert_allclose(implicit, unrolled, rtol=1e-8)


def test_failed_runs_are_left_out_of_value_and_gradient():
    """Hard output bounds and a run started far outside them: its QPs are infeasible
    (fallback), so the objective is the mean over the runs without fallbacks (their
    costs from a study of the same runs), and the gradient is finite and that of the
    same mean (a central difference of the objective, which leaves the failed runs out
    throughout).
    The dual active-set method alone (w_Δu > 0 keeps every knob's Hessian positive
    definite)."""
    x_far = np.array([30.0, 30.0, 0.0, 0.0])
    family = plants.quadruple_tank_family(3, 0.05)
    hard = lambda k: mpc(k, soft=False, qp_method="dual")  # noqa: E731
    x0 = np.stack([np.zeros(4), np.zeros(4), x_far])
    three = objective(hard, family, combine="zip", seeds=[0, 1, 2], x0=x0)
    theta = tuning.to_theta(SPEC, {"wu": 0.2, "alpha": 0.7, "q": 0.01})
    value_and_grad = jax.jit(jax.value_and_grad(three))
    value, grad = value_and_grad(theta)
    assert np.isfinite(value) and all(np.isfinite(g) for g in grad.values())
    res = jm.run_study({"mpc": hard(tuning.to_knobs(SPEC, theta))}, family, CASE.noise, SETPOINTS, seeds=[0, 1, 2],
                       combine="zip", x0=x0, w_du=0.1 * np.eye(2), u_bounds=CASE.u_bounds, y_bounds=CASE.y_bounds)
    met = res.metrics["mpc"]
    valid = met.fallbacks == 0
    assert not valid[2] and valid[0]
    np.testing.assert_allclose(value, np.mean((met.cost + 10.0 * met.squared_excess)[valid]), rtol=1e-10)
    h = 1e-5
    for k in SPEC:
        plus, minus = (value_and_grad(dict(theta, **{k: theta[k] + s}))[0] for s in (h, -h))
        np.testing.assert_allclose(grad[k], (plus - minus) / (2 * h), rtol=1e-4, atol=1e-6)


def test_bounded_knobs_stay_in_their_ranges_under_tuning():
    """Knobs with (low, high): the maps round-trip, and tuning toward optima outside the
    ranges (s → 100 past 10, α → 0.2 below 0.5, b → 5 past 1) ends inside, at the bound
    nearest each optimum; bad bounds are refused."""
    spec = {"s": Knob("positive", low=1e-3, high=10.0), "a": Knob("unit", low=0.5, high=0.99),
            "b": Knob("real", low=-1.0, high=1.0)}
    start = {"s": 0.01, "a": 0.9, "b": 0.0}
    back = tuning.to_knobs(spec, tuning.to_theta(spec, start))
    for name in spec:
        np.testing.assert_allclose(back[name], start[name], rtol=1e-12, atol=1e-15)

    def objective(theta):
        k = tuning.to_knobs(spec, theta)
        return (jnp.log(k["s"]) - jnp.log(100.0)) ** 2 + (k["a"] - 0.2) ** 2 + (k["b"] - 5.0) ** 2

    result = tuning.tune(spec, objective, [start], steps=30, progress=False)
    ends = {name: float(np.asarray(v)[0]) for name, v in result.knobs.items()}
    assert 9.5 < ends["s"] < 10.0 and 0.5 < ends["a"] < 0.52 and 0.95 < ends["b"] < 1.0, ends
    for knob, match in ((Knob("positive", low=0.0, high=1.0), "bounds must be finite"),
                        (Knob("unit", low=0.5, high=1.0), "bounds must be finite"),
                        (Knob("pd", (2, 2), low=0.1, high=1.0), "takes no bounds"),
                        (Knob("real", low=1.0), "give both low and high")):
        with pytest.raises(ValueError, match=match):
            tuning.to_theta({"k": knob}, {"k": 0.5 if knob.kind != "pd" else np.eye(2)})
    with pytest.raises(ValueError, match="must lie inside its bounds"):
        tuning.to_theta(spec, dict(start, s=20.0))


def test_lbfgs_reaches_the_rosenbrock_minimum_and_rejects_non_finite_steps():
    """tune's L-BFGS on the 4-D Rosenbrock function (minimum at x = 1) from two starts in
    one call, and on a function that is NaN off its start point: every step is given up
    and counted, and the start is kept."""
    spec = {"x": Knob("real", (4,))}
    rosen = lambda t: jnp.sum(100 * (t["x"][1:] - t["x"][:-1] ** 2) ** 2 + (1 - t["x"][:-1]) ** 2)  # noqa: E731
    starts = [{"x": np.array([-1.2, 1.0, -1.2, 1.0])}, {"x": np.array([0.5, 0.5, 0.5, 0.5])}]
    result = tuning.tune(spec, rosen, starts, steps=80, progress=False)
    np.testing.assert_allclose(result.knobs["x"], np.ones((2, 4)), atol=1e-6)
    assert np.all(np.diff(result.history, axis=0) <= 1e-12) and np.all(result.rejected == 0)
    start = np.array([0.3, -0.2, 0.1, 0.4])
    nowhere = lambda t: jnp.sum(t["x"] ** 2) + jnp.where(jnp.any(t["x"] != start), jnp.nan, 0.0)  # noqa: E731
    stuck = tuning.tune(spec, nowhere, [{"x": start}], steps=3, progress=False)
    assert stuck.rejected[0] == 3 and np.all(stuck.history == np.sum(start ** 2))
    np.testing.assert_array_equal(stuck.knobs["x"][0], start)
    assert stuck.evaluations[0] == 1 + 3 * tuning.BACKTRACKS


def test_tune_compiles_once_per_objective_at_a_level_for_its_size():
    """tune keeps its compiled program per objective: a second call (as many starts,
    other values, other steps) traces the objective no more and reaches the minimum too.
    An objective from closed_loop_objective carries its run-steps, and tune compiles at
    level 0 where they times the steps are at most study.QUICK_RUN_STEPS, else at 1
    (also for an objective without them); an unhashable objective still tunes."""
    spec = {"x": Knob("real", (2,)), "s": Knob("positive")}
    traced = []

    def bowl(t):
        traced.append(1)
        return jnp.sum((t["x"] - 1.0) ** 2) + (t["s"] - 2.0) ** 2

    first = tuning.tune(spec, bowl, [{"x": np.zeros(2), "s": 1.0}], steps=30, progress=False)
    count = len(traced)
    again = tuning.tune(spec, bowl, [{"x": np.full(2, 3.0), "s": 0.5}], steps=40, progress=False)
    assert len(traced) == count > 0
    np.testing.assert_allclose(first.knobs["x"][0], [1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(again.theta["s"], [2.0], atol=1e-6)  # bowl reads theta (log s)

    class Unhashable:
        __hash__ = None

        def __call__(self, t):
            return bowl(t)

    np.testing.assert_allclose(tuning.tune(spec, Unhashable(), [{"x": np.zeros(2), "s": 1.0}], steps=30,
                                           progress=False).knobs["x"][0], [1.0, 1.0], atol=1e-6)
    obj = objective(lqg)
    assert obj.run_steps > 0
    quick = study.QUICK_RUN_STEPS // obj.run_steps
    assert tuning._tune_level(obj, quick) == 0 and tuning._tune_level(obj, quick + 1) == 1
    assert tuning._tune_level(bowl, 1) == 1


def test_tune_lowers_the_objective_from_a_poor_start():
    obj = objective(lqg)
    starts = [{"wu": 5.0, "alpha": 0.99, "q": 1e-4}, {"wu": 0.01, "alpha": 0.3, "q": 1.0}]
    result = tuning.tune(SPEC, obj, starts, steps=6, progress=False)
    assert result.history.shape == (7, 2)
    assert np.all(result.history[-1] < result.history[0])
    assert np.all(result.rejected == 0)
    assert result.knobs["alpha"].shape == (2,)
    np.testing.assert_allclose(jax.jit(obj)(jax.tree_util.tree_map(lambda a: a[result.best], result.theta)),
                               result.history[-1][result.best], rtol=1e-10)
