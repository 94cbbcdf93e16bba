"""Threads for the scoring kernels: one torch intra-op thread around runs of many tiny ops,
job-level Python threads instead, and the scratch buffers those threads reuse.

Farthest point sampling and the fast path's loops are hundreds of small sequential ops; with
intra-op parallelism each one ends in a barrier that costs more than the op, and on a shared,
oversubscribed CPU one descheduled thread stalls every barrier (docs/notes/scorer.md).
"""

from __future__ import annotations

import contextlib
import threading
from concurrent.futures import ThreadPoolExecutor
from typing import Callable, TypeVar

import torch

T = TypeVar("T")


class single_threaded_ops:
    """Context: torch intra-op threads = 1, restored on exit."""

    def __enter__(self):
        self.n = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.n)


class BufferStock:
    """Scratch buffers kept between calls, lent to one worker thread at a time.

    The scoring kernels work through multi-megabyte scratch tensors; a fresh one per call
    page-faults on first touch, which cost more than the kernels on small sets
    (docs/notes/features.md, docs/notes/scorer.md). A worker borrows a buffer that `fits`, or a
    new `make()` one, and gives it back; at most `keep` idle buffers are kept.
    """

    def __init__(self, make: Callable[..., T], keep: int = 8):
        self._make = make
        self._idle: list[T] = []
        self._lock = threading.Lock()
        self._keep = keep

    @contextlib.contextmanager
    def borrowed(self, fits: Callable[[T], bool] = lambda _: True, *make_args):
        with self._lock:
            buf = next((b for b in self._idle if fits(b)), None)
            if buf is not None:
                self._idle.remove(buf)
        buf = buf if buf is not None else self._make(*make_args)
        try:
            yield buf
        finally:
            with self._lock:
                self._idle.append(buf)
                del self._idle[:-self._keep]


def on_threads(work: Callable[[int], T], n: int) -> list[T]:
    """[work(0), ..., work(n - 1)], on n Python threads when n > 1 (torch and OpenCV release
    the GIL inside their ops)."""
    if n <= 1:
        return [work(i) for i in range(n)]
    with ThreadPoolExecutor(n) as ex:
        return list(ex.map(work, range(n)))
