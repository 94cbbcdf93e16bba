"""One Open3D thread around the calls whose result depends on the thread count.

Open3D 0.20 runs ICP's normal equations and RANSAC plane fitting on TBB threads; their
reductions (and RANSAC's shared random stream) are combined in whatever order the threads
finish, so the same input gives a pose that differs in the last bits from run to run, and a
plane that differs between a 1-thread Ray worker and a 2-thread process. A pose must not depend
on the machine it ran on, so these calls run on one thread (ICP costs about 0.6 ms more per call:
docs/notes/determinism.md).
"""

from __future__ import annotations

import contextlib
import threading

_lock = threading.Lock()
_inside = 0
"""Threads inside a one-thread block now; the first sets the limit, the last restores it."""
_before = 0


@contextlib.contextmanager
def one_open3d_thread():
    """Open3D limited to one thread inside the block; the previous limit restored after the
    last concurrent block ends. Blocks on several Python threads run at once (Open3D releases
    the GIL), each call on one Open3D thread. Open3D code outside any block meanwhile runs on
    one thread too: slower, never different."""
    import open3d as o3d  # deferred: open3d takes ~1 s to import and most callers of geometry never need it

    global _inside, _before
    with _lock:
        if _inside == 0:
            _before = o3d.utility.get_max_threads()
            o3d.utility.set_max_threads(1)
        _inside += 1
    try:
        yield
    finally:
        with _lock:
            _inside -= 1
            if _inside == 0:
                o3d.utility.set_max_threads(_before)


open3d_random_stream = threading.Lock()
"""Held from `o3d.utility.random.seed(seed)` to the end of the call that draws from Open3D's one
global random stream (plane RANSAC, feature RANSAC), so that another thread cannot reseed it or
draw from it in between and a seed gives one answer."""
