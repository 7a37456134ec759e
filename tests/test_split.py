"""jaxmpc.jit's split_batch: a batch run in parts across the CPU's cores equals the
whole batch, compiles once, and refuses arguments and outputs without a batch axis."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import _split, plants, study
from jaxmpc._internals import enable_x64
from conftest import TOL, compiles


def _member(x, A, scale):
    return {"Ax": scale * (A @ x["v"]) + x["c"], "norm": jnp.sum(x["v"] ** 2)}


pytestmark = pytest.mark.fast_path("split")


@pytest.fixture
def parts(monkeypatch):
    """Three cores (parts of a batch), each part's call counted."""
    calls = []
    run_parts = _split.run_parts
    monkeypatch.setattr(_split, "cores", lambda: 3)
    monkeypatch.setattr(_split, "run_parts", lambda call, parts: calls.append(len(parts)) or run_parts(call, parts))
    return calls


def _problem(dtype, size=7):
    rng = np.random.default_rng(0)
    x = {"v": rng.normal(size=(size, 4)).astype(dtype), "c": rng.normal(size=(size, 3)).astype(dtype)}
    return x, rng.normal(size=(3, 4)).astype(dtype)


def test_parts_equal_the_batch_and_compile_once(dtype, parts, jax_events):
    """Seven members in three parts (the last padded), one argument whole to every part
    and one static: equal to NumPy member by member, one compile for all the parts and
    none on a second call."""
    x, A = _problem(dtype)
    f = jm.jit(lambda x, A, scale: jax.vmap(_member, (0, None, None))(x, A, scale), level=0, split_batch=(0,),
               static_argnames=("scale",))
    out = f(x, A, scale=2.0)
    assert parts == [3] and compiles(jax_events) == 1
    assert isinstance(out["Ax"], jax.Array) and out["Ax"].dtype == dtype and out["Ax"].shape == (7, 3)
    tol = TOL[dtype]["design"]
    np.testing.assert_allclose(out["Ax"], 2.0 * x["v"] @ A.T + x["c"], rtol=tol, atol=tol)
    np.testing.assert_allclose(out["norm"], np.sum(x["v"] ** 2, axis=1), rtol=tol)
    jax_events.clear()
    again = f(x, A, scale=2.0)
    assert compiles(jax_events) == 0 and parts == [3, 3]
    np.testing.assert_array_equal(again["Ax"], out["Ax"])


def test_parts_take_the_callers_thread_local_settings(parts):
    """The parts run on worker threads; their arguments are placed under the calling
    thread's settings (here float64 off inside the suite's float64 mode), as the whole
    call would place them."""
    f = jm.jit(lambda v, s: jax.vmap(lambda x: x * s)(v), level=0, split_batch=(0,))
    with enable_x64(False):
        out = f(np.arange(6.0), 2.0)
    assert parts == [3] and out.dtype == np.float32
    np.testing.assert_array_equal(out, 2.0 * np.arange(6.0))


def test_typed_key_outputs_are_joined(parts):
    """Typed PRNG keys made inside the parts (NumPy cannot hold them) join as keys, the
    whole batch's keys."""
    next_key = jax.vmap(lambda raw: jax.random.split(jax.random.wrap_key_data(raw))[0])
    raw = jax.random.key_data(jax.random.split(jax.random.key(3), 7))
    out = jm.jit(next_key, level=0, split_batch=True)(raw)
    assert parts == [3] and jax.dtypes.issubdtype(out.dtype, jax.dtypes.prng_key)
    np.testing.assert_array_equal(jax.random.key_data(out), jax.random.key_data(next_key(raw)))


def test_a_split_call_goes_whole_where_it_cannot_split(parts, monkeypatch):
    """One member, typed PRNG keys, a weakly typed argument (whose dtype promotion a
    NumPy copy would change), a call inside another transformation, a jit option other
    than static arguments and one core: the batch goes whole, with its result."""
    f = jm.jit(jax.vmap(lambda v: 3.0 * v + 1.0), level=0, split_batch=True)
    v = np.arange(6.0).reshape(3, 2)
    np.testing.assert_allclose(f(v[:1]), 3.0 * v[:1] + 1.0)
    np.testing.assert_allclose(jax.jit(f)(v), 3.0 * v + 1.0)
    draw = jax.vmap(lambda k: jax.random.normal(k, (2,)))
    keys = jax.random.split(jax.random.key(1), 4)
    np.testing.assert_array_equal(jm.jit(draw, level=0, split_batch=True)(keys), draw(keys))
    weak = jnp.broadcast_to(jnp.asarray(2.0), (3,))
    assert weak.weak_type
    product = jm.jit(jax.vmap(lambda a, b: a * b), level=0, split_batch=True)(np.ones(3, np.float32), weak)
    assert product.dtype == np.float32
    kept = jm.jit(jax.vmap(lambda v: 3.0 * v + 1.0), level=0, split_batch=True, keep_unused=True)
    np.testing.assert_allclose(kept(v), 3.0 * v + 1.0)  # a jit option beyond static arguments
    monkeypatch.setattr(_split, "cores", lambda: 1)
    np.testing.assert_allclose(f(v), 3.0 * v + 1.0)
    assert parts == []


def test_split_batch_refuses_arguments_and_outputs_without_a_batch_axis():
    f = jm.jit(jax.vmap(lambda a, b: a + b), level=0, split_batch=True)
    with pytest.raises(ValueError, match="argument 1 has 2 members on axis 0 where the arguments before it have 3"):
        f(np.ones(3), np.ones(2))
    with pytest.raises(ValueError, match=r"argument 0\['s'\] has no batch axis"):
        jm.jit(lambda t: t["v"] * t["s"], level=0, split_batch=True)({"v": np.ones(3), "s": 2.0})
    if _split.cores() > 1:
        with pytest.raises(ValueError, match="an output of shape \\(\\) has no batch axis"):
            jm.jit(lambda a: a.sum(), level=0, split_batch=True)(np.ones(4))
    for bad in ((0, "x"), 1, (-1,)):
        with pytest.raises(ValueError, match="split_batch must be"):
            jm.jit(lambda a: a, split_batch=bad)
    with pytest.raises(ValueError, match="give one of them"):
        jm.jit(lambda a: a, level=0, one_problem=True, split_batch=True)
    with pytest.raises(ValueError, match="split_batch needs a level"):
        jm.jit(lambda a: a, level=None, split_batch=True)


def test_a_study_in_parts_equals_the_study_whole(monkeypatch):
    """run_study's chunk split across three cores (nine runs) gives the metrics and
    trajectories of the whole chunk."""
    case = plants.quadruple_tank_case()
    C = np.asarray(case.model.C)
    lqg = jm.lqg_design(case.model, case.noise, C.T @ C, 0.1 * np.eye(2), 0.9)
    controllers = {"lqg": jm.saturated(jm.lqg_controller(lqg), case.u_bounds, case.du_bounds)}

    def run(cores):
        monkeypatch.setattr(_split, "cores", lambda: cores)
        return study.run_study(controllers, plants.quadruple_tank_family(3, 0.05), case.noise, np.ones((6, 2)),
                               seeds=3, u_bounds=case.u_bounds, y_bounds=case.y_bounds, trajectories=True)

    whole, split = run(1), run(3)
    for a, b in zip(jax.tree_util.tree_leaves((whole.metrics, whole.z, whole.u)),
                    jax.tree_util.tree_leaves((split.metrics, split.z, split.u))):
        np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_cores_are_capped_by_a_cgroup_cpu_quota(tmp_path, monkeypatch):
    """A container's CPU quota (cgroup v2 cpu.max, or v1's quota over period, rounded up)
    caps the parts, which the affinity alone would not: no quota, no cap."""
    v2, v1, none = tmp_path / "v2", tmp_path / "v1", tmp_path / "none"
    for folder in (v2, v1 / "cpu", none):
        folder.mkdir(parents=True)
    (v2 / "cpu.max").write_text("150000 100000\n")
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("250000\n")
    (v1 / "cpu" / "cpu.cfs_period_us").write_text("100000\n")
    assert _split.cgroup_cpus(str(v2)) == 2 and _split.cgroup_cpus(str(v1)) == 3
    assert _split.cgroup_cpus(str(none)) is None
    (v2 / "cpu.max").write_text("max 100000\n")
    (v1 / "cpu" / "cpu.cfs_quota_us").write_text("-1\n")
    assert _split.cgroup_cpus.__wrapped__(str(v2)) is None and _split.cgroup_cpus.__wrapped__(str(v1)) is None
    monkeypatch.setattr(_split, "cgroup_cpus", lambda: 1)
    assert _split.cores() == 1
