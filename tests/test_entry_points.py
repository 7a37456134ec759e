"""Every one-problem entry point (``jit(..., one_problem=True)``, listed as made in
``jaxmpc._compile.one_problem_programs``): its NumPy evaluation (the ``eager`` fast path)
equals its compiled program on random problems, in both dtypes, and the evaluation
covers exactly the programs listed here, so one that starts to compile instead (an
operation without a NumPy rule, a JAX that writes one otherwise) is seen."""

import jax
import numpy as np
import pytest

import jaxmpc as jm
from jaxmpc import _compile, _internals
from jaxmpc.plants import quadruple_tank
from conftest import TOL, random_dare_problem

# The one-problem programs that NumPy does not evaluate, each for an operation
# without a rule; every other one-problem program has its first calls evaluated.
COMPILED_ALWAYS = {
    "jaxmpc.simulate.covariance_sqrt": {"eigh"},  # LAPACK's eigenvectors' signs are its own
}


# The library's programs, made as jaxmpc was imported (before any test made one of its own).
LIBRARY_PROGRAMS = [p for p in _compile.one_problem_programs if p.program_name.startswith("jaxmpc.")]


def _calls(dtype):
    """(name, call) pairs of public entry points on small random problems in ``dtype``,
    which together reach every one-problem program."""
    rng = np.random.default_rng(3)
    cast = lambda *arrays: [None if a is None else np.asarray(a, dtype) for a in arrays]  # noqa: E731
    A, B, Q, R, S = cast(*random_dare_problem(rng, 3, 2, cross=True))
    C = cast(rng.normal(size=(2, 3)))[0]
    R1, R2 = cast(np.eye(3) * 0.1, np.eye(2) * 0.01)
    G = cast(rng.normal(size=(2, 3)))[0]
    M = cast(rng.normal(size=(4, 4)))[0]
    H = cast(M @ M.T + 4 * np.eye(4))[0]
    f = cast(rng.normal(size=4))[0]
    Aq = cast(np.vstack([np.eye(4), rng.normal(size=(2, 4))]))[0]
    lower, upper = cast(-0.3 * np.ones(6), 0.3 * np.ones(6))
    model = quadruple_tank()
    model = jm.LinearModel(*cast(model.Phi, model.Gamma, model.C))
    noise = jm.Noise(*cast(0.01 * np.eye(4), 1e-3 * np.eye(2)))
    bounds = (-np.ones(2, dtype), np.ones(2, dtype))
    eye = np.eye(2, dtype=dtype)
    mpc = lambda: jm.mpc_design(model, noise, 6, 2, eye, 0.1 * eye, eye, 0.9, bounds,  # noqa: E731
                                (-0.3 * bounds[1], 0.3 * bounds[1]), (-2 * bounds[1], 2 * bounds[1]))
    return [
        ("c2d", lambda: jm.c2d(*cast(-np.eye(3) + 0.1 * M[:3, :3], B, C), 0.1)),
        ("dare", lambda: jm.dare(A, B, Q, R, S)),
        ("lqr_finite", lambda: jm.lqr_finite(A, B, Q, R, Q, 5)),
        ("dlyap", lambda: jm.dlyap(0.5 * A, Q)),
        ("kalman_filter", lambda: jm.kalman_filter(A, C, R1, R2)),
        ("kalman_predictor_finite", lambda: jm.kalman_predictor_finite(A, C, R1, R2, R1, 4)),
        ("lqg_closed_loop", lambda: jm.lqg_closed_loop(A, B, C, G, np.zeros((3, 2), dtype))),
        ("spectral_radius", lambda: jm.spectral_radius(A)),
        ("state_prediction", lambda: jm.state_prediction(A, B, np.zeros((3, 0), dtype), 4, 2)),
        ("qp_setup and qp_solve", lambda: jm.qp_solve(jm.qp_setup(H, Aq, lower, upper), f, lower, upper)),
        ("qp_solve warm-started", lambda: jm.qp_solve(jm.qp_setup(H, Aq, lower, upper), f, lower, upper,
                                                      np.full(f.shape, 0.1, dtype), np.zeros(lower.shape, dtype))),
        ("qp_solve_working", lambda: _solve_working(H, f, Aq, lower, upper)),
        ("solve_qp", lambda: jm.solve_qp(H, f, Aq, lower, upper)),
        ("solve_box_qp", lambda: jm.solve_box_qp(H, f, lower[:4], upper[:4])),
        ("solve_box_qp, H indefinite: the general solver", lambda: jm.solve_box_qp(
            np.diag(np.array([1, -1, 1, 1], dtype)), f, lower[:4], upper[:4])),
        ("constrained_target_design", lambda: jm.constrained_target_design(
            model.Phi, model.Gamma, model.C, np.zeros((4, 2), dtype), bounds, np.eye(2, dtype=dtype))),
        ("lqg_design", lambda: jm.lqg_design(model, noise, model.C.T @ model.C, 0.1 * np.eye(2, dtype=dtype), 0.9)),
        ("mpc_design and mpc_unconstrained_gains", lambda: jm.mpc_unconstrained_gains(mpc())),
        ("covariance_sqrt", lambda: jm.covariance_sqrt(R1)),
        ("solve_pole_placement", lambda: jm.solve_pole_placement(A, C, np.array([0.1, 0.2 + 0.1j, 0.2 - 0.1j]))),
    ]


def _solve_working(H, f, A, lower, upper):
    setup = jm.qp_setup(H, A, lower, upper)
    return jm.qp_solve_working(setup, f, lower, upper, jm.qp_working_set(setup))


def _leaves(tree):
    return [np.asarray(v) for v in jax.tree_util.tree_leaves(tree)]


@pytest.mark.fast_path("eager")
def test_every_one_problem_program_evaluated_by_numpy_equals_its_compiled_program(dtype, monkeypatch):
    """Each call evaluated by NumPy (the budget ample) and then compiled (the fast path
    off): the same leaves, integers exactly, floats to the dtype's tolerance. The calls
    reach every registered program; NumPy evaluated all but COMPILED_ALWAYS, whose
    programs have exactly the operations it lists without a rule."""
    from jaxmpc import _eager

    programs = {p.program_name: p for p in LIBRARY_PROGRAMS}
    assert len(programs) == len(LIBRARY_PROGRAMS)  # one name each
    monkeypatch.setattr(_compile, "EAGER_SECONDS", 1e9)
    current, reached, missing = [None], set(), {}
    for name, program in programs.items():  # fresh budgets; each evaluation attributed to its program
        monkeypatch.setattr(program, "_evaluating", {})
        monkeypatch.setattr(program, "_evaluated", _attributed(program._evaluated, current, name, reached))
    evaluate = _eager.evaluate

    def spy(closed, args, seconds=float("inf")):
        missing.setdefault(current[0], set()).update(_eager.unsupported(closed.jaxpr))
        return evaluate(closed, args, seconds)

    monkeypatch.setattr(_eager, "evaluate", spy)
    tol = TOL[dtype]["loose"]
    before = {name: p.evaluations for name, p in programs.items()}
    for name, call in _calls(dtype):
        monkeypatch.delenv(_internals.ENVIRONMENT, raising=False)
        eager = call()
        monkeypatch.setenv(_internals.ENVIRONMENT, "eager")
        compiled = call()
        got, want = _leaves(eager), _leaves(compiled)
        assert len(got) == len(want), name
        for a, b in zip(got, want):
            assert a.dtype == b.dtype and a.shape == b.shape, name
            if np.issubdtype(b.dtype, np.floating):
                scale = max(1.0, float(np.max(np.abs(np.where(np.isfinite(b), b, 0))))) if b.size else 1.0
                np.testing.assert_allclose(a, b, rtol=tol, atol=tol * scale, err_msg=name)
            else:
                np.testing.assert_array_equal(a, b, err_msg=name)
    evaluated = {name for name, p in programs.items() if p.evaluations > before[name]}
    assert reached == set(programs), sorted(set(programs) - reached)
    assert evaluated == set(programs) - set(COMPILED_ALWAYS), (sorted(set(programs) - set(COMPILED_ALWAYS) - evaluated),
                                                               sorted(evaluated & set(COMPILED_ALWAYS)))
    assert {name: ops for name, ops in missing.items() if ops} == COMPILED_ALWAYS


def _attributed(evaluated, current, name, reached):
    def run(*args):
        reached.add(name)
        outer, current[0] = current[0], name
        try:
            return evaluated(*args)
        finally:
            current[0] = outer
    return run
