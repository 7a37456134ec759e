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

A stored file holds a JSON header (the key, the format, JAX's version, the output's
tree structure, a SHA-256 of the rest) and ``jax.export``'s serialisation of the
program: no pickle, so a file in a folder that others can write (a shared cluster
cache) can hold no Python code to run. A file that is foreign, truncated, altered, or
written by another format or JAX is ignored: the call compiles and answers, and
stores its own program in its place. The output tree is described by its containers
(tuples, lists, dicts with string keys, None, and jaxmpc's own named tuples, found
among its imported modules by name); a program with another output is not stored.
"""

from __future__ import annotations

import contextvars
import enum
import functools
import hashlib
import inspect
import json
import os
import pathlib
import sys
import tempfile
import types
from importlib.metadata import version

import jax
import numpy as np

from . import _internals

FOLDER = contextvars.ContextVar("jaxmpc_program_folder", default=None)  # set by compilation_cache
_loaded: dict = {}  # key -> (jitted call of the exported program, output tree)
SIMPLE = (type(None), bool, int, float, complex, str, bytes)


def describe(value):
    """Describe a static argument or function the same way in every process.

    A description of a static argument or function that is the same in every process
    exactly when the value is, or None where there is none (then nothing is stored).
    """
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
    """Jaxmpc's module-level constants (upper-case names) as they are now.

    A test or a user may change one at run time, and the programs with it.
    """
    found = []
    for name, module in sorted((n, m) for n, m in sys.modules.items() if n.startswith("jaxmpc") and m is not None):
        for attr, value in sorted(vars(module).items()):
            described = describe(value) if attr.isupper() else None
            if described is not None:
                found.append((name, attr, described))
    return tuple(found)


def _settings(context):
    """JAX's trace-affecting settings (its jit cache's trace context).

    An entry with no stable description (the axis environment, empty at top level) by its
    type.
    """
    return tuple(describe(v) or type(v).__qualname__ for v in context)


def _key(fun, static, leaves, in_tree, options):
    """Return the stored program's file name, or None where the call does not qualify."""
    settings = _internals.trace_settings()
    described = describe((fun, static))
    if described is None or settings is None or jax.process_count() != 1 or len(jax.devices()) != 1:
        return None
    avals = []
    for leaf in leaves:
        if isinstance(leaf, jax.Array) and len(leaf.sharding.device_set) != 1:
            return None
        avals.append(str(jax.typeof(leaf)))
    text = repr((_source_digest(), _constants(), jax.__version__, version("jaxlib"), jax.default_backend(),
                 str(jax.devices()), _settings(settings), sorted(options.items()), described, str(in_tree),
                 avals))
    return hashlib.sha256(text.encode()).hexdigest()


def split_static(fun, jit_kwargs: dict, args: tuple, kwargs: dict):
    """Split a call of ``jax.jit(fun, **jit_kwargs)`` into its static and dynamic arguments.

    (static positional arguments by position, static keyword arguments, the dynamic
    (args, kwargs)) of a call of ``jax.jit(fun, **jit_kwargs)``: ``static_argnums``, and
    ``static_argnames`` whether given by keyword or by position, as ``jax.jit`` reads them.
    """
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
    """Call ``fun`` through its stored program, exporting it first if there is none.

    ``fun(*args, **kwargs)`` through its stored program (exported first if there is
    none yet), or ``NotImplemented`` where the call does not qualify (no folder set, an
    undescribable function or static argument, several devices or processes, or a
    program that ``jax.export`` cannot hold).
    """
    program = stored_program(fun, jit_kwargs, options, args, kwargs)
    if program is NotImplemented:
        return NotImplemented
    call, out_tree, leaves = program
    return jax.tree_util.tree_unflatten(out_tree, call(*leaves))


def stored_program(fun, jit_kwargs: dict, options: dict, args: tuple, kwargs: dict):
    """Return the stored program, its output tree and the leaves it takes.

    (the jitted stored program, its output tree, the call's dynamic leaves it takes)
    for :func:`stored_call`, or ``NotImplemented`` where the call does not qualify.
    """
    folder = FOLDER.get()
    if folder is None or set(jit_kwargs) - {"static_argnames", "static_argnums"}:
        return NotImplemented
    static_args, static_kwargs, dynamic = split_static(fun, jit_kwargs, args, kwargs)
    leaves, in_tree = jax.tree_util.tree_flatten(dynamic)
    try:
        key = _key(fun, (static_args, static_kwargs), leaves, in_tree, options)
    except TypeError:  # an argument with no abstract value: the call goes as usual and says so
        return NotImplemented
    if key is None:
        return NotImplemented
    if key not in _loaded:
        path = os.path.join(folder, key + ".jaxmpc")
        loaded = _load(path, options, key, leaves)
        if loaded is None:
            loaded = _export(fun, static_args, static_kwargs, in_tree, leaves, path, options, key)
        if not loaded:
            return NotImplemented
        _loaded[key] = loaded
    return _loaded[key] + (leaves,)


def stored_shape(fun, args, evaluate):
    """Return the abstract result of ``fun`` on ``args``, kept beside the stored programs.

    ``evaluate()``, the abstract result of ``fun`` on ``args`` (a pytree of
    ``jax.ShapeDtypeStruct``, from ``jax.eval_shape``), kept beside the stored programs
    under the key a program of ``fun`` on ``args`` would have, so that a later process
    reads it instead of tracing ``fun`` (a study's check of its controllers). Outside
    :func:`jaxmpc.compilation_cache`, or where the call does not qualify, it evaluates.
    """
    key = _internals.guarded("stored", lambda: _shape_key(fun, args), lambda: None)
    if key is None:
        return evaluate()
    path = os.path.join(FOLDER.get(), key + ".shape")
    stored = _read(path, key)
    if stored is not None:
        try:
            header = stored[0]
            shapes = [jax.ShapeDtypeStruct(tuple(shape), np.dtype(dtype)) for shape, dtype in header["shapes"]]
            return jax.tree_util.tree_unflatten(_tree_from_json(header["tree"]), shapes)
        except Exception:  # a header of another form: evaluated and written anew
            pass
    out = evaluate()
    flat, tree = jax.tree_util.tree_flatten(out)
    shapes = [(list(v.shape), str(v.dtype)) for v in flat]
    described = _tree_to_json(tree)
    if described is not None and all(_plain_dtype(dtype) for _, dtype in shapes):
        _write(path, {"key": key, "shapes": shapes, "tree": described})
    return out


def _shape_key(fun, args):
    if FOLDER.get() is None:
        return None
    leaves, in_tree = jax.tree_util.tree_flatten(args)
    try:
        return _key(fun, "eval_shape", leaves, in_tree, {})
    except TypeError:  # an argument with no abstract value
        return None


def _plain_dtype(name: str) -> bool:
    try:
        return str(np.dtype(name)) == name
    except TypeError:
        return False


# -- Stored files: a JSON header and a blob, no pickle ------------------------------------

_MAGIC = b"jaxmpc stored program\n"
_FORMAT = 1


def _write(path: str, header: dict, blob: bytes = b"") -> None:
    """Write ``header`` and ``blob`` at ``path``, whole or not at all.

    ``header`` (with the format, JAX's version and the blob's digest) and ``blob`` at
    ``path``, written whole or not at all (a folder that cannot be written stores nothing).
    """
    header = dict(header, format=_FORMAT, jax=jax.__version__, sha256=hashlib.sha256(blob).hexdigest())
    text = json.dumps(header).encode()
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        with tempfile.NamedTemporaryFile("wb", dir=os.path.dirname(path), delete=False) as file:
            file.write(_MAGIC + len(text).to_bytes(8, "little") + text + blob)
        os.replace(file.name, path)
    except OSError:
        pass


def _read(path: str, key: str):
    """Read the header and blob at ``path`` where :func:`_write` wrote them for ``key``.

    (header, blob) of the file at ``path`` where it is one that :func:`_write` wrote for
    ``key`` with this format and JAX, whole and unaltered; None otherwise (no file, a
    foreign or truncated one, another version).
    """
    try:
        with open(path, "rb") as file:
            data = file.read()
        if not data.startswith(_MAGIC):
            return None
        start = len(_MAGIC) + 8
        end = start + int.from_bytes(data[len(_MAGIC):start], "little")
        header, blob = json.loads(data[start:end]), data[end:]
    except (OSError, ValueError):
        return None
    if (not isinstance(header, dict) or header.get("format") != _FORMAT or header.get("jax") != jax.__version__
            or header.get("key") != key or header.get("sha256") != hashlib.sha256(blob).hexdigest()):
        return None
    return header, blob


class _Leaf:
    pass


def _tree_to_json(tree):
    """Describe the pytree structure ``tree`` as JSON, or return None.

    A JSON description of the pytree structure ``tree``, or None where it holds a node
    :func:`_tree_from_json` does not rebuild (then nothing is stored).
    """
    def walk(node):
        if isinstance(node, _Leaf):
            return "*"
        if node is None:
            return None
        if type(node) in (tuple, list):
            return [type(node).__name__, [walk(v) for v in node]]
        if type(node) is dict and all(isinstance(k, str) for k in node):
            return ["dict", [[k, walk(v)] for k, v in node.items()]]
        cls = type(node)
        if isinstance(node, tuple) and hasattr(cls, "_fields") and _jaxmpc_class(cls.__module__, cls.__qualname__):
            return ["namedtuple", cls.__module__, cls.__qualname__, [walk(v) for v in node]]
        raise TypeError(f"no description of {cls}")

    try:
        described = walk(jax.tree_util.tree_unflatten(tree, [_Leaf() for _ in range(tree.num_leaves)]))
        return described if _tree_from_json(json.loads(json.dumps(described))) == tree else None
    except (TypeError, ValueError):
        return None


def _tree_from_json(described):
    """Rebuild the pytree structure that :func:`_tree_to_json` described; a ``ValueError`` for anything else."""
    def build(node):
        if node == "*":
            return _Leaf()
        if node is None:
            return None
        kind = node[0]
        if kind in ("tuple", "list"):
            return (tuple if kind == "tuple" else list)(build(v) for v in node[1])
        if kind == "dict":
            return {str(k): build(v) for k, v in node[1]}
        if kind == "namedtuple":
            cls = _jaxmpc_class(node[1], node[2])
            if cls is not None:
                return cls(*(build(v) for v in node[3]))
        raise ValueError(f"not a stored tree: {node!r}")

    try:
        return jax.tree_util.tree_structure(build(described))
    except (TypeError, IndexError, KeyError) as error:
        raise ValueError(f"not a stored tree: {error}") from None


def _jaxmpc_class(module: str, qualname: str):
    """Look up one of jaxmpc's named-tuple classes by module and name.

    The named-tuple class ``module.qualname`` of one of jaxmpc's imported modules, or
    None (nothing is imported: a stored file names classes, it cannot load code).
    """
    if not isinstance(module, str) or not isinstance(qualname, str) or module.split(".")[0] != "jaxmpc":
        return None
    found = sys.modules.get(module)
    for part in qualname.split("."):
        found = getattr(found, part, None)
    return found if isinstance(found, type) and issubclass(found, tuple) and hasattr(found, "_fields") else None


def _callable(exported, options):
    return jax.jit(exported.call, compiler_options=options or None)


def _load(path, options, key, leaves):
    """Return the stored program at ``path`` for ``key``, taking ``leaves`` (its jitted call and output tree).

    None where there is none or it is not one this process wrote for the call (another JAX,
    a partial or foreign file); ``False`` where an earlier process could not export it.
    """
    if os.path.exists(path + ".unexportable"):
        return False
    stored = _read(path, key)
    if stored is None:
        return None
    header, blob = stored
    _internals.prepare_exported_calls()
    try:
        exported = jax.export.deserialize(bytearray(blob))
        out_tree = _tree_from_json(header["tree"])
        avals = [jax.typeof(leaf) for leaf in leaves]
        if ([(tuple(a.shape), a.dtype) for a in exported.in_avals] != [(tuple(a.shape), a.dtype) for a in avals]
                or len(exported.out_avals) != out_tree.num_leaves):
            return None
    except Exception:  # a blob that jax.export does not read, a header of another form
        return None
    return _callable(exported, options), out_tree


def _export(fun, static_args, static_kwargs, in_tree, leaves, path, options, key):
    """Export the call, store it at ``path`` and return it.

    Where ``jax.export`` cannot hold the program, mark it so (later processes then compile
    it as usual) and return None. A program whose serialisation or output tree cannot be
    stored still serves this process.
    """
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
    described = _tree_to_json(out_tree[0])
    try:
        blob = bytes(exported.serialize())
    except ImportError:  # no flatbuffers: serves this process alone
        blob = None
    if described is not None and blob is not None:
        _write(path, {"key": key, "tree": described}, blob)
    return _callable(exported, options), out_tree[0]
