"""The machine's cores as tokens, so that work splits only where a core is idle.

`estimate_scene` spreads a frame's objects over the cores; an object's own stages could split
too (its alignment chunks, its exact subsets, its top-k ICP), but two levels of threads on two
cores only fight over them. So a thread at work owns its core, and the other cores are tokens
in `_spare`: `map_spare` runs a split stage on as many more threads as it can take tokens
(none while every core is busy with an object; all of them for a single object, or for the
last object of a frame once the others are done). A split never changes a result: the pieces
are independent and come back in order.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, Iterable, Sequence, TypeVar

T = TypeVar("T")
R = TypeVar("R")

CORES = max(1, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1))
"""Cores this process may run on."""
_spare = threading.Semaphore(CORES - 1)
"""One token per core beyond the one the asking thread runs on."""


def take_spare(n: int) -> int:
    """Up to `n` idle cores' tokens, without waiting; how many were taken (give them back)."""
    got = 0
    while got < n and _spare.acquire(blocking=False):
        got += 1
    return got


def give_back(n: int) -> None:
    for _ in range(n):
        _spare.release()


def map_spare(fn: Callable[[T], R], items: Iterable[T]) -> list[R]:
    """[fn(x) for x in items], in order, on this thread plus one per idle core (up to one per item)."""
    items = list(items)
    extra = take_spare(min(len(items), CORES) - 1) if len(items) > 1 else 0
    if extra == 0:
        return [fn(x) for x in items]
    try:
        with ThreadPoolExecutor(extra + 1, thread_name_prefix="spare") as ex:
            return list(ex.map(fn, items))
    finally:
        give_back(extra)


def spread(items: Sequence[T], work: Callable[[T], R], threads: int, order: Sequence[int] | None = None) -> list[R]:
    """[work(x) for x in items] on up to `threads` threads (this one and idle cores), each taking
    the next item in `order` (default: as given; costly first balances best) until none is left.
    A thread that runs out gives its core back at once, so a split stage of the last items can
    use it. The first exception is raised here, after the others' items finished; no new item
    starts after it."""
    n = min(int(threads), len(items))
    queue = list(range(len(items)) if order is None else order)
    results: list = [None] * len(items)
    if n <= 1:
        for i in queue:
            results[i] = work(items[i])
        return results
    errors: list[BaseException] = []
    lock = threading.Lock()

    def drain() -> None:
        while True:
            with lock:
                if errors or not queue:
                    return
                i = queue.pop(0)
            try:
                results[i] = work(items[i])
            except BaseException as e:  # noqa: BLE001 - raised again in the caller
                with lock:
                    errors.append(e)
                return

    def worker() -> None:
        try:
            drain()
        finally:
            give_back(1)

    helpers = [threading.Thread(target=worker, name=f"object-{k}") for k in range(take_spare(n - 1))]
    for h in helpers:
        h.start()
    drain()
    give_back(1)  # this thread's core is idle while it waits: lend it to the helpers' split stages
    for h in helpers:
        h.join()
    _spare.acquire()  # and take it back
    if errors:
        raise errors[0]
    return results
