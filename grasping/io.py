"""Grasp files (contract): a JSON list of {"T_obj_grasp": 4x4, "width": metres, "quality": [0,1]}.

Franka hand convention (approach +z, fingers along +-x), object frame, metres. Reading checks
every entry and names the bad one, so a hand-written file fails with a message, not a traceback.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_json
from app.core.types import Grasp


def save_grasps(path: str | Path, grasps: list[Grasp]) -> None:
    """Write grasps atomically."""
    data = [
        {
            "T_obj_grasp": np.asarray(g.T_obj_grasp, dtype=float).tolist(),
            "width": float(g.width),
            "quality": float(g.quality),
        }
        for g in grasps
    ]
    atomic_write_json(Path(path), data)


def load_grasps(path: str | Path) -> list[Grasp]:
    """Read and validate a grasps JSON; AppError says what is wrong and where."""
    path = Path(path)
    if not path.is_file():
        raise AppError(
            f"grasp file {path} not found; register the object again (python -m app register) "
            "or write the file by hand (a JSON list of {T_obj_grasp, width, quality})"
        )
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise AppError(f"grasp file {path} is not valid JSON ({e}); fix or regenerate it") from None
    if not isinstance(data, list):
        raise AppError(f"grasp file {path} must hold a JSON list of grasps, got {type(data).__name__}")
    grasps = []
    for i, item in enumerate(data):
        where = f"grasp file {path}, entry {i}"
        if not isinstance(item, dict) or "T_obj_grasp" not in item:
            raise AppError(f"{where}: expected an object with T_obj_grasp (4x4), width and quality")
        try:
            T = np.asarray(item["T_obj_grasp"], dtype=np.float64)
            width = float(item.get("width", 0.08))
            quality = float(item.get("quality", 1.0))
        except (TypeError, ValueError):
            raise AppError(f"{where}: T_obj_grasp, width and quality must be numbers") from None
        if T.shape != (4, 4) or not np.all(np.isfinite(T)):
            raise AppError(f"{where}: T_obj_grasp must be a finite 4x4 matrix, got shape {T.shape}")
        R = T[:3, :3]
        if np.abs(R.T @ R - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
            raise AppError(f"{where}: the rotation of T_obj_grasp is not a proper rotation")
        if not 0.0 < width <= 0.08 + 1e-9:
            raise AppError(f"{where}: width {width} m must be in (0, 0.08] (the Panda opens 8 cm)")
        if not 0.0 <= quality <= 1.0:
            raise AppError(f"{where}: quality {quality} must be in [0, 1]")
        grasps.append(Grasp(T_obj_grasp=T, width=width, quality=quality))
    return grasps


def library_grasps(obj) -> list[Grasp]:
    """The grasps registered with a library object (`app.library.LibraryObject`), read once."""
    return obj.extra("grasps.json", "grasps", load_grasps)
