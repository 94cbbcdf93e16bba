"""ICP refinement of a pose on the observed depth near the projected model (Open3D).

The reference refines with point-to-point ICP (1 cm correspondences) on the depth inside the
projected model's enlarged box. We do the same crop, use the camera-visible model points as the
source, and default to point-to-plane with a Tukey kernel (robust to the table and neighbours in
the box) in two stages (2.5x then 1x the correspondence distance) so a 1-2 cm start converges.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from app.core.errors import AppError
from app.core.types import ObjectModel, RGBDFrame
from app.geometry.depth import backproject_pixels, depth_at_points, project
from app.geometry.threads import one_open3d_thread


@dataclass(frozen=True)
class IcpResult:
    T_cam_obj: np.ndarray
    """(4, 4) refined pose."""
    fitness: float
    """Share of source (visible model) points with a scene point within the final distance."""
    rmse: float
    """RMS distance of those inlier correspondences, metres."""
    converged: bool
    """True when one more iteration moves the pose by less than `refine_pose`'s `settled` and fitness > 0."""


ICP_METHODS = ("point_to_plane", "generalized", "point_to_point")


def _crop_scene(frame: RGBDFrame, model: ObjectModel, T: np.ndarray, margin: float, stride: int, depth_margin: float):
    """Back-projected depth pixels inside the enlarged box of the projected model and its depth range."""
    K = frame.K
    H, W = frame.depth.shape
    x = model.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    z = x[:, 2]
    front = z > 1e-3
    if front.sum() < 3:
        return np.zeros((0, 3))
    u, v = project(x[front], K).T
    du, dv = (u.max() - u.min()) * margin + 3, (v.max() - v.min()) * margin + 3
    u0, u1 = int(max(0, np.floor(u.min() - du))), int(min(W, np.ceil(u.max() + du) + 1))
    v0, v1 = int(max(0, np.floor(v.min() - dv))), int(min(H, np.ceil(v.max() + dv) + 1))
    if u1 <= u0 or v1 <= v0:
        return np.zeros((0, 3))
    d = frame.depth[v0:v1:stride, u0:u1:stride]
    vv, uu = np.nonzero((d > 0) & (d > z.min() - depth_margin) & (d < z.max() + depth_margin))
    zz = d[vv, uu].astype(np.float64)
    uu = uu * stride + u0
    vv = vv * stride + v0
    return backproject_pixels(uu, vv, zz, K)


def _seen(frame: RGBDFrame, model: ObjectModel, T: np.ndarray, occlusion: float | None) -> np.ndarray:
    """(N,) the model points ICP pairs at pose T: facing the camera and, with `occlusion`, seen
    (see `refine_pose`); every point where fewer than 10 qualify (a pose over nothing: the
    facing ones, else all)."""
    x = model.points.astype(np.float64) @ T[:3, :3].T + T[:3, 3]
    vis = np.einsum("ij,ij->i", model.normals.astype(np.float64) @ T[:3, :3].T, x) < 0
    if occlusion is not None:
        z = depth_at_points(x, frame.depth, frame.K)
        seen = vis & (z > 0) & (z > x[:, 2] - occlusion)
        if seen.sum() >= 10:
            return seen
    if vis.sum() < 10:
        vis[:] = True
    return vis


def refine_pose(
    frame: RGBDFrame,
    model: ObjectModel,
    T_cam_obj: np.ndarray,
    max_corr: float = 0.01,
    method: str = "point_to_plane",
    iterations: int = 20,
    coarse_factor: float = 2.5,
    box_margin: float = 0.15,
    stride: int = 2,
    occlusion: float | None = None,
    block: int = 5,
    settled: tuple[float, float] = (5e-4, 0.1),
    profile: dict | None = None,
) -> IcpResult:
    """Refine `T_cam_obj` by ICP of the visible model points onto the nearby observed depth.

    `method`: "point_to_plane" (Tukey kernel, default), "generalized" (Open3D's generalized ICP,
    plane-to-plane: each pair weighed by both surfaces' local covariances) or "point_to_point"
    (the reference). Why generalized: point-to-plane pairs slide along a rounded surface (the
    demo's duck), and from right starts it walked away where plane-to-plane held
    (docs/notes/hypotheses.md, twenty-eighth session).
    `max_corr` is the final correspondence distance in metres; a first stage uses
    `coarse_factor` x that. When no usable depth lies near the pose the input pose is returned
    with fitness 0 and converged False (a wrong hypothesis, not an error).

    `occlusion`: the source is the model points the camera can see at the current pose:
    facing it, on the image, over observed depth no nearer than the point by more than
    `occlusion` x the stage's correspondence distance; chosen again every `block` iterations.
    Why: points behind an occluder pair with its surface and drag the pose away from a right
    start (docs/notes/hypotheses.md, twenty-seventh session). None (default): the facing points,
    chosen once, as the reference does. `settled` (metres, degrees): one more iteration moves
    the pose by less than this, or it is not `converged`.
    """
    import open3d as o3d

    reg = o3d.pipelines.registration
    # generalized ICP makes each cloud's covariances from normals of its 20 nearest neighbours
    # when the cloud has none; made here once, not in every stage's call: the same poses to the bit
    neighbours = o3d.geometry.KDTreeSearchParamKNN(20)
    if method not in ICP_METHODS:
        raise AppError(f"unknown ICP method {method!r}; use one of {', '.join(ICP_METHODS)}")
    frame.check_depth()
    prof = profile if profile is not None else {}
    t0 = time.perf_counter()
    T = np.asarray(T_cam_obj, dtype=np.float64)
    scene = _crop_scene(frame, model, T, box_margin, stride, max(coarse_factor * max_corr, 0.1 * model.diameter))
    points = model.points.astype(np.float64)

    def source(T, dist):
        vis = _seen(frame, model, T, None if occlusion is None else occlusion * dist)
        cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points[vis]))
        if method == "generalized":  # its covariances, once for every stage (as the call would make them)
            with one_open3d_thread():
                cloud.estimate_normals(neighbours)
        return cloud, int(vis.sum())

    dists = ([coarse_factor * max_corr] if coarse_factor > 1 else []) + [max_corr]
    src, n_model = source(T, dists[0])
    prof.update(crop_s=time.perf_counter() - t0, n_scene=len(scene), n_model=n_model)
    if len(scene) < 10:
        return IcpResult(T.copy(), 0.0, float("inf"), False)
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(scene))
    t1 = time.perf_counter()
    if method == "point_to_plane":
        tgt.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=max(0.01, 3 * max_corr), max_nn=20))
        tgt.orient_normals_towards_camera_location(np.zeros(3))
    elif method == "generalized":
        with one_open3d_thread():
            tgt.estimate_normals(neighbours)
    prof["normals_s"] = time.perf_counter() - t1

    def est(dist):
        if method == "point_to_plane":
            return reg.TransformationEstimationPointToPlane(reg.TukeyLoss(k=dist))
        if method == "generalized":
            return reg.TransformationEstimationForGeneralizedICP(kernel=reg.TukeyLoss(k=dist))
        return reg.TransformationEstimationPointToPoint()

    register = reg.registration_generalized_icp if method == "generalized" else reg.registration_icp

    steps = [iterations] if occlusion is None else [block] * (iterations // block) + [iterations % block] * bool(iterations % block)
    cur = T
    with one_open3d_thread():  # the threaded reduction is not reproducible
        for k, (dist, n) in enumerate((dist, n) for dist in dists for n in steps):
            if k and occlusion is not None:
                src = source(cur, dist)[0]  # the points seen where the pose is now
            crit = reg.ICPConvergenceCriteria(relative_fitness=1e-6, relative_rmse=1e-6, max_iteration=n)
            cur = register(src, tgt, dist, cur, est(dist), crit).transformation
        final = register(src, tgt, max_corr, cur, est(max_corr), reg.ICPConvergenceCriteria(max_iteration=1))
    step = np.linalg.inv(cur) @ final.transformation
    ang = np.degrees(np.arccos(np.clip((np.trace(step[:3, :3]) - 1) / 2, -1, 1)))
    prof["last_step"] = (float(np.linalg.norm(step[:3, 3])), float(ang))
    converged = bool(final.fitness > 0 and prof["last_step"][0] < settled[0] and ang < settled[1])
    prof["icp_s"] = time.perf_counter() - t1
    rmse = float(final.inlier_rmse) if final.fitness > 0 else float("inf")
    return IcpResult(np.asarray(final.transformation).copy(), float(final.fitness), rmse, converged)


def refine_poses(
    frame: RGBDFrame, model: ObjectModel, T_cam_obj: np.ndarray, top_k: int | None = None, **options
) -> list[IcpResult]:
    """`refine_pose` for each of the first `top_k` poses of (M, 4, 4) `T_cam_obj` (all by default).

    One Open3D ICP per pose (each a compiled call; only the short list of finalists is refined).
    """
    T = np.asarray(T_cam_obj, dtype=np.float64).reshape(-1, 4, 4)
    if top_k is not None:
        T = T[:top_k]
    return [refine_pose(frame, model, t, **options) for t in T]
