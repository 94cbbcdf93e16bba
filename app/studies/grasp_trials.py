"""Grasp trials: cluttered scene -> camera image -> pose (estimated, PPF-only or ground truth) ->
grasp planned in the robot frame -> executed in PyBullet -> statistics.

Why each trial builds its own world: the clutter is dropped and settled by physics
(app.sim.scenes), the camera renders it without the robot in view, and only then is the Panda
added at its fixed base; the camera's pose relative to the base (`T_base_cam`) is the known
extrinsic, so an estimate T_cam_obj becomes T_base_obj = T_base_cam @ T_cam_obj, exactly as on
a real cell. Planning never sees the target's true pose (grasping.execute).

Scene frame: app.sim puts the table top at z = 0 around the origin; the robot base stands on the
table at `base_xy`, facing +x, so the clutter is 0.35-0.65 m in front of it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.types import CameraIntrinsics, RGBDFrame
from app.geometry.depth import depth_to_points
from app.geometry.pose_error import adds_or_add
from app.geometry.transforms import invert_T, look_at, make_T, rotate_vectors, rotation_error_deg, transform_points
from app.library.library import ObjectLibrary
from app.sim.catalog import ObjectSpec, get_object, list_objects
from app.sim.gt import instance_gt, lone_object_depth
from app.sim.scenes import build_clutter_scene
from app.sim.sensor import SensorModel
from app.sim.world import SimWorld, load_asset
from app.studies.grasp_summary import TrialRecord, summarize
from grasping.annotate import annotate_grasps, grasps_to_arrays
from grasping.execute import ExecConfig, PlanConfig, rehearse_grasp
from grasping.io import library_grasps
from grasping.panda import Panda, pq_to_pose

POSE_SOURCES = ("estimated", "ppf", "gt")
SOURCE_METHOD = {"estimated": "both+zephyr", "ppf": "ppf"}


@dataclass(frozen=True)
class CellConfig:
    """The robot cell: where the base stands and where the camera looks from (base frame)."""

    base_xy: tuple[float, float] = (-0.5, 0.0)
    camera_eye_base: tuple[float, float, float] = (0.85, -0.2, 0.42)
    """Camera position in the robot base frame (metres): across the table from the robot, 0.56 m
    from the clutter (at 0.8 m the estimator often found no correct hypothesis; see the note)."""
    camera_target_base: tuple[float, float, float] = (0.5, 0.0, 0.03)
    width: int = 640
    height: int = 480
    fov_y_deg: float = 45.0
    n_distractors: tuple[int, int] = (2, 4)
    """Inclusive range of clutter objects besides the target."""
    sensor_noise: bool = True
    min_visib_fract: float = 0.1
    """A scene whose target the camera sees less of than this (BOP's `visib_fract`: visible
    share of its silhouette, truncation included) is dropped and drawn again from the next
    sub-seed: the BOP rule for which instances are test targets. Objects roll: over 72 trials
    4 targets ended 0-9 % in view (at the image border or behind a neighbour), and no pose
    estimator can be asked to find those. 0 keeps every first draw."""
    max_redraws: int = 20

    @property
    def T_world_base(self) -> np.ndarray:
        return make_T(np.eye(3), [self.base_xy[0], self.base_xy[1], 0.0])

    @property
    def T_base_cam(self) -> np.ndarray:
        return look_at(np.array(self.camera_eye_base), np.array(self.camera_target_base))


def _scene_spec(obj):
    """Catalogue-style spec that makes the simulator load exactly the library's mesh."""
    mass = 0.2
    try:
        mass = get_object(obj.name).mass
    except AppError:
        pass
    path = Path(obj.mesh_path)
    if path.suffix.lower() != ".obj":
        try:
            return get_object(obj.name)
        except AppError:
            raise AppError(
                f"object '{obj.name}': the simulator needs an OBJ mesh but the library holds {path.name}; "
                "register the object from an OBJ file"
            ) from None
    return ObjectSpec(
        name=obj.name,
        source="folder",
        textured=True,
        params={"path": str(path.resolve()), "scale": [1.0, 1.0, 1.0]},
        split="test",
        mass=mass,
    )


def _distractor_pool(target_name: str):
    return [s for s in list_objects("all") if s.name != target_name and not s.name.startswith("duck")]


def pose_errors(model, T_est: np.ndarray | None, T_gt: np.ndarray) -> dict:
    if T_est is None:
        return {"add_m": None, "te_m": None, "re_deg": None}

    return {
        "add_m": float(adds_or_add(model, T_est[None], T_gt)[0]),
        "te_m": float(np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3])),
        "re_deg": float(rotation_error_deg(T_est[:3, :3], T_gt[:3, :3])),
    }


def run_trial(
    obj,
    grasps,
    scene_index: int,
    seed: int,
    pose_source: str,
    cell: CellConfig = CellConfig(),
    scorer=None,
    plan_cfg: PlanConfig | None = None,
    exec_cfg: ExecConfig | None = None,
    trace: bool = False,
    pose_noise: tuple[float, float] = (0.0, 0.0),
    hull_surface: tuple[np.ndarray, np.ndarray] | None = None,
    method: str | None = None,
    observe=None,
    sim_spec=None,
    T_sim_obj: np.ndarray | None = None,
    config=None,
) -> TrialRecord:
    """One scene, one pose, one grasp attempt.

    `config`: the estimator's `EstimatorConfig` (default: its defaults), seeded per scene. An
    estimate that is not found (confidence under `config.confidence.min_confidence`) is not
    grasped: the trial ends as "not_found", as a robot must not reach for a pose it does not trust.

    `observe`, when given, is called once the pose is known as
    `observe(frame, estimate_or_None, T_cam_obj_gt, T_world_cam)`, so a caller (the demo) can
    keep the observation and the rated hypotheses for pictures and recordings.

    `sim_spec` puts another body than the library's mesh into the scene (the demo: the real
    object, while the library holds its scan); `T_sim_obj` is then the pose of the library
    object's frame in that body's mesh frame, so ground truth and grasps stay in the library's
    frame.

    `pose_noise` (metres, degrees): Gaussian noise added to the pose before planning (per-axis
    translation std, rotation angle std about a random axis through the model's centre), for
    measuring how much pose error the grasps tolerate.
    """
    if pose_source not in POSE_SOURCES:
        raise AppError(f"unknown pose source {pose_source!r}; choose one of {', '.join(POSE_SOURCES)}")
    t0 = time.perf_counter()
    world, scene, frame, rng, redraws, visib = _observed_scene(obj, scene_index, seed, cell, sim_spec)
    with world:
        target = scene.targets[0].body
        T_world_cam = cell.T_world_base @ cell.T_base_cam
        T_world_obj_true = world.object_pose(target) @ (np.eye(4) if T_sim_obj is None else T_sim_obj)
        T_cam_obj_gt = invert_T(T_world_cam) @ T_world_obj_true

        t_est = time.perf_counter()
        if pose_source == "gt":
            T_cam_obj = T_cam_obj_gt
        else:
            from app.estimation.config import EstimatorConfig
            from app.estimation.estimator import estimate_pose

            est = estimate_pose(
                frame,
                obj,
                method if (method and pose_source == "estimated") else SOURCE_METHOD[pose_source],
                scorer=scorer,
                config=(config or EstimatorConfig()).replace(seed=seed + scene_index),
                gt_T_cam_obj=T_cam_obj_gt,  # used by the oracle methods only
            )
            T_cam_obj = None if est is None else est.T_cam_obj
        estimate_s = time.perf_counter() - t_est
        if observe is not None:
            observe(frame, None if pose_source == "gt" else est, T_cam_obj_gt, T_world_cam)
        if T_cam_obj is not None and (pose_noise[0] > 0 or pose_noise[1] > 0):
            T_cam_obj = perturb_pose(T_cam_obj, obj.model.points.mean(axis=0), pose_noise, rng)
        errors = pose_errors(obj.model, T_cam_obj, T_cam_obj_gt)
        base = dict(
            scene=scene_index, seed=seed, pose_error=errors, estimate_s=estimate_s, n_distractors=len(scene.objects) - 1,
            visib_fract=visib, redraws=redraws,
        )
        if T_cam_obj is None:
            return TrialRecord(
                outcome="no_estimate",
                success=False,
                total_s=time.perf_counter() - t0,
                message="the estimator returned no pose",
                **base,
            )
        if pose_source != "gt" and est is not None and not est.found:
            return TrialRecord(
                outcome="not_found",
                success=False,
                total_s=time.perf_counter() - t0,
                message=f"not found: confidence {est.confidence:.2f} under the threshold; no grasp attempted",
                **base,
            )

        # the robot arrives after the picture; grasps move by T_base_cam @ T_cam_obj
        panda = Panda(world.client, cell.T_world_base)
        T_base_obj = cell.T_base_cam @ T_cam_obj
        T_world_obj_est = cell.T_world_base @ T_base_obj
        T_obj_body = invert_T(T_world_obj_true) @ _link_pose(world, target)
        obstacles = [o.body for o in scene.objects if o.body != target] + (
            [scene.table_body] if scene.table_body >= 0 else []
        )
        t_pts = time.perf_counter()
        target_pts, target_nrm, cloud, seen_target = planning_points(obj, frame, T_world_cam, T_world_obj_est,
                                                                     hull_surface)
        t_pts = time.perf_counter() - t_pts
        tr: dict | None = {} if trace else None
        res = rehearse_grasp(
            panda,
            target,
            T_world_obj_est,
            grasps,
            obstacles,
            plan_cfg or PlanConfig(),
            exec_cfg or ExecConfig(),
            T_obj_body,
            trace=tr,
            table_z=0.0 if scene.table_body >= 0 else None,
            target_points=target_pts,
            target_normals=target_nrm,
            obstacle_points=cloud,
            observed_target=seen_target,
            movable=[o.body for o in scene.objects if o.body != target],
        )
        return TrialRecord(
            outcome=res.outcome,
            success=res.success,
            lifted_m=res.lifted_m,
            time_s=t_pts + res.plan_s + res.exec_s,
            total_s=time.perf_counter() - t0,
            grasp_index=res.grasp_index,
            n_reachable=res.n_reachable,
            n_collision_free=res.n_collision_free,
            message=res.message,
            trace=tr or {},
            **base,
        )


def _observed_scene(obj, scene_index: int, seed: int, cell: CellConfig, sim_spec):
    """(open world, scene, frame, rng, redraws, visib_fract): the first draw of scene
    `scene_index` whose target is visible enough (`CellConfig.min_visib_fract`). Draw 0 uses
    the sub-seed [seed, scene_index], so every scene that passes is the scene it always was."""
    camera = CameraIntrinsics.from_fov(cell.width, cell.height, cell.fov_y_deg)
    T_world_cam = cell.T_world_base @ cell.T_base_cam
    sensor = SensorModel() if cell.sensor_noise else SensorModel.noise_free()
    pool = _distractor_pool(obj.name)
    for attempt in range(cell.max_redraws + 1):
        rng = np.random.default_rng([seed, scene_index] + ([attempt] if attempt else []))
        k = int(rng.integers(cell.n_distractors[0], cell.n_distractors[1] + 1))
        distractors = [pool[i] for i in rng.choice(len(pool), size=min(k, len(pool)), replace=False)]
        world = SimWorld()
        try:
            scene = build_clutter_scene(world, sim_spec if sim_spec is not None else _scene_spec(obj), distractors, rng)
            if not scene.targets:  # rolled off the table: draw again
                world.close()
                if attempt == cell.max_redraws:
                    raise AppError(
                        f"scene {scene_index}: the target rolled off the table in all {attempt + 1} draws; try another --seed"
                    )
                continue
            render = world.render(camera, T_world_cam, lighting=sensor.sample_lighting(rng))
            rgb, depth = sensor.apply(render.rgb, render.depth, rng, fx=camera.fx)
            target = scene.targets[0]
            T_cam_mesh = invert_T(T_world_cam) @ world.object_pose(target.body)
            lone = lone_object_depth(load_asset(str(Path(target.mesh_path).resolve())), camera, T_cam_mesh)
            visib = float(instance_gt(lone, camera, render.depth, depth)[0]["visib_fract"])
        except BaseException:
            world.close()
            raise
        if visib >= cell.min_visib_fract or attempt == cell.max_redraws:
            frame = RGBDFrame(rgb=rgb, depth=depth.astype(np.float32), camera=camera, scene_id=scene_index)
            return world, scene, frame, rng, attempt, visib
        world.close()
    raise AssertionError("unreachable")


def planning_points(
    obj,
    frame,
    T_world_cam,
    T_world_obj_est,
    hull_surface=None,
    crop: float = 0.3,
    table_clearance: float = 0.015,
    target_radius: float = 0.02,
):
    """What the planner knows of the scene, world frame: (target points and their outward
    normals at the estimated pose, observed depth points that are neither table nor the
    estimated target, within `crop` m, observed depth points of the estimated target).
    Points lower than `table_clearance` count as table: depth noise (~4 mm at 0.8 m) puts many
    table points a few millimetres up, where the fingertips go. Points within `target_radius` of
    the estimated object count as the object: with a pose error of a centimetre or two the
    object's own surface would otherwise block every grasp of it.

    `hull_surface` (points, normals; object frame) stands in for the target's shape where given
    (the simulator's bodies are convex hulls); otherwise the model points and normals.
    """
    from scipy.spatial import cKDTree

    pts_obj, nrm_obj = (obj.model.points, obj.model.normals) if hull_surface is None else hull_surface
    target = transform_points(T_world_obj_est, np.asarray(pts_obj, dtype=np.float64))
    normals = rotate_vectors(T_world_obj_est, np.asarray(nrm_obj, dtype=np.float64))
    cloud_cam, _ = depth_to_points(frame.depth, frame.K, stride=3)
    cloud = transform_points(T_world_cam, cloud_cam.astype(np.float64))
    centre = T_world_obj_est[:3, 3]
    keep = (cloud[:, 2] > table_clearance) & (np.linalg.norm(cloud - centre, axis=1) < crop)
    cloud = cloud[keep]
    seen = cloud[:0]
    if len(cloud):
        # the observed target lies on the real surface, which can sit deep inside the hull
        near = np.concatenate([target, transform_points(T_world_obj_est, np.asarray(obj.model.points, np.float64))])
        d, _ = cKDTree(near).query(cloud, distance_upper_bound=target_radius)
        seen, cloud = cloud[np.isfinite(d)], cloud[~np.isfinite(d)]
    return target.astype(np.float32), normals.astype(np.float32), cloud.astype(np.float32), seen.astype(np.float32)


def perturb_pose(T: np.ndarray, centre: np.ndarray, noise: tuple[float, float], rng) -> np.ndarray:
    """T with a random rotation about `centre` (object frame) and a translation added."""
    from scipy.spatial.transform import Rotation

    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    R_d = Rotation.from_rotvec(axis * np.radians(rng.normal(0.0, noise[1]))).as_matrix()
    R = T[:3, :3]
    R_new = R_d @ R
    t_new = T[:3, 3] + R @ centre - R_new @ centre + rng.normal(0.0, noise[0], 3)
    return make_T(R_new, t_new)


def _link_pose(world, body: int) -> np.ndarray:
    import pybullet as p

    return pq_to_pose(*p.getBasePositionAndOrientation(body, physicsClientId=world.client))


def convex_hull_surface(mesh, seed: int = 0, n: int = 1500) -> tuple[np.ndarray, np.ndarray]:
    """(points (n + V, 3), outward unit normals) on the mesh's convex hull (object frame): the
    simulated body's shape, its samples' face normals and its vertices' normals."""
    import trimesh

    hull = mesh.convex_hull
    pts, face = trimesh.sample.sample_surface_even(hull, n, seed=seed)
    points = np.concatenate([pts, hull.vertices]).astype(np.float32)
    normals = np.concatenate([hull.face_normals[face], hull.vertex_normals]).astype(np.float32)
    return points, normals


def hull_grasps(obj, seed: int = 0) -> list:
    """Grasps annotated on the convex hull of the object's mesh: the simulator's collision shape.

    Why: app.sim gives every body its convex hull for collision, so grasps on concave parts (a
    mug's rim, a duck's neck) cannot hold there, while a real gripper on the real object could.
    """
    return annotate_grasps(obj.mesh.convex_hull, seed=seed)


def grasps_on_hull(grasps: list, mesh, tol: float = 0.002) -> list:
    """The grasps whose two contacts lie on the mesh's convex hull (within `tol` metres).

    Why: the simulator's bodies collide as convex hulls, so a contact in a concave part (one
    side of a duck's head under its beak, a mug's inner wall) touches nothing there; such grasps
    closed on one side only and were never lifted (5 of 8 ground-truth failures over 216
    trials once the annotation kept every closing direction).
    """
    import trimesh

    if not grasps:
        return []
    T, w, _ = grasps_to_arrays(grasps)
    half = T[:, :3, 0] * (w[:, None] / 2.0)
    contacts = np.concatenate([T[:, :3, 3] + half, T[:, :3, 3] - half])
    inside = trimesh.proximity.signed_distance(mesh.convex_hull, contacts)  # > 0 inside
    ok = np.max(inside.reshape(2, -1), axis=0) <= tol
    return [g for g, k in zip(grasps, ok, strict=True) if k]


def simulator_grasps(obj, seed: int = 0, grasp_set: str = "both") -> list:
    """Grasps for trials in app.sim, best first: the library's ('library'), those annotated on
    the convex hull ('hull'), or the library's that hold on the hull plus the hull's ('both')."""
    if grasp_set not in ("library", "hull", "both"):
        raise AppError(f"grasp set must be library, hull or both, got {grasp_set!r}")
    if grasp_set == "library":
        return list(library_grasps(obj))
    grasps = hull_grasps(obj, seed)
    if grasp_set == "both":
        grasps = grasps_on_hull(list(library_grasps(obj)), obj.mesh) + grasps
    return sorted(grasps, key=lambda g: -g.quality)


def run_trials(
    library_dir,
    object_name: str,
    n_scenes: int,
    pose_source: str,
    seed: int = 0,
    distractors: tuple[int, int] = (2, 4),
    camera_eye=None,
    camera_target=None,
    min_visib_fract: float = 0.1,
    grasp_set: str = "both",
    record: Path | None = None,
    progress: bool = True,
    plan_cfg: PlanConfig | None = None,
    exec_cfg: ExecConfig | None = None,
    pose_noise: tuple[float, float] = (0.0, 0.0),
    scorer_path: Path | None = None,
    method: str | None = None,
    config=None,
) -> dict:
    """`n_scenes` trials of one library object (`config`: see `run_trial`); the summary (`summarize`)."""
    if pose_source not in POSE_SOURCES:
        raise AppError(f"unknown pose source {pose_source!r}; choose one of {', '.join(POSE_SOURCES)}")
    lib = ObjectLibrary(library_dir)
    obj = lib.load(object_name)
    grasps = simulator_grasps(obj, seed, grasp_set)
    if not grasps:
        raise AppError(
            f"object '{object_name}' has no feasible grasp: nothing on it fits the Panda's 8 cm opening "
            "(or every grasp collides with the hand); add grasps by hand with register --grasps FILE"
        )
    cell_kw = {"n_distractors": (int(distractors[0]), int(distractors[1])), "min_visib_fract": float(min_visib_fract)}
    if camera_eye is not None:
        cell_kw["camera_eye_base"] = tuple(float(v) for v in camera_eye)
    if camera_target is not None:
        cell_kw["camera_target_base"] = tuple(float(v) for v in camera_target)
    cell = CellConfig(**cell_kw)
    hull = convex_hull_surface(obj.mesh, seed)
    scorer = None
    if method is not None and pose_source != "estimated":
        raise AppError("--method applies to --pose-source estimated only")
    if pose_source == "estimated" and (method or SOURCE_METHOD["estimated"]).endswith("+zephyr"):
        from app.scoring.weights import load_scorer

        scorer = load_scorer(scorer_path)
    rec, record_note = None, ""
    if record is not None:
        try:
            from app.viewers import rerun_log
        except ImportError:
            rerun_log = None
            record_note = "--record: the rerun recorder (app.viewers.rerun_log) is not available in this version"
        if rerun_log is not None:
            rec = rerun_log.open_recording(record, app_id="zephyr-grasp")
    from tqdm import tqdm

    records = []
    try:
        for i in tqdm(range(n_scenes), desc=f"grasp {object_name} ({pose_source})", disable=not progress):
            r = run_trial(
                obj,
                grasps,
                i,
                seed,
                pose_source,
                cell,
                scorer,
                plan_cfg,
                exec_cfg,
                trace=rec is not None,
                pose_noise=pose_noise,
                hull_surface=hull,
                method=method,
                config=config,
            )
            records.append(r)
            if rec is not None and r.trace.get("T_world_grasp") is not None:
                rerun_log.log_grasp_trial(
                    rec,
                    i,
                    T_world_grasp=r.trace["T_world_grasp"],
                    width=float(r.trace["width"]),
                    success=r.success,
                    ee_trajectory=r.trace.get("ee"),
                    object_trajectory=r.trace.get("object"),
                    candidates_T_world=r.trace.get("candidates"),
                    label=r.outcome,
                )
    finally:
        if rec is not None:
            rerun_log.close(rec)
    summary = summarize(records, pose_source, object_name)
    summary["grasps"] = grasp_set
    summary["method"] = (
        (method or SOURCE_METHOD["estimated"]) if pose_source == "estimated" else SOURCE_METHOD.get(pose_source, "gt")
    )
    summary["pose_noise"] = {"translation_std_m": float(pose_noise[0]), "rotation_std_deg": float(pose_noise[1])}
    summary["n_grasps"] = len(grasps)
    summary["cell"] = {"T_base_cam": cell.T_base_cam.tolist(), "base_xy": list(cell.base_xy),
                       "min_visib_fract": cell.min_visib_fract}
    if record is not None:
        summary["record"] = str(record) if rec is not None else None
        summary["record_note"] = record_note
    return summary
