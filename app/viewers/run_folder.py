"""The run folder: what the estimator / demo writes and the viewers read.

Layout (**contract** between `estimate`, `run_demo.py`, the grasp trials and `view`)::

    RUN_DIR/                      any folder (the demo's run folder, an `estimate --out` folder)
      frames/
        NAME/                     one object in one image; NAME = 000001_000003_mug by default
          meta.json               small facts, plain JSON (below)
          arrays.npz              numpy arrays (below), compressed

`meta.json`: `format` ("zephyr-run-frame"), `version` (1), `name`, `obj_name`, `scene_id`,
`im_id`, `camera` {fx, fy, cx, cy, width, height}, `score`, `chosen_index`, `timings_s`,
`model` {name, diameter, has_color, mesh_path}, `n_hypotheses`, `has_gt`, `has_T_world_cam`,
`n_grasps`, `executed` (null or {width, quality, success}), `extra` (free-form dict).

`arrays.npz` (metres, OpenCV camera frame, 4x4 float64 poses named `T_to_from`):
`rgb` (H,W,3) uint8, `depth` (H,W) float32, `model_points`/`model_normals`/`model_colors` (N,3)
float32, `T_cam_obj` (4,4) the chosen and refined pose, `hyp_T_cam_obj` (M,4,4),
`hyp_gen_scores` (M,) generator scores, `hyp_source` (M,) int8 (SOURCE_PPF/SIFT/OTHER),
`hyp_scores` (M,) the scorer's ratings; optional: `gt_T_cam_obj` (4,4), `T_world_cam` (4,4)
camera in the robot/world frame, `T_world_robot` (4,4) robot base in the world (identity if
absent), `grasp_T_obj` (G,4,4) candidate grasps in the object frame with `grasp_width` (G,) and
`grasp_quality` (G,), `exec_T_obj_grasp` (4,4) the executed grasp in the object frame,
`joint_trajectory` (T,9) Panda joint angles over the executed trial (arm joints 1-7, then the
two finger joints in metres; yourdfpy's actuated-joint order of pybullet_data's panda.urdf).

Each frame folder is written to a temporary name and renamed when complete (`atomic_dir`), so a
reader sees either the old or the new frame, never half of one. Frames are found by listing
`frames/*/meta.json`; there is no index file for writers to race on.
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_dir, atomic_write_json, to_jsonable
from app.core.types import (
    CameraIntrinsics,
    Grasp,
    ObjectModel,
    PoseEstimate,
    PoseHypotheses,
    RGBDFrame,
)

FORMAT = "zephyr-run-frame"
VERSION = 1
FRAMES = "frames"


@dataclass
class RunFrame:
    """One object in one image, as read back from a run folder."""

    name: str
    frame: RGBDFrame
    model: ObjectModel
    estimate: PoseEstimate
    gt_T_cam_obj: np.ndarray | None = None
    grasps: list[Grasp] = field(default_factory=list)
    executed_grasp: Grasp | None = None
    executed_success: bool | None = None
    T_world_cam: np.ndarray | None = None
    """(4,4) camera in the world (robot) frame, or None when unknown."""
    T_world_robot: np.ndarray = field(default_factory=lambda: np.eye(4))
    joint_trajectory: np.ndarray | None = None
    """(T, 9) Panda joint angles of the executed trial, or None."""
    meta: dict = field(default_factory=dict)
    path: Path | None = None

    @property
    def grasp_T_obj(self) -> np.ndarray:
        """(G,4,4) candidate grasps in the object frame."""
        if not self.grasps:
            return np.zeros((0, 4, 4))
        return np.stack([g.T_obj_grasp for g in self.grasps])


@dataclass
class Run:
    """All frames of a run folder, in name order."""

    path: Path
    frames: list[RunFrame]

    def names(self) -> list[str]:
        return [f.name for f in self.frames]

    def get(self, name: str) -> RunFrame:
        for f in self.frames:
            if f.name == name:
                return f
        raise AppError(f"no frame named {name!r} in {self.path}; choose one of: {', '.join(self.names())}")


def default_name(frame: RGBDFrame, obj_name: str) -> str:
    return safe_name(f"{frame.scene_id:06d}_{frame.im_id:06d}_{obj_name}")


def safe_name(name: str) -> str:
    """A folder-safe frame name (letters, digits, `-`, `_`, `.`)."""
    s = re.sub(r"[^A-Za-z0-9_.-]+", "_", str(name)).strip("._")
    if not s:
        raise AppError(f"frame name {name!r} has no usable characters; use letters, digits, - or _")
    return s


def _check_T(name: str, T) -> np.ndarray | None:
    if T is None:
        return None
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4):
        raise ValueError(f"{name} must be a 4x4 pose, got shape {T.shape}")
    return T


def save_run_frame(
    run_dir: str | Path,
    frame: RGBDFrame,
    model: ObjectModel,
    estimate: PoseEstimate,
    gt_T_cam_obj: np.ndarray | None = None,
    grasps: list[Grasp] | None = None,
    executed_grasp: Grasp | None = None,
    T_world_cam: np.ndarray | None = None,
    name: str | None = None,
    *,
    executed_success: bool | None = None,
    joint_trajectory: np.ndarray | None = None,
    T_world_robot: np.ndarray | None = None,
    extra: dict | None = None,
) -> Path:
    """Write one object-in-image result into `run_dir/frames/NAME/` (replacing an older one).

    Returns the frame folder. `name` defaults to `SCENE_IM_OBJ` (zero-padded ids).
    """
    name = safe_name(name) if name is not None else default_name(frame, estimate.obj_name or model.name)
    hyps = estimate.hypotheses
    arrays: dict[str, np.ndarray] = {
        "rgb": frame.rgb,
        "depth": frame.depth,
        "model_points": np.asarray(model.points, dtype=np.float32),
        "model_normals": np.asarray(model.normals, dtype=np.float32),
        "model_colors": np.asarray(model.colors, dtype=np.float32),
        "T_cam_obj": np.asarray(estimate.T_cam_obj, dtype=np.float64),
        "hyp_T_cam_obj": np.asarray(hyps.T_cam_obj, dtype=np.float64),
        "hyp_gen_scores": np.asarray(hyps.scores, dtype=np.float64),
        "hyp_source": np.asarray(hyps.source, dtype=np.int8),
        "hyp_scores": np.asarray(estimate.hypothesis_scores, dtype=np.float64),
    }
    for key, T in (("gt_T_cam_obj", gt_T_cam_obj), ("T_world_cam", T_world_cam), ("T_world_robot", T_world_robot)):
        T = _check_T(key, T)
        if T is not None:
            arrays[key] = T
    grasps = list(grasps or [])
    if grasps:
        arrays["grasp_T_obj"] = np.stack([np.asarray(g.T_obj_grasp, dtype=np.float64) for g in grasps])
        arrays["grasp_width"] = np.array([g.width for g in grasps], dtype=np.float64)
        arrays["grasp_quality"] = np.array([g.quality for g in grasps], dtype=np.float64)
    if executed_grasp is not None:
        arrays["exec_T_obj_grasp"] = np.asarray(executed_grasp.T_obj_grasp, dtype=np.float64)
    if joint_trajectory is not None:
        jt = np.asarray(joint_trajectory, dtype=np.float64)
        if jt.ndim != 2:
            raise ValueError(f"joint_trajectory must be (T, n_joints), got {jt.shape}")
        arrays["joint_trajectory"] = jt
    cam = frame.camera
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "name": name,
        "obj_name": estimate.obj_name or model.name,
        "scene_id": int(frame.scene_id),
        "im_id": int(frame.im_id),
        "camera": {"fx": cam.fx, "fy": cam.fy, "cx": cam.cx, "cy": cam.cy, "width": cam.width, "height": cam.height},
        "score": float(estimate.score),
        "confidence": None if estimate.confidence is None else float(estimate.confidence),
        "found": bool(estimate.found),
        "chosen_index": int(estimate.chosen_index),
        "timings_s": {k: float(v) for k, v in estimate.timings_s.items()},
        "model": {
            "name": model.name,
            "diameter": float(model.diameter),
            "has_color": bool(model.has_color),
            "mesh_path": str(model.mesh_path),
        },
        "n_hypotheses": len(hyps),
        "has_gt": gt_T_cam_obj is not None,
        "has_T_world_cam": T_world_cam is not None,
        "n_grasps": len(grasps),
        "executed": None
        if executed_grasp is None
        else {
            "width": float(executed_grasp.width),
            "quality": float(executed_grasp.quality),
            "success": None if executed_success is None else bool(executed_success),
        },
        "extra": to_jsonable(extra or {}),
    }
    final = Path(run_dir) / FRAMES / name
    with atomic_dir(final, overwrite=True) as tmp:
        np.savez_compressed(tmp / "arrays.npz", **arrays)
        atomic_write_json(tmp / "meta.json", meta)
    return final


def add_grasp_trial(
    run_dir: str | Path,
    name: str,
    grasps: list[Grasp] | None = None,
    executed_grasp: Grasp | None = None,
    executed_success: bool | None = None,
    joint_trajectory: np.ndarray | None = None,
    T_world_cam: np.ndarray | None = None,
    T_world_robot: np.ndarray | None = None,
) -> Path:
    """Add grasp candidates / the executed grasp to a frame already in the run folder.

    Arguments left at None keep what the frame already holds.
    """
    rf = load_run_frame(Path(run_dir) / FRAMES / safe_name(name))
    return save_run_frame(
        run_dir,
        rf.frame,
        rf.model,
        rf.estimate,
        gt_T_cam_obj=rf.gt_T_cam_obj,
        grasps=rf.grasps if grasps is None else grasps,
        executed_grasp=rf.executed_grasp if executed_grasp is None else executed_grasp,
        T_world_cam=rf.T_world_cam if T_world_cam is None else T_world_cam,
        name=rf.name,
        executed_success=rf.executed_success if executed_success is None else executed_success,
        joint_trajectory=rf.joint_trajectory if joint_trajectory is None else joint_trajectory,
        T_world_robot=rf.T_world_robot if T_world_robot is None else T_world_robot,
        extra=rf.meta.get("extra"),
    )


def load_run_frame(folder: str | Path) -> RunFrame:
    """Read one `frames/NAME/` folder; a user error names the file that is missing or broken."""
    folder = Path(folder)
    meta_path, arr_path = folder / "meta.json", folder / "arrays.npz"
    if not meta_path.is_file() or not arr_path.is_file():
        raise AppError(
            f"{folder} is not a run frame (needs meta.json and arrays.npz); re-run the estimate that wrote it"
        )
    try:
        meta = json.loads(meta_path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise AppError(f"{meta_path} is not valid JSON ({e}); re-run the estimate that wrote it") from None
    if meta.get("format") != FORMAT:
        raise AppError(f"{meta_path} is not a {FORMAT} file (format={meta.get('format')!r})")
    if int(meta.get("version", 0)) > VERSION:
        raise AppError(
            f"{meta_path} has version {meta.get('version')}, newer than this viewer ({VERSION}); update the app"
        )
    try:
        with np.load(arr_path, allow_pickle=False) as z:
            a = {k: z[k] for k in z.files}
        cam = CameraIntrinsics(**meta["camera"])
        frame = RGBDFrame(a["rgb"], a["depth"], cam, int(meta["scene_id"]), int(meta["im_id"]))
        mm = meta["model"]
        model = ObjectModel(
            name=mm["name"],
            points=a["model_points"],
            normals=a["model_normals"],
            colors=a["model_colors"],
            diameter=float(mm["diameter"]),
            mesh_path=mm.get("mesh_path", ""),
            has_color=bool(mm.get("has_color", True)),
        )
        hyps = PoseHypotheses(a["hyp_T_cam_obj"], a["hyp_gen_scores"], a["hyp_source"].astype(np.int8))
        est = PoseEstimate(
            obj_name=meta["obj_name"],
            T_cam_obj=a["T_cam_obj"],
            score=float(meta["score"]),
            hypotheses=hyps,
            hypothesis_scores=a["hyp_scores"],
            chosen_index=int(meta["chosen_index"]),
            timings_s=dict(meta.get("timings_s", {})),
            confidence=meta.get("confidence"),
            found=bool(meta.get("found", True)),
        )
    except (KeyError, ValueError, OSError) as e:
        raise AppError(
            f"{folder} is incomplete or corrupt ({type(e).__name__}: {e}); re-run the estimate that wrote it"
        ) from None
    grasps = []
    if "grasp_T_obj" in a:
        grasps = [
            Grasp(T, float(w), float(q))
            for T, w, q in zip(a["grasp_T_obj"], a["grasp_width"], a["grasp_quality"], strict=True)
        ]
    executed = None
    success = None
    if "exec_T_obj_grasp" in a and meta.get("executed"):
        ex = meta["executed"]
        executed = Grasp(a["exec_T_obj_grasp"], float(ex["width"]), float(ex["quality"]))
        success = ex.get("success")
    return RunFrame(
        name=meta["name"],
        frame=frame,
        model=model,
        estimate=est,
        gt_T_cam_obj=a.get("gt_T_cam_obj"),
        grasps=grasps,
        executed_grasp=executed,
        executed_success=success,
        T_world_cam=a.get("T_world_cam"),
        T_world_robot=a.get("T_world_robot", np.eye(4)),
        joint_trajectory=a.get("joint_trajectory"),
        meta=meta,
        path=folder,
    )


def load_run(run_dir: str | Path) -> Run:
    """Read every frame of a run folder (or a single `frames/NAME` folder).

    Raises AppError when the folder is missing or holds no results, saying how to make some.
    """
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise AppError(
            f"run folder {run_dir} does not exist; pass the folder written by `estimate --out` or run_demo.py"
        )
    if not run_dir.is_dir():
        raise AppError(f"{run_dir} is a file, not a run folder; pass the folder that holds frames/")
    if (run_dir / "meta.json").is_file():
        return Run(run_dir, [load_run_frame(run_dir)])
    metas = sorted((run_dir / FRAMES).glob("*/meta.json"))
    metas = [m for m in metas if not m.parent.name.startswith(".")]  # skip partial writes
    if not metas:
        raise AppError(
            f"run folder {run_dir} holds no results (no {FRAMES}/*/meta.json); write some with "
            "`python -m app estimate ... --out DIR` or `python run_demo.py`, then view that folder"
        )
    return Run(run_dir, [load_run_frame(m.parent) for m in metas])
