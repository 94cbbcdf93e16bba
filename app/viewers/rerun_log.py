"""Rerun recordings (.rrd) of estimates and grasp trials, for `--record FILE.rrd`.

The API a command needs is four calls::

    rec = open_recording("out.rrd", app_id="zephyr-estimate")   # writes as it goes
    log_estimate(rec, frame, model, estimate, frame_index=i, gt=gt_T_cam_obj, T_world_cam=None)
    log_grasp_trial(rec, trial_index=j, T_world_grasp=..., width=..., success=..., ...)
    close(rec)

(or `with recording(path, app_id) as rec:`). Open the file with `rerun FILE.rrd` (the viewer
bundled with rerun-sdk, `.venv/bin/rerun`).

Timelines: `frame` (image index), `stage` (0 observation, 1 hypotheses as generated, 2 scored,
3 chosen + refined), and for grasp trials `trial` and `step`.

Entities (all poses metres; the camera entity carries T_world_cam, identity when unknown):
- `world/cam`                      Transform3D of the camera
- `world/cam/image`                Pinhole (K, resolution), `.../image/rgb`, `.../image/depth`
- `world/cam/cloud`                scene points in colour from depth + RGB
- `world/cam/hypotheses/boxes`     the model's bounding box at each of the top-k hypotheses,
                                   coloured by score (red high, blue low), labelled with scores
- `world/cam/hypotheses/points`    the model points at the top-k hypotheses, same colours
- `world/cam/chosen`, `world/cam/gt`   model points at the chosen pose (own colours) / GT (green)
- `overlay/hypotheses`             the Figure-1 style picture (app.viewers.pictures)
- `scores/hypotheses`              bar chart of the scorer's scores, best first
- `timings/<stage>`                seconds per stage (scalars over `frame`)
- `summary`                        markdown text of the estimate
- `world/grasp/...`                grasp glyph, end-effector path, outcome (trials)
"""

from __future__ import annotations

import contextlib
import uuid
from pathlib import Path
from typing import Iterator

import numpy as np

from app.core.errors import AppError
from app.core.io import ensure_writable_dir
from app.core.types import SOURCE_NAMES, ObjectModel, PoseEstimate, RGBDFrame
from app.viewers._common import (
    backproject_colored,
    confidence_text,
    grasp_segments_batch,
    pose_errors,
    score_colors,
    transform_points,
)

STAGES = {"observation": 0, "hypotheses": 1, "scored": 2, "chosen": 3}
MAX_CLOUD_POINTS = 40_000
POINTS_PER_HYP = 150


def _rr():
    import rerun as rr

    return rr


def default_blueprint():
    """3D scene on the left; image, overlay and scores/timings/summary tabs on the right."""
    import rerun.blueprint as rrb

    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Spatial3DView(name="scene", origin="world"),
            rrb.Vertical(
                rrb.Horizontal(
                    rrb.Spatial2DView(name="camera", origin="world/cam/image"),
                    rrb.Spatial2DView(name="hypotheses overlay", origin="overlay"),
                ),
                rrb.Tabs(
                    rrb.BarChartView(name="scores", origin="scores"),
                    rrb.TimeSeriesView(name="timings", origin="timings"),
                    rrb.TextDocumentView(name="summary", origin="summary"),
                    rrb.TextLogView(name="grasp log", origin="world/grasp"),
                ),
                row_shares=[2, 1],
            ),
            column_shares=[3, 2],
        ),
        collapse_panels=True,
    )


def open_recording(path: str | Path, app_id: str = "zephyr", *, blueprint: bool = True):
    """A RecordingStream streaming to `path` (.rrd), with the default layout attached."""
    rr = _rr()
    path = Path(path)
    if path.suffix != ".rrd":
        raise AppError(f"recording path {path} must end in .rrd")
    ensure_writable_dir(path.parent)
    rec = rr.RecordingStream(application_id=app_id, recording_id=uuid.uuid4())
    rec.save(path, default_blueprint=default_blueprint() if blueprint else None)
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    return rec


def close(rec) -> None:
    """Flush and finish the file (writes the footer)."""
    rec.flush()
    rec.disconnect()


@contextlib.contextmanager
def recording(path: str | Path, app_id: str = "zephyr") -> Iterator[object]:
    rec = open_recording(path, app_id)
    try:
        yield rec
    finally:
        close(rec)


def _set_time(rec, frame_index: int, stage: str | None) -> None:
    rec.set_time("frame", sequence=int(frame_index))
    if stage is not None:
        rec.set_time("stage", sequence=STAGES[stage])


def log_frame(rec, frame: RGBDFrame, frame_index: int, T_world_cam: np.ndarray | None = None) -> None:
    """Camera pose, pinhole, RGB, depth and the coloured scene cloud (stage `observation`)."""
    rr = _rr()
    _set_time(rec, frame_index, "observation")
    T = np.eye(4) if T_world_cam is None else np.asarray(T_world_cam, dtype=np.float64)
    rec.log("world/cam", rr.Transform3D(translation=T[:3, 3], mat3x3=T[:3, :3]))
    cam = frame.camera
    rec.log(
        "world/cam/image",
        rr.Pinhole(
            image_from_camera=frame.K,
            resolution=[cam.width, cam.height],
            camera_xyz=rr.ViewCoordinates.RDF,
            image_plane_distance=0.1,
        ),
    )
    rec.log("world/cam/image/rgb", rr.Image(frame.rgb))
    rec.log("world/cam/image/depth", rr.DepthImage(frame.depth, meter=1.0))
    pts, cols = backproject_colored(frame.rgb, frame.depth, frame.K, max_points=MAX_CLOUD_POINTS)
    rec.log("world/cam/cloud", rr.Points3D(pts, colors=cols, radii=0.0015))


def _bbox(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo, hi = points.min(axis=0), points.max(axis=0)
    return (lo + hi) / 2, (hi - lo) / 2


def _log_hyp_set(
    rec,
    model: ObjectModel,
    T: np.ndarray,
    scores: np.ndarray,
    idx: np.ndarray,
    sources: np.ndarray,
    sub: np.ndarray,
    label_prefix: str,
) -> None:
    rr = _rr()
    from scipy.spatial.transform import Rotation

    cols = score_colors(scores[idx])
    c_obj, half = _bbox(model.points)
    Ts = T[idx]
    centers = transform_points(Ts, c_obj[None])[:, 0]
    quats = Rotation.from_matrix(Ts[:, :3, :3]).as_quat()  # xyzw
    labels = [f"#{i} {label_prefix}{scores[i]:.3g} {SOURCE_NAMES.get(int(sources[i]), '?')}" for i in idx]
    rec.log(
        "world/cam/hypotheses/boxes",
        rr.Boxes3D(
            centers=centers,
            half_sizes=np.repeat(half[None], len(idx), axis=0),
            quaternions=[rr.Quaternion(xyzw=q) for q in quats],
            colors=cols,
            labels=labels,
            show_labels=False,
            radii=0.0008,
        ),
    )
    P = transform_points(Ts, sub).reshape(-1, 3)
    rec.log("world/cam/hypotheses/points", rr.Points3D(P, colors=np.repeat(cols, len(sub), axis=0), radii=0.0012))


def log_estimate(
    rec,
    frame: RGBDFrame,
    model: ObjectModel,
    estimate: PoseEstimate,
    frame_index: int,
    gt: np.ndarray | None = None,
    *,
    T_world_cam: np.ndarray | None = None,
    top_k: int = 50,
    overlay: bool = True,
    seed: int = 0,
) -> None:
    """Log one estimate through its stages (observation, hypotheses, scored, chosen)."""
    rr = _rr()
    log_frame(rec, frame, frame_index, T_world_cam)
    hyps = estimate.hypotheses
    M = len(hyps)
    rng = np.random.default_rng(seed)
    pts = model.points
    sub = pts if len(pts) <= POINTS_PER_HYP else pts[rng.choice(len(pts), POINTS_PER_HYP, replace=False)]
    if M:
        # Stage 1: as generated, best by the generator's own score.
        _set_time(rec, frame_index, "hypotheses")
        gen_idx = np.argsort(-hyps.scores, kind="stable")[:top_k]
        _log_hyp_set(rec, model, hyps.T_cam_obj, hyps.scores, gen_idx, hyps.source, sub, "gen ")
        # Stage 2: rated by the scorer.
        _set_time(rec, frame_index, "scored")
        s = estimate.hypothesis_scores
        idx = np.argsort(-s, kind="stable")[:top_k]
        _log_hyp_set(rec, model, hyps.T_cam_obj, s, idx, hyps.source, sub, "s=")
        order = np.argsort(-s, kind="stable")
        rec.log("scores/hypotheses", rr.BarChart(s[order], color=[230, 80, 40]))
        if overlay:
            from app.viewers.pictures import hypotheses_overlay

            img = hypotheses_overlay(
                frame.rgb, frame.K, pts, hyps.T_cam_obj, s, chosen_T=estimate.T_cam_obj, top_k=min(top_k, 20)
            )
            rec.log("overlay/hypotheses", rr.Image(img))
    # Stage 3: chosen + refined, and the ground truth.
    _set_time(rec, frame_index, "chosen")
    colors = model.colors if model.has_color and model.colors.max() > 0 else np.full_like(model.colors, 0.7)
    rec.log(
        "world/cam/chosen",
        rr.Points3D(transform_points(estimate.T_cam_obj, pts), colors=(colors * 255).astype(np.uint8), radii=0.002),
    )
    lines = [
        f"# {estimate.obj_name}: scene {frame.scene_id}, image {frame.im_id}",
        f"- hypotheses: {M}, chosen #{estimate.chosen_index}, {confidence_text(estimate)}",
    ]
    if gt is not None:
        rec.log("world/cam/gt", rr.Points3D(transform_points(gt, pts), colors=[0, 230, 0], radii=0.0012))
        e = pose_errors(estimate.T_cam_obj, np.asarray(gt), pts)
        lines.append(
            f"- error vs GT: {e['rot_deg']:.2f} deg, {e['trans_mm']:.1f} mm, ADD {e['add_mm']:.1f} mm, "
            f"ADD-S {e['adds_mm']:.1f} mm"
        )
        for k in ("rot_deg", "trans_mm", "add_mm"):
            rec.log(f"errors/{k}", rr.Scalars(float(e[k])))
    for name, t in estimate.timings_s.items():
        rec.log(f"timings/{name}", rr.Scalars(float(t)))
    if estimate.timings_s:
        lines.append("- timings: " + ", ".join(f"{k} {v:.3f} s" for k, v in estimate.timings_s.items()))
    rec.log("summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN))


def log_grasp_trial(
    rec,
    trial_index: int,
    *,
    T_world_grasp: np.ndarray,
    width: float,
    success: bool | None = None,
    ee_trajectory: np.ndarray | None = None,
    object_trajectory: np.ndarray | None = None,
    candidates_T_world: np.ndarray | None = None,
    candidate_widths: np.ndarray | None = None,
    label: str = "",
    frame_index: int | None = None,
) -> None:
    """Log one grasp trial: the chosen grasp glyph, other candidates, the end-effector path
    ((T,4,4) poses or (T,3) positions, one `step` each) and the object's path, and the outcome.
    """
    rr = _rr()
    rec.set_time("trial", sequence=int(trial_index))
    if frame_index is not None:
        rec.set_time("frame", sequence=int(frame_index))
    rec.set_time("step", sequence=0)
    seg = grasp_segments_batch(np.asarray(T_world_grasp)[None], np.array([width]))
    color = {True: [0, 220, 0], False: [230, 30, 30], None: [255, 0, 255]}[None if success is None else bool(success)]
    rec.log("world/grasp/chosen", rr.LineStrips3D(seg, colors=color, radii=0.002))
    if candidates_T_world is not None and len(candidates_T_world):
        w = np.full(len(candidates_T_world), width) if candidate_widths is None else np.asarray(candidate_widths)
        rec.log(
            "world/grasp/candidates",
            rr.LineStrips3D(grasp_segments_batch(candidates_T_world, w), colors=[150, 150, 150], radii=0.0008),
        )

    def positions(traj):
        traj = np.asarray(traj, dtype=np.float64)
        return traj[:, :3, 3] if traj.ndim == 3 else traj.reshape(-1, 3)

    if ee_trajectory is not None and len(ee_trajectory):
        p = positions(ee_trajectory)
        rec.log("world/grasp/ee_path", rr.LineStrips3D([p], colors=[255, 160, 0], radii=0.0015))
        obj_p = positions(object_trajectory) if object_trajectory is not None else None
        # One send_columns call per trajectory instead of a Python loop of log() calls.
        steps = rr.TimeColumn("step", sequence=np.arange(len(p)))
        trial = rr.TimeColumn("trial", sequence=np.full(len(p), int(trial_index)))
        rec.send_columns(
            "world/grasp/ee",
            indexes=[trial, steps],
            columns=rr.Points3D.columns(positions=p, radii=np.full(len(p), 0.006)),
        )
        if obj_p is not None and len(obj_p) == len(p):
            rec.send_columns(
                "world/grasp/object",
                indexes=[trial, steps],
                columns=rr.Points3D.columns(positions=obj_p, radii=np.full(len(p), 0.01)),
            )
    outcome = {True: "success", False: "failure", None: "outcome unknown"}[None if success is None else bool(success)]
    rec.log(
        "world/grasp/log",
        rr.TextLog(
            f"trial {trial_index}: {outcome}{' - ' + label if label else ''}", level="INFO" if success else "WARN"
        ),
    )
