"""Mesh files the simulator writes for itself: textured quads (table, walls, the scan board) and
the on-disk cache that builds each such mesh once per machine."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from app.sim.catalog import default_cache_dir
from app.sim.procedural import export_obj


def write_quad_obj(out_dir: Path, name: str, size_xy: tuple[float, float], texture: np.ndarray,
                   uv_repeat: float | tuple[float, float] = 1.0) -> Path:
    """A textured rectangle in the z = 0 plane, centred, normal +z, image row 0 at +y, column 0 at -x."""
    import trimesh
    from PIL import Image

    sx, sy = size_xy[0] / 2, size_xy[1] / 2
    v = np.array([[-sx, -sy, 0], [sx, -sy, 0], [sx, sy, 0], [-sx, sy, 0]], dtype=np.float64)
    uv = np.array([[0, 0], [1, 0], [1, 1], [0, 1]], dtype=np.float64) * np.asarray(uv_repeat, dtype=np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    mesh = trimesh.Trimesh(v, f, visual=trimesh.visual.TextureVisuals(uv=uv, image=Image.fromarray(texture)),
                           process=False)
    return export_obj(mesh, texture, out_dir, name)


def cached_mesh(key: str, build, cache_dir: Path | None = None) -> Path:
    """CACHE/key/<obj> made once by `build(folder) -> obj path`, safe against concurrent builders."""
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = cache / key
    found = sorted(target.glob("*.obj")) if target.is_dir() else []
    if found:
        return found[0]
    cache.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{key}.", dir=cache))
    name = build(tmp).name
    try:
        os.replace(tmp, target)
    except OSError:
        shutil.rmtree(tmp, ignore_errors=True)
    return target / name
