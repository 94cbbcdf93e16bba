"""TorchScript for the scorer's loops of many small ops, compiled once per process on first use.

A scripted function runs its whole loop without the GIL and without Python between the ops, so
threads that score different objects at once do not wait on each other (docs/notes/scorer.md,
docs/notes/speed.md). Where TorchScript is missing or cannot compile (no source files, e.g. a
zipped install), the same function runs as plain Python: the same results, only slower with
several threads.
"""

from __future__ import annotations

import threading
import warnings

import torch

USE_TORCHSCRIPT = True
"""False: run the loops as plain Python (the fallback; tests compare the two)."""
_SCRIPTED: dict = {}
_SCRIPT_LOCK = threading.Lock()


def scripted(fn):
    """A getter of `fn` compiled by TorchScript on its first call (or of `fn` itself)."""

    def get():
        if not USE_TORCHSCRIPT:
            return fn
        with _SCRIPT_LOCK:
            if fn.__name__ not in _SCRIPTED:
                try:
                    with warnings.catch_warnings():
                        warnings.simplefilter("ignore", DeprecationWarning)
                        _SCRIPTED[fn.__name__] = torch.jit.script(fn)
                except (OSError, RuntimeError, AttributeError) as e:
                    warnings.warn(f"TorchScript unavailable ({type(e).__name__}); the scorer's loops run as "
                                  "plain Python (same scores, slower with several threads)", RuntimeWarning,
                                  stacklevel=2)
                    _SCRIPTED[fn.__name__] = fn
            return _SCRIPTED[fn.__name__]

    get.__wrapped__ = fn
    return get
