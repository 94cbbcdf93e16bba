"""Cluttered table-top scenes and camera orbits, shared by `synth`, grasping and the demo.

`build_clutter_scene(world, targets, distractors, rng)` puts a textured table in the world, drops
the objects from staggered heights with random orientations over a small region and steps the
physics until they rest, so occlusion and contact are real rather than sampled.
`sample_camera_poses` gives OpenCV cameras on a hemisphere looking at the clutter.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from app.geometry.transforms import look_at, make_T, random_rotation
from app.sim.catalog import ObjectSpec, materialize
from app.sim.mesh_files import cached_mesh, write_quad_obj
from app.sim.procedural import _palette, _value_noise
from app.sim.world import load_asset

N_TABLE_VARIANTS = 8


@dataclass
class SceneObject:
    body: int
    spec: ObjectSpec
    mesh_path: Path
    is_target: bool


@dataclass
class ClutterScene:
    objects: list[SceneObject]
    table_body: int
    centre: np.ndarray
    """(3,) world point the clutter is around (on the table top)."""
    settle_steps: int = 0

    @property
    def targets(self) -> list[SceneObject]:
        return [o for o in self.objects if o.is_target]

    def poses(self, world) -> dict[int, np.ndarray]:
        """body -> T_world_obj (mesh frame, metres)."""
        return {o.body: world.object_pose(o.body) for o in self.objects}


def table_mesh(variant: int, cache_dir: Path | None = None, size: tuple[float, float] = (3.0, 3.0)) -> Path:
    """One of N_TABLE_VARIANTS seeded table-top textures on a `size` rectangle (cached)."""
    def build(folder: Path) -> Path:
        rng = np.random.default_rng([777, variant])
        n_px = 512
        base = _palette(rng, 2).astype(np.float32)
        base[0] = base[0] * 0.5 + np.array([150, 120, 90]) * 0.5  # bias towards wood / grey tones
        n = _value_noise(rng, n_px, 5)
        yy = np.mgrid[0:n_px, 0:n_px][0].astype(np.float32) / n_px
        if variant % 2 == 0:  # wood-like grain
            w = 0.5 + 0.5 * np.sin(2 * np.pi * (yy * rng.uniform(6, 14) + 2.0 * n))
        else:  # mottled
            w = n
        tex = (base[0][None, None] * (1 - 0.35 * w[..., None]) + base[1][None, None] * 0.35 * w[..., None]).astype(np.uint8)
        # 10 repeats over 3 m, whatever the size: the same texel size on every table.
        return write_quad_obj(folder, "table", size, tex, uv_repeat=(10.0 * size[0] / 3.0, 10.0 * size[1] / 3.0))

    key = f"table_v2_{variant}" if tuple(size) == (3.0, 3.0) else f"table_v2_{variant}_{size[0]:g}x{size[1]:g}"
    return cached_mesh(key, build, cache_dir)


def add_table(world, rng: np.random.Generator | None = None, cache_dir: Path | None = None, variant: int | None = None,
              size: tuple[float, float] = (3.0, 3.0)) -> int:
    """A static table top at z = 0 (infinite plane collision, a `size` textured visual)."""
    if variant is None:
        variant = int((rng or np.random.default_rng(0)).integers(N_TABLE_VARIANTS))
    return world.add_object(table_mesh(variant, cache_dir, size), np.eye(4), static=True, plane_collision=True,
                            name="table", friction=0.9)


def build_clutter_scene(
    world,
    targets: ObjectSpec | Sequence[ObjectSpec],
    distractors: Sequence[ObjectSpec] = (),
    rng: np.random.Generator | None = None,
    cache_dir: Path | None = None,
    region: float = 0.3,
    table: bool = True,
    max_settle_steps: int = 2400,
    room: bool = False,
) -> ClutterScene:
    """Drop `targets` (annotated) and `distractors` (clutter) onto a table and let them settle.

    Objects start over a disk of diameter `region` centred at the origin, 2-8 cm apart in
    height, with uniform random orientations; any that end more than 0.6 m from the centre
    (rolled off) are removed. Returns the bodies with their specs.

    `room` (app.sim.room) makes the table a finite top on legs in a room with walls and
    clutter at its edges; it draws the table as the plain scene does, so the objects land
    exactly where they would without the room (bar those that end beyond the table's edge,
    which are removed).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    if isinstance(targets, ObjectSpec):
        targets = [targets]
    table_size = (3.0, 3.0)
    if table and room:
        from app.sim.room import ROOM_TABLE_SIZES

        variant = int(rng.integers(N_TABLE_VARIANTS))
        table_size = ROOM_TABLE_SIZES[variant % len(ROOM_TABLE_SIZES)]
        table_body = add_table(world, cache_dir=cache_dir, variant=variant, size=table_size)
    else:
        table_body = add_table(world, rng, cache_dir) if table else -1
    items = [(s, True) for s in targets] + [(s, False) for s in distractors]
    order = rng.permutation(len(items))
    objs: list[SceneObject] = []
    placed: list[tuple[np.ndarray, float, float]] = []  # (xy, radius, z of centre)

    for k in order:
        spec, is_target = items[k]
        mesh = materialize(spec, cache_dir)
        asset = load_asset(str(Path(mesh).resolve()))
        radius = float(np.max(np.linalg.norm(asset.vertices - asset.com, axis=1)))
        ang = rng.uniform(0, 2 * np.pi)
        rr = region / 2 * np.sqrt(rng.uniform())
        xy = np.array([rr * np.cos(ang), rr * np.sin(ang)])
        # Lowest free height over the objects already placed (bounding spheres), so the pile
        # falls only a few centimetres and stays compact.
        z = radius + 0.005
        for pxy, pr, pz in placed:
            if np.linalg.norm(xy - pxy) < pr + radius:
                z = max(z, pz + pr + radius + 0.005)
        placed.append((xy, radius, z))
        R = random_rotation(rng)
        p_com = np.array([xy[0], xy[1], z])
        T = make_T(R, p_com - R @ asset.com)
        body = world.add_object(mesh, T, mass=spec.mass, friction=float(rng.uniform(0.5, 1.0)), name=spec.name)
        objs.append(SceneObject(body, spec, Path(mesh), is_target))
    steps = world.settle(max_steps=max_settle_steps)
    kept = []
    for o in objs:
        t = world.object_pose(o.body)[:3, 3]
        off_table = room and (abs(t[0]) > table_size[0] / 2 or abs(t[1]) > table_size[1] / 2)
        if np.hypot(t[0], t[1]) > 0.6 or t[2] < -0.05 or off_table:
            world.remove(o.body)
        else:
            kept.append(o)
    if room:
        from app.sim.room import add_room

        reach = max((float(np.hypot(*world.object_pose(o.body)[:2, 3])) for o in kept), default=0.0)
        add_room(world, rng, table_size, keep_clear=max(0.3, reach + 0.1), cache_dir=cache_dir)
    return ClutterScene(kept, table_body, np.zeros(3), steps)


def sample_camera_poses(
    rng: np.random.Generator,
    n: int,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    radius: tuple[float, float] = (0.5, 1.2),
    elevation_deg: tuple[float, float] = (30.0, 80.0),
    azimuth_deg: tuple[float, float] = (0.0, 360.0),
    target_jitter: float = 0.03,
    roll_deg: float = 10.0,
    off_centre: tuple[float, float] | None = None,
) -> np.ndarray:
    """(n, 4, 4) T_world_cam of OpenCV cameras on a hemisphere around `target`, looking at it.

    `off_centre` (lo, hi): each camera aims instead at a point a uniform lo-hi fraction of its
    distance to one side of `target`, so that the clutter sits near the image border and
    some objects are cut by it, as in hand-held real frames.
    """
    target = np.asarray(target, dtype=np.float64)
    out = np.zeros((n, 4, 4))
    for i in range(n):
        r = rng.uniform(*radius)
        el = np.deg2rad(rng.uniform(*elevation_deg))
        az = np.deg2rad(rng.uniform(*azimuth_deg))
        eye = target + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        aim = target + rng.uniform(-target_jitter, target_jitter, 3)
        if off_centre is not None:
            side = rng.uniform(0, 2 * np.pi)
            aim = aim + r * rng.uniform(*off_centre) * np.array([np.cos(side), np.sin(side), 0.0])
        T = look_at(eye, aim)
        a = np.deg2rad(rng.uniform(-roll_deg, roll_deg))
        Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        T[:3, :3] = T[:3, :3] @ Rz
        out[i] = T
    return out


def orbit_camera_poses(
    rng: np.random.Generator,
    n: int,
    target: Sequence[float] = (0.0, 0.0, 0.0),
    radius: tuple[float, float] = (0.35, 0.6),
    elevation_deg: tuple[float, float] = (35.0, 70.0),
    target_jitter: float = 0.01,
) -> np.ndarray:
    """(n, 4, 4) a hand-held scan: one loop around `target`, elevation and distance drifting."""
    target = np.asarray(target, dtype=np.float64)
    out = np.zeros((n, 4, 4))
    phase = rng.uniform(0, 2 * np.pi)
    for i in range(n):
        s = i / max(n, 1)
        az = phase + 2 * np.pi * s + rng.normal(0, 0.03)
        el = np.deg2rad(elevation_deg[0] + (elevation_deg[1] - elevation_deg[0]) * (0.5 + 0.5 * np.sin(2 * np.pi * 2 * s)))
        r = radius[0] + (radius[1] - radius[0]) * (0.5 + 0.5 * np.cos(2 * np.pi * 1.5 * s + phase))
        eye = target + r * np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
        out[i] = look_at(eye, target + rng.uniform(-target_jitter, target_jitter, 3))
    return out
