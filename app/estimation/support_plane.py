"""The scene's supporting plane, and how far a hypothesis sinks into it.

A pose that puts a box's top face on the table top and the rest of the box inside the table
fits the visible depth and normals as well as a real box would; only the print, if any, says
otherwise. Objects cannot pass through the surface they stand on, so such a pose is physically
impossible. On the ycbv-like benchmark 15 of the 26 final poses that were far (> 5 cm) from
the object while the best hypothesis was near it had more than 5 % of their points over 1 cm
inside the dominant plane, and none of the 587 ground-truth poses of both benchmarks had more
than 2 % (docs/notes/scorer.md, ninth session).

The plane is Open3D's RANSAC plane of the observed points (`app.hypotheses.plane.find_plane`,
the one PPF removes before voting), kept only when it holds >= 20 % of them.
"""

from __future__ import annotations

import numpy as np

from app.core.types import RGBDFrame
from app.geometry.scene import Scene
from app.hypotheses.plane import find_plane

PLANE_VOXEL_M = 0.01
"""Voxel size of the point cloud the plane is fitted to (RANSAC on ~10k points)."""


def support_plane(frame: RGBDFrame | Scene, seed: int = 0) -> np.ndarray | None:
    """(a, b, c, d) with unit normal and the camera on the positive side (d > 0), or None when no
    plane holds a fifth of the observed points. Found once per scene and seed."""
    scene = Scene.of(frame)
    return scene.memo(("support_plane", seed), lambda: _plane(scene, seed))


def _plane(scene: Scene, seed: int) -> np.ndarray | None:
    pts, _ = scene.points(2)
    if len(pts) < 100:
        return None
    plane = find_plane(pts, PLANE_VOXEL_M, seed)
    if plane is None:
        return None
    return -plane if plane[3] < 0 else plane


def plane_penetration(points: np.ndarray, T_cam_obj: np.ndarray, plane: np.ndarray, depth_m: float = 0.01) -> np.ndarray:
    """(M,) share of the model points (N, 3) that each pose (M, 4, 4) puts more than `depth_m`
    on the far side of `plane`: one (M, 3) @ (3, N) product of the plane normal in each
    hypothesis's object frame with the points."""
    T = np.asarray(T_cam_obj, dtype=np.float64)
    n = np.asarray(plane[:3], dtype=np.float64)
    n_obj = np.einsum("mji,j->mi", T[:, :3, :3], n)  # R^T n
    offset = T[:, :3, 3] @ n + float(plane[3])
    dist = n_obj.astype(np.float32) @ np.asarray(points, dtype=np.float32).T + offset[:, None].astype(np.float32)
    return (dist < -depth_m).mean(axis=1)
