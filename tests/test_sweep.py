"""Paired comparisons of a study's controllers, sweeps of operating conditions, and the
study-level checks: the paired intervals against their nominal coverage on synthetic
samples with a known difference, the summary's paired rows against NumPy on the
study's own runs, a swept study against a loop of single studies, the sweep's table,
figure and command line, and bad study-level inputs."""

import json

import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import plants, study, sweep

STEPS = 20
NOISE = jm.Noise(1e-3 * np.eye(4), 1e-4 * np.eye(2))
CASE = plants.quadruple_tank_case()


def test_paired_intervals_cover_a_known_difference_at_their_nominal_rate():
    """400 replications of 60 paired runs whose difference has mean 0.3 (t interval) and
    of 100 runs whose difference has median 0.3 (bootstrap interval): each 95% interval
    covers the truth in 95% ± 3.5% of them; better/worse count the signs of a − b."""
    rng = np.random.default_rng(0)
    mean_hits = median_hits = 0
    for i in range(400):
        shared = rng.normal(size=60) * 5.0  # what paired runs share cancels
        a, b = shared + 0.3 + rng.normal(size=60), shared + rng.normal(size=60)
        p = jm.paired_difference(a, b, resamples=0)
        mean_hits += p.mean_low <= 0.3 <= p.mean_high
        d = 0.3 + rng.laplace(size=100)
        q = jm.paired_difference(d, np.zeros(100), resamples=400, seed=i)
        median_hits += q.median_low <= 0.3 <= q.median_high
    assert abs(mean_hits / 400 - 0.95) <= 0.035, mean_hits
    assert abs(median_hits / 400 - 0.95) <= 0.035, median_hits
    p = jm.paired_difference([1.0, 2.0, 3.0, 4.0], [2.0, 2.0, 1.0, 1.0])
    assert (p.better, p.worse, p.runs) == (0.25, 0.5, 4)
    with pytest.raises(ValueError, match="same runs"):
        jm.paired_difference([1.0, 2.0], [1.0])


def _controllers(du=0.15):
    C = np.asarray(CASE.model.C)
    du_bounds = (-du * np.ones(2), du * np.ones(2))
    lqg = jm.lqg_design(CASE.model, NOISE, C.T @ C, 0.1 * np.eye(2), 0.9)
    mpc = jm.mpc_design(CASE.model, NOISE, 8, 2, np.eye(2), 0.1 * np.eye(2), None, 0.9, CASE.u_bounds, du_bounds,
                        CASE.y_bounds)
    return {"LQG": study.saturated(study.lqg_controller(lqg), CASE.u_bounds, du_bounds),
            "MPC": study.mpc_controller(mpc)}, du_bounds


def test_a_swept_study_is_a_loop_of_single_studies_and_pairs_its_runs():
    """combine="sweep": the runs (plants and seeds zipped) under each of two sweeps'
    values, one compiled study, equal to a zip study per value; the summaries per value
    pair the runs as NumPy does on the per-run costs."""
    controllers, du_bounds = _controllers()
    family = plants.quadruple_tank_family(3, 0.05, 1)
    family = family._replace(Gamma_d=family.Gamma)
    distance = sweep.bound_distance_sweep([1.0, 0.2], CASE.y_bounds[1], STEPS, others=[1.0, 1.0])
    held = sweep.step_schedule(STEPS, 2, [0.0, 0.0], [1.5, 1.5])
    step = sweep.disturbance_step_sweep([0.0, 0.8], [1.0, -1.0], held)
    sweeps, setpoints, disturbances = sweep.stack_sweeps(distance, step)
    assert [s.first for s in sweeps] == [0, 2] and setpoints.shape == (4, STEPS, 2)
    assert np.all(disturbances[:2] == 0) and np.allclose(disturbances[3, -1], [0.8, -0.8])
    bounds = dict(u_bounds=CASE.u_bounds, du_bounds=du_bounds, y_bounds=CASE.y_bounds)
    res = study.run_study(controllers, family, NOISE, setpoints, disturbances=disturbances, seeds=[5, 6, 7],
                          combine="sweep", **bounds)
    assert res.axes["MPC"] == ("scenario", "run") and res.metrics["MPC"].cost.shape == (4, 3)
    for i in range(4):
        single = study.run_study(controllers, family, NOISE, setpoints[i], disturbances=disturbances[i],
                                 seeds=[5, 6, 7], combine="zip", **bounds)
        for name in controllers:
            for a, b in zip(res.metrics[name], single.metrics[name]):
                np.testing.assert_allclose(np.asarray(a)[i], b, rtol=1e-10, atol=1e-12)
    summaries = sweep.sweep_summaries(res, sweeps[1])
    for i, summary in enumerate(summaries):
        cost = summary.pair("MPC")
        want = res.metrics["MPC"].cost[2 + i] - res.metrics["LQG"].cost[2 + i]
        np.testing.assert_allclose(cost.mean, want.mean(), rtol=1e-12)
        assert cost.runs == 3 and summary.reference == "LQG"
    with pytest.raises(ValueError, match=r"scenario must lie in \[0, 4\)"):
        jm.summarize(res, scenario=4)
    text = sweep.sweep_table(summaries, sweeps[1])
    assert "disturbance step size" in text and len(text.splitlines()) == 5
    frame = res.to_dataframe(reference="LQG")
    assert set(frame["scenario"]) == {0, 1, 2, 3} and list(frame["seed"][:3]) == [5, 6, 7]
    mpc_rows = frame[frame["controller"] == "MPC"]
    np.testing.assert_allclose(mpc_rows["cost_difference"], (res.metrics["MPC"].cost - res.metrics["LQG"].cost).ravel())
    assert np.all(frame[frame["controller"] == "LQG"]["cost_difference"] == 0)
    dataset = res.to_xarray(reference="LQG")["MPC"]
    np.testing.assert_allclose(dataset.cost_difference.sel(scenario=3), res.metrics["MPC"].cost[3]
                               - res.metrics["LQG"].cost[3])


def test_summary_pairs_each_controller_with_the_reference(tmp_path):
    """The paired rows: the cost difference's mean and fractions from the runs' own
    costs, violation-rate rows only where the two differ, in the table, the records and
    the DataFrame; a sweep figure is written."""
    pytest.importorskip("matplotlib")
    controllers, du_bounds = _controllers(du=0.05)
    family = plants.quadruple_tank_family(6, 0.05, 2)
    setpoints = sweep.step_schedule(STEPS, 2, [0.0, 0.0], [2.3, 1.0])
    res = study.run_study(controllers, family, NOISE, setpoints, seeds=6, combine="zip", u_bounds=CASE.u_bounds,
                          du_bounds=du_bounds, y_bounds=CASE.y_bounds)
    summary = jm.summarize(res, reference="MPC")
    rows = {m: p for c, m, p in summary.paired}
    d = res.metrics["LQG"].cost - res.metrics["MPC"].cost
    np.testing.assert_allclose(rows["cost difference"].mean, d.mean(), rtol=1e-12)
    assert rows["cost difference"].better == np.mean(d < 0)
    for bound, field in (("u", "u_violation_steps"), ("du", "du_violation_steps"), ("y", "y_violation_steps")):
        differ = np.any((getattr(res.metrics["LQG"], field) > 0) != (getattr(res.metrics["MPC"], field) > 0))
        assert (f"{bound} violated (rate difference)" in rows) == bool(differ)
    assert "paired with MPC" in summary.table()
    assert summary.paired_records()[0]["reference"] == "MPC"
    pytest.importorskip("pandas")
    assert len(summary.to_dataframe()) == len(summary.rows) + len(summary.paired)
    with pytest.raises(ValueError, match="reference must be one of"):
        jm.summarize(res, reference="PID")
    one = sweep.bound_distance_sweep([0.5], CASE.y_bounds[1], STEPS)
    figure = jm.plots.sweep_figure([summary], one, tmp_path / "sweep.png")
    assert figure.stat().st_size > 0


def test_bad_study_level_inputs_name_the_argument(tmp_path):
    controllers, du_bounds = _controllers()
    lqg = controllers["LQG"]
    bad_setpoints = np.ones((STEPS, 2))
    bad_setpoints[3, 1] = np.nan
    with pytest.raises(ValueError, match="setpoints must be finite"):
        study.run_study(controllers, CASE.model, NOISE, bad_setpoints)
    with pytest.raises(ValueError, match="qp_method must be one of"):
        study.mpc_controller(controllers["MPC"].params, qp_method="bogus")
    with pytest.raises(ValueError, match="u_bounds: low must have 2 entries"):
        study.saturated(study.lqg_controller(lqg.params[0]), (-np.ones(3), np.ones(3)))
    with pytest.raises(ValueError, match="du_bounds: low must not exceed high"):
        study.saturated(study.lqg_controller(lqg.params[0]), CASE.u_bounds, (np.ones(2), -np.ones(2)))
    damaged = tmp_path / "results.npz"
    damaged.write_bytes(b"PK\x03\x04 not a zip file")
    with pytest.raises(ValueError, match="results.npz is not a readable StudyResults file"):
        jm.StudyResults.load(damaged)
    with pytest.raises(ValueError, match="combine='sweep' needs plant, x0 and seed axes of one length"):
        study.run_study(controllers, plants.quadruple_tank_family(3), NOISE, np.ones((2, STEPS, 2)), seeds=2,
                        combine="sweep")
    with pytest.raises(ValueError, match="values must be a non-empty vector of finite numbers"):
        sweep.condition_sweep("d", [np.nan], lambda v: np.ones((STEPS, 2)))
    from jaxmpc.__main__ import main

    config = tmp_path / "config.json"
    for options, match in (({"spread": 2.0}, "spread must be a number in"), ({"sweep": "yes"}, "sweep must be true"),
                           ({"sweep": True, "tune": True}, "separate jobs")):
        config.write_text(json.dumps(options))
        with pytest.raises(SystemExit, match=match):
            main(["demo", "--config", str(config)])
    config.write_text("{not json")
    with pytest.raises(SystemExit, match="cannot read the config file"):
        main(["demo", "--config", str(config)])


def test_command_line_sweep(tmp_path):
    """demo --sweep at a small size: its tables, sweep.csv and both figures."""
    pytest.importorskip("matplotlib")
    from jaxmpc.__main__ import main

    out = tmp_path / "out"
    main(["demo", "--sweep", "--sweep-runs", "3", "--steps", "20", "--horizon", "6", "--out", str(out), "--no-cache"])
    for name in ("sweep.csv", "sweep_1.png", "sweep_2.png"):
        assert (out / name).stat().st_size > 0
    lines = (out / "sweep.csv").read_text().splitlines()
    assert lines[0].startswith("sweep,value,controller,reference,measure,mean") and len(lines) > 10
