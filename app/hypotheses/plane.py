"""The dominant plane of the scene (the table): removed before PPF voting, since its pairs
would vote for any flat face, and excluded from the re-score, since a pose sunk into the table
with one face flush to it would otherwise fit perfectly.
"""

from __future__ import annotations

import threading

import numpy as np

from app.core.types import RGBDFrame
from app.geometry.depth import backproject
from app.geometry.threads import one_open3d_thread

_random_stream = threading.Lock()


def find_plane(pts: np.ndarray, voxel: float, seed: int, min_share: float = 0.2) -> np.ndarray | None:
    """Dominant plane (a, b, c, d), unit normal, by RANSAC on a voxel-downsampled copy, or None.

    None when the plane holds fewer than `min_share` of the points (no table in view).
    """
    import open3d as o3d  # deferred: ~1 s to import, and only scenes with a table need it

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    small = pc.voxel_down_sample(max(voxel, 0.005))
    if len(small.points) < 50:
        return None
    # one thread: threaded RANSAC draws depend on the thread count; seed and RANSAC under one
    # lock: Open3D's random stream is global, and another object's thread must not draw from
    # it between the seed and this RANSAC
    with one_open3d_thread(), _random_stream:
        o3d.utility.random.seed(seed)
        plane, inl = small.segment_plane(distance_threshold=0.008, ransac_n=3, num_iterations=200)
    if len(inl) < min_share * len(small.points):
        return None
    plane = np.asarray(plane, dtype=np.float64)
    return plane / np.linalg.norm(plane[:3])


def without_plane(pts: np.ndarray, nrm: np.ndarray, voxel: float, seed: int, plane: np.ndarray | None = None):
    """Drop the points within 8 mm of the dominant plane (if there is one)."""
    if plane is None:
        plane = find_plane(pts, voxel, seed)
    if plane is None:
        return pts, nrm
    keep = np.abs(pts @ plane[:3] + plane[3]) > 0.008
    return pts[keep], nrm[keep]


def plane_pixel_mask(frame: RGBDFrame, plane: np.ndarray | None) -> np.ndarray | None:
    """(H, W) bool: pixels whose back-projected point lies within 8 mm of `plane`."""
    if plane is None:
        return None
    P = backproject(frame.depth, frame.K)
    return (frame.depth > 0) & (np.abs(P @ plane[:3].astype(np.float32) + np.float32(plane[3])) < 0.008)
