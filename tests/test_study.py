"""Monte Carlo studies: the vmapped study against a Python loop of single runs, chunking,
sharding over two processes' forced host devices (subprocesses under jax.distributed),
compile caching, the command line, results on disk and in xarray, nonlinear plants, the
reference plants, and the errors for bad study inputs."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import plants, simulate, study
from conftest import compiles

STEPS = 30
NOISE = jm.Noise(1e-3 * np.eye(4), 1e-4 * np.eye(2))
U_B = (-1.0 * np.ones(2), 1.0 * np.ones(2))
Y_B = (-1.5 * np.ones(2), 1.5 * np.ones(2))


def _lqg(alpha, model=None):
    model = plants.quadruple_tank() if model is None else model
    C = np.asarray(model.C)
    return jm.lqg_design(model, jm.Noise(0.01 * np.eye(4), 1e-3 * np.eye(2)), C.T @ C, 0.1 * np.eye(2), alpha)


@pytest.fixture(scope="module")
def setting():
    tunings = jax.tree_util.tree_map(lambda *a: jnp.stack(a), _lqg(0.9), _lqg(0.6))
    controllers = {"plain": study.lqg_controller(_lqg(1.0)),
                   "tuned": study.saturated(study.lqg_controller(tunings, tunings=2), U_B)}
    family = plants.quadruple_tank_family(2, 0.1, seed=3)
    x0 = np.array([[0.0, 0.0, 0.0, 0.0], [0.2, -0.1, 0.05, 0.0]])
    k = np.arange(STEPS)[:, None]
    setpoints = np.where(k >= 5, np.array([1.2, -0.8]), 0.0)
    kwargs = dict(x0=x0, seeds=[4, 11], w_du=0.1 * np.eye(2), u_bounds=U_B, y_bounds=Y_B, settle=5)
    return controllers, family, setpoints, kwargs


@pytest.fixture(scope="module")
def product_results(setting):
    controllers, family, setpoints, kwargs = setting
    return study.run_study(controllers, family, NOISE, setpoints, trajectories=True, **kwargs)


def test_study_equals_a_python_loop_of_single_runs(setting, product_results):
    controllers, family, setpoints, kwargs = setting
    res = product_results
    assert res.axes["plain"] == ("plant", "x0", "scenario", "seed")
    assert res.axes["tuned"] == ("tuning", "plant", "x0", "scenario", "seed")
    assert res.metrics["tuned"].cost.shape == (2, 2, 2, 1, 2)
    w_e, w_du = jnp.eye(2), jnp.asarray(kwargs["w_du"])
    bounds = lambda b: tuple(jnp.asarray(v) for v in b)  # noqa: E731
    for t in range(2):
        for p in range(2):
            plant = jm.LinearModel(*(jnp.asarray(M[p]) for M in family[:3]))
            for x in range(2):
                for k, seed in enumerate(kwargs["seeds"]):
                    w, v = simulate.draw_noise(jax.random.PRNGKey(seed), STEPS, NOISE.R1, NOISE.R2)
                    for name, c in controllers.items():
                        if name == "plain" and t == 1:
                            continue
                        params = jax.tree_util.tree_map(lambda a: a[t], c.params) if c.tunings else c.params
                        traj = simulate.closed_loop(plant, c.step, params, c.init(params),
                                                    jnp.asarray(kwargs["x0"][x]), jnp.asarray(setpoints),
                                                    w=w, v=v)
                        ref = simulate.closed_loop_metrics(traj, plant.C, w_e, w_du, bounds(U_B),
                                                           bounds(Y_B), 5)
                        index = ((t,) if c.tunings else ()) + (p, x, 0, k)
                        got = jax.tree_util.tree_map(lambda a: a[index], res.metrics[name])
                        for a, b in zip(got, ref):
                            np.testing.assert_allclose(a, b, rtol=1e-10, atol=1e-12)
                        np.testing.assert_allclose(res.u[name][index], traj.u, rtol=1e-10, atol=1e-12)
    # The saturated tunings respect the input bounds; the plain design does not.
    assert np.all(res.metrics["tuned"].u_violation_steps == 0)
    assert np.any(res.metrics["plain"].u_violation_steps > 0)


def test_metrics_against_numpy(product_results):
    """Cost, IAE and offset of one run recomputed with NumPy from its trajectory."""
    res = product_results
    z, u = res.z["plain"][1, 1, 0, 1], res.u["plain"][1, 1, 0, 1]
    e = z - res.setpoints[0]
    du = np.diff(u, axis=0, prepend=np.zeros((1, 2)))
    met = jax.tree_util.tree_map(lambda a: a[1, 1, 0, 1], res.metrics["plain"])
    np.testing.assert_allclose(met.cost, np.sum(e**2) + 0.1 * np.sum(du**2), rtol=1e-12)
    np.testing.assert_allclose(met.iae, np.abs(e).sum(axis=0), rtol=1e-12)
    np.testing.assert_allclose(met.offset, e[-5:].mean(axis=0), rtol=1e-12)
    excess = np.maximum(np.maximum(U_B[0] - u, u - U_B[1]), 0).max(axis=1)
    assert met.u_violation_steps == np.sum(excess > 1e-9)
    np.testing.assert_allclose(met.u_violation, excess.max(), rtol=1e-12)


def test_chunked_and_zipped_studies_equal_the_full_product(setting, product_results):
    controllers, family, setpoints, kwargs = setting
    chunked = study.run_study(controllers, family, NOISE, setpoints, chunk_size=3, progress=False, **kwargs)
    for name in controllers:
        for a, b in zip(chunked.metrics[name], product_results.metrics[name]):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    zipped = study.run_study(controllers, family, NOISE, setpoints, combine="zip",
                             **dict(kwargs, x0=kwargs["x0"][1]))
    assert zipped.axes["plain"] == ("run",)
    ds = zipped.to_xarray()["plain"]  # the run's coordinates on the study axes
    assert list(ds.plant.values) == [0, 1] and list(ds.x0.values) == [0, 0] and list(ds.seed.values) == [4, 11]
    for i in range(2):  # run i: plant i, x0 1, seed i
        np.testing.assert_allclose(zipped.metrics["plain"].cost[i],
                                   product_results.metrics["plain"].cost[i, 1, 0, i], rtol=1e-12)
        assert ds.cost.sel(run=i) == zipped.metrics["plain"].cost[i]


@pytest.mark.parametrize("platform, count", [("cpu", 1), ("cpu", 4), ("gpu", 1), ("gpu", 3)])
def test_default_chunks_are_equal_within_both_caps(platform, count, monkeypatch):
    """chunk_runs against a brute-force search: the fewest chunks within the run-step cap
    (and on CPU the runs-a-core cap), then the smallest equal chunk, a multiple of the
    devices, that covers the runs."""
    from types import SimpleNamespace

    monkeypatch.setattr(study._split, "cores", lambda: 2)
    devices = [SimpleNamespace(platform=platform)] * count
    for total, steps in [(1, 100), (999, 100), (2_500, 100), (10_000, 100), (1_000_000, 100), (7, 10**6),
                         (123_457, 40)]:
        cap = max(1, study.CHUNK_RUN_STEPS // steps)
        if platform == "cpu":
            cap = min(cap, study.CHUNK_RUNS_PER_CORE * (count if count > 1 else 2))
        chunks = next(c for c in range(1, total + 1) if c * cap >= total)
        size = next(s for s in range(count, total + count + 1, count) if s * chunks >= total)
        assert study.chunk_runs(total, steps, devices) == size, (total, steps)


def test_chunks_sized_by_run_steps_and_sampled_trajectories(setting, product_results, monkeypatch, tmp_path):
    """Chunks of CHUNK_RUN_STEPS run-steps by default and trajectories=k give the full
    study's metrics and summary, and the trajectories of k runs spread evenly over all
    (the flat run order, tuning-major), which survive the npz round trip."""
    controllers, family, setpoints, kwargs = setting
    monkeypatch.setattr(study, "CHUNK_RUN_STEPS", 3 * STEPS)  # chunks of 3 runs
    sampled = study.run_study(controllers, family, NOISE, setpoints, trajectories=3, progress=False, **kwargs)
    for name in controllers:
        for a, b in zip(sampled.metrics[name], product_results.metrics[name]):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
        total = product_results.metrics[name].cost.size
        runs = sampled.trajectory_runs[name]
        np.testing.assert_array_equal(runs, np.round(np.linspace(0, total - 1, 3)))
        full = product_results.z[name].reshape((total,) + product_results.z[name].shape[-2:])
        np.testing.assert_allclose(sampled.z[name], full[runs], rtol=1e-12, atol=1e-14)
    for a, b in zip(jm.summarize(sampled).rows, jm.summarize(product_results).rows):
        assert a[:2] == b[:2]
        np.testing.assert_allclose(a[2:], b[2:], rtol=1e-9, atol=1e-12)
    sampled.save(tmp_path / "sampled.npz")
    loaded = jm.StudyResults.load(tmp_path / "sampled.npz")
    np.testing.assert_array_equal(loaded.trajectory_runs["tuned"], sampled.trajectory_runs["tuned"])
    assert loaded.to_xarray()["tuned"].z.dims == ("sampled_run", "time", "output")
    with pytest.raises(ValueError, match="trajectories must be a bool or a non-negative int"):
        study.run_study(controllers, family, NOISE, setpoints, trajectories=-1, **kwargs)


def test_results_round_trip_through_npz_and_label_their_axes(product_results, tmp_path):
    res = product_results
    res.save(tmp_path / "study.npz")
    back = study.StudyResults.load(tmp_path / "study.npz")
    for field in ("metrics", "z", "u", "design_status"):
        a, b = getattr(res, field), getattr(back, field)
        assert a.keys() == b.keys()
        for name in a:
            for x, y in zip(jax.tree_util.tree_leaves(a[name]), jax.tree_util.tree_leaves(b[name])):
                assert np.asarray(x).dtype == y.dtype
                np.testing.assert_array_equal(x, y)
    assert back.axes == res.axes and back.seconds == res.seconds and back.sizes == res.sizes
    for x, y in zip(jax.tree_util.tree_leaves((res.setpoints, res.u_bounds, res.y_bounds, res.seeds)),
                    jax.tree_util.tree_leaves((back.setpoints, back.u_bounds, back.y_bounds, back.seeds))):
        np.testing.assert_array_equal(x, y)
    assert back.du_bounds is None and study.summarize(back).rows == study.summarize(res).rows
    res.save(tmp_path / "metrics.npz", trajectories=False)
    assert study.StudyResults.load(tmp_path / "metrics.npz").z is None
    with pytest.raises(ValueError, match="not a saved StudyResults"):
        np.savez(tmp_path / "other.npz", meta=np.array(json.dumps({"format": "other"})))
        study.StudyResults.load(tmp_path / "other.npz")

    ds = res.to_xarray()["tuned"]
    assert ds.cost.dims == ("tuning", "plant", "x0", "scenario", "seed")
    assert list(ds.seed.values) == [4, 11] and ds.z.dims[-2:] == ("time", "output")
    assert ds.cost.sel(tuning=1, plant=0, x0=1, scenario=0, seed=11) == res.metrics["tuned"].cost[1, 0, 1, 0, 1]
    np.testing.assert_array_equal(ds.iae.sel(seed=4).values, res.metrics["tuned"].iae[..., 0, :])
    frame = res.to_dataframe()
    assert len(frame) == 8 + 16 and {"iae_y1", "iae_y2", "tuning", "seed"} <= set(frame.columns)
    row = frame[(frame.controller == "plain") & (frame.plant == 1) & (frame.x0 == 0) & (frame.seed == 11)]
    assert row.cost.item() == res.metrics["plain"].cost[1, 0, 0, 1]
    assert row.offset_y2.item() == res.metrics["plain"].offset[1, 0, 0, 1, 1]


def test_nonlinear_plant_study_equals_a_loop_of_closed_loop_runs():
    """Two nonlinear tanks with drawn parameters under random inflow disturbances: the
    study equals closed_loop with each plant's step and output, run by run; the family
    without spread is the nominal nonlinear tank."""
    family = plants.quadruple_tank_nonlinear_family(2, 0.05, seed=1, substeps=2)
    nominal = plants.quadruple_tank_nonlinear(substeps=2)
    flat = plants.quadruple_tank_nonlinear_family(1, 0.0, substeps=2)
    x, u = jnp.array([0.3, -0.2, 0.1, 0.4]), jnp.array([0.2, -0.1])
    one = jax.tree_util.tree_map(lambda a: a[0], flat.params)
    np.testing.assert_allclose(flat.step(one, x, u, None), nominal.step(x, u), rtol=1e-13)
    dist = jm.random_disturbance(2, std=0.5, pole=0.9)
    steps, seeds = 20, [2, 9]
    setpoints = np.where(np.arange(steps)[:, None] >= 3, np.array([0.5, -0.3]), 0.0)
    lqg = _lqg(0.8)
    res = study.run_study({"lqg": study.lqg_controller(lqg)}, family, NOISE, setpoints, seeds=seeds,
                          disturbances=dist, trajectories=True, u_bounds=U_B)
    assert res.metrics["lqg"].cost.shape == (2, 1, 1, 2)
    for p in range(2):
        theta = jax.tree_util.tree_map(lambda a: a[p], family.params)
        for k, seed in enumerate(seeds):
            w, v = simulate.draw_noise(jax.random.PRNGKey(seed), steps, NOISE.R1, NOISE.R2)
            traj = simulate.closed_loop(family.model, jm.lqg_step, lqg, jm.lqg_init(lqg), jnp.zeros(4),
                                        jnp.asarray(setpoints), w=w, v=v,
                                        disturbances=jm.disturbances.draw_for_seed(dist, seed, steps),
                                        plant_step=lambda x, u, d: family.step(theta, x, u, d),
                                        plant_output=lambda x: family.output(theta, x))
            np.testing.assert_allclose(res.u["lqg"][p, 0, 0, k], traj.u, rtol=1e-10, atol=1e-12)
            np.testing.assert_allclose(res.z["lqg"][p, 0, 0, k], traj.x @ np.asarray(family.model.C).T,
                                       rtol=1e-10, atol=1e-12)
    assert not np.allclose(res.u["lqg"][0, 0, 0, 0], res.u["lqg"][1, 0, 0, 0])  # the plants differ
    bad = plants.NonlinearPlants(family.step, lambda theta, x: x, family.params, family.model)
    with pytest.raises(ValueError, match=r"plants.output \(2,\)"):
        study.run_study({"lqg": study.lqg_controller(lqg)}, bad, NOISE, setpoints)


def test_plants_of_another_order_given_as_a_list():
    """A fifth-order plant (the tank with a first-order sensor lag on level 1) under a
    controller designed on the fourth-order model, against a NumPy loop."""
    nominal = plants.quadruple_tank()
    Phi = np.zeros((5, 5))
    Phi[:4, :4] = nominal.Phi
    Phi[4, 0], Phi[4, 4] = 0.3, 0.7  # sensor state s(k+1) = 0.7 s(k) + 0.3 h1(k)
    C = np.zeros((2, 5))
    C[0, 4], C[1, 1] = 0.5, 0.5
    lag = jm.LinearModel(Phi, np.vstack([nominal.Gamma, np.zeros((1, 2))]), C)
    params = _lqg(0.9)
    setpoints = np.ones((25, 2))
    noise = jm.Noise(np.zeros((5, 5)), np.zeros((2, 2)))
    res = study.run_study({"lqg": study.lqg_controller(params)}, [lag, lag], noise, setpoints, trajectories=True)
    assert res.metrics["lqg"].cost.shape == (2, 1, 1, 1)
    G, L, P, Gm, Cm = (np.asarray(M) for M in (params.G, params.L, params.Phi, params.Gamma, params.C))
    inv = np.linalg.inv(np.eye(P.shape[0]) - P)
    Ku = np.linalg.pinv(Cm @ inv @ Gm)
    x, x_hat, e_f, us = np.zeros(5), np.zeros(4), np.zeros(2), []
    for k in range(25):
        e = C @ x - Cm @ x_hat
        e_f = 0.9 * e_f + 0.1 * e
        u_s = Ku @ (setpoints[k] - e_f - Cm @ inv @ (L @ e_f))
        x_s = inv @ (Gm @ u_s + L @ e_f)
        u = u_s - G @ (x_hat - x_s)
        us.append(u)
        x_hat = P @ x_hat + Gm @ u + L @ e
        x = Phi @ x + lag.Gamma @ u
    np.testing.assert_allclose(res.u["lqg"][1, 0, 0, 0], np.array(us), rtol=1e-9, atol=1e-12)


def test_second_study_call_does_not_recompile(setting, jax_events):
    controllers, family, setpoints, kwargs = setting
    run = lambda: study.run_study(controllers, family, NOISE, setpoints, **kwargs)  # noqa: E731
    run()
    assert ("/jax/core/compile/jaxpr_trace_duration", "_run_chunk") in jax_events
    jax_events.clear()
    again = run()
    assert compiles(jax_events) == 0 and all(fun != "_run_chunk" for _, fun in jax_events)
    assert np.all(np.isfinite(again.metrics["plain"].cost))


def test_summary_table_and_records(product_results):
    summary = study.summarize(product_results)
    table = summary.table()
    assert "plain" in table and "tuned" in table and "IAE y2" in table
    records = summary.records()
    cost = next(r for r in records if r["controller"] == "tuned" and r["measure"] == "cost")
    values = np.asarray(product_results.metrics["tuned"].cost).ravel()
    assert cost["mean"] == pytest.approx(values.mean())
    assert cost["p95"] == pytest.approx(np.percentile(values, 95))


MULTIHOST = textwrap.dedent("""
    import sys
    import jax
    process, port = int(sys.argv[1]), sys.argv[2]
    jax.distributed.initialize(f"127.0.0.1:{port}", num_processes=2, process_id=process)
    jax.config.update("jax_enable_x64", True)
    import jax.numpy as jnp
    import numpy as np
    import jaxmpc as jm
    from jaxmpc import plants, study, tuning
    assert jax.process_count() == 2 and len(jax.devices()) == 4, jax.devices()
    model = plants.quadruple_tank()
    C = np.asarray(model.C)
    design = lambda k: study.lqg_controller(jm.lqg_design(model, C.T @ C, k["wu"] * jnp.eye(2),
                                                          jm.Noise(0.01 * jnp.eye(4), 1e-3 * jnp.eye(2)), 0.9))
    family, noise = plants.quadruple_tank_family(3, 0.1), jm.Noise(1e-3 * np.eye(4), 1e-4 * np.eye(2))
    args = ({"lqg": design({"wu": 0.1})}, family, noise, np.ones((20, 2)))
    # Both processes' devices, 8 runs a chunk (the last one padded), gathered to each process,
    # against this process alone on one device.
    spread = study.run_study(*args, seeds=5, chunk_size=8, progress=False, trajectories=True)
    local = study.run_study(*args, seeds=5, devices=jax.local_devices()[:1], trajectories=True)
    for a, b in zip(jax.tree_util.tree_leaves((spread.metrics, spread.u)),
                    jax.tree_util.tree_leaves((local.metrics, local.u))):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-14)
    # The tuning objective over the 4 devices (15 runs padded to 16): the mean cost, and
    # its gradient against a central difference.
    spec = {"wu": tuning.Knob("positive")}
    objective = jax.jit(jax.value_and_grad(tuning.closed_loop_objective(spec, design, family, noise,
                                                                        np.ones((20, 2)), seeds=5)))
    theta = tuning.to_theta(spec, {"wu": 0.1})
    value, grad = objective(theta)
    np.testing.assert_allclose(np.asarray(value), np.mean(local.metrics["lqg"].cost), rtol=1e-12)
    h = 1e-5
    plus, minus = (np.asarray(objective({"wu": theta["wu"] + s})[0]) for s in (h, -h))
    fd = (plus - minus) / (2 * h)
    np.testing.assert_allclose(np.asarray(grad["wu"]), fd, rtol=1e-5)
    print("MULTIHOST OK", process)
""")


def test_two_processes_with_two_devices_each_equal_one_process():
    """jax.distributed on this machine: two CPU processes (a coordinator on 127.0.0.1),
    each with two forced host devices, run the same study and tuning objective."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    flags = os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2"
    env = dict(os.environ, XLA_FLAGS=flags, JAX_PLATFORMS="cpu")
    workers = [subprocess.Popen([sys.executable, "-c", MULTIHOST, str(i), str(port)], env=env, text=True,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE) for i in range(2)]
    try:
        outputs = [w.communicate(timeout=300) for w in workers]
    finally:
        for w in workers:
            w.kill()
    for i, (out, err) in enumerate(outputs):
        assert f"MULTIHOST OK {i}" in out, err[-3000:]


def test_command_line_runs_end_to_end(tmp_path, monkeypatch):
    """The demo with --save and --tune; tune itself (tested in test_tuning) is replaced
    by one that returns its start, so that the command's own steps are what runs."""
    from jaxmpc import tuning
    from jaxmpc.__main__ import main

    def start_only(spec, objective, starts, *, steps, progress):
        knobs = {k: np.array([v]) for k, v in starts[0].items()}
        return tuning.TuneResult(None, knobs, np.linspace(2.0, 1.0, steps + 1)[:, None], np.zeros(1, int),
                                 np.ones(1, int), 0, None)

    monkeypatch.setattr(tuning, "tune", start_only)

    config = tmp_path / "config.json"
    config.write_text(json.dumps({"runs": 3, "steps": 12, "horizon": 4, "tune_steps": 1}))
    # --no-cache: the session's cache stays
    main(["demo", "--config", str(config), "--out", str(tmp_path / "out"), "--no-cache", "--save", "--tune"])
    for name in ("summary.csv", "bands.png", "cost.png", "constraints.png", "tuning.png"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    saved = study.StudyResults.load(tmp_path / "out" / "results.npz")
    assert list(saved.metrics) == ["LQG (clipped u, du)", "MPC", "LQG tuned", "MPC tuned"]
    assert all(met.cost.shape == (3,) for met in saved.metrics.values()) and saved.z is not None
    config.write_text(json.dumps({"runs": 3, "colour": "red"}))
    with pytest.raises(SystemExit, match="unknown option"):
        main(["demo", "--config", str(config)])
    with pytest.raises(SystemExit, match="runs must be a positive integer"):
        main(["demo", "--runs", "-2"])


def test_command_line_process_flushes_its_output_and_exits_with_python_codes(tmp_path):
    """``python -m jaxmpc`` ends its process without the interpreter's teardown
    (``__main__.cli``): its printed table, piped, and its figure are complete and it
    exits 0; a bad argument still exits 2 with argparse's message."""
    env = {k: v for k, v in os.environ.items() if k != "JAXMPC_CACHE_DIR"}
    command = [sys.executable, "-m", "jaxmpc", "design", "--runs", "3", "--out", str(tmp_path), "--no-cache"]
    done = subprocess.run(command, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    assert "designs solved" in done.stdout and done.stdout.rstrip().endswith(f"{tmp_path / 'design_demo.png'}")
    assert (tmp_path / "design_demo.png").stat().st_size > 0
    bad = subprocess.run(command[:5] + ["0"], capture_output=True, text=True, env=env, timeout=300)
    assert bad.returncode == 2 and "--runs must be at least 1" in bad.stderr


def test_reference_plants():
    """The embedded plants (the quadruple tank discretised on the host) against the
    library's c2d and scipy's zero-order hold, and the other reference plants' shapes."""
    import scipy.signal

    nominal = plants.quadruple_tank()
    same = plants.quadruple_tank_family(2, 0.0)
    np.testing.assert_allclose(same.Phi[1], nominal.Phi, rtol=1e-14)
    setting = plants._SETTINGS["minimum_phase"]
    A, B, C = plants._tank_continuous(np.asarray(setting["h0"]), setting["k"], setting["gamma"], plants._OUTLET_AREA)
    library = jm.c2d(A, B, C, 5.0)
    Phi, Gamma, *_ = scipy.signal.cont2discrete((A, B, C, np.zeros((2, 2))), 5.0, method="zoh")
    for M, expected in ((nominal.Phi, library.Phi), (nominal.Gamma, library.Gamma), (nominal.Phi, Phi),
                        (nominal.Gamma, Gamma), (nominal.C, C)):
        assert isinstance(M, np.ndarray) and M.dtype == np.float64
        np.testing.assert_allclose(M, expected, rtol=1e-12, atol=1e-14)
    rand = plants.random_plant(7, 5, 2, 3, radius=0.9)
    assert np.max(np.abs(np.linalg.eigvals(rand.Phi))) <= 0.9 + 1e-9
    assert np.linalg.matrix_rank(np.hstack([np.linalg.matrix_power(rand.Phi, i) @ rand.Gamma
                                            for i in range(5)])) == 5
    reactor = plants.cstr()
    assert reactor.C.shape == (1, 2) and reactor.Cr is not None
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(reactor.Phi)))) > 1.0  # Example 1's 350 K point: a saddle
    assert np.max(np.abs(np.linalg.eigvals(np.asarray(plants.cstr(steady_state="low").Phi)))) < 1.0


@pytest.mark.parametrize("change,match", [
    (dict(plants=plants.random_plant(0, 4, 2, 3)), "does not fit the plants"),
    (dict(seeds=[]), "seeds must be"),
    (dict(seeds=-3), "seeds must be a positive count"),
    (dict(combine="cartesian"), "combine must be one of"),
    (dict(combine="zip", x0=np.zeros((3, 4)), seeds=2), "combine='zip' needs axes of one length"),
    (dict(chunk_size=0), "chunk_size must be a positive int"),
    (dict(controllers={"x": object()}), "must be a Controller"),
    (dict(controllers={}), "non-empty dict"),
    (dict(setpoints=np.ones((10, 3))), "setpoints must have shape"),
    (dict(noise=jm.Noise(np.eye(3), np.eye(2))), "noise.R1 must be 4x4"),
])
def test_bad_study_inputs(change, match):
    args = dict(controllers={"lqg": study.lqg_controller(_lqg(0.9))}, plants=plants.quadruple_tank(),
                noise=NOISE, setpoints=np.ones((10, 2)))
    args.update(change)
    if "plants" in change:  # a 3-output plant needs matching noise to reach the controller check
        args["noise"] = jm.Noise(np.eye(4), np.eye(3))
        args["setpoints"] = np.ones((10, 3))
    with pytest.raises(ValueError, match=match):
        study.run_study(args.pop("controllers"), args.pop("plants"), args.pop("noise"),
                        args.pop("setpoints"), **args)


def _numpy_saturated_lqg(params, plant, setpoints, u_bounds, du_bounds, observer):
    """The innovation-bias LQG (eqs. 44–45, 95–103, 86) behind an actuator that clips
    each move, then each input; the estimate is propagated with the applied or the
    commanded input."""
    G, L, P, Gm, Cm = (np.asarray(M) for M in (params.G, params.L, params.Phi, params.Gamma, params.C))
    inv = np.linalg.inv(np.eye(P.shape[0]) - P)
    Ku = np.linalg.pinv(Cm @ inv @ Gm)
    alpha = np.asarray(params.alpha)
    x, x_hat, e_f, u_prev, us = np.zeros(4), np.zeros(4), np.zeros(2), np.zeros(2), []
    for r in setpoints:
        e = np.asarray(plant.C) @ x - Cm @ x_hat
        e_f = alpha * e_f + (1 - alpha) * e
        u_s = Ku @ (r - e_f - Cm @ inv @ (L @ e_f))
        x_s = inv @ (Gm @ u_s + L @ e_f)
        command = u_s - G @ (x_hat - x_s)
        u = np.clip(np.clip(command, u_prev + du_bounds[0], u_prev + du_bounds[1]), *u_bounds)
        x_hat = P @ x_hat + Gm @ (u if observer == "applied" else command) + L @ e
        x = np.asarray(plant.Phi) @ x + np.asarray(plant.Gamma) @ u
        us.append(u)
        u_prev = u
    return np.array(us)


@pytest.mark.parametrize("observer", ["applied", "commanded"])
def test_saturated_actuator_clips_moves_and_inputs_against_numpy(observer):
    plant, params = plants.quadruple_tank(), _lqg(0.9)
    du_bounds = (-0.2 * np.ones(2), 0.2 * np.ones(2))
    setpoints = np.where(np.arange(STEPS)[:, None] >= 3, np.array([1.5, -1.2]), 0.0)
    c = study.saturated(study.lqg_controller(params), U_B, du_bounds, observer=observer)
    traj = simulate.closed_loop(plant, c.step, c.params, c.init(c.params), jnp.zeros(4), jnp.asarray(setpoints))
    want = _numpy_saturated_lqg(params, plant, setpoints, U_B, du_bounds, observer)
    np.testing.assert_allclose(traj.u, want, rtol=1e-9, atol=1e-12)
    moves = np.diff(want, axis=0, prepend=np.zeros((1, 2)))
    assert np.max(np.abs(moves)) <= 0.2 + 1e-12 and np.any(np.isclose(np.abs(moves), 0.2))  # the rate bound binds
    metrics = simulate.closed_loop_metrics(traj, plant.C, jnp.eye(2), jnp.zeros((2, 2)), U_B, Y_B, 5,
                                           du_bounds=(-0.1 * np.ones(2), 0.1 * np.ones(2)))
    assert int(metrics.du_violation_steps) == int(np.sum(np.max(np.abs(moves), axis=1) > 0.1 + 1e-9))
    np.testing.assert_allclose(metrics.du_violation, np.max(np.abs(moves)) - 0.1, rtol=1e-9)


def test_saturated_rejects_what_it_cannot_wrap():
    with pytest.raises(ValueError, match="observer"):
        study.saturated(study.lqg_controller(_lqg(0.9)), U_B, observer="estimated")
    opaque = study.Controller(lambda p, s, y, r: (jnp.zeros(2), s, None), lambda p: jnp.zeros(1), jnp.zeros(1))
    with pytest.raises(ValueError, match="observer='commanded'"):
        study.saturated(opaque, U_B)
    with pytest.raises(ValueError, match="du_bounds: low must have 2 entries"):
        study.saturated(study.lqg_controller(_lqg(0.9)), U_B, (-np.ones(3), np.ones(3)))


def test_summary_counts_diverged_runs_apart():
    """No feedback on a stable and an unstable plant (Φ scaled by 1.2): the unstable run's
    error grows as 1.2^k, past DIVERGED_ERROR times the setpoints' scale; the summary
    counts it as diverged and takes the other measures over the stable run alone."""
    nominal = plants.quadruple_tank()
    unstable = nominal._replace(Phi=1.2 * np.asarray(nominal.Phi))
    idle = study.Controller(lambda params, state, y, r: (jnp.zeros(2), state, None), lambda params: jnp.zeros(()),
                            jnp.zeros(()))
    res = study.run_study({"idle": idle}, [nominal, unstable], jm.Noise(np.zeros((4, 4)), np.zeros((2, 2))),
                          np.zeros((60, 2)), x0=np.ones(4))
    peak = np.asarray(res.metrics["idle"].peak_error).ravel()
    assert peak[0] < 1.0 < study.DIVERGED_ERROR < peak[1]
    rows = {r[1]: r for r in study.summarize(res).rows}
    assert rows["diverged (fraction of runs)"][2] == 0.5
    assert rows["cost"][2] == pytest.approx(float(np.asarray(res.metrics["idle"].cost).ravel()[0]))
    assert "diverged" in study.summarize(res).table()


def test_violations_within_the_solvers_tolerance_are_not_counted():
    """closed_loop_metrics counts an input above its bound only beyond 10× the QP's
    default tolerance times the bound's size: 1.5 + 1e-8 is met to tolerance, 1.5 + 1e-4
    is a violation; squared_excess keeps both."""
    plant = plants.quadruple_tank()
    for over, counted in ((1e-8, 0), (1e-4, 20)):
        u = jnp.full(2, 1.5 + over)
        traj = simulate.closed_loop(plant, lambda p, s, y, r: (u, s, None), None, jnp.zeros(()), jnp.zeros(4),
                                    jnp.zeros((20, 2)))
        bounds = (-1.5 * np.ones(2), 1.5 * np.ones(2))
        metrics = simulate.closed_loop_metrics(traj, plant.C, jnp.eye(2), jnp.zeros((2, 2)), bounds,
                                               (-np.inf * np.ones(2), np.inf * np.ones(2)), 5)
        assert int(metrics.u_violation_steps) == counted
        np.testing.assert_allclose(metrics.squared_excess, 40 * over**2, rtol=1e-6)


def test_a_second_study_of_the_same_controller_traces_nothing():
    """The controller's check before a study (an abstract trace of one step) and the
    study's chunk find the first call's traces: a second call with new setpoints of the
    same shapes traces the step no more and gives other metrics, and a third with the
    first call's setpoints gives the first call's metrics."""
    traced = []

    def step(params, state, y, r):
        traced.append(1)
        return -0.1 * (y - r), state, None

    idle = study.Controller(step, lambda params: jnp.zeros(()), jnp.zeros(()))
    noise = jm.Noise(1e-4 * np.eye(4), 1e-4 * np.eye(2))

    def run(level):
        return study.run_study({"p": idle}, [plants.quadruple_tank()], noise, np.full((30, 2), level), seeds=2)

    first = run(0.5)
    count = len(traced)
    assert count >= 1
    second = run(-0.5)
    assert len(traced) == count
    again = run(0.5)
    np.testing.assert_array_equal(np.asarray(again.metrics["p"].cost), np.asarray(first.metrics["p"].cost))
    assert not np.array_equal(np.asarray(second.metrics["p"].cost), np.asarray(first.metrics["p"].cost))
