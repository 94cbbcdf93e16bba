"""Room backgrounds for `synth --room`: walls, a floor, table legs and clutter at the table's edges.

Real test frames see a room behind the table: walls and furniture 1-3 m away (far depth that
shadows and range limits act on), boxes, shelves and screens at the table's edges. An endless
table top teaches the scorer none of that. Every part is a static, low-poly, cached box or
quad, so a room adds little render time and no physics.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.geometry.transforms import make_T
from app.sim.mesh_files import cached_mesh, write_quad_obj
from app.sim.procedural import _box, _Builder, _palette, _value_noise, export_obj, make_texture
from app.sim.world import load_asset

TABLE_HEIGHT = 0.75
ROOM_TABLE_SIZES = ((1.2, 0.8), (1.6, 0.9), (1.4, 1.0), (2.0, 1.0))
"""Table tops (x, y metres) of a room, picked by the table's texture variant."""
N_VARIANTS = 6
WALL_SIZE = (7.0, 3.25)
PARTS = ("wall", "floor", "leg", "box", "screen", "shelf")


def _rot_z(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _surface_texture(rng: np.random.Generator, kind: str, size: int = 256) -> np.ndarray:
    """Painted plaster with a poster or window (walls), planks or carpet (floor)."""
    import cv2

    hue = _palette(rng, 1)[0].astype(np.float32)
    n = _value_noise(rng, size, 4)
    if kind == "wall":
        base = 0.35 * hue + 0.65 * rng.uniform(150, 235)
        img = np.clip(base[None, None] + (n[..., None] - 0.5) * 12.0, 0, 255).astype(np.uint8)
        x0, y0 = int(rng.uniform(0.1, 0.6) * size), int(rng.uniform(0.15, 0.45) * size)
        w, h = int(rng.uniform(0.15, 0.35) * size), int(rng.uniform(0.15, 0.35) * size)
        if rng.random() < 0.5:  # a poster
            img[y0:y0 + h, x0:x0 + w] = cv2.resize(make_texture(rng, "label", 128), (w, h))
        else:  # a window: bright, with a frame
            img[y0:y0 + h, x0:x0 + w] = 90
            img[y0 + 3:y0 + h - 3, x0 + 3:x0 + w - 3] = np.clip(rng.uniform(215, 255, 3), 0, 255).astype(np.uint8)
        return img
    base = 0.5 * hue + 0.5 * np.array([120, 95, 70], np.float32)
    yy = np.mgrid[0:size, 0:size][0].astype(np.float32) / size
    if rng.random() < 0.5:  # planks
        w = 0.5 + 0.5 * np.sin(2 * np.pi * (yy * rng.uniform(8, 16) + 1.5 * n))
        w[(np.arange(size) % (size // 8)) < 2] = 1.6
    else:  # carpet
        w = n + 0.4 * rng.random((size, size)).astype(np.float32)
    return np.clip(base[None, None] * (1.1 - 0.35 * w[..., None]), 0, 255).astype(np.uint8)


def _box_obj(folder: Path, name: str, ext, tex: np.ndarray) -> Path:
    b = _Builder()
    _box(b, np.asarray(ext, dtype=np.float64), n_sub=1)
    return export_obj(b.mesh(tex), tex, folder, name)


def room_part(kind: str, variant: int, cache_dir: Path | None = None) -> Path:
    """The cached OBJ of one part variant (box-like parts are centred on their bounding box)."""
    def build(folder: Path) -> Path:
        rng = np.random.default_rng([778, PARTS.index(kind), variant])
        if kind == "wall":
            return write_quad_obj(folder, kind, WALL_SIZE, _surface_texture(rng, "wall"))
        if kind == "floor":
            return write_quad_obj(folder, kind, (10.0, 10.0), _surface_texture(rng, "floor"), uv_repeat=6.0)
        if kind == "leg":
            return _box_obj(folder, kind, (0.05, 0.05, TABLE_HEIGHT), np.full((8, 12, 3), 60 + 25 * variant, np.uint8))
        if kind == "box":  # cardboard or a printed carton
            ext = rng.uniform([0.15, 0.12, 0.1], [0.4, 0.35, 0.35])
            tex = make_texture(rng, "label" if rng.random() < 0.5 else "lowtex", 256)
            return _box_obj(folder, kind, ext, tex)
        if kind == "screen":  # a dark bezel; the front cell (-y face) shows a dim picture
            tex = np.full((128, 192, 3), 25, np.uint8)
            tex[8:56, 136:184] = (make_texture(rng, "pattern", 48).astype(np.float32) * 0.35).astype(np.uint8)
            return _box_obj(folder, kind, (rng.uniform(0.45, 0.65), 0.04, rng.uniform(0.28, 0.4)), tex)
        # shelf: a tall cabinet full of books (bands)
        ext = (rng.uniform(0.6, 1.0), rng.uniform(0.3, 0.4), rng.uniform(1.2, 2.0))
        return _box_obj(folder, kind, ext, make_texture(rng, "bands", 256))

    return cached_mesh(f"room_v1_{kind}_{variant}", build, cache_dir)


def add_room(world, rng: np.random.Generator, table_size: tuple[float, float], keep_clear: float = 0.3,
             cache_dir: Path | None = None) -> list[int]:
    """Floor, legs under the table top (z = 0), four walls 1-3 m from the centre, 2-4 clutter items.

    Boxes and screens stand on the table within 0.12 m of its edge and at least `keep_clear`
    from the centre (clear of the objects); shelves stand against a wall. Returns the bodies.
    """
    def add(kind: str, R: np.ndarray, t) -> int:
        mesh = room_part(kind, int(rng.integers(N_VARIANTS)), cache_dir)
        return world.add_object(mesh, make_T(R, np.asarray(t, dtype=np.float64)), static=True, name=f"room_{kind}")

    hx, hy = table_size[0] / 2, table_size[1] / 2
    bodies = [add("floor", np.eye(3), (0.0, 0.0, -TABLE_HEIGHT))]
    for sx in (-1, 1):
        for sy in (-1, 1):
            bodies.append(add("leg", np.eye(3), (sx * (hx - 0.06), sy * (hy - 0.06), -TABLE_HEIGHT / 2)))
    yaw0 = rng.uniform(0, 2 * np.pi)
    walls = []
    for k in range(4):
        a, dist = yaw0 + k * np.pi / 2, rng.uniform(1.0, 3.0)
        out = np.array([np.cos(a), np.sin(a), 0.0])
        # Quad normal (+z) towards the centre, quad y up.
        R = np.stack([np.cross([0.0, 0.0, 1.0], -out), [0.0, 0.0, 1.0], -out], axis=1)
        bodies.append(add("wall", R, dist * out + [0.0, 0.0, WALL_SIZE[1] / 2 - TABLE_HEIGHT]))
        walls.append((a, dist))
    placed: list[tuple[np.ndarray, float]] = []
    for kind in rng.choice(["box", "box", "screen", "shelf"], size=int(rng.integers(2, 5))):
        mesh = room_part(str(kind), int(rng.integers(N_VARIANTS)), cache_dir)
        v = load_asset(str(Path(mesh).resolve())).vertices
        half = 0.5 * np.ptp(v[:, :2], axis=0)
        r = float(np.hypot(*half))
        for _ in range(20):
            if kind == "shelf":
                a, dist = walls[int(rng.integers(4))]
                along = rng.uniform(-1.5, 1.5)
                xy = (dist - half[1] - 0.02) * np.array([np.cos(a), np.sin(a)]) + along * np.array([-np.sin(a), np.cos(a)])
                yaw, z = a - np.pi / 2, -TABLE_HEIGHT
            else:
                side = int(rng.integers(4))
                inset = rng.uniform(0.0, 0.12) + max(half)
                t = rng.uniform(-1, 1)
                xy = [np.array([hx - inset, t * (hy - inset)]), np.array([-hx + inset, t * (hy - inset)]),
                      np.array([t * (hx - inset), hy - inset]), np.array([t * (hx - inset), -hy + inset])][side]
                yaw, z = np.arctan2(xy[1], xy[0]) - np.pi / 2 + rng.normal(0, 0.2), 0.0
                if np.linalg.norm(xy) - r < keep_clear:
                    continue
            if any(np.linalg.norm(xy - p) < r + pr for p, pr in placed):
                continue
            placed.append((xy, r))
            R = _rot_z(yaw)
            bottom = float(v[:, 2].min())
            bodies.append(world.add_object(mesh, make_T(R, [xy[0], xy[1], z - bottom]), static=True,
                                           name=f"room_{kind}"))
            break
    return bodies
