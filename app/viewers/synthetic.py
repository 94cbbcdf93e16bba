"""A small synthetic run (a coloured box on a table, scored hypotheses, grasps) for tests and
for trying the viewers without running the estimator.

Rendered by Open3D ray casting so it depends on nothing above `app.core`; the numbers are made
up (hypotheses are GT perturbed by growing noise, scored by minus their error plus noise), but
the shapes and frames are exactly what the estimator writes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.core.types import (
    SOURCE_PPF,
    SOURCE_SIFT,
    CameraIntrinsics,
    Grasp,
    ObjectModel,
    PoseEstimate,
    PoseHypotheses,
    RGBDFrame,
)
from app.geometry.transforms import look_at
from app.viewers.run_folder import save_run_frame

BOX_SIZE = np.array([0.08, 0.05, 0.12])
FACE_RGB = np.array(
    [[230, 60, 40], [40, 160, 60], [40, 90, 220], [240, 200, 40], [200, 60, 200], [40, 200, 200]],
    dtype=np.uint8,
)
PANDA_HOME = np.array([0.0, -0.785, 0.0, -2.356, 0.0, 1.571, 0.785, 0.04, 0.04])


def _rotvec_to_R(rv: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(rv).as_matrix()


def _box_model(spacing: float, rng: np.random.Generator) -> ObjectModel:
    """Points on a jittered grid of `spacing` on each face, like the 7 mm voxel sampling."""
    half = BOX_SIZE / 2
    pts, nrm, col = [], [], []
    for axis in range(3):
        a, b = [i for i in range(3) if i != axis]
        ga = np.arange(-half[a] + spacing / 2, half[a], spacing)
        gb = np.arange(-half[b] + spacing / 2, half[b], spacing)
        A, B = np.meshgrid(ga, gb, indexing="ij")
        n_face = A.size
        for sign in (-1.0, 1.0):
            face = 2 * axis + (sign > 0)
            p = np.zeros((n_face, 3))
            p[:, a], p[:, b] = A.ravel(), B.ravel()
            p[:, [a, b]] += rng.uniform(-0.15, 0.15, size=(n_face, 2)) * spacing
            p[:, axis] = sign * half[axis]
            n = np.zeros((n_face, 3))
            n[:, axis] = sign
            pts.append(p)
            nrm.append(n)
            col.append(np.repeat(FACE_RGB[face][None] / 255.0, n_face, axis=0))
    return ObjectModel(
        name="synthetic_box",
        points=np.concatenate(pts).astype(np.float32),
        normals=np.concatenate(nrm).astype(np.float32),
        colors=np.concatenate(col).astype(np.float32),
        diameter=float(np.linalg.norm(BOX_SIZE)),
    )


def _render(T_world_cam: np.ndarray, T_world_obj: np.ndarray, cam: CameraIntrinsics) -> tuple[np.ndarray, np.ndarray]:
    import open3d as o3d

    box = o3d.geometry.TriangleMesh.create_box(*BOX_SIZE)
    box.translate(-BOX_SIZE / 2)
    box.transform(T_world_obj)
    table = o3d.geometry.TriangleMesh.create_box(1.2, 1.2, 0.01)
    table.translate([-0.1, -0.6, -0.01])
    scene = o3d.t.geometry.RaycastingScene()
    box_id = scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(box))
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(table))
    T_cam_world = np.linalg.inv(T_world_cam)
    rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
        o3d.core.Tensor(cam.K), o3d.core.Tensor(T_cam_world), cam.width, cam.height
    )
    ans = scene.cast_rays(rays)
    t = ans["t_hit"].numpy()
    geom = ans["geometry_ids"].numpy()
    hit = np.isfinite(t)
    r = rays.numpy()
    p_world = r[..., :3] + r[..., 3:] * np.where(hit, t, 0)[..., None]
    depth = np.where(hit, (p_world - T_world_cam[:3, 3]) @ T_world_cam[:3, 2], 0).astype(np.float32)
    # Colours: box faces by the outward normal in the object frame; a checkered table.
    n_world = ans["primitive_normals"].numpy()
    n_obj = n_world @ T_world_obj[:3, :3]
    axis = np.argmax(np.abs(n_obj), axis=-1)
    face = 2 * axis + (np.take_along_axis(n_obj, axis[..., None], -1)[..., 0] > 0)
    checker = ((np.floor(p_world[..., 0] / 0.1) + np.floor(p_world[..., 1] / 0.1)) % 2).astype(bool)
    rgb = np.where(checker[..., None], 200, 150).astype(np.uint8).repeat(3, axis=-1)
    is_box = hit & (geom == box_id)
    rgb[is_box] = FACE_RGB[face[is_box]]
    rgb[~hit] = (40, 40, 50)
    return rgb, depth


def make_synthetic_frame(
    width: int = 160, height: int = 120, n_hyps: int = 30, seed: int = 0, scene_id: int = 0, im_id: int = 0
) -> dict:
    """Everything `save_run_frame` takes, for one synthetic image (a dict of its arguments)."""
    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics.from_fov(width, height, 45.0)
    T_world_obj = np.eye(4)
    T_world_obj[:3, :3] = _rotvec_to_R(np.array([0, 0, rng.uniform(-0.6, 0.6)]))
    T_world_obj[:3, 3] = [0.5 + rng.uniform(-0.03, 0.03), rng.uniform(-0.03, 0.03), BOX_SIZE[2] / 2]
    T_world_cam = look_at([0.5 + 0.45, -0.35, 0.45], T_world_obj[:3, 3])
    rgb, depth = _render(T_world_cam, T_world_obj, cam)
    frame = RGBDFrame(rgb, depth, cam, scene_id, im_id)
    model = _box_model(0.007, rng)
    gt = np.linalg.inv(T_world_cam) @ T_world_obj
    # Hypotheses: GT perturbed by growing noise; the scorer's rating falls with the error.
    mag = np.linspace(0.0, 1.0, n_hyps)
    rv = rng.normal(size=(n_hyps, 3))
    rv *= (mag * 0.8 / np.linalg.norm(rv, axis=1))[:, None]
    dt = rng.normal(size=(n_hyps, 3)) * (mag * 0.04)[:, None]
    from scipy.spatial.transform import Rotation

    dR = Rotation.from_rotvec(rv).as_matrix()
    T = np.repeat(gt[None], n_hyps, axis=0)
    T[:, :3, :3] = gt[None, :3, :3] @ dR
    T[:, :3, 3] += dt
    perm = rng.permutation(n_hyps)
    T, mag = T[perm], mag[perm]
    rating = -3.0 * mag + rng.normal(scale=0.1, size=n_hyps)
    source = np.where(rng.random(n_hyps) < 0.5, SOURCE_PPF, SOURCE_SIFT).astype(np.int8)
    hyps = PoseHypotheses(T, rng.uniform(0, 100, n_hyps), source)
    chosen = int(np.argmax(rating))
    refined = T[chosen].copy()
    refined[:3, 3] = 0.5 * (refined[:3, 3] + gt[:3, 3])
    est = PoseEstimate(
        "synthetic_box",
        refined,
        float(rating[chosen]),
        hyps,
        rating,
        chosen,
        {"ppf": 0.1, "sift": 0.05, "features": 0.02, "scoring": 0.03, "icp": 0.01},
    )
    # Grasps: top-down pinches across the 5 cm side, rotated about the approach axis by 180 deg.
    grasps = []
    for k, dx in enumerate((-0.02, 0.0, 0.02)):
        for flip in (1.0, -1.0):
            G = np.eye(4)
            G[:3, :3] = np.array([[0, flip, 0], [flip, 0, 0], [0, 0, -1.0]]).T
            G[:3, :3] = np.stack([[0, flip, 0], np.cross([0, 0, -1.0], [0, flip, 0]), [0, 0, -1.0]], axis=1)
            G[:3, 3] = [dx, 0.0, BOX_SIZE[2] / 2 - 0.02]
            grasps.append(Grasp(G, 0.06, 0.9 - 0.1 * k))
    traj = PANDA_HOME[None] + np.linspace(0, 1, 20)[:, None] * np.array([0.3, 0.4, 0, 0.3, 0, -0.2, 0, -0.03, -0.03])
    return dict(
        frame=frame,
        model=model,
        estimate=est,
        gt_T_cam_obj=gt,
        grasps=grasps,
        executed_grasp=grasps[0],
        T_world_cam=T_world_cam,
        executed_success=True,
        joint_trajectory=traj,
    )


def make_synthetic_run(
    run_dir: str | Path, n_frames: int = 2, width: int = 160, height: int = 120, n_hyps: int = 30, seed: int = 0
) -> Path:
    """Write `n_frames` synthetic frames into `run_dir` (see `app.viewers.run_folder`)."""
    for i in range(n_frames):
        kw = make_synthetic_frame(width, height, n_hyps, seed + i, scene_id=1, im_id=i)
        save_run_frame(run_dir, **kw)
    return Path(run_dir)
