"""The demo's run folder: summary.json (**contract**), summary.md, pictures, run.rrd, frames/."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_json, atomic_write_text, to_jsonable
from app.core.types import Grasp
from app.geometry.transforms import invert_T
from app.studies.grasp_summary import NOT_ATTEMPTED
from app.viewers import rerun_log
from app.viewers._common import confidence_text
from app.viewers.pictures import hypotheses_overlay
from app.viewers.run_folder import save_run_frame
from grasping.io import library_grasps


def _median(values):
    v = [x for x in values if x is not None]
    return float(np.median(v)) if v else None


def build_summary(args, obj, scan, reg, scenes, timings) -> dict:
    errs = [s.pose_error for s in scenes]
    with_gt = [e for e in errs if e.get("mssd_recall") is not None]
    grasps = [s.grasp for s in scenes if s.grasp]

    attempted = [g for g in grasps if g.get("outcome") not in (None, *NOT_ATTEMPTED)]
    found = sum(s.estimate is not None and s.estimate.found for s in scenes)
    return to_jsonable({
        "object": obj.name,
        "method": args.method,
        "scan": {
            "source": "mesh" if args.mesh else ("user" if args.scan_dir else "simulated"),
            "mesh": str(Path("scan") / "mesh.obj") if not args.mesh else str(args.mesh),
            "chamfer_mm": scan.chamfer_mm,
            "frames": scan.report.get("frames"),
            "camera_pose_error": scan.report.get("gt_camera_pose_error"),
            "reprojection_error_px": (scan.report.get("reprojection_error_px") or {}).get("median"),
            "passes": [{"scan_dir": a["scan_dir"], "alignment_fitness": a["fitness"], "alignment_rmse_mm": a["rmse_mm"]}
                       for a in scan.report.get("passes", [])],
            "seconds": scan.seconds,
        },
        "register_s": float(reg.timings_s.get("total", timings.get("register", 0.0))),
        "register_steps_s": reg.timings_s,
        "model": {"points": reg.n_points, "diameter_m": reg.diameter, "has_color": reg.has_color},
        "pose": {
            "scenes": len(scenes),
            "found": found,
            "not_found": len(scenes) - found,
            "mssd_recall": float(np.mean([e["mssd_recall"] for e in with_gt])) if with_gt else None,
            "mssd_recall_at_0.1d": (float(np.mean([e["mssd_mm"] is not None and e["mssd_mm"] < 100 * obj.model.diameter
                                                    for e in with_gt])) if with_gt else None),
            "median_mssd_mm": _median([e.get("mssd_mm") for e in with_gt]),
            "median_te_mm": _median([e.get("te_mm") for e in with_gt]),
            "median_re_deg": _median([e.get("re_deg") for e in with_gt]),
            "per_scene": [{"scene": s.scene, **s.pose_error,
                           "score": (s.estimate.score if s.estimate is not None else None),
                           "confidence": (s.estimate.confidence if s.estimate is not None else None),
                           "found": bool(s.estimate is not None and s.estimate.found),
                           "timings_s": (s.estimate.timings_s if s.estimate is not None else None)} for s in scenes],
        },
        "grasp": {
            "trials": len(grasps),
            "attempted": len(attempted),
            "successes": int(sum(g["success"] for g in grasps)),
            "success_rate": (float(np.mean([g["success"] for g in grasps])) if grasps else None),
            "per_scene": [{"scene": s.scene, **s.grasp} for s in scenes if s.grasp],
        },
        "timings_s": timings,
        "complete": True,
    })


def summary_markdown(s: dict) -> str:
    def f(x, fmt="{:.2f}"):
        return "n/a" if x is None else fmt.format(x)

    ch = s["scan"]["chamfer_mm"] or {}
    lines = [
        f"# Scan-to-grasp demo: {s['object']}",
        "",
        "| stage | result |",
        "|---|---|",
        f"| scan | {s['scan']['source']}; Chamfer {f(ch.get('scan_to_true'))} / {f(ch.get('true_to_scan'))} mm "
        f"(scan->true / true->scan); reprojection {f(s['scan']['reprojection_error_px'])} px"
        + "".join(f"; pass {k + 2} aligned, fitness {f(a['alignment_fitness'])}, RMSE {f(a['alignment_rmse_mm'])} mm"
                  for k, a in enumerate(s["scan"].get("passes", [])[1:])) + " |",
        f"| register | {f(s['register_s'], '{:.1f}')} s, {s['model']['points']} points, no training |",
        f"| pose ({s['method']}) | found in {s['pose']['found']}/{s['pose']['scenes']} scenes "
        f"(not found: {s['pose'].get('not_found', 0)}); MSSD recall "
        f"{f(s['pose']['mssd_recall'])}; median MSSD {f(s['pose']['median_mssd_mm'], '{:.1f}')} mm, "
        f"te {f(s['pose']['median_te_mm'], '{:.1f}')} mm, re {f(s['pose']['median_re_deg'], '{:.1f}')} deg |",
        f"| grasp | {s['grasp']['successes']}/{s['grasp']['trials']} lifted (success rate {f(s['grasp']['success_rate'])}); "
        f"{s['grasp']['attempted']} attempted, none on a pose not found |",
        "",
        "| timing | seconds |",
        "|---|---|",
    ]
    lines += [f"| {k} | {v:.1f} |" for k, v in s["timings_s"].items()]
    lines += ["", "| scene | MSSD mm | te mm | re deg | confidence | grasp |", "|---|---|---|---|---|---|"]
    grasp_by_scene = {g["scene"]: g for g in s["grasp"]["per_scene"]}
    for p in s["pose"]["per_scene"]:
        g = grasp_by_scene.get(p["scene"], {})
        lines.append(f"| {p['scene']} | {f(p.get('mssd_mm'), '{:.1f}')} | {f(p.get('te_mm'), '{:.1f}')} | "
                     f"{f(p.get('re_deg'), '{:.1f}')} | {f(p.get('confidence'))} | {g.get('outcome', '-')} |")
    return "\n".join(lines) + "\n"


def write_outputs(run_dir: Path, args, obj, scan, reg, scenes, timings) -> dict:
    """Pictures, run frames for the viewer, the rerun recording, then the summary."""
    run_dir = Path(run_dir)
    (run_dir / "pictures").mkdir(exist_ok=True)
    try:
        grasps = library_grasps(obj)[:50]  # the best-rated candidates, for the viewer's glyphs
    except AppError:  # an object registered without grasps still gets its pictures
        grasps = []
    rec = rerun_log.open_recording(run_dir / "run.rrd", "zephyr-demo")
    try:
        for i, s in enumerate(scenes):
            if s.estimate is None or s.frame is None:
                continue
            est = s.estimate
            hypotheses_overlay(s.frame.rgb, s.frame.K, obj.model.points, est.hypotheses.T_cam_obj, est.hypothesis_scores,
                               chosen_T=est.T_cam_obj, out_path=run_dir / "pictures" / f"scene_{s.scene:03d}.png",
                               label=confidence_text(est))
            executed = None
            if s.trace.get("T_world_grasp") is not None and s.T_world_cam is not None:
                T_world_obj = s.T_world_cam @ est.T_cam_obj  # the grasp was planned on the estimate
                executed = Grasp(invert_T(T_world_obj) @ s.trace["T_world_grasp"], float(s.trace["width"]), 1.0)
            save_run_frame(run_dir, s.frame, obj.model, est, gt_T_cam_obj=s.T_cam_obj_gt, T_world_cam=s.T_world_cam,
                           name=f"scene_{s.scene:03d}", grasps=grasps, executed_grasp=executed,
                           executed_success=s.grasp.get("success") if executed is not None else None)
            rerun_log.log_estimate(rec, s.frame, obj.model, est, frame_index=i, gt=s.T_cam_obj_gt, T_world_cam=s.T_world_cam)
            if executed is not None:
                rerun_log.log_grasp_trial(rec, i, T_world_grasp=s.trace["T_world_grasp"], width=float(s.trace["width"]),
                                          success=s.grasp.get("success"), ee_trajectory=s.trace.get("ee"),
                                          object_trajectory=s.trace.get("object"),
                                          candidates_T_world=s.trace.get("candidates"),
                                          label=s.grasp.get("outcome", ""), frame_index=i)
    finally:
        rerun_log.close(rec)
    summary = build_summary(args, obj, scan, reg, scenes, timings)
    atomic_write_text(run_dir / "summary.md", summary_markdown(summary))
    atomic_write_json(run_dir / "summary.json", summary)
    return summary


def print_summary(summary: dict, run_dir: Path) -> None:
    print()
    print(summary_markdown(summary))
    print(f"run folder: {run_dir}  (view: python -m app view {run_dir}; recording: {run_dir / 'run.rrd'})")
