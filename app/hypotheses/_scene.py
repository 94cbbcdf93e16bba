"""The observation as the hypothesis generators see it: points with camera-facing normals.

Computed once per frame and shared by PPF, SIFT and ICP (normals of the full-resolution depth
image, points at a pixel stride).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.types import RGBDFrame
from app.geometry.depth import depth_to_points, normals_from_depth


@dataclass(frozen=True)
class SceneCloud:
    points: np.ndarray
    """(N, 3) float32 camera-frame points with a defined normal."""
    normals: np.ndarray
    """(N, 3) float32 unit normals, oriented to the camera."""
    normal_image: np.ndarray
    """(H, W, 3) float32 per-pixel normals (zeros where undefined)."""


def scene_cloud(frame: RGBDFrame, stride: int = 2, normal_step: int = 5) -> SceneCloud:
    """Points (every `stride`-th pixel) and normals of `frame`; raises AppError on empty depth.

    `normal_step`: pixel distance of the central differences of `normals_from_depth` (larger =
    smoother normals under sensor noise). 5 by measurement: it doubled PPF oracle recall on the
    stereo-like depth noise of `synth --preset ycbv-like` (docs/notes/hypotheses.md).
    """
    frame.check_depth()
    K = frame.K
    N = normals_from_depth(frame.depth, K, step=normal_step)
    pts, px = depth_to_points(frame.depth, K, stride=stride)
    n = N[px[:, 1], px[:, 0]]
    ok = np.abs(n).sum(1) > 0
    return SceneCloud(pts[ok], n[ok].astype(np.float32), N)
