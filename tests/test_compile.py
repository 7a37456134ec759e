"""jaxmpc.jit (per-program XLA options) and the persistent-cache opt-in."""

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
import scipy.signal
from conftest import TOL, random_dare_problem, rel_err

import jaxmpc as jm
from jaxmpc import plants, riccati, study


def _loop(x):
    """A small loop-heavy program: Newton's square root, as a while loop."""
    return jax.lax.fori_loop(0, 30, lambda _, y: 0.5 * (y + x / y), jnp.ones_like(x))


def test_jit_levels_agree_with_jax_jit_and_nest():
    """Every level computes what jax.jit computes (and what NumPy does); inside another
    jit, and under vmap and grad, the wrapped function is an ordinary jitted function."""
    x = np.linspace(1.0, 9.0, 5)
    reference = np.asarray(jax.jit(_loop)(x))
    np.testing.assert_allclose(reference, np.sqrt(x), rtol=1e-14)
    for level in (0, 1, None):
        fn = jm.jit(_loop, level=level)
        np.testing.assert_allclose(fn(x), reference, rtol=1e-14)
        np.testing.assert_allclose(jax.jit(lambda v: 2.0 * fn(v))(x), 2.0 * reference, rtol=1e-14)
        np.testing.assert_allclose(jax.vmap(fn)(x), reference, rtol=1e-14)
        np.testing.assert_allclose(jax.grad(lambda v: fn(v).sum())(x), 0.5 / np.sqrt(x), rtol=1e-10)
    assert fn.__name__ == "_loop"
    from jaxmpc._compile import fast_compile_options

    assert fast_compile_options("gpu") == {}  # XLA's defaults off CPU
    assert fast_compile_options("cpu", 1)["xla_backend_optimization_level"] == 1


@pytest.mark.fast_path("xla_options")
def test_level_1_programs_take_none_of_the_level_0_flags(monkeypatch):
    """fast_compile_flags puts level 0's settings in XLA_FLAGS (the suite); a level-1
    program is compiled with its own value of each, so none reaches it (level 0's
    one-module codegen made the demo's level-1 programs compile slower)."""
    from jaxmpc._compile import fast_compile_flags

    flags = dict(flag[2:].split("=") for flag in fast_compile_flags().split())
    seen = []
    jit = jax.jit

    def spy(fun, *args, **kwargs):
        if kwargs.get("compiler_options") and fun.__name__ != "_compile_options_probe":
            seen.append(kwargs["compiler_options"])
        return jit(fun, *args, **kwargs)

    monkeypatch.setattr(jax, "jit", spy)
    monkeypatch.setenv("JAXMPC_XLA_LEVEL", "1")  # the suite compiles every jaxmpc program at level 0
    np.testing.assert_allclose(jm.jit(lambda x: 3.0 * x + 1.0)(np.arange(3.0)), [1.0, 4.0, 7.0])
    assert len(seen) == 1 and set(flags) <= set(seen[0])
    assert seen[0]["xla_backend_optimization_level"] == 1 and seen[0]["xla_cpu_parallel_codegen_split_count"] == 32


def test_an_eager_design_is_traced_for_one_problem_and_leaves_vmap_its_batched_forms(dtype):
    """A top-level call of a ``one_problem`` entry point writes the products and solves
    of its program, nested entry points' included, as ``dot`` and LAPACK's QR
    (triangular solves); the nested entry point (the DARE) under ``vmap``, traced after
    that call on the same shapes, keeps the batched forms (no ``dot``, no triangular
    solve): the two traces share no cache entry. Both give scipy's X, and one_problem
    without a level is refused."""
    rng = np.random.default_rng(11)
    problems = [random_dare_problem(rng, 3, 2, unstable=k == 1)[:4] for k in range(3)]
    expected = [scipy.linalg.solve_discrete_are(*problem) for problem in problems]
    tol = 1e-8 if dtype == np.float64 else 1e-4
    solve = lambda A, B, Q, R: riccati.solve_checked_dare(A, B, Q, R, 0 * B, max_iter=50, tol=tol)  # noqa: E731
    design = jm.jit(solve, level=0, one_problem=True)
    for problem, X in zip(problems, expected):
        assert rel_err(design(*(M.astype(dtype) for M in problem)).X, X) <= TOL[dtype]["design"] * 10
    stacked = [np.stack([p[i] for p in problems]).astype(dtype) for i in range(4)]
    batched = jax.vmap(solve)(*stacked)
    for k, X in enumerate(expected):
        assert rel_err(batched.X[k], X) <= TOL[dtype]["design"] * 10

    one_text = str(design.trace(*(M.astype(dtype) for M in problems[0])).jaxpr)
    batched_text = str(jax.make_jaxpr(jax.vmap(solve))(*stacked))
    assert "triangular_solve" in one_text and "dot_general" in one_text
    assert "lu_pivots_to_permutation" not in one_text  # QR: no pivot loop to compile
    assert "triangular_solve" not in batched_text and "dot_general" not in batched_text
    with pytest.raises(ValueError, match="one_problem"):
        jm.jit(_loop, level=None, one_problem=True)


def test_spd_inverse_for_one_problem_is_a_cholesky_without_a_loop(dtype):
    """Traced for one problem, ``_linalg.spd_inverse`` (the QP set-up's H⁻¹ and KKT
    inverse) is LAPACK's Cholesky factor and a triangular solve, with no loop in the
    program (the design's); under ``vmap`` it keeps its Gauss–Jordan loop. Both equal
    NumPy's inverse of a positive-definite K; for one problem an indefinite K gives NaN."""
    from jaxmpc import _linalg

    rng = np.random.default_rng(4)
    M = rng.normal(size=(3, 6, 6))
    K = (M @ np.swapaxes(M, 1, 2) + 6 * np.eye(6)).astype(dtype)
    tol = 1e-12 if dtype == np.float64 else 1e-5
    one = jm.jit(_linalg.spd_inverse, level=0, one_problem=True)
    for k in K:
        np.testing.assert_allclose(one(k), np.linalg.inv(k.astype(np.float64)), rtol=tol, atol=tol)
    np.testing.assert_allclose(jax.vmap(_linalg.spd_inverse)(K), np.linalg.inv(K.astype(np.float64)), rtol=tol,
                               atol=tol)
    one_text, batched_text = str(one.trace(K[0]).jaxpr), str(jax.make_jaxpr(jax.vmap(_linalg.spd_inverse))(K))
    assert "cholesky" in one_text and "scan" not in one_text and "while" not in one_text
    assert "cholesky" not in batched_text and "scan" in batched_text
    indefinite = np.diag([2.0, -1.0, 3.0, 1.0, 1.0, 1.0]).astype(dtype)
    assert np.all(np.isnan(one(indefinite)))


def test_eager_calls_compile_only_their_own_programs(caplog):
    """Eager library calls validate, convert, transpose and slice their arguments and
    results on the host, so a first call on new shapes compiles jaxmpc's program and no
    per-argument operations (a conversion, a transpose, a zeros, a slice, each a
    program of its own): every program compiled is one of the entry points. Their
    results agree with scipy."""
    import logging
    import re

    rng = np.random.default_rng(3)
    A = -np.eye(5) + 0.3 * rng.normal(size=(5, 5))
    B, C = rng.normal(size=(5, 3)), rng.normal(size=(2, 5))
    with caplog.at_level(logging.WARNING, logger="jax"), jax.log_compiles():
        model = jm.c2d(A, B, C, 0.1, Bd=rng.normal(size=(5, 1)))
        X = jm.dare(model.Phi, model.Gamma, np.eye(5), np.eye(3))
        L, P = jm.kalman_predictor(model.Phi, model.C, np.eye(5), 0.1 * np.eye(2))
        filter_gains = jm.kalman_filter(model.Phi, model.C, np.eye(5), 0.1 * np.eye(2))
        G, _ = jm.lqr(model.Phi, model.Gamma, np.eye(5), np.eye(3))
        radius = jm.spectral_radius(jm.lqg_closed_loop(model.Phi, model.Gamma, model.C, G, L))
        S = jm.covariance_sqrt(np.diag([1.0, 0.0, 4.0]))
    compiled = {m.group(1) for r in caplog.records if (m := re.match(r"Compiling jit\((\w+)\)", r.getMessage()))}
    assert compiled <= {"_zoh", "_solve_dare", "_filter_from_predictor", "_lqg_closed_loop", "spectral_radius",
                        "covariance_sqrt"}, compiled

    expected = scipy.signal.cont2discrete((A, np.hstack([B, np.zeros((5, 1))]), C, 0), 0.1)[:2]
    np.testing.assert_allclose(model.Phi, expected[0], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(model.Gamma, expected[1][:, :3], rtol=1e-10, atol=1e-12)
    Phi, Gamma = np.asarray(model.Phi), np.asarray(model.Gamma)
    np.testing.assert_allclose(X, scipy.linalg.solve_discrete_are(Phi, Gamma, np.eye(5), np.eye(3)), rtol=1e-8)
    P_ref = scipy.linalg.solve_discrete_are(Phi.T, np.asarray(model.C).T, np.eye(5), 0.1 * np.eye(2))
    np.testing.assert_allclose(P, P_ref, rtol=1e-8)
    np.testing.assert_allclose(filter_gains[0], P_ref @ C.T @ np.linalg.inv(C @ P_ref @ C.T + 0.1 * np.eye(2)),
                               rtol=1e-8)
    closed = np.block([[Phi - Gamma @ np.asarray(G), Gamma @ np.asarray(G)],
                       [np.zeros((5, 5)), Phi - np.asarray(L) @ C]])
    np.testing.assert_allclose(radius, np.max(np.abs(np.linalg.eigvals(closed))), rtol=1e-5)
    np.testing.assert_allclose(np.asarray(S) @ np.asarray(S).T, np.diag([1.0, 0.0, 4.0]), atol=1e-12)


def _python(code, *args, **env):
    out = subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=240,
                         env={**{k: v for k, v in os.environ.items() if not k.startswith("JAX_")}, **env})
    assert out.returncode == 0, out.stderr[-2000:]
    return out.stdout.strip().splitlines()[-1]


def test_cache_is_off_by_default_and_the_opt_in_writes_programs(tmp_path):
    """Importing jaxmpc leaves JAX's persistent cache off; compilation_cache turns it on
    in the folder given for its block alone (JAX's setting is back to None after it), a
    program compiled inside is written there, and a second process finds it (and then
    compiles nothing)."""
    assert _python("import jax, jaxmpc; print(jax.config.jax_compilation_cache_dir)") == "None"
    code = ("import jax, numpy as np, jaxmpc as jm\n"
            "with jm.compilation_cache({!r}, 0.0) as folder:\n"
            "    jax.jit(lambda x: jax.numpy.sin(x) * 3)(np.ones(7)).block_until_ready()\n"
            "    inside = jax.config.jax_compilation_cache_dir\n"
            "print(inside == folder, jax.config.jax_compilation_cache_dir)").format(str(tmp_path))
    assert _python(code) == "True None"
    written = sorted(os.listdir(tmp_path))
    assert any(name.startswith("jit__lambda") for name in written), written
    _python(code)
    assert sorted(os.listdir(tmp_path)) == written


STORED = """
import contextlib, sys, jax, numpy as np, jaxmpc as jm
from jax import monitoring
from jaxmpc import plants, study
from jaxmpc._internals import enable_x64
traced = set()
monitoring.register_event_duration_secs_listener(
    lambda event, _, **kw: traced.add(kw.get("fun_name")) if event.endswith("jaxpr_trace_duration") else None)
folder, mode = sys.argv[1:]
scope = jm.compilation_cache(folder, 0.0) if mode == "stored" else contextlib.nullcontext()
with enable_x64(True), scope:
    case = plants.quadruple_tank_case()
    C = np.asarray(case.model.C)
    lqg = jm.lqg_design(case.model, C.T @ C, 0.1 * np.eye(2), case.noise, 0.9)
    clipped = jm.saturated(jm.lqg_controller(lqg), case.u_bounds, case.du_bounds)  # a stable factory's step
    res = study.run_study({"lqg": clipped}, plants.quadruple_tank_family(2, 0.05), case.noise, np.ones((5, 2)),
                          seeds=2, u_bounds=case.u_bounds, y_bounds=case.y_bounds)
    mine = jm.jit(lambda x: 2 * x)(np.ones(3))  # a user's function: compiled as usual
np.savez(folder + f"/{mode}.npz", *jax.tree_util.tree_leaves((lqg, res.metrics)))
print(sorted(name for name in traced if name not in ("<lambda>",) and not name.startswith("_threefry")))
"""


@pytest.mark.fast_path("stored")
def test_compilation_cache_keeps_traced_programs_that_a_later_process_loads(tmp_path, monkeypatch):
    """Inside compilation_cache, jaxmpc's own entry points (here an LQG design and a
    study of it behind saturation) store their traced programs: a second process traces
    none of them again, and both return the same, to the bit, and what the same script
    computes without the cache, to rounding (there the design's first call is evaluated
    by NumPy, not compiled). The key changes with a static argument, a module
    constant and the arguments' shapes; a user's function, or a closure not made by a
    stable factory, has none (it is compiled as usual)."""
    folder = str(tmp_path)

    def run(mode):
        traced = _python(STORED, folder, mode)
        saved = np.load(os.path.join(folder, f"{mode}.npz"))
        return traced, [saved[k] for k in saved.files]

    _, plain = run("plain")
    assert not os.path.exists(os.path.join(folder, "jaxmpc-programs"))
    first, stored_first = run("stored")
    assert "flat" in first  # exported: traced once, inside jax.export
    stored = set(os.listdir(os.path.join(folder, "jaxmpc-programs")))
    again, stored_again = run("stored")
    assert "flat" not in again, again
    assert set(os.listdir(os.path.join(folder, "jaxmpc-programs"))) == stored
    for a, b, c in zip(stored_first, stored_again, plain, strict=True):
        np.testing.assert_array_equal(a, b)
        np.testing.assert_allclose(a, c, rtol=1e-10, atol=1e-14)

    from jaxmpc import _batching, _programs, actuators, riccati

    leaves, tree = jax.tree_util.tree_flatten(((np.eye(3),) * 4, {}))
    key = lambda static, leaves=leaves: _programs._key(riccati._solve_dare, static, leaves, tree, {})  # noqa: E731
    base = key(({}, {"max_iter": 50, "tol": 1e-8}))
    assert base is not None and base == key(({}, {"max_iter": 50, "tol": 1e-8}))
    assert key(({}, {"max_iter": 40, "tol": 1e-8})) != base
    assert key(({}, {"max_iter": 50, "tol": 1e-8}), [np.eye(3, dtype=np.float32)] * 4) != base
    monkeypatch.setattr(_batching, "COMPACT_PARTS", _batching.COMPACT_PARTS + 1)
    assert key(({}, {"max_iter": 50, "tol": 1e-8})) != base
    assert _programs.describe(lambda x: x) is None
    assert _programs.describe(actuators._with_qp_method(jm.mpc_step, "dual"))
    scale = 2.0
    assert _programs.describe(lambda x: scale * x) is None


@pytest.mark.fast_path("stored")
def test_a_study_checks_its_controllers_once_inside_compilation_cache(tmp_path):
    """A study's check of each controller (``jax.eval_shape`` of its step) is kept beside
    the stored programs: inside ``compilation_cache`` a second check of the same
    controller on the same shapes reads the stored shape, where outside it, and for a
    function with no description, each check traces the step again. The stored shape is
    the traced one, and a study of a controller that does not fit still fails."""
    from jaxmpc import _linalg, _programs

    evaluations = []

    def evaluate(fun, *args):
        def run():
            evaluations.append(1)
            return jax.eval_shape(fun, *args)
        return run

    args = (np.ones((3, 3)), 2.0 * np.ones((3, 3)))
    check = lambda fun: _programs.stored_shape(fun, args, evaluate(fun, *args))  # noqa: E731
    traced = check(_linalg.mm)
    with jm.compilation_cache(tmp_path):
        first, again = check(_linalg.mm), check(_linalg.mm)
        check(lambda a, b: _linalg.mm(a, b))
        check(lambda a, b: _linalg.mm(a, b))
    assert len(evaluations) == 4  # outside; the first inside; the closure twice
    assert jax.tree_util.tree_structure(again) == jax.tree_util.tree_structure(traced)
    for a, b, c in zip(*(jax.tree_util.tree_leaves(t) for t in (traced, first, again))):
        assert a.shape == b.shape == c.shape and a.dtype == b.dtype == c.dtype

    case = plants.quadruple_tank_case()
    model = case.model
    three_outputs = jm.LinearModel(model.Phi, model.Gamma, np.vstack([model.C, model.C[:1]]))
    wrong = jm.lqg_design(three_outputs, jm.Noise(np.eye(4), np.eye(3)), np.eye(4), np.eye(2))
    right = jm.lqg_design(model, jm.Noise(np.eye(4), np.eye(2)), np.eye(4), np.eye(2))
    family, setpoints = plants.quadruple_tank_family(2, 0.0), np.zeros((5, 2))
    with jm.compilation_cache(tmp_path):
        for _ in range(2):  # a failed check stores nothing
            with pytest.raises(ValueError, match="does not fit the plants"):
                study.run_study({"LQG": study.lqg_controller(wrong)}, family, case.noise, setpoints,
                                seeds=np.arange(2))
        results = study.run_study({"LQG": study.lqg_controller(right)}, family, case.noise, setpoints,
                                  seeds=np.arange(2))
    assert np.all(np.isfinite(results.metrics["LQG"].cost)) and results.metrics["LQG"].cost.size == 4


def test_command_line_cache_is_on_unless_turned_off(tmp_path):
    """The command line keeps every program in JAXMPC_CACHE_DIR; JAXMPC_CACHE=0 (or
    --no-cache) turns that off."""
    code = ("import jax, numpy as np; from jaxmpc.__main__ import cache_scope\n"
            "with cache_scope() as folder:\n"
            "    jax.jit(lambda x: x + 1)(np.ones(3)).block_until_ready()\n"
            "print(folder)")
    on, off = tmp_path / "on", tmp_path / "off"
    assert _python(code, JAXMPC_CACHE_DIR=str(on)) == str(on) and os.listdir(on)
    assert _python(code, JAXMPC_CACHE_DIR=str(off), JAXMPC_CACHE="0") == "None" and not off.exists()
