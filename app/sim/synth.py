"""`synthesize(preset, out_dir, ...)`: simulated scenes written as a BOP dataset.

Presets (Python objects, not files):
- `lmo-like`: the plain / low-texture TEST objects and the duck, 6-9 per scene, packed tightly
  with 3-5 unannotated training-object distractors (as LM-O's clutter is unannotated) and low
  cameras (elevation 15-45 deg): mean visible fraction ~0.76, a quarter under 0.5.
- `ycbv-like`: the textured TEST objects (printed cans, boxes, a bottle, a mug, a blob, the
  duck), incl. symmetric ones (a banded can, a plain box) whose symmetries go to models_info.
- `train`: TRAINING objects only (procedural train set, pybullet_data train objects and, with
  `objects_dir`, e.g. the YCB folder), for the scorer's training data; split 'train'.
- `train-clutter`: the same objects packed 6-9 to a small region under low cameras, so that
  training sees lmo-like occlusion too; split 'train'.
- `scan`: one object standing on a ChArUco board, the camera orbiting it (48 frames by
  default at 0.35-0.6 m, elevation 35-70 deg); world frame = the board-up frame of
  `app.geometry.board`; camera poses and the board pose are ground truth. `scan_pose`
  'flipped' (upside down) or 'side' drops the object turned over and lets it settle, for the
  second pass of a two-sided scan: its underside, which no camera of an upright scan sees, faces
  up. scene_gt.json holds the settled object pose of every pass.

Layout (docs: ../shared/docs/architecture.md): OUT/models/obj_XXXXXX.ply (mm, vertex colours,
texture PNG beside) + models_info.json; OUT/<split>/<scene:06d>/{rgb,depth,mask,mask_visib}/,
scene_camera.json (cam_K, depth_scale 0.1, cam_R_w2c / cam_t_w2c), scene_gt.json,
scene_gt_info.json, scene_camera_gt.json (T_world_cam, metres); OUT/test_targets_bop19.json;
OUT/objects.json (obj_id -> catalogue name, source mesh, split, symmetries). Everything is
written into a temporary folder and renamed at the end.

Determinism: scene `s` draws everything from `default_rng([seed, s])`, so a dataset depends
only on (preset, seed, sizes), and scene s is the same whatever `scenes` is.
"""

from __future__ import annotations

import dataclasses
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from app.bop import io as bop_io
from app.core.environment import environment
from app.core.errors import AppError
from app.core.io import atomic_dir, atomic_write_json
from app.core.types import CameraIntrinsics
from app.geometry import board as rb
from app.geometry.transforms import invert_T
from app.sim.catalog import ObjectSpec, check_mesh_file, list_objects, materialize, object_symmetries
from app.sim.gt import instance_gt, lone_object_depth
from app.sim.mesh_files import write_quad_obj
from app.sim.scenes import add_table, build_clutter_scene, orbit_camera_poses, sample_camera_poses
from app.sim.sensor import RANDOM_SENSORS, SENSOR_PRESETS, SensorModel, sensor_preset
from app.sim.world import SimWorld, load_asset

DEPTH_SCALE = 0.1
"""BOP depth_scale of our depth PNGs: depth x 0.1 = mm (16 bit -> up to 6.5 m)."""
ABSENT_TARGETS_FILE = "test_targets_absent.json"
"""Side file of `synthesize(absent=N)`: queries for objects that are not in the image, inst_count
0. Beside the BOP targets file, not in it, so BOP tools never see a target with no instance."""
SCAN_POSES = {"upright": 0.0, "side": np.pi / 2, "flipped": np.pi}
"""Rotation (radians, about the object's x axis) before the object is dropped on the scan board."""
PARTS = ("physics", "render", "masks", "noise", "writing")


@dataclass(frozen=True)
class Preset:
    name: str
    targets: Callable[[Path | None], list[ObjectSpec]]
    distractors: Callable[[Path | None], list[ObjectSpec]]
    n_targets: tuple[int, int]
    n_distractors: tuple[int, int]
    region: float
    radius: tuple[float, float] = (0.5, 1.2)
    elevation_deg: tuple[float, float] = (30.0, 80.0)
    split: str = "test"
    images_per_scene: int = 5
    description: str = ""


def _lmo_targets(_d):
    return [s for s in list_objects("test") if not s.textured or s.name == "duck"]


def _ycbv_targets(_d):
    # Textured test objects plus the plain box (YCB-V's wood block / foam brick analogue), so
    # the set has symmetric cans and boxes as YCB-V does.
    return [s for s in list_objects("test") if s.textured or s.name == "test_box_plain_0"]


def _train_distractors(d):
    return list_objects("train", objects_dir=d)


def _train_targets(d):
    return list_objects("train", objects_dir=d)


PRESETS: dict[str, Preset] = {
    "lmo-like": Preset("lmo-like", _lmo_targets, _train_distractors, (6, 9), (3, 5), region=0.14,
                       radius=(0.5, 1.0), elevation_deg=(15.0, 45.0),
                       description="untextured/low-texture test objects, heavy occlusion, distractors"),
    "ycbv-like": Preset("ycbv-like", _ycbv_targets, _train_distractors, (3, 6), (0, 2), region=0.25,
                        description="textured test objects incl. symmetric cans and boxes"),
    "train": Preset("train", _train_targets, lambda d: [], (4, 8), (0, 0), region=0.25, split="train",
                    description="training objects only (procedural + pybullet_data + --objects DIR)"),
    "train-clutter": Preset("train-clutter", _train_targets, lambda d: [], (6, 9), (0, 0), region=0.14,
                            radius=(0.5, 1.0), elevation_deg=(15.0, 45.0), split="train",
                            description="training objects only, packed and occluded like lmo-like"),
    "scan": Preset("scan", lambda d: [], lambda d: [], (1, 1), (0, 0), region=0.0, radius=(0.35, 0.6),
                   elevation_deg=(35.0, 70.0), images_per_scene=48,
                   description="one object on a ChArUco board, camera orbiting it"),
}


@dataclass
class SynthReport:
    out_dir: Path
    n_scenes: int
    n_images: int
    seconds: float
    cpu_seconds: float = 0.0
    """Process CPU time (all threads): a load-independent cost figure on a shared machine."""
    part_seconds: dict[str, float] = field(default_factory=dict)
    obj_ids: dict[int, str] = field(default_factory=dict)

    @property
    def images_per_s(self) -> float:
        return self.n_images / max(self.seconds, 1e-9)


def default_camera(width: int = 640, height: int = 480) -> CameraIntrinsics:
    """LM-O-like intrinsics (fx = fy = 572.4 px at 640x480), scaled to the image size."""
    s = width / 640.0
    return CameraIntrinsics(572.4 * s, 572.4 * s, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))


# ----------------------------------------------------------------------------- board
def _board_image(board) -> tuple[np.ndarray, tuple[float, float], dict, np.ndarray]:
    """(RGB image, (W, H) metres, board JSON dict, T_world_board) of the scan board
    (`app.geometry.board`, the scanner's board definitions)."""
    spec = rb.load_board(board if board is not None else rb.DEFAULT_BOARD)
    w, h = rb.board_size_m(spec)
    ppm = max(2000.0, 8.0 * 10 / max(spec.marker_length, 1e-3))
    img = rb.board_image(spec, ppm)
    spec_json = spec.to_json()
    T_world_board = rb.T_up_board(spec)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    return np.ascontiguousarray(img), (float(w), float(h)), spec_json, T_world_board


# ----------------------------------------------------------------------------- writing
def _write_models(root: Path, used: dict[int, ObjectSpec], cache_dir: Path | None) -> None:
    import trimesh
    from scipy.spatial.distance import pdist

    info, objects = {}, {}
    for obj_id, spec in sorted(used.items()):
        mesh_path = materialize(spec, cache_dir)
        asset = load_asset(str(Path(mesh_path).resolve()))
        mesh = trimesh.load(mesh_path, force="mesh", process=False)
        bop_io.save_ply_model(root / "models" / f"obj_{obj_id:06d}.ply", mesh)
        diameter = float(pdist(asset.hull).max()) if len(asset.hull) > 1 else 0.0
        visual, geo = object_symmetries(spec)
        sym = bop_io.symmetries_from_bop(visual or {})
        info[obj_id] = bop_io.models_info_entry(asset.vertices, diameter, sym if sym.is_symmetric else None)
        objects[obj_id] = {"name": spec.name, "source": spec.source, "split": spec.split, "textured": spec.textured,
                           "mesh_path": str(mesh_path), "symmetries": visual, "geometric_symmetries": geo,
                           "params": spec.params}
    bop_io.save_models_info(root / "models" / "models_info.json", info)
    atomic_write_json(root / "objects.json", {str(k): v for k, v in objects.items()})


def _write_image(scene_dir: Path, im_id: int, rgb, depth, masks: list, visibs: list) -> None:
    bop_io.save_image(scene_dir / "rgb" / f"{im_id:06d}.png", rgb)
    bop_io.save_depth(scene_dir / "depth" / f"{im_id:06d}.png", depth, DEPTH_SCALE)
    for gt_id, (m, v) in enumerate(zip(masks, visibs, strict=True)):
        bop_io.save_mask(scene_dir / "mask" / f"{im_id:06d}_{gt_id:06d}.png", m)
        bop_io.save_mask(scene_dir / "mask_visib" / f"{im_id:06d}_{gt_id:06d}.png", v)


def _mat(T: np.ndarray) -> list:
    return np.asarray(T, dtype=float).tolist()


# ----------------------------------------------------------------------------- main
def synthesize(
    preset: str,
    out_dir: Path | str,
    scenes: int = 1,
    images_per_scene: int | None = None,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    objects_dir: Path | str | None = None,
    split_name: str | None = None,
    board=None,
    scan_object: str = "duck",
    scan_pose: str = "upright",
    sensor: SensorModel | str | None = None,
    backend: str = "tiny",
    room: bool = False,
    overwrite: bool = False,
    cache_dir: Path | str | None = None,
    progress: bool = True,
    absent: int = 0,
    copies: int = 1,
) -> SynthReport:
    """Render `scenes` x `images_per_scene` images of `preset` into the BOP dataset `out_dir`.

    `sensor` is a `SensorModel`, a `SENSOR_PRESETS` name, or 'random': one of `RANDOM_SENSORS`
    per scene, drawn from its own stream of (seed, scene), so that the scenes' objects and
    cameras are those of any fixed-sensor set with the same seed.
    `room` puts the table in a room (app.sim.room) and aims the cameras beside the clutter
    (`sample_camera_poses(off_centre=...)`), so that some objects are cut by the image border.
    `absent`: per image, this many target-pool objects that are not in the scene are queried in
    OUT/ABSENT_TARGETS_FILE (inst_count 0; their models are written too), so that a confidence
    can learn, and be checked, to say "not here". `copies`: each drawn target stands 1..copies
    times in its scene (inst_count counts them). Both draw from their own streams, so the scenes
    of a set with the defaults are unchanged.
    """
    from tqdm import tqdm

    if preset not in PRESETS:
        raise AppError(f"unknown preset {preset!r}; choose one of {', '.join(PRESETS)}")
    if scenes < 1:
        raise AppError("--scenes must be at least 1")
    P = PRESETS[preset]
    ips = int(images_per_scene if images_per_scene is not None else P.images_per_scene)
    if ips < 1:
        raise AppError("--images-per-scene must be at least 1")
    if width < 16 or height < 16:
        raise AppError("--width and --height must be at least 16 pixels")
    if scan_pose not in SCAN_POSES:
        raise AppError(f"unknown scan pose {scan_pose!r}; choose one of {', '.join(SCAN_POSES)}")
    if room and preset == "scan":
        raise AppError("--room is for the clutter presets; the scan preset films a board on a table")
    split = split_name or P.split
    sensor = sensor if sensor is not None else SensorModel()
    if isinstance(sensor, str) and sensor != "random":
        sensor = sensor_preset(sensor)
    scene_sensors: dict[int, str] = {}
    camera = default_camera(width, height)
    cache = Path(cache_dir) if cache_dir is not None else None
    objects_dir = Path(objects_dir) if objects_dir is not None else None

    # Object pools and fixed obj_ids (position in the preset's target list, 1-based).
    if preset == "scan":
        from app.sim.catalog import get_object

        pool = [get_object(scan_object, objects_dir)]
        distractor_pool: list[ObjectSpec] = []
    else:
        pool = P.targets(objects_dir)
        dist_names = {s.name for s in pool}
        distractor_pool = [s for s in P.distractors(objects_dir) if s.name not in dist_names]
    if not pool:
        raise AppError(f"preset {preset}: no objects to place; check --objects")
    obj_id_of = {s.name: i + 1 for i, s in enumerate(pool)}
    # Validate every object before anything is written: a bad mesh in a folder fails fast,
    # even if this run's scenes would not have drawn it.

    for s in pool + distractor_pool:
        if s.source == "folder":
            check_mesh_file(Path(s.params["path"]))
    # Validate (and cache) every mesh before anything is written: a bad mesh fails fast.
    t_start = time.perf_counter()
    c_start = time.process_time()
    parts = dict.fromkeys(PARTS, 0.0)
    used: dict[int, ObjectSpec] = {}
    n_images = 0
    board_data = _board_image(board) if preset == "scan" else None

    # One writer thread: PNG encoding releases the GIL, so it overlaps the next render.
    with atomic_dir(Path(out_dir), overwrite=overwrite) as root, ThreadPoolExecutor(max_workers=1) as writer:
        targets_all = []
        absent_all: list[dict] = []
        pending = []
        bar = tqdm(total=scenes * ips, desc=f"synth {preset}", unit="img", disable=not progress)
        for scene_id in range(scenes):
            srng = np.random.default_rng([seed, scene_id])
            if isinstance(sensor, str):
                name = RANDOM_SENSORS[int(np.random.default_rng([seed, scene_id, 20]).integers(len(RANDOM_SENSORS)))]
                scene_sensors[scene_id] = name
                scene_sensor = SENSOR_PRESETS[name]
            else:
                scene_sensor = sensor
            scene_dir = root / split / f"{scene_id:06d}"
            for sub in ("rgb", "depth", "mask", "mask_visib"):
                (scene_dir / sub).mkdir(parents=True, exist_ok=True)
            t0 = time.perf_counter()
            world = SimWorld()
            try:
                if preset == "scan":
                    img, (bw, bh), spec_json, T_world_board = board_data
                    board_obj = write_quad_obj(root / ".board", "board", (bw, bh), img)
                    tbl = add_table(world, srng, cache)
                    world.set_object_pose(tbl, np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, -0.001], [0, 0, 0, 1.0]]))
                    world.add_object(board_obj, np.eye(4), static=True, plane_collision=True, name="board")
                    spec = pool[0]
                    mesh = materialize(spec, cache)
                    asset = load_asset(str(Path(mesh).resolve()))
                    yaw = srng.uniform(0, 2 * np.pi)
                    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
                    a = SCAN_POSES[scan_pose]
                    R = R @ np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
                    zmin = float((asset.vertices @ R.T)[:, 2].min())
                    T = np.eye(4)
                    T[:3, :3] = R
                    T[:3, 3] = [0.0, 0.0, -zmin + 0.002]
                    body = world.add_object(mesh, T, mass=spec.mass, name=spec.name)
                    world.settle(max_steps=1200 if a == 0.0 else 2400)
                    from app.sim.scenes import SceneObject

                    annotated = [SceneObject(body, spec, Path(mesh), True)]
                    height_obj = float(np.ptp(asset.vertices[:, 2]))
                    aim = np.array([0.0, 0.0, 0.35 * height_obj])
                    if a != 0.0:  # a turned-over object may roll: aim at where it came to rest
                        placed = asset.vertices @ world.object_pose(body)[:3, :3].T + world.object_pose(body)[:3, 3]
                        aim = np.array([*(placed.max(0) + placed.min(0))[:2] / 2, 0.35 * np.ptp(placed[:, 2])])
                    cams = orbit_camera_poses(srng, ips, target=aim, radius=P.radius,
                                              elevation_deg=P.elevation_deg)
                else:
                    k = int(srng.integers(P.n_targets[0], P.n_targets[1] + 1))
                    k = min(k, len(pool))
                    chosen = [pool[i] for i in sorted(srng.choice(len(pool), size=k, replace=False))]
                    if copies > 1:
                        crng = np.random.default_rng([seed, scene_id, 24])
                        chosen = [s for s in chosen for _ in range(int(crng.integers(1, copies + 1)))]
                    kd = min(int(srng.integers(P.n_distractors[0], P.n_distractors[1] + 1)), len(distractor_pool))
                    dist = [distractor_pool[i] for i in srng.choice(len(distractor_pool), size=kd, replace=False)] if kd else []
                    sc = build_clutter_scene(world, chosen, dist, srng, cache_dir=cache, region=P.region, room=room)
                    annotated = sorted(sc.targets, key=lambda o: obj_id_of[o.spec.name])
                    cams = sample_camera_poses(srng, ips, target=(0, 0, 0.03), radius=P.radius,
                                               elevation_deg=P.elevation_deg, off_centre=(0.15, 0.35) if room else None)
                poses = {o.body: world.object_pose(o.body) for o in annotated}
                for o in annotated:
                    used[obj_id_of[o.spec.name]] = o.spec
                parts["physics"] += time.perf_counter() - t0

                scene_camera, scene_gt, scene_info, cam_gt = {}, {}, {}, {}
                for im_id in range(ips):
                    T_world_cam = cams[im_id]
                    T_cam_world = invert_T(T_world_cam)
                    t0 = time.perf_counter()
                    light = scene_sensor.sample_lighting(srng)
                    r = world.render(camera, T_world_cam, light, backend=backend)
                    t1 = time.perf_counter()
                    rgb, depth = scene_sensor.apply(r.rgb, r.depth, srng, fx=camera.fx)
                    t2 = time.perf_counter()
                    gts, infos, masks, visibs = [], [], [], []
                    counts: dict[int, int] = {}
                    for o in annotated:
                        T_cam_obj = T_cam_world @ poses[o.body]
                        lone = lone_object_depth(load_asset(str(o.mesh_path.resolve())), camera, T_cam_obj)
                        info, m, v = instance_gt(lone, camera, r.depth, depth)
                        gts.append({"obj_id": obj_id_of[o.spec.name], "T_cam_obj": T_cam_obj})
                        infos.append(info)
                        masks.append(m)
                        visibs.append(v)
                        if info["visib_fract"] >= 0.1:
                            counts[obj_id_of[o.spec.name]] = counts.get(obj_id_of[o.spec.name], 0) + 1
                    targets_all += [{"im_id": im_id, "inst_count": c, "obj_id": i, "scene_id": scene_id}
                                    for i, c in sorted(counts.items())]
                    if absent > 0:
                        here = {obj_id_of[o.spec.name] for o in annotated}
                        others = [i for i in sorted(obj_id_of.values()) if i not in here]
                        arng = np.random.default_rng([seed, scene_id, im_id, 23])
                        for i in sorted(arng.choice(others, size=min(absent, len(others)), replace=False).tolist()):
                            absent_all.append({"im_id": im_id, "inst_count": 0, "obj_id": int(i), "scene_id": scene_id})
                            used[int(i)] = pool[int(i) - 1]
                    t3 = time.perf_counter()
                    pending.append(writer.submit(_write_image, scene_dir, im_id, rgb, depth, masks, visibs))
                    if len(pending) > 2:  # bounded queue: keep memory flat, surface errors early
                        pending.pop(0).result()
                    t4 = time.perf_counter()
                    parts["render"] += t1 - t0
                    parts["noise"] += t2 - t1
                    parts["masks"] += t3 - t2
                    parts["writing"] += t4 - t3
                    scene_camera[im_id] = {"K": camera.K, "depth_scale": DEPTH_SCALE, "T_cam_world": T_cam_world}
                    scene_gt[im_id] = gts
                    scene_info[im_id] = infos
                    entry = {"T_world_cam": _mat(T_world_cam)}
                    if preset == "scan":
                        entry["T_board_cam"] = _mat(invert_T(T_world_board) @ T_world_cam)
                        entry["T_world_board"] = _mat(T_world_board)
                    cam_gt[im_id] = entry
                    n_images += 1
                    bar.update(1)
            finally:
                world.close()
            t0 = time.perf_counter()
            while pending:
                pending.pop(0).result()
            bop_io.save_scene_camera(scene_dir / "scene_camera.json", scene_camera)
            bop_io.save_scene_gt(scene_dir / "scene_gt.json", scene_gt)
            bop_io.save_scene_gt_info(scene_dir / "scene_gt_info.json", scene_info)
            bop_io.save_json(scene_dir / "scene_camera_gt.json", cam_gt)
            if preset == "scan":
                atomic_write_json(scene_dir / "board.json", spec_json, indent=None)
                atomic_write_json(scene_dir / "gt" / "board_pose.json", {"T_world_board": _mat(T_world_board)})
            parts["writing"] += time.perf_counter() - t0
        bar.close()
        t0 = time.perf_counter()
        if (root / ".board").exists():
            import shutil

            shutil.rmtree(root / ".board")
        _write_models(root, used, cache)
        bop_io.save_targets(root / "test_targets_bop19.json", targets_all)
        if absent > 0:
            bop_io.save_targets(root / ABSENT_TARGETS_FILE, absent_all)
        atomic_write_json(root / "synth.json", {
            "preset": preset, "scenes": scenes, "images_per_scene": ips, "seed": seed, "width": width,
            "height": height, "split": split, "backend": backend, "scan_pose": scan_pose if preset == "scan" else None, "room": room, "objects_dir": str(objects_dir) if objects_dir else None,
            **_sensor_record(sensor, scene_sensors),
            **({"absent": absent} if absent else {}), **({"copies": copies} if copies > 1 else {}),
            "camera": {"fx": camera.fx, "fy": camera.fy, "cx": camera.cx, "cy": camera.cy},
            "environment": environment(),
        })
        parts["writing"] += time.perf_counter() - t0
    total = time.perf_counter() - t_start
    return SynthReport(Path(out_dir), scenes, n_images, total, time.process_time() - c_start, parts, {i: s.name for i, s in used.items()})


def _sensor_record(sensor: SensorModel | str, scene_sensors: dict[int, str]) -> dict:
    """synth.json's account of the sensor: its parameters, and its preset name where it has one."""
    if isinstance(sensor, str):
        return {"sensor": "random", "scene_sensors": {str(k): v for k, v in scene_sensors.items()},
                "sensor_presets": {n: dataclasses.asdict(SENSOR_PRESETS[n]) for n in sorted(set(scene_sensors.values()))}}
    name = next((n for n, m in SENSOR_PRESETS.items() if m == sensor), None)
    return {"sensor": dataclasses.asdict(sensor), "sensor_name": name}
