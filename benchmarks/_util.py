"""Timing helpers shared by the benchmarks: warm-up apart, medians over repeats."""

import time

import jax
import numpy as np


def time_compiled(fn, *args, repeats=5):
    """(compile-and-first-run seconds, median seconds of later runs) of a jitted fn."""
    return time_interleaved([fn], *args, repeats=repeats)[0]


def time_interleaved(fns, *args, repeats=5):
    """[(compile-and-first-run seconds, median seconds of later runs)] of jitted fns on
    the same arguments, their runs taken in turn: a ratio of two of them then compares
    runs under the same machine load, which drifts over a benchmark's minutes."""
    first = []
    for fn in fns:
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        first.append(time.perf_counter() - t0)
    runs = [[] for _ in fns]
    for _ in range(repeats):
        for fn, times in zip(fns, runs):
            t0 = time.perf_counter()
            jax.block_until_ready(fn(*args))
            times.append(time.perf_counter() - t0)
    return [(c, float(np.median(times))) for c, times in zip(first, runs)]


def time_loop(fn, items, repeats=3):
    """Median seconds per item of a plain Python loop ``for x in items: fn(*x)``."""
    per_item = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x in items:
            fn(*x)
        per_item.append((time.perf_counter() - t0) / len(items))
    return float(np.median(per_item))


def paired_ratios(peer, fn, args, items, repeats=9, pause=0.2):
    """Ratios of a peer's time to a jitted ``fn``'s, one pair per repeat, taken in turn.

    Each pair: a pause, ``peer()`` (its seconds per item, e.g. a Python loop over DAQP),
    then ``fn(*args)`` timed over ``items`` items. Both halves of a ratio see the same phase
    of the machine's load, which drifts by tens of per cent within minutes; the pause lets
    XLA's CPU threads, which spin for a while after a batched run, settle before the
    peer's loop is timed. ``fn`` must be compiled already.
    """
    ratios = []
    for _ in range(repeats):
        time.sleep(pause)
        peer_s = peer()
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ratios.append(peer_s / ((time.perf_counter() - t0) / items))
    return ratios
