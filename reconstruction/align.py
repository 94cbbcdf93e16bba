"""Rigid alignment of two partial scans of one object (a two-sided scan's passes).

The object was turned over between the passes, so the board is no common frame: only the
surface both passes saw (the sides) ties them together. Open3D's global registration (FPFH
features, RANSAC on feature matches) finds the rough pose without an initial guess; point-to-
plane ICP refines it. Fitness is the share of the second pass's points that end within `2 x
voxel` of the first pass's surface: an alignment onto the wrong object, or onto too little
shared surface, scores low and is refused rather than fused into a wrong mesh.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Alignment:
    T: np.ndarray
    """T_target_source (4x4): source points into the target's frame."""
    fitness: float
    """Share of source points within `max_distance` of the target after ICP (0-1)."""
    rmse_m: float
    """RMS distance of those inlier pairs (metres)."""
    max_distance_m: float
    ransac_fitness: float


def _cloud(points: np.ndarray, normals: np.ndarray, voxel: float):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    return pc.voxel_down_sample(voxel)


def align_partial_scans(source_pts: np.ndarray, source_nrm: np.ndarray, target_pts: np.ndarray,
                        target_nrm: np.ndarray, voxel: float = 0.002, feature_voxel: float = 0.004,
                        seed: int = 0) -> Alignment:
    """Align the source surface (points with outward normals) onto the target surface.

    The normals must face outwards (as the fused meshes' do): FPFH depends on their sign.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    o3d.utility.random.seed(seed)
    src, tgt = _cloud(source_pts, source_nrm, feature_voxel), _cloud(target_pts, target_nrm, feature_voxel)
    feat = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * feature_voxel, max_nn=100)
    fs, ft = reg.compute_fpfh_feature(src, feat), reg.compute_fpfh_feature(tgt, feat)
    d = 1.5 * feature_voxel
    ransac = reg.registration_ransac_based_on_feature_matching(
        src, tgt, fs, ft, True, d, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
        reg.RANSACConvergenceCriteria(200000, 0.9995))
    src_f, tgt_f = _cloud(source_pts, source_nrm, voxel), _cloud(target_pts, target_nrm, voxel)
    T = ransac.transformation
    for dist in (4 * voxel, 2 * voxel):  # coarse to fine: RANSAC leaves a few mm
        T = reg.registration_icp(src_f, tgt_f, dist, T, reg.TransformationEstimationPointToPlane(),
                                 reg.ICPConvergenceCriteria(max_iteration=60)).transformation
    ev = reg.evaluate_registration(src_f, tgt_f, 2 * voxel, T)
    return Alignment(np.asarray(T).copy(), float(ev.fitness), float(ev.inlier_rmse), 2 * voxel,
                     float(ransac.fitness))


def seen_through(points: np.ndarray, normals: np.ndarray, frames, tol: float = 0.006, window: int = 5,
                 min_frames: int = 2, min_cos: float = 0.5) -> float:
    """Share of `points` that lie in space the `frames` saw to be empty, in `min_frames` or more.

    A correct alignment puts the second pass's surface on the first pass's surface or where the
    first pass could not look (under the object); a wrong one puts some of it in front of what
    the first pass's camera saw, which no fitness on the shared surface reveals (a box slid
    along one of its faces fits as well). `frames`: (depth metres, K, T_cam_points) per frame.
    Only frames that face a point (cosine >= `min_cos` to its outward normal) judge it: along a
    grazing ray a wall a millimetre off looks centimetres deep. The depth is the smallest in a
    `window` neighbourhood, so that silhouettes do not count.
    """
    import cv2

    bad = np.zeros(len(points), np.int32)
    kernel = np.ones((window, window), np.uint8)
    for depth, K, T_cam in frames:
        dmin = cv2.erode(np.where(depth > 0, depth, np.inf).astype(np.float32), kernel)
        pc = points @ T_cam[:3, :3].T + T_cam[:3, 3]
        nc = normals @ T_cam[:3, :3].T
        facing = -np.sum(nc * pc, axis=1) >= min_cos * np.linalg.norm(pc, axis=1)
        idx = np.flatnonzero((pc[:, 2] > 0.05) & facing)
        uv = np.round(pc[idx, :2] / pc[idx, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
        h, w = depth.shape
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx, uv = idx[inside], uv[inside]
        bad[idx] += dmin[uv[:, 1], uv[:, 0]] > pc[idx, 2] + tol
    return float(np.mean(bad >= min_frames)) if len(points) else 0.0
