"""A batch of independent members split across the CPU's cores.

XLA's CPU runtime runs a program's operations one after another and spreads only large
ones over threads, so a batched closed loop (a chain of small operations, ``vmap`` over
runs) keeps about one core busy however many the machine has. A :func:`jaxmpc.jit` with
``split_batch`` cuts the batch axis into one equal part per core, compiles the program
once, for a part, and runs the parts at once on threads (XLA releases Python's lock
while it runs); the result is the parts' outputs joined along the batch axis. The
members of a ``vmap`` do not interact, so each is computed as in the whole batch. The
last part is padded by repeating members from the start, whose outputs are dropped. A
batch whose operations are large enough for XLA to spread them already (a thousand cold
QPs in one call) gains little or loses (benchmarks/bench_qp.py); closed loops and
studies gain.
"""

from __future__ import annotations

import functools
import math
import os
import pathlib
from concurrent.futures import ThreadPoolExecutor

import jax
import numpy as np

from ._internals import ArgumentError

_pool: list = []  # the thread pool, made at the first split call


def cores() -> int:
    """Return the CPU cores this process may run on.

    Its affinity, capped by its cgroup's CPU quota (a container's ``--cpus``, which the
    affinity does not show).
    """
    try:
        count = len(os.sched_getaffinity(0))
    except AttributeError:  # no affinity on this platform
        count = os.cpu_count() or 1
    quota = cgroup_cpus()
    return count if quota is None else max(1, min(count, quota))


@functools.lru_cache(maxsize=None)
def cgroup_cpus(root: str = "/sys/fs/cgroup") -> int | None:
    """Return the CPUs that the cgroup's quota allows, or None without a quota.

    The CPUs that the cgroup's quota allows, rounded up (cgroup v2's ``cpu.max``, else
    v1's ``cpu.cfs_quota_us`` over ``cpu.cfs_period_us``), or None without a quota.
    """
    folder = pathlib.Path(root)
    try:
        quota, period = (folder / "cpu.max").read_text().split()[:2]
        return None if quota == "max" else math.ceil(int(quota) / int(period))
    except (OSError, ValueError):
        pass
    try:
        quota, period = (int((folder / "cpu" / name).read_text()) for name in ("cpu.cfs_quota_us", "cpu.cfs_period_us"))
    except (OSError, ValueError):
        return None
    return math.ceil(quota / period) if quota > 0 and period > 0 else None


def batch_size(named_arguments) -> int | None:
    """Return the common batch length of the named arguments' arrays.

    The common length of axis 0 of every array in ``named_arguments`` ((name, pytree)
    pairs), or None where they hold no array; a ``ValueError`` naming the argument where
    one has no batch axis or another length.
    """
    size = None
    for name, tree in named_arguments:
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            where = f"{name}{jax.tree_util.keystr(path)}"
            shape = np.shape(leaf)
            if not shape:
                raise ArgumentError(f"split_batch: {where} has no batch axis (shape {shape}); every array of a split "
                                 "argument needs one, as axis 0")
            if size is None:
                size = shape[0]
            elif shape[0] != size:
                raise ArgumentError(f"split_batch: {where} has {shape[0]} members on axis 0 where the arguments before "
                                 f"it have {size}")
    return size


def plain(tree) -> bool:
    """Whether every leaf of ``tree`` is an array that NumPy reads as JAX does.

    Not a weakly typed JAX array (whose type promotion a NumPy copy would change) and not a
    typed PRNG key.
    """
    for leaf in jax.tree_util.tree_leaves(tree):
        if isinstance(leaf, jax.Array) and (jax.dtypes.issubdtype(leaf.dtype, jax.dtypes.extended) or leaf.weak_type):
            return False
    return True


def part_bounds(size: int, parts: int) -> list[tuple[int, int]]:
    """Return (start, stop) of each of ``parts`` equal parts of a batch of ``size``.

    The last part's stop may lie past the batch's end: it is filled by wrapping around to
    the first members.
    """
    per = -(-size // parts)
    return [(start, start + per) for start in range(0, size, per)]


def take(tree, start: int, stop: int):
    """Take members ``start`` to ``stop`` of ``tree``'s arrays on axis 0, past the end wrapping around to the first.

    By NumPy (a ``jax.numpy`` slice compiles per shape): a view where the part lies inside
    the batch, a copy for a wrapped last part.
    """
    def part(leaf):
        leaf = np.asarray(leaf)
        if stop <= leaf.shape[0]:
            return leaf[start:stop]
        return np.concatenate([leaf[start:], leaf[:stop - leaf.shape[0]]])

    return jax.tree_util.tree_map(part, tree)


def run_parts(call, parts: list) -> list:
    """``call(part)`` for every part, at once on threads, each waited for."""
    if not _pool:
        _pool.append(ThreadPoolExecutor(max_workers=cores(), thread_name_prefix="jaxmpc-split"))
    return list(_pool[0].map(lambda part: jax.block_until_ready(call(part)), parts))


def joined(outputs: list, size: int):
    """Return the parts' outputs joined along axis 0 and cut to the batch's ``size``, as arrays on the default device.

    A ``ValueError`` where an output has no batch axis.
    """
    per = -(-size // len(outputs))

    def join(*leaves):
        if np.ndim(leaves[0]) == 0 or np.shape(leaves[0])[0] != per:
            raise ArgumentError(f"split_batch: an output of shape {np.shape(leaves[0])} has no batch axis of the "
                             f"part's {per} members; the function must map axis 0 of its inputs to axis 0 of "
                             "every output (as jax.vmap does)")
        if jax.dtypes.issubdtype(leaves[0].dtype, jax.dtypes.extended):  # typed PRNG keys: not NumPy arrays
            return jax.numpy.concatenate(leaves)[:size]
        return np.concatenate([np.asarray(leaf) for leaf in leaves])[:size]

    return jax.device_put(jax.tree_util.tree_map(join, *outputs))
