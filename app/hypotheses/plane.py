"""The dominant plane of the scene (the table): removed before PPF voting, since its pairs
would vote for any flat face, and excluded from the re-score, since a pose sunk into the table
with one face flush to it would otherwise fit perfectly.

The plane's points are those within `PLANE_BAND_M` of it, and, where the sensor is noisier than
that band, those within three robust deviations of it whose normal is the plane's: a real
structured-light table at 1-2 m scatters beyond 8 mm, and the flat residue left behind votes
for box faces sunk into the table. The normal keeps the foot of every object standing on it.
"""

from __future__ import annotations

import numpy as np

from app.core.types import RGBDFrame
from app.geometry.depth import backproject
from app.geometry.threads import one_open3d_thread, open3d_random_stream

PLANE_BAND_M = 0.008
"""Points this close to the plane are the plane's, whatever their normal."""
NOISE_SIGMAS = 3.0
"""The noise band's half width, in robust deviations of the plane's own points."""
NOISE_WINDOW_M = 0.03
"""Points this close with the plane's normal measure its noise."""
PARALLEL_COS = 0.9
"""|cos| between a point's normal and the plane's above which the point may be the plane's."""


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
    with one_open3d_thread(), open3d_random_stream:
        o3d.utility.random.seed(seed)
        plane, inl = small.segment_plane(distance_threshold=0.008, ransac_n=3, num_iterations=200)
    if len(inl) < min_share * len(small.points):
        return None
    plane = np.asarray(plane, dtype=np.float64)
    return plane / np.linalg.norm(plane[:3])


def noise_band(dist: np.ndarray, cos: np.ndarray) -> float:
    """Half width of the plane's noise band: `NOISE_SIGMAS` robust deviations (1.4826 MAD) of the
    residuals of the points near it with its normal, or `PLANE_BAND_M` where that is wider."""
    r = dist[(np.abs(dist) < NOISE_WINDOW_M) & (cos > PARALLEL_COS)]
    if len(r) < 50:
        return PLANE_BAND_M
    mad = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    return max(PLANE_BAND_M, NOISE_SIGMAS * mad)


def on_plane(dist: np.ndarray, cos: np.ndarray, band: float) -> np.ndarray:
    """(N,) bool: the plane's points (module docstring) from their signed distances to it and
    the |cos| of their normals' angle to its normal."""
    near = np.abs(dist) <= PLANE_BAND_M
    if band <= PLANE_BAND_M:
        return near
    return near | ((np.abs(dist) < band) & (cos > PARALLEL_COS))


def without_plane(pts: np.ndarray, nrm: np.ndarray, voxel: float, seed: int, plane: np.ndarray | None = None):
    """Drop the dominant plane's points (if there is one); also returns the band used (None
    without a plane), so the re-score's pixel mask takes the same points."""
    if plane is None:
        plane = find_plane(pts, voxel, seed)
    if plane is None:
        return pts, nrm, None
    dist = pts @ plane[:3] + plane[3]
    cos = np.abs(nrm @ plane[:3])
    band = noise_band(dist, cos)
    keep = ~on_plane(dist, cos, band)
    return pts[keep], nrm[keep], band


def plane_pixel_mask(frame: RGBDFrame, plane: np.ndarray | None, normal_image: np.ndarray | None = None,
                     band: float | None = None) -> np.ndarray | None:
    """(H, W) bool: pixels whose back-projected point is the plane's (`on_plane`, with the
    per-pixel normals; within `PLANE_BAND_M` alone without them)."""
    if plane is None:
        return None
    P = backproject(frame.depth, frame.K)
    dist = P @ plane[:3].astype(np.float32) + np.float32(plane[3])
    valid = frame.depth > 0
    if normal_image is None or band is None or band <= PLANE_BAND_M:
        return valid & (np.abs(dist) < PLANE_BAND_M)
    cos = np.abs(normal_image @ plane[:3].astype(np.float32))
    return valid & on_plane(dist, cos, band)
