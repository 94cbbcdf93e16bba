"""The scan-to-grasp demo's stages, each a plain function over plain data.

scan -> register -> (scenes: estimate + grasp) -> summary. `run_demo.py` chains them and owns
the run folder; nothing here knows about the command line.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.bop import io as bio
from app.bop.dataset import load_scene_frame
from app.core.errors import AppError
from app.estimation.scene_estimate import estimate_scene
from app.evaluation.metrics import mssd, symmetry_transforms
from app.geometry.depth import depth_at_points
from app.geometry.transforms import rotate_vectors, rotation_error_deg, transform_points
from app.library.library import ObjectLibrary
from app.registration import register_object
from app.studies.grasp_trials import CellConfig, convex_hull_surface, run_trial, simulator_grasps
from reconstruction.sim_scan import ScanOutcome, reconstruct_scan, scan_chamfer_mm, simulate_scan  # noqa: F401 - the demo's scan stage

MESH_FORMATS = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
BOP_THRESHOLDS = np.arange(0.05, 0.51, 0.05)


@dataclass
class SceneOutcome:
    scene: int
    estimate: object | None
    frame: object
    T_cam_obj_gt: np.ndarray | None
    pose_error: dict
    grasp: dict = field(default_factory=dict)
    T_world_cam: np.ndarray | None = None
    trace: dict = field(default_factory=dict)
    """The grasp trial's trace (chosen grasp T_world_grasp, opening, end-effector path)."""


# ----------------------------------------------------------------------------- scan
def check_mesh_file(path: Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise AppError(f"mesh file {path} does not exist")
    if path.suffix.lower() not in MESH_FORMATS:
        raise AppError(f"unknown mesh format '{path.suffix}' for {path}; use one of {', '.join(MESH_FORMATS)}")
    return path


# ----------------------------------------------------------------------------- register
def register(mesh_path: Path, name: str, library: Path):
    report = register_object(mesh_path, name, library, force=True, progress=True)
    return ObjectLibrary(library).load(name), report


# ----------------------------------------------------------------------------- pose quality
def mssd_recall(model, T_est: np.ndarray | None, T_gt: np.ndarray) -> tuple[float | None, float]:
    """(MSSD in metres, recall over the BOP thresholds 0.05..0.5 x diameter) of one estimate."""
    if T_est is None:
        return None, 0.0

    e = mssd(T_est, T_gt, model.points.astype(np.float64), symmetry_transforms(model.symmetries))
    return e, float(np.mean(e < BOP_THRESHOLDS * model.diameter))


def pose_error_dict(model, T_est, T_gt) -> dict:
    if T_est is None or T_gt is None:
        return {"mssd_mm": None, "mssd_recall": 0.0 if T_gt is not None else None, "te_mm": None, "re_deg": None}
    e, rec = mssd_recall(model, T_est, T_gt)
    return {"mssd_mm": e * 1000, "mssd_recall": rec,
            "te_mm": float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]) * 1000),
            "re_deg": float(rotation_error_deg(T_est[:3, :3], T_gt[:3, :3]))}


def fit_share(frame, model, T_cam_obj, tol: float = 0.01) -> float:
    """Share of camera-facing model points that land in the image on observed depth within `tol`.

    Off-image points count as not fitting, so this is also how much of the object is in view
    (the BOP targets rule keeps instances with at least 10 % visible).
    """
    p = transform_points(T_cam_obj, model.points)
    n = rotate_vectors(T_cam_obj, model.normals)
    facing = (p[:, 2] > 0) & (np.sum(n * p, axis=1) < 0)
    if not facing.any():
        return 0.0
    d = depth_at_points(p, frame.depth, frame.K)
    return float(np.sum(facing & (d > 0) & (np.abs(d - p[:, 2]) < tol)) / facing.sum())


# ----------------------------------------------------------------------------- scenes
def simulated_scenes(obj, n_scenes: int, seed: int, scorer, method: str = "both+zephyr", sim_spec=None,
                     T_sim_obj: np.ndarray | None = None, min_visible: float = 0.1,
                     progress: bool = True, config=None) -> list[SceneOutcome]:
    """Cluttered simulated scenes with the object: estimate its pose, then grasp from that pose.

    `sim_spec` / `T_sim_obj`: the body the simulator drops (the real object behind a scan) and
    the pose of the library object's frame in it; default: the library mesh itself. A scene where
    the camera sees less than `min_visible` of the object (BOP's visib_fract) is drawn again by
    the trial itself (`CellConfig.min_visib_fract`), as in `python -m app grasp`. `config`: the
    estimator's `EstimatorConfig`; a pose that is not found (confidence under its
    `confidence.min_confidence`) is not grasped (`run_trial`).

    Grasps: the library's annotations that hold on the convex hull (the simulator's collision
    shape) plus those annotated on the hull, as `python -m app grasp` does by default.
    """
    from tqdm import tqdm

    grasps = simulator_grasps(obj, seed)
    if not grasps:
        raise AppError(f"object '{obj.name}' has no feasible grasp for the Panda's 8 cm opening")
    hull = convex_hull_surface(obj.mesh, seed)
    outcomes = []
    bar = tqdm(total=n_scenes, desc="scenes: estimate + grasp", disable=not progress)
    cell = CellConfig(min_visib_fract=min_visible)
    for i in range(n_scenes):
        seen = {}

        def observe(frame, estimate, T_cam_obj_gt, T_world_cam, _seen=seen):
            _seen.update(frame=frame, estimate=estimate, gt=T_cam_obj_gt, T_world_cam=T_world_cam)

        rec = run_trial(obj, grasps, i, seed, "estimated", cell=cell, scorer=scorer, hull_surface=hull,
                        method=method, observe=observe, sim_spec=sim_spec, T_sim_obj=T_sim_obj, trace=True,
                        config=config)
        est = seen.get("estimate")
        T_est = est.T_cam_obj if est is not None else None
        err = pose_error_dict(obj.model, T_est, seen.get("gt"))
        g = {"outcome": rec.outcome, "success": bool(rec.success), "lifted_m": rec.lifted_m, "time_s": rec.time_s,
             "message": rec.message}
        outcomes.append(SceneOutcome(i, est, seen.get("frame"), seen.get("gt"), err, g, seen.get("T_world_cam"),
                                     rec.trace or {}))
        bar.update(1)
    bar.close()
    return outcomes


def user_scenes(scene_dir: Path, obj, scorer, method: str, min_fit: float, progress: bool = True,
                config=None) -> list[SceneOutcome]:
    """The user's own cluttered frames (one BOP scene folder): estimate in each (`config`: the
    estimator's `EstimatorConfig`)."""
    from tqdm import tqdm

    scene_dir = Path(scene_dir)
    if not (scene_dir / "scene_camera.json").is_file():
        raise AppError(f"{scene_dir} is not a BOP scene folder (no scene_camera.json with cam_K and depth_scale)")
    cams = bio.load_scene_camera(scene_dir / "scene_camera.json")
    outcomes = []
    for im_id in tqdm(sorted(cams), desc="scene frames: estimate", disable=not progress):
        frame = load_scene_frame(scene_dir, im_id, cams)
        est = estimate_scene(frame, [obj], method, scorer=scorer, config=config)[obj.name]
        if est is not None and fit_share(frame, obj.model, est.T_cam_obj) < min_fit:
            est = None
        outcomes.append(SceneOutcome(im_id, est, frame, None, pose_error_dict(obj.model, None, None)))
    if all(o.estimate is None for o in outcomes):
        raise AppError(f"object '{obj.name}' was not found in any frame of {scene_dir} "
                       f"(no pose with at least {min_fit:.0%} of its visible surface on the observed depth)")
    return outcomes
