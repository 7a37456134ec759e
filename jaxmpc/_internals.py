"""Every JAX internal that jaxmpc reads, each beside its probe, and the switches of the fast paths built on them.

jaxmpc computes everything through public ``jax.jit``, ``jax.vmap`` and
``jax.custom_batching.custom_vmap``. Five fast paths make its answers come sooner, and
each rests on something that JAX does not promise to keep:

``eager``
    A one-problem program's first calls evaluated by NumPy from its jaxpr
    (:mod:`jaxmpc._eager`): the jaxpr's equations and the parameters of their
    primitives (``jax.extend.core``; the names each rule reads are ``_eager.PARAMS``).
``stored``
    Traced programs kept on disk (:mod:`jaxmpc._programs`): ``jax.export``, and JAX's
    trace-affecting settings, which key the stored programs (:func:`trace_settings`).
``split``
    A batch split over the CPU's cores (:mod:`jaxmpc._split`): a jitted function's
    ``trace().lower().compile()`` called from threads.
``vmap_rules``
    The solvers' ``vmap`` rules called at once under ``vmap`` (:mod:`jaxmpc._batching`):
    JAX's batch trace (:func:`vmap_trace`, :func:`call_rule`).
``xla_options``
    Per-program XLA options (:mod:`jaxmpc._compile`): the compile options this XLA knows
    (:func:`drop_rejected_options` finds those it rejects once a compile has failed).

Also here, each with a public fallback: whether a call is outside every transformation
(:func:`top_level`), JAX's scoped 64-bit mode (:func:`enable_x64`), JAX's scoped
persistent-cache settings (:func:`scoped_cache_settings`), and the binding of LAPACK's
kernels before a deserialised program calls them (:func:`prepare_exported_calls`).

A fast path runs where its probe, run once per process at its first use, finds what it
needs. It is off where the environment variable ``JAXMPC_FAST_PATHS_OFF`` names it
(names separated by commas, or ``all``), where its probe fails, or from the first time
it raises: then one :class:`FastPathWarning` names it, and that call and every later one
take the plain ``jax.jit``/``jax.vmap`` route, with the same results, slower
(:func:`guarded`). Nothing a fast path reads from JAX can raise to the caller.
"""

from __future__ import annotations

import contextlib
import functools
import os
import warnings

import jax
import numpy as np

try:  # JAX's trace state and batch trace (vmap_rules, top_level)
    from jax._src import core as _core
    from jax._src.interpreters import batching as _batching
except ImportError:  # pragma: no cover - another JAX layout: the probes say so
    _core = _batching = None
try:  # JAX's settings: trace-affecting context (stored), scoped persistent-cache settings
    from jax._src import config as _config
except ImportError:  # pragma: no cover
    _config = None
try:  # jaxprs' types (eager), imported with jaxmpc so that a first answer does not pay for it
    from jax.extend import core as _jaxpr_core
except ImportError:  # pragma: no cover
    _jaxpr_core = None

FAST_PATHS = {
    "eager": "first calls of one-problem programs evaluated by NumPy",
    "stored": "traced programs kept in the compilation cache's folder",
    "split": "a batch split across the CPU's cores",
    "vmap_rules": "the solvers' vmap rules called at once under vmap",
    "xla_options": "per-program XLA compile options",
}
ENVIRONMENT = "JAXMPC_FAST_PATHS_OFF"


class ArgumentError(ValueError):
    """A ``ValueError`` about the caller's own arguments, raised inside a fast path.

    :func:`guarded` lets it through (the plain route would not say what is wrong).
    """


class FastPathWarning(RuntimeWarning):
    """A fast path was switched off for the rest of the process (the message says which and why).

    Results are the same, computed through plain ``jax.jit``.
    """


_off: dict = {}  # fast path -> why it is off (its probe failed, or it raised)
_probed: set = set()
_probes: dict = {}


def requested_off() -> set:
    """Return the fast paths that ``JAXMPC_FAST_PATHS_OFF`` names.

    The fast paths that ``JAXMPC_FAST_PATHS_OFF`` names (read at every call, so a
    test or a debugging session may set it at run time); a ``ValueError`` for a name
    that is none of them.
    """
    text = os.environ.get(ENVIRONMENT, "").strip()
    if not text:
        return set()
    names = {name.strip() for name in text.split(",") if name.strip()}
    if "all" in names:
        return set(FAST_PATHS)
    unknown = names - set(FAST_PATHS)
    if unknown:
        raise ValueError(f"{ENVIRONMENT} names {sorted(unknown)}; the fast paths are {sorted(FAST_PATHS)} (or all)")
    return names


def on(name: str) -> bool:
    """Whether fast path ``name`` runs.

    Not switched off by the environment, its probe (run at the first question) passed, and
    it has not raised.
    """
    if name in requested_off() or name in _off:
        return False
    if name not in _probed:
        _probed.add(name)
        try:
            problem = _probes[name]()
        except Exception as error:  # a probe reads what may not be there
            problem = f"its probe raised {type(error).__name__}: {error}"
        if problem:
            switch_off(name, problem)
            return False
    return True


def switch_off(name: str, reason: str) -> None:
    """Turn fast path ``name`` off for the rest of the process, with one warning."""
    if name in _off:
        return
    _off[name] = reason
    warnings.warn(f"jaxmpc's fast path {name!r} ({FAST_PATHS[name]}) is off for this process: {reason}. "
                  f"jaxmpc takes plain jax.jit instead, with the same results, slower (JAX {jax.__version__}; "
                  f"{ENVIRONMENT}={name} turns it off without this warning)", FastPathWarning, stacklevel=3)


def guarded(name: str, fast, plain):
    """Call ``fast()`` where fast path ``name`` is on and answers, else ``plain()``.

    ``fast()`` where fast path ``name`` is on and answers, else ``plain()`` (also where
    ``fast()`` gives ``NotImplemented``: the call does not qualify). Where ``fast()``
    raises, ``plain()`` answers; if it does, the fault was the fast path's, which is
    switched off; if it raises too, that is the call's own error, which propagates.
    """
    if not on(name):
        return plain()
    try:
        out = fast()
    except ArgumentError:
        raise
    except Exception as error:
        out = plain()
        switch_off(name, f"it raised {type(error).__name__}: {error}")
        return out
    return plain() if out is NotImplemented else out


def active() -> dict:
    """Each fast path and whether it runs in this process (probing those not yet asked)."""
    return {name: on(name) for name in FAST_PATHS}


def _probe(name):
    def register(probe):
        _probes[name] = probe
        return probe
    return register


# -- Trace state ------------------------------------------------------------------------

def top_level(args) -> bool:
    """Tell whether a call with ``args`` happens outside any JAX transformation.

    Whether a call with ``args`` happens outside any JAX transformation (only there may
    a jit carry compiler options or a fast path take over the call): JAX's own test
    where it has one, else whether no argument is a tracer.
    """
    clean = getattr(_core, "trace_state_clean", None)
    if clean is not None:
        try:
            return bool(clean())
        except Exception:  # pragma: no cover - another signature
            pass
    return not any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(args))


def enable_x64(enabled: bool = True):
    """Return JAX's scoped 64-bit mode (``jax.enable_x64``, or its ``jax.experimental`` form)."""
    scoped = getattr(jax, "enable_x64", None)
    if scoped is None:
        from jax import experimental
        scoped = experimental.enable_x64
    return scoped(enabled)


# -- vmap_rules: JAX's batch trace --------------------------------------------------------

def vmap_trace(leaves):
    """Return the ``vmap`` being traced (JAX's batch trace) when some of ``leaves`` are values it batches, else None.

    Also where the fast path is off, and for ``vmap`` over a named or sharded axis
    (``spmd_axis_name``, explicit meshes), which the rules do not keep.
    """
    if not on("vmap_rules"):
        return None
    try:
        return _batch_trace(leaves)
    except Exception as error:
        switch_off("vmap_rules", f"reading JAX's batch trace raised {type(error).__name__}: {error}")
        return None


def _batch_trace(leaves):
    trace = _core.trace_ctx.trace
    if (not isinstance(trace, _batching.BatchTrace) or trace.axis_data.spmd_name is not None
            or getattr(trace.axis_data, "explicit_mesh_axis", None) is not None):
        return None
    tag = trace.tag
    return trace if any(isinstance(v, _batching.BatchTracer) and v._trace.tag is tag for v in leaves) else None


def call_rule(trace, rule, args):
    """Run a ``vmap`` rule at the level above the batch trace and batch its results again.

    ``rule(axis_size, in_batched, *args)`` for ``args`` batched by ``trace``
    (:func:`vmap_trace`), run at the level above it and its results batched by it again:
    what ``vmap`` does with a ``custom_vmap`` function, less the trace of the function
    for one member that ``custom_vmap`` makes first (for its use outside ``vmap``).
    """
    leaves, tree = jax.tree_util.tree_flatten(args)
    values, dims = zip(*map(trace.to_batch_info, leaves)) if leaves else ((), ())
    with _core.set_current_trace(trace.parent_trace):
        values = [v if d is None else jax.numpy.moveaxis(v, d, 0) for v, d in zip(values, dims)]
        in_batched = list(tree.unflatten([d is not None for d in dims]))
        out, out_batched = rule(trace.axis_data.size, in_batched, *tree.unflatten(values))
    flat, out_tree = jax.tree_util.tree_flatten(out)
    return out_tree.unflatten([_batching.BatchTracer(trace, v, 0) if b else v
                               for v, b in zip(flat, out_tree.flatten_up_to(out_batched))])


@_probe("vmap_rules")
def _probe_vmap_rules():
    """Check that a rule called at once under ``vmap`` sees the batch and is batched as it says.

    A rule called at once under ``vmap`` (abstractly, nothing compiled) sees the batch's
    size and which argument it batches, and its output is batched as it says.
    """
    if _core is None or _batching is None:
        return "this JAX has no jax._src.core or jax._src.interpreters.batching"
    seen = []

    def rule(axis_size, in_batched, x, y):
        seen.append((axis_size, in_batched))
        return x * 2 + y, True

    def fun(x, y):
        trace = _batch_trace([x, y])
        return x if trace is None else call_rule(trace, rule, (x, y))

    out = jax.eval_shape(jax.vmap(fun, in_axes=(0, None)), jax.ShapeDtypeStruct((3, 2), np.float32),
                         jax.ShapeDtypeStruct((2,), np.float32))
    if seen != [(3, [True, False])] or out.shape != (3, 2):
        return f"a vmap rule called at once saw {seen} and gave shape {out.shape}, not [(3, [True, False])] and (3, 2)"
    return None


# -- stored: trace-affecting settings and scoped cache settings ---------------------------

def trace_settings():
    """Return JAX's trace-affecting settings as they are now.

    JAX's trace-affecting settings as they are now (its jit cache's trace context), a
    tuple, or None where this JAX does not have it.
    """
    context = getattr(_config, "trace_context", None)
    return None if context is None else tuple(context())


_CACHE_SETTINGS = ("compilation_cache_dir", "persistent_cache_min_compile_time_secs",
                   "persistent_cache_min_entry_size_bytes")


def scoped_cache_settings(folder: str, min_compile_seconds: float):
    """Return a context manager that points JAX's persistent cache at ``folder``.

    A context manager that sets JAX's persistent cache to ``folder`` for the block
    alone (JAX's context-manager form of each setting), or None where this JAX has none.
    """
    states = [getattr(_config, name, None) for name in _CACHE_SETTINGS]
    if not all(callable(state) for state in states):
        return None
    # A minimum entry size of 0 would make JAX set its default globally: 1 byte stores all.
    try:
        scopes = [state(value) for state, value in zip(states, (folder, float(min_compile_seconds), 1))]
        if not all(hasattr(scope, "__enter__") and hasattr(scope, "__exit__") for scope in scopes):
            return None
    except Exception:  # another signature
        return None
    stack = contextlib.ExitStack()
    for scope in scopes:
        stack.enter_context(scope)
    return stack


@functools.lru_cache(maxsize=None)
def prepare_exported_calls() -> None:
    """Let a deserialised program call LAPACK.

    Jaxlib binds its LAPACK kernels at the first lowering of a linear-algebra operation, and
    a process whose first such program is a stored one called them unbound (a segmentation
    fault, JAX 0.7 to 0.9; later releases bind them when they call an exported program).
    Lowering a one-by-one Cholesky factor binds them; nothing is compiled.
    """
    import jax.numpy as jnp

    jax.jit(jnp.linalg.cholesky).lower(np.eye(1, dtype=np.float32))


@_probe("stored")
def _probe_stored():
    if trace_settings() is None:
        return "this JAX has no jax._src.config.trace_context to key stored programs by"
    from jax import export
    missing = [name for name in ("export", "deserialize") if not callable(getattr(export, name, None))]
    return f"jax.export has no {missing}" if missing else None


# -- split: a compiled program called from threads ----------------------------------------

@_probe("split")
def _probe_split():
    jitted = jax.jit(lambda x: x)
    if not callable(getattr(jitted, "trace", None)):
        return "a jitted function has no trace() (ahead-of-time lowering)"
    if not hasattr(jax.dtypes, "extended"):
        return "jax.dtypes has no extended (typed PRNG keys)"
    return None


# -- xla_options: the compile options this XLA knows --------------------------------------

_known_options: dict = {}  # (backend, option names) -> the names this XLA accepts


def known_compile_options(backend: str, options: dict) -> dict:
    """Return ``options`` less those that this backend's XLA rejected.

    ``options`` less those that :func:`drop_rejected_options` found this backend's XLA
    to reject (all of them until a compile with them has failed).
    """
    known = _known_options.get((backend, tuple(sorted(options))))
    return dict(options) if known is None else {name: options[name] for name in known}


def drop_rejected_options(backend: str, options: dict) -> bool:
    """After a compile with ``options`` failed.

    Find those this XLA rejects by compiling a trivial program with each (once per backend
    and set of names), warn naming them and leave them out of :func:`known_compile_options`
    from now on. Whether any was rejected (if none, the failure was not the options').
    """
    key = (backend, tuple(sorted(options)))
    if key in _known_options:
        return False

    def compiles(chosen):
        try:
            jax.jit(_compile_options_probe, compiler_options=chosen).lower(np.float32(1)).compile()
            return True
        except Exception:
            return False

    known = tuple(name for name in sorted(options) if compiles({name: options[name]}))
    _known_options[key] = known
    rejected = sorted(set(options) - set(known))
    if rejected:
        warnings.warn(f"this XLA (JAX {jax.__version__}) rejects the compile options {rejected}; jaxmpc "
                      "compiles without them", FastPathWarning, stacklevel=3)
    return bool(rejected)


def _compile_options_probe(x):
    return x + 1


@_probe("xla_options")
def _probe_xla_options():
    try:
        jax.jit(lambda x: x, compiler_options={"xla_backend_optimization_level": 0})
    except TypeError as error:
        return f"jax.jit takes no compiler_options ({error})"
    return None


# -- eager: jaxprs ------------------------------------------------------------------------

@functools.lru_cache(maxsize=None)
def jaxpr_types():
    """(``Literal``, ``Jaxpr``, ``ClosedJaxpr``) of ``jax.extend.core``."""
    return _jaxpr_core.Literal, _jaxpr_core.Jaxpr, _jaxpr_core.ClosedJaxpr


def sub_jaxprs(params: dict) -> list:
    """Return the jaxprs held in an equation's parameters (a call's, a loop's bodies, a cond's branches)."""
    _, Jaxpr, ClosedJaxpr = jaxpr_types()
    found = []
    for value in params.values():
        for v in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(v, ClosedJaxpr):
                found.append(v.jaxpr)
            elif isinstance(v, Jaxpr):
                found.append(v)
    return found


@_probe("eager")
def _probe_eager():
    """Check that NumPy evaluates a small traced program as JAX computes it.

    A small program with a call, a loop, a scan, a branch, a custom derivative, a
    gather and a scatter, traced (nothing compiled) and evaluated by NumPy, gives what
    NumPy computes directly.
    """
    from . import _eager

    jaxpr_types()
    x = np.arange(1.0, 7.0).reshape(2, 3)
    closed = jax.make_jaxpr(_eager_probe_program)(x, np.int32(1))
    if not _eager.supported(closed.jaxpr):
        unsupported = sorted(_eager.unsupported(closed.jaxpr))
        return f"the NumPy evaluation has no rule for {unsupported} as this JAX writes them"
    got = _eager.evaluate(closed, [x, np.int32(1)])
    want = _eager_probe_expected(x, 1)
    if got is None or len(got) != len(want) or not all(
            np.shape(g) == np.shape(w) and np.allclose(g, w, rtol=1e-6) for g, w in zip(got, want)):
        return "the NumPy evaluation of a probe program differs from NumPy's own result"
    return None


def _eager_probe_program(x, i):
    import jax.numpy as jnp
    from jax import lax

    from ._linalg import put_rows, rows

    @jax.custom_jvp
    def softplus(v):
        return jnp.log1p(jnp.exp(v))

    softplus.defjvp(lambda p, t: (softplus(p[0]), t[0] / (1 + jnp.exp(-p[0]))))
    doubled = jax.jit(lambda v: 2 * v)(x)
    count = lax.while_loop(lambda c: c[0] < 4, lambda c: (c[0] + 1, c[1] + c[0]), (0, 0.0))[1]
    sums = lax.scan(lambda c, r: (c + r, c @ r), jnp.zeros(3, x.dtype), x)
    branch = lax.cond(i > 0, lambda v: 3 * v, lambda v: -v, x)
    row = rows(x, i) + jnp.sum(x, axis=0)
    put = put_rows(x, jnp.stack([i, i + 5]), x[0])
    return doubled, count, sums, branch, softplus(x), row, put


def _eager_probe_expected(x, i):
    put = x.copy()
    put[i] = x[0]
    carry, ys = np.zeros(3), []
    for r in x:
        ys.append(carry @ r)
        carry = carry + r
    return [2 * x, 6.0, carry, np.array(ys), 3 * x, np.log1p(np.exp(x)), x[i] + x.sum(0), put]
