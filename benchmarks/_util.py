"""Timing helpers shared by the benchmarks: warm-up apart, medians over repeats."""

import time

import jax
import numpy as np


def time_compiled(fn, *args, repeats=5):
    """(compile-and-first-run seconds, median seconds of later runs) of a jitted fn."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - t0
    runs = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        runs.append(time.perf_counter() - t0)
    return first, float(np.median(runs))


def time_loop(fn, items, repeats=3):
    """Median seconds per item of a plain Python loop ``for x in items: fn(*x)``."""
    per_item = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for x in items:
            fn(*x)
        per_item.append((time.perf_counter() - t0) / len(items))
    return float(np.median(per_item))
