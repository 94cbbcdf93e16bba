"""One torch intra-op thread around runs of many tiny ops.

Farthest point sampling and the fast path's loops are hundreds of small sequential ops; with
intra-op parallelism each one ends in a barrier that costs more than the op, and on a shared,
oversubscribed CPU one descheduled thread stalls every barrier (docs/notes/scorer.md).
"""

from __future__ import annotations

import torch


class single_threaded_ops:
    """Context: torch intra-op threads = 1, restored on exit."""

    def __enter__(self):
        self.n = torch.get_num_threads()
        torch.set_num_threads(1)

    def __exit__(self, *exc):
        torch.set_num_threads(self.n)
