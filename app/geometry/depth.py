"""Depth images to points and normals, points to pixels: the camera model, vectorised over pixels."""

from __future__ import annotations

import numpy as np


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) metres -> (H, W, 3) camera-frame points (zeros where depth is 0)."""
    h, w = depth.shape
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    u = np.arange(w, dtype=np.float32)[None, :]
    v = np.arange(h, dtype=np.float32)[:, None]
    z = depth.astype(np.float32)
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=-1)


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (u, v) (centres at integers) at z-depth z -> (..., 3) camera-frame points
    ((u - cx) / fx z, (v - cy) / fy z, z), in the inputs' precision (int pixels and float32 z
    with a float64 K: float64)."""
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)


def valid_pixels(depth: np.ndarray, stride: int = 1, mask: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(v, u) int of the pixels with depth > 0 (and `mask`) on every `stride`-th row and
    column, in row-major order."""
    valid = depth > 0
    if mask is not None:
        valid &= mask
    if stride > 1:
        sub = np.zeros_like(valid)
        sub[::stride, ::stride] = True
        valid &= sub
    return np.nonzero(valid)


def depth_to_points(depth: np.ndarray, K: np.ndarray, stride: int = 1, mask: np.ndarray | None = None):
    """Valid pixels as points. Returns (points (N,3) float32, pixels (N,2) int [u, v])."""
    v, u = valid_pixels(depth, stride, mask)
    z = depth[v, u].astype(np.float32)
    return backproject_pixels(u, v, z, K).astype(np.float32), np.stack([u, v], axis=1)


def normals_from_depth(depth: np.ndarray, K: np.ndarray, step: int = 2, max_rel_jump: float = 0.03,
                       one_sided: bool = False) -> np.ndarray:
    """Per-pixel normals from central differences of back-projected points, oriented to the camera.

    Cross product of the horizontal and vertical tangents (`step` pixels apart): the
    integral-image plane fit of the reference at a fraction of the cost. Pixels whose
    neighbours are missing or jump by more than `max_rel_jump` x depth (occlusion edges) get
    a zero normal, which the features treat as undefined. `one_sided`: where only one neighbour
    of an axis is there (or agrees), its one-sided difference stands in for the central one, so
    a small object's rim beside missing depth keeps its normals (docs/notes/hypotheses.md).
    """
    if one_sided:
        return _normals_one_sided(depth, K, step, max_rel_jump)
    P = backproject(depth, K)
    h, w = depth.shape
    s = step
    N = np.zeros((h, w, 3), dtype=np.float32)
    if h <= 2 * s or w <= 2 * s:
        return N
    c = P[s:-s, s:-s]
    dx = P[s:-s, 2 * s :] - P[s:-s, : -2 * s]
    dy = P[2 * s :, s:-s] - P[: -2 * s, s:-s]
    n = np.cross(dx, dy)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    z = depth[s:-s, s:-s]
    zl, zr = depth[s:-s, : -2 * s], depth[s:-s, 2 * s :]
    zu, zd = depth[: -2 * s, s:-s], depth[2 * s :, s:-s]
    lim = max_rel_jump * z * 2 * s
    ok = (
        (z > 0) & (zl > 0) & (zr > 0) & (zu > 0) & (zd > 0)
        & (np.abs(zr - zl) < lim) & (np.abs(zd - zu) < lim) & (norm[..., 0] > 0)
    )
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-12), 0.0)
    # Orient towards the camera: n . p < 0.
    flip = np.sum(n * c, axis=-1) > 0
    n[flip] *= -1
    N[s:-s, s:-s] = n
    return N


def _normals_one_sided(depth: np.ndarray, K: np.ndarray, s: int, max_rel_jump: float) -> np.ndarray:
    """`normals_from_depth` whose tangents fall back to one side: central difference where both
    neighbours `s` pixels away are there and within the jump limit of this pixel, else the one
    that is (half the baseline, half the limit), else undefined."""
    h, w = depth.shape
    N = np.zeros((h, w, 3), dtype=np.float32)
    if h <= 2 * s or w <= 2 * s:
        return N
    P = backproject(depth, K)
    z = depth.astype(np.float32)
    c, zc = P[s:-s, s:-s], z[s:-s, s:-s]
    lim = max_rel_jump * zc * s

    def tangent(lo, hi):
        (p0, z0), (p1, z1) = lo, hi
        ok0 = (z0 > 0) & (np.abs(z0 - zc) < lim)
        ok1 = (z1 > 0) & (np.abs(z1 - zc) < lim)
        t = np.where((ok0 & ok1)[..., None], p1 - p0, np.where(ok1[..., None], p1 - c, c - p0))
        return t, ok0 | ok1

    tx, okx = tangent((P[s:-s, : -2 * s], z[s:-s, : -2 * s]), (P[s:-s, 2 * s :], z[s:-s, 2 * s :]))
    ty, oky = tangent((P[: -2 * s, s:-s], z[: -2 * s, s:-s]), (P[2 * s :, s:-s], z[2 * s :, s:-s]))
    n = np.cross(tx, ty)
    norm = np.linalg.norm(n, axis=-1, keepdims=True)
    ok = (zc > 0) & okx & oky & (norm[..., 0] > 0)
    n = np.where(ok[..., None], n / np.maximum(norm, 1e-12), 0.0)
    n[np.sum(n * c, axis=-1) > 0] *= -1
    N[s:-s, s:-s] = n
    return N


def project(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) float pixel coordinates (u, v): fx x / z + cx.

    The one projection (`backproject_pixels` inverts it). |z| < 1e-9 is taken as 1e-9 so that
    every pixel is finite; callers keep the points in front (z > their own threshold).
    """
    z = np.where(np.abs(points[..., 2]) < 1e-9, 1e-9, points[..., 2])
    u = K[0, 0] * points[..., 0] / z + K[0, 2]
    v = K[1, 1] * points[..., 1] / z + K[1, 2]
    return np.stack([u, v], axis=-1)


def depth_at_points(points: np.ndarray, depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(N,) the observed depth at the pixel (nearest) each camera-frame point projects to; 0 where
    the point is not in front of the camera, falls off the image or lands on missing depth."""
    h, w = depth.shape
    out = np.zeros(len(points), dtype=np.float64)
    front = np.flatnonzero(points[:, 2] > 0)
    uv = np.round(project(points[front], K)).astype(np.int64)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    out[front[inside]] = depth[uv[inside, 1], uv[inside, 0]]
    return out


def project_homogeneous(points: np.ndarray, K: np.ndarray) -> np.ndarray:
    """`project` as the BOP toolkit writes it (`misc.project_pts`): p K^T, then divided by z.

    A named variant: (fx x + cx z) / z differs from `project`'s fx x / z + cx in the last bits,
    and MSPD (`app.evaluation.metrics.mspd`, the benchmark's AR_MSPD) and the VSD render box use
    these pixels. No guard for z = 0.
    """
    p = points @ np.asarray(K, dtype=np.float64).T
    return p[..., :2] / p[..., 2:3]
