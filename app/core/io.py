"""Atomic writes: a reader never sees a half-written file or folder presented as complete."""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
import threading
from pathlib import Path
from typing import Iterator

import numpy as np

from app.core.errors import AppError


def _json_default(o):
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o)}")


def ensure_writable_dir(path: Path) -> Path:
    """Create `path` (and parents) or raise a user error saying why it cannot be written."""
    path = Path(path)
    try:
        path.mkdir(parents=True, exist_ok=True)
        # one name per thread: two threads of one process writing into one folder (the
        # objects of a frame, `app.estimation.scene_estimate`) removed each other's probe
        probe = path / f".write_probe_{os.getpid()}_{threading.get_ident()}"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as e:
        raise AppError(f"cannot write to {path}: {e.strerror or e}; choose another output folder") from None
    return path


def atomic_write_bytes(path: Path, data: bytes) -> None:
    path = Path(path)
    ensure_writable_dir(path.parent)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(OSError):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: Path, obj, indent: int | None = 2) -> None:
    atomic_write_text(path, json.dumps(obj, indent=indent, default=_json_default) + "\n")


def to_jsonable(obj):
    """Round-trip through JSON so numpy scalars/arrays become plain Python values."""
    return json.loads(json.dumps(obj, default=_json_default))


@contextlib.contextmanager
def atomic_dir(final: Path, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary sibling folder; rename it to `final` only if the block completes.

    On any exception (Ctrl-C included) the temporary folder is removed, so `final` either does
    not exist or is complete.
    """
    final = Path(final)
    if final.exists() and not overwrite and any(final.iterdir()):
        raise AppError(f"{final} already exists and is not empty; remove it or pass --force")
    ensure_writable_dir(final.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{final.name}.partial.", dir=final.parent))
    try:
        yield tmp
        if final.exists():
            shutil.rmtree(final)
        os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
