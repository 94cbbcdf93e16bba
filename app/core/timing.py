"""The microbenchmarks' one stopwatch: medians of repeated calls (`app.bench`, `app.viewers.timing`).

Here, in the lowest layer, because the viewers' timing (layer 6) and the bench commands
(layer 9) both use it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np


@dataclass(frozen=True)
class Timing:
    wall_s: float
    """Median wall time (`time.perf_counter`) of one call, seconds."""
    cpu_s: float
    """Median CPU time of this process (`time.process_time`) over the same calls: on a shared,
    loaded machine it shows the work apart from the waiting for a core."""
    out: Any = None
    """What the last call returned."""


def time_calls(fn: Callable[[], Any], repeats: int, warmup: bool = False) -> Timing:
    """Call `fn()` `repeats` times (once more first, untimed, with `warmup`: allocations,
    caches, kernels) and take the medians."""
    if warmup:
        fn()
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        out = fn()
        walls.append(time.perf_counter() - t)
        cpus.append(time.process_time() - c)
    return Timing(float(np.median(walls)), float(np.median(cpus)), out)


def median_time(fn: Callable[[], Any], repeats: int, warmup: bool = False) -> float:
    """Median wall time of `fn()` over `repeats` calls, seconds (`time_calls(...).wall_s`)."""
    return time_calls(fn, repeats, warmup).wall_s


def paired_median_times(fa: Callable[[], Any], fb: Callable[[], Any], repeats: int) -> tuple[float, float, float]:
    """Medians of fa's and fb's times, run in turn after one warm-up call each, and the median
    of their per-turn ratio: on a machine whose speed drifts, both see the same conditions."""
    fa(), fb()
    ta, tb = [], []
    for _ in range(repeats):
        for fn, ts in ((fa, ta), (fb, tb)):
            t = time.perf_counter()
            fn()
            ts.append(time.perf_counter() - t)
    return float(np.median(ta)), float(np.median(tb)), float(np.median(np.array(ta) / np.array(tb)))
