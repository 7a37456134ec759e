"""Random disturbances: the sample statistics of the draws (mean, variance, lag-1
correlation of the coloured noise; rate and size of the steps) against the requested
ones, reproducibility per seed, bad statistics, and a study with them against a Python
loop of single runs."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import disturbances, plants, simulate, study


def test_draws_have_the_requested_statistics(dtype):
    dist = disturbances.random_disturbance(2, mean=[0.3, 0.0], std=[0.5, 0.0], pole=[0.8, 0.0],
                                           step_rate=[0.0, 0.05], step_std=[0.0, 0.2], dtype=dtype)
    runs, steps = 4000, 200
    d = np.asarray(jax.jit(jax.vmap(lambda key: disturbances.draw(dist, key, steps)))(
        jax.random.split(jax.random.PRNGKey(0), runs)), np.float64)
    assert d.shape == (runs, steps, 2)
    coloured = d[:, :, 0] - 0.3
    assert abs(coloured.mean()) < 0.01
    np.testing.assert_allclose(coloured.var(axis=0).mean(), 0.25, rtol=0.03)  # stationary from k = 0
    lag1 = np.mean(coloured[:, 1:] * coloured[:, :-1]) / np.mean(coloured ** 2)
    np.testing.assert_allclose(lag1, 0.8, atol=0.01)
    jumps = np.diff(np.concatenate([np.zeros((runs, 1)), d[:, :, 1]], axis=1), axis=1)
    started = jumps != 0
    np.testing.assert_allclose(started.mean(), 0.05, atol=0.002)
    np.testing.assert_allclose(jumps[started].std(), 0.2, rtol=0.03)
    np.testing.assert_array_equal(disturbances.draw_for_seed(dist, 7, 20), disturbances.draw_for_seed(dist, 7, 20))
    assert not np.allclose(disturbances.draw_for_seed(dist, 7, 20), disturbances.draw_for_seed(dist, 8, 20))


@pytest.mark.parametrize("change,match", [(dict(pole=1.0), "pole must lie in"), (dict(std=-0.1), "std must lie in"),
                                          (dict(step_rate=[0.1, 0.2, 0.3]), "step_rate must be a scalar or have 2"),
                                          (dict(mean=np.nan), "mean must lie in")])
def test_bad_statistics_are_refused(change, match):
    with pytest.raises(ValueError, match=match):
        disturbances.random_disturbance(2, **change)


def test_study_with_random_disturbances_equals_a_loop_of_single_runs():
    model = plants.quadruple_tank()
    plant = model._replace(Gamma_d=model.Gamma)
    C = np.asarray(model.C)
    noise = jm.Noise(1e-3 * np.eye(4), 1e-4 * np.eye(2))
    lqg = jm.lqg_design(model, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), C.T @ C, 0.1 * np.eye(2), 0.8)
    dist = disturbances.random_disturbance(2, std=0.05, pole=0.95, step_rate=0.05, step_std=0.1)
    steps, seeds = 25, [3, 5]
    setpoints = np.where(np.arange(steps)[:, None] >= 5, np.array([0.5, -0.3]), 0.0)
    res = study.run_study({"lqg": study.lqg_controller(lqg)}, plant, noise, setpoints, seeds=seeds,
                          disturbances=dist, trajectories=True)
    for k, seed in enumerate(seeds):
        w, v = simulate.draw_noise(jax.random.PRNGKey(seed), steps, noise.R1, noise.R2)
        d = disturbances.draw_for_seed(dist, seed, steps)
        traj = simulate.closed_loop(plant, jm.lqg_step, lqg, jm.lqg_init(lqg), jnp.zeros(4), jnp.asarray(setpoints),
                                    w=w, v=v, disturbances=d)
        np.testing.assert_allclose(res.u["lqg"][0, 0, 0, k], traj.u, rtol=1e-10, atol=1e-12)
    assert not np.allclose(res.u["lqg"][0, 0, 0, 0], res.u["lqg"][0, 0, 0, 1])
    with pytest.raises(ValueError, match="3 channels"):
        study.run_study({"lqg": study.lqg_controller(lqg)}, plant, noise, setpoints,
                        disturbances=disturbances.random_disturbance(3, std=0.1))
