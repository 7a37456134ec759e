"""Traced programs kept on disk, so that a later process skips tracing and lowering.

JAX's persistent compilation cache spares a second process the XLA compile, but it
still traces and lowers every program before it can look the compile up; for
jaxmpc's designs and studies that is most of a second run. Inside
:func:`jaxmpc.compilation_cache`, a top-level call of one of jaxmpc's own compiled
entry points is exported (``jax.export``) and stored beside the compiled programs,
keyed by everything its trace depends on: jaxmpc's source and module constants,
JAX's version and trace-affecting configuration, the device, the function and its
static arguments, and the shapes and dtypes of the others. A later call with the same
key loads the program and calls it. Only functions whose behaviour the key captures
qualify: jaxmpc's own (module-level functions, or those built by
:func:`jaxmpc._compile.stable` factories from describable arguments), on one device
and one process; anything else is compiled as usual.
"""

from __future__ import annotations

import contextvars
import enum
import functools
import hashlib
import inspect
import os
import pathlib
import pickle
import sys
import tempfile
import types
from importlib.metadata import version

import jax
import numpy as np

FOLDER = contextvars.ContextVar("jaxmpc_program_folder", default=None)  # set by compilation_cache
_LOADED: dict = {}  # key -> (jitted call of the exported program, output tree)
SIMPLE = (type(None), bool, int, float, complex, str, bytes)


def describe(value):
    """A description of a static argument or function that is the same in every process
    exactly when the value is, or None where there is none (then nothing is stored)."""
    if isinstance(value, enum.Enum):
        return (type(value).__module__, type(value).__qualname__, value.name)
    if isinstance(value, SIMPLE) or isinstance(value, (np.dtype, np.generic)):
        return (type(value).__name__, repr(value))
    if isinstance(value, (tuple, list)):
        parts = [describe(v) for v in value]
        return None if None in parts else (type(value).__module__, type(value).__qualname__, tuple(parts))
    if isinstance(value, dict):
        parts = [(describe(k), describe(v)) for k, v in sorted(value.items(), key=repr)]
        return None if any(None in p for p in parts) else ("dict", tuple(parts))
    if isinstance(value, functools.partial):
        parts = (describe(value.func), describe(value.args), describe(value.keywords))
        return None if None in parts else ("partial",) + parts
    if isinstance(value, jax.custom_vjp):
        return describe(value.fun)
    made = getattr(value, "_jaxmpc_made_by", None)
    if made is not None:  # built by a stable factory: the factory and its arguments
        parts = [describe(v) for v in made]
        return None if None in parts else ("made",) + tuple(parts)
    if isinstance(value, types.FunctionType) and value.__module__.startswith("jaxmpc") and not value.__closure__:
        return ("function", value.__module__, value.__qualname__, value.__code__.co_firstlineno)
    return None


@functools.lru_cache(maxsize=None)
def _source_digest() -> str:
    root = pathlib.Path(__file__).parent
    digest = hashlib.sha256()
    for path in sorted(root.rglob("*.py")):
        digest.update(str(path.relative_to(root)).encode() + path.read_bytes())
    return digest.hexdigest()


def _constants():
    """jaxmpc's module-level constants (upper-case names) as they are now: a test or a
    user may change one at run time, and the programs with it."""
    found = []
    for name, module in sorted((n, m) for n, m in sys.modules.items() if n.startswith("jaxmpc") and m is not None):
        for attr, value in sorted(vars(module).items()):
            described = describe(value) if attr.isupper() else None
            if described is not None:
                found.append((name, attr, described))
    return tuple(found)


def _settings(context):
    """JAX's trace-affecting settings (its jit cache's trace context); an entry with no
    stable description (the axis environment, empty at top level) by its type."""
    return tuple(describe(v) or type(v).__qualname__ for v in context)


def _key(fun, static, leaves, in_tree, options):
    """The stored program's file name, or None where the call does not qualify."""
    trace_context = getattr(getattr(jax._src, "config", None), "trace_context", None)
    described = describe((fun, static))
    if described is None or trace_context is None or jax.process_count() != 1 or len(jax.devices()) != 1:
        return None
    avals = []
    for leaf in leaves:
        if isinstance(leaf, jax.Array) and len(leaf.sharding.device_set) != 1:
            return None
        avals.append(str(jax.typeof(leaf)))
    text = repr((_source_digest(), _constants(), jax.__version__, version("jaxlib"), jax.default_backend(),
                 str(jax.devices()), _settings(trace_context()), sorted(options.items()), described, str(in_tree),
                 avals))
    return hashlib.sha256(text.encode()).hexdigest()


def split_static(fun, jit_kwargs: dict, args: tuple, kwargs: dict):
    """(static positional arguments by position, static keyword arguments, the dynamic
    (args, kwargs)) of a call of ``jax.jit(fun, **jit_kwargs)``: ``static_argnums``, and
    ``static_argnames`` whether given by keyword or by position, as ``jax.jit`` reads them."""
    names, nums = jit_kwargs.get("static_argnames", ()), jit_kwargs.get("static_argnums", ())
    names = (names,) if isinstance(names, str) else tuple(names)
    nums = {nums} if isinstance(nums, int) else set(nums)
    try:
        positional = [p.name for p in inspect.signature(fun).parameters.values()
                      if p.kind in (p.POSITIONAL_ONLY, p.POSITIONAL_OR_KEYWORD)]
    except (TypeError, ValueError):  # no signature: names are keywords alone
        positional = []
    nums |= {i for i, name in enumerate(positional) if name in names}
    static_args = {i: a for i, a in enumerate(args) if i in nums}
    static_kwargs = {k: v for k, v in kwargs.items() if k in names}
    dynamic = (tuple(a for i, a in enumerate(args) if i not in nums),
               {k: v for k, v in kwargs.items() if k not in names})
    return static_args, static_kwargs, dynamic


def stored_call(fun, jit_kwargs: dict, options: dict, args: tuple, kwargs: dict):
    """``fun(*args, **kwargs)`` through its stored program (exported first if there is
    none yet), or ``NotImplemented`` where the call does not qualify (no folder set, an
    undescribable function or static argument, several devices or processes, or a
    program that ``jax.export`` cannot hold)."""
    program = stored_program(fun, jit_kwargs, options, args, kwargs)
    if program is NotImplemented:
        return NotImplemented
    call, out_tree, leaves = program
    return jax.tree_util.tree_unflatten(out_tree, call(*leaves))


def stored_program(fun, jit_kwargs: dict, options: dict, args: tuple, kwargs: dict):
    """(the jitted stored program, its output tree, the call's dynamic leaves it takes)
    for :func:`stored_call`, or ``NotImplemented`` where the call does not qualify."""
    folder = FOLDER.get()
    if folder is None or set(jit_kwargs) - {"static_argnames", "static_argnums"}:
        return NotImplemented
    static_args, static_kwargs, dynamic = split_static(fun, jit_kwargs, args, kwargs)
    leaves, in_tree = jax.tree_util.tree_flatten(dynamic)
    try:
        key = _key(fun, (static_args, static_kwargs), leaves, in_tree, options)
    except Exception:  # an argument with no abstract value: the call goes as usual and says so
        return NotImplemented
    if key is None:
        return NotImplemented
    if key not in _LOADED:
        path = os.path.join(folder, key + ".jaxmpc")
        loaded = _load(path, options)
        if loaded is None:
            loaded = _export(fun, static_args, static_kwargs, in_tree, leaves, path, options)
        if not loaded:
            return NotImplemented
        _LOADED[key] = loaded
    return _LOADED[key] + (leaves,)


def stored_shape(fun, args, evaluate):
    """``evaluate()``, the abstract result of ``fun`` on ``args`` (a pytree of
    ``jax.ShapeDtypeStruct``, from ``jax.eval_shape``), kept beside the stored programs
    under the key a program of ``fun`` on ``args`` would have, so that a later process
    reads it instead of tracing ``fun`` (a study's check of its controllers). Outside
    :func:`jaxmpc.compilation_cache`, or where the call does not qualify, it evaluates."""
    folder = FOLDER.get()
    leaves, in_tree = jax.tree_util.tree_flatten(args)
    try:
        key = None if folder is None else _key(fun, "eval_shape", leaves, in_tree, {})
    except Exception:  # an argument with no abstract value
        key = None
    if key is None:
        return evaluate()
    path = os.path.join(folder, key + ".shape")
    try:
        with open(path, "rb") as file:
            shapes, tree = pickle.load(file)
        return tree.unflatten([jax.ShapeDtypeStruct(shape, np.dtype(dtype)) for shape, dtype in shapes])
    except Exception:  # none stored yet, or unreadable
        pass
    out = evaluate()
    flat, tree = jax.tree_util.tree_flatten(out)
    try:
        os.makedirs(folder, exist_ok=True)
        with tempfile.NamedTemporaryFile("wb", dir=folder, delete=False) as file:
            pickle.dump(([(tuple(v.shape), str(v.dtype)) for v in flat], tree), file)
        os.replace(file.name, path)
    except (OSError, pickle.PicklingError):
        pass
    return out


def _callable(exported, options):
    return jax.jit(exported.call, compiler_options=options or None)


def _load(path, options):
    """The stored program at ``path``; None where there is none or it cannot be read
    (another JAX, a partial file); ``False`` where an earlier process could not export it."""
    if os.path.exists(path + ".unexportable"):
        return False
    try:
        with open(path, "rb") as file:
            blob, out_tree = pickle.load(file)
        return _callable(jax.export.deserialize(blob), options), out_tree
    except Exception:
        return None


def _export(fun, static_args, static_kwargs, in_tree, leaves, path, options):
    """Export the call, store it at ``path`` and return it; where ``jax.export`` cannot
    hold the program, mark it so (later processes then compile it as usual) and return
    None. Without serialisation (no ``flatbuffers``) the program still serves this process."""
    out_tree = []

    def flat(*leaves):
        args, kwargs = jax.tree_util.tree_unflatten(in_tree, leaves)
        full = list(args)
        for i in sorted(static_args):
            full.insert(i, static_args[i])
        out, tree = jax.tree_util.tree_flatten(fun(*full, **kwargs, **static_kwargs))
        out_tree.append(tree)
        return out

    os.makedirs(os.path.dirname(path), exist_ok=True)
    try:
        exported = jax.export.export(jax.jit(flat))(*leaves)
    except Exception:
        pathlib.Path(path + ".unexportable").touch()
        return None
    try:
        blob = (bytes(exported.serialize()), out_tree[0])
        with tempfile.NamedTemporaryFile("wb", dir=os.path.dirname(path), delete=False) as file:
            pickle.dump(blob, file)
        os.replace(file.name, path)
    except (ImportError, OSError, pickle.PicklingError):
        pass
    return _callable(exported, options), out_tree[0]
