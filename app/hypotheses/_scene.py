"""The observation as the hypothesis generators see it: points with camera-facing normals.

Computed once per scene (`app.geometry.scene`) and shared by every object's PPF (normals of the
full-resolution depth image, points at a pixel stride).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.types import RGBDFrame
from app.geometry.scene import Scene


@dataclass(frozen=True)
class SceneCloud:
    points: np.ndarray
    """(N, 3) float32 camera-frame points with a defined normal."""
    normals: np.ndarray
    """(N, 3) float32 unit normals, oriented to the camera."""
    normal_image: np.ndarray
    """(H, W, 3) float32 per-pixel normals (zeros where undefined)."""


def scene_cloud(frame: RGBDFrame | Scene, stride: int = 2, normal_step: int = 5, one_sided: bool = False) -> SceneCloud:
    """Points (every `stride`-th pixel) and normals of `frame`; raises AppError on empty depth.
    Made once per scene and parameters: every object of a frame shares it.

    `normal_step`: pixel distance of the central differences of `normals_from_depth` (larger =
    smoother normals under sensor noise; 5 by measurement, docs/notes/hypotheses.md).
    `one_sided`: normals beside missing depth from one-sided differences (`normals_from_depth`).
    """
    scene = Scene.of(frame)
    key = ("scene_cloud", stride, normal_step) + (("one_sided",) if one_sided else ())
    return scene.memo(key, lambda: _cloud(scene, stride, normal_step, one_sided))


def _cloud(scene: Scene, stride: int, normal_step: int, one_sided: bool = False) -> SceneCloud:
    scene.check_depth()
    N = scene.normals(normal_step, one_sided)
    pts, px = scene.points(stride)
    n = N[px[:, 1], px[:, 0]]
    ok = np.abs(n).sum(1) > 0
    return SceneCloud(pts[ok], n[ok].astype(np.float32), N)
