"""Per-instance masks and `scene_gt_info` entries computed the way the BOP toolkit does.

bop_toolkit `scripts/calc_gt_info.py`: render each object *alone* at its GT pose (on a canvas
larger than the image, so truncated parts count), compare with the scene depth for the visible
part (`visib_mode='bop19'`: visible where the object's depth is within `delta` = 15 mm behind
the scene depth, or where the scene depth is missing), and report
bbox_obj / bbox_visib ([x, y, w, h], w = x_max - x_min as `misc.calc_2d_bbox`), px_count_all,
px_count_valid (silhouette pixels with a depth measurement), px_count_visib, visib_fract.

The lone-object render is an Open3D ray cast restricted to the object's projected box: a
5-20 cm object covers a small part of a 640x480 image, so this costs ~1 ms per instance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.types import CameraIntrinsics
from app.geometry.raycast import MeshRaycaster

_RAYCASTERS: dict[str, MeshRaycaster] = {}


def _raycaster(asset) -> MeshRaycaster:
    key = str(asset.path)
    if key not in _RAYCASTERS:
        if len(_RAYCASTERS) > 128:
            _RAYCASTERS.clear()
        _RAYCASTERS[key] = MeshRaycaster(asset.vertices, asset.faces)
    return _RAYCASTERS[key]


@dataclass(frozen=True)
class LoneDepth:
    """Depth of one object alone on a window of the (extended) image plane."""

    depth: np.ndarray
    """(h, w) float32 metres, 0 = not the object."""
    x0: int
    y0: int
    """Image coordinates of the window's top-left pixel (may be negative / beyond the image)."""


def lone_object_depth(asset, camera: CameraIntrinsics, T_cam_obj: np.ndarray, extend: float = 1.0) -> LoneDepth:
    """Ray-cast the object alone over its projected box, clipped to the image grown by
    `extend` x its size on each side (BOP renders truncated objects on a larger canvas)."""
    W, H = camera.width, camera.height
    X0, Y0 = -int(extend * W), -int(extend * H)
    X1, Y1 = W + int(extend * W), H + int(extend * H)
    p = asset.hull @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
    if np.all(p[:, 2] <= 1e-3):
        return LoneDepth(np.zeros((0, 0), np.float32), 0, 0)
    if np.any(p[:, 2] <= 1e-3):
        x0, y0, x1, y1 = X0, Y0, X1, Y1
    else:
        u = camera.fx * p[:, 0] / p[:, 2] + camera.cx
        v = camera.fy * p[:, 1] / p[:, 2] + camera.cy
        x0, x1 = int(np.floor(u.min())) - 1, int(np.ceil(u.max())) + 2
        y0, y1 = int(np.floor(v.min())) - 1, int(np.ceil(v.max())) + 2
        x0, y0, x1, y1 = max(x0, X0), max(y0, Y0), min(x1, X1), min(y1, Y1)
    if x1 <= x0 or y1 <= y0:
        return LoneDepth(np.zeros((0, 0), np.float32), 0, 0)
    K = camera.K.copy()
    K[0, 2] -= x0
    K[1, 2] -= y0
    d = _raycaster(asset).render_depth(K, x1 - x0, y1 - y0, T_cam_obj)
    return LoneDepth(d.astype(np.float32), x0, y0)


def _bbox(ys: np.ndarray, xs: np.ndarray) -> list[int]:
    if xs.size == 0:
        return [-1, -1, -1, -1]
    return [int(xs.min()), int(ys.min()), int(xs.max() - xs.min()), int(ys.max() - ys.min())]


def instance_gt(lone: LoneDepth, camera: CameraIntrinsics, scene_depth: np.ndarray, sensor_depth: np.ndarray,
                delta: float = 0.015) -> tuple[dict, np.ndarray, np.ndarray]:
    """(gt_info entry, mask (H, W) bool, mask_visib (H, W) bool) of one instance.

    `scene_depth` is the depth the visibility is judged on (we pass the noise-free render, as
    BOP does for its synthetic PBR images); `sensor_depth` is the saved depth (px_count_valid).
    """
    W, H = camera.width, camera.height
    mask = np.zeros((H, W), bool)
    visib = np.zeros((H, W), bool)
    d = lone.depth
    if d.size == 0:
        return _info([-1] * 4, [-1] * 4, 0, 0, 0), mask, visib
    ys_all, xs_all = np.nonzero(d > 0)
    px_all = int(ys_all.size)
    bbox_obj = _bbox(ys_all + lone.y0, xs_all + lone.x0)
    # Overlap of the window with the image.
    ix0, iy0 = max(lone.x0, 0), max(lone.y0, 0)
    ix1, iy1 = min(lone.x0 + d.shape[1], W), min(lone.y0 + d.shape[0], H)
    if ix1 > ix0 and iy1 > iy0:
        dw = d[iy0 - lone.y0:iy1 - lone.y0, ix0 - lone.x0:ix1 - lone.x0]
        sc = scene_depth[iy0:iy1, ix0:ix1]
        m = dw > 0
        v = m & ((dw - sc <= delta) | (sc == 0))
        mask[iy0:iy1, ix0:ix1] = m
        visib[iy0:iy1, ix0:ix1] = v
        px_valid = int(np.count_nonzero(sensor_depth[iy0:iy1, ix0:ix1][m] > 0))
    else:
        px_valid = 0
    px_visib = int(np.count_nonzero(visib))
    ys, xs = np.nonzero(visib)
    return _info(bbox_obj, _bbox(ys, xs), px_all, px_valid, px_visib), mask, visib


def _info(bbox_obj, bbox_visib, px_all, px_valid, px_visib) -> dict:
    return {
        "bbox_obj": bbox_obj,
        "bbox_visib": bbox_visib,
        "px_count_all": int(px_all),
        "px_count_valid": int(px_valid),
        "px_count_visib": int(px_visib),
        "visib_fract": float(px_visib / px_all) if px_all > 0 else 0.0,
    }
