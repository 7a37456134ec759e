"""Test set-up: float64 available (tests may set global config; the library never does),
per-dtype tolerances in one table, and generators of random design problems."""

import os

from jaxmpc._compile import fast_compile_flags

# The test problems are small, so the suite's time goes mostly to XLA compiling: LLVM at
# -O0 and the older kernel emitters (jaxmpc._compile) compile such programs fastest.
# Set before JAX starts its backend; the benchmarks keep the defaults.
os.environ.setdefault("XLA_FLAGS", fast_compile_flags())
os.environ.setdefault("JAXMPC_XLA_LEVEL", "0")  # jaxmpc's own programs too (studies compile at level 1)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# One table of tolerances per dtype (relative errors against an independent reference).
TOL = {
    np.float64: {"design": 1e-8, "grad": 1e-6, "loose": 1e-6},
    np.float32: {"design": 2e-3, "grad": 5e-2, "loose": 1e-2},
}


def pytest_configure(config):
    """A persistent compilation cache for the session (in pytest's cache folder): each
    module drops JAX's in-memory caches (below), and a program compiled in one module or
    in the other xdist worker (a design's Riccati solve, a QP set-up, a closed loop on
    the same shapes) then loads from disk instead of compiling again."""
    config.addinivalue_line("markers", "fast_path(name): a test of that fast path's own behaviour (its traces, "
                                       "compiles, parts), skipped where it is off (JAXMPC_FAST_PATHS_OFF)")
    if getattr(config, "cache", None) is not None:
        jax.config.update("jax_compilation_cache_dir", str(config.cache.mkdir("jax-compilation")))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_code():
    """Drop JAX's compiled executables after each test module. Each one keeps memory
    mappings, and one process compiling the whole suite otherwise approaches the
    kernel's limit (vm.max_map_count, 65,530 by default) and XLA crashes compiling."""
    yield
    jax.clear_caches()


_listening: list = []  # the event lists of the jax_events fixtures now running


def _listen(name, *_, **kwargs):
    if name.endswith(("jaxpr_trace_duration", "backend_compile_duration", "compilation_cache/cache_hits")):
        for events in _listening:
            events.append((name, kwargs.get("fun_name")))


# Registered once with JAX's public listeners (releases before 0.8 cannot unregister one).
jax.monitoring.register_event_duration_secs_listener(_listen)
jax.monitoring.register_event_listener(_listen)


@pytest.fixture
def jax_events():
    """The (event, function name) pairs of JAX's traces, backend compiles and
    persistent-cache hits while the test runs, e.g.
    ("/jax/core/compile/backend_compile_duration", None)."""
    events = []
    _listening.append(events)
    yield events
    _listening.remove(events)


def compiles(events) -> int:
    """How many programs ``events`` (of the ``jax_events`` fixture) show compiled, or
    loaded from the suite's persistent cache in place of a compile."""
    return sum(name.endswith(("backend_compile_duration", "cache_hits")) for name, _ in events)


@pytest.fixture(params=[np.float64, np.float32], ids=["float64", "float32"])
def dtype(request):
    return request.param


def rel_err(a, b):
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def central_fd(f, args, i, direction, h=1e-6):
    """Central finite difference of f(*args) along ``direction`` in argument i."""
    plus, minus = list(args), list(args)
    plus[i] = args[i] + h * direction
    minus[i] = args[i] - h * direction
    return float((f(*plus) - f(*minus)) / (2 * h))


def random_dare_problem(rng, n, m, *, unstable=False, rank_q=None, cross=False):
    """A well-posed DARE (stabilisable, detectable): (A, B, Q, R, S)."""
    A = rng.normal(size=(n, n))
    radius = np.max(np.abs(np.linalg.eigvals(A)))
    A *= (rng.uniform(1.05, 1.6) if unstable else rng.uniform(0.3, 0.95)) / radius
    B = rng.normal(size=(n, m))
    k = n if rank_q is None else rank_q
    F = rng.normal(size=(k, n))
    Q = F.T @ F + (0.0 if rank_q is not None else 0.1 * np.eye(n))
    Rf = rng.normal(size=(m, m))
    R = Rf @ Rf.T + m * np.eye(m)
    S = None
    if cross:
        # Keep Q - S R^-1 S^T positive semi-definite: S = F^T T with a small T.
        T = 0.3 * rng.normal(size=(k, m))
        S = F.T @ T
        Q = Q + S @ np.linalg.solve(R, S.T)
    return A, B, Q, R, S


# The heaviest test files first (by measured time), so that the two workers finish
# together: xdist hands out whole files in collection order (``--no-loadscope-reorder``
# in addopts; its default order, by number of tests, put heavy files of few tests last).
HEAVIEST_FIRST = ["test_qp.py", "test_tuning.py", "test_state_space_mpc.py", "test_internals.py", "test_riccati.py",
                  "test_box_qp.py", "test_mpc.py", "test_study.py", "test_closed_loop.py", "test_entry_points.py",
                  "test_design_review.py",
                  "test_kalman.py", "test_prediction.py", "test_model.py"]


def pytest_runtest_setup(item):
    from jaxmpc import _internals

    for mark in item.iter_markers("fast_path"):
        if not _internals.on(mark.args[0]):
            pytest.skip(f"the fast path {mark.args[0]!r} is off")


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(HEAVIEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
