"""OpenCV's `cv2.ppf_match_3d` PPF detector, wrapped for comparison with ours (not for production).

Equal sampling: the detector trains with the same relative sampling and distance steps as ours
(OpenCV takes them relative to the model's bounding-box extents, we to its diameter), and it is
fed the same camera-facing, plane-removed scene cloud; its scene quantisation step is set so the
cell equals our scene voxel along the scene's largest extent (OpenCV samples the scene relative to
the scene's bounding box and allocates a dense grid, so the step is kept >= 0.008). The reference
points are every `ref_step`-th, as ours.
"""

from __future__ import annotations

import time

import numpy as np

from app.core.types import SOURCE_OTHER, ObjectModel, PoseHypotheses, RGBDFrame
from app.hypotheses._scene import SceneCloud, scene_cloud
from app.hypotheses.plane import without_plane
from app.hypotheses.ppf_features import normal_aware_downsample


def train_opencv_ppf(model: ObjectModel, sampling: float = 0.05, dist_step: float = 0.05):
    """A trained `cv2.ppf_match_3d_PPF3DDetector` (training time is in `.train_s`)."""
    import cv2

    t0 = time.perf_counter()
    det = cv2.ppf_match_3d_PPF3DDetector(sampling, dist_step)
    det.trainModel(np.hstack([model.points, model.normals]).astype(np.float32))
    return det, time.perf_counter() - t0


def opencv_ppf_hypotheses(
    frame: RGBDFrame,
    detector,
    model: ObjectModel,
    top_k: int = 100,
    sampling: float = 0.05,
    ref_step: int = 5,
    remove_plane: bool = True,
    depth_stride: int = 2,
    scene: SceneCloud | None = None,
    seed: int = 0,
    profile: dict | None = None,
) -> PoseHypotheses:
    """OpenCV's top `top_k` poses by its vote count (source SOURCE_OTHER)."""
    prof = profile if profile is not None else {}
    t0 = time.perf_counter()
    if scene is None:
        scene = scene_cloud(frame, stride=depth_stride)
    pts, nrm = scene.points, scene.normals
    vox = sampling * model.diameter
    if remove_plane and len(pts) > 100:
        pts, nrm, _ = without_plane(pts, nrm, vox, seed)
    sp, sn = normal_aware_downsample(pts.astype(np.float64), nrm.astype(np.float64), vox, normal_bins=0)
    if len(sp) < 10:
        return PoseHypotheses.empty()
    extent = float((sp.max(0) - sp.min(0)).max())
    rel = max(0.008, vox / max(extent, 1e-6))
    pc = np.hstack([sp, sn]).astype(np.float32)
    t1 = time.perf_counter()
    results = detector.match(pc, 1.0 / ref_step, rel)
    t2 = time.perf_counter()
    prof.update(scene_s=t1 - t0, match_s=t2 - t1, n_scene=len(sp), n_results=len(results))
    results = sorted(results, key=lambda r: -r.numVotes)[:top_k]
    if not results:
        return PoseHypotheses.empty()
    T = np.stack([np.asarray(r.pose, dtype=np.float64) for r in results])
    votes = np.array([float(r.numVotes) for r in results])
    return PoseHypotheses(T, votes, np.full(len(T), SOURCE_OTHER, dtype=np.int8))
