"""Measure the scan pipeline on synthetic scans (the numbers in docs/notes/reconstruction.md).

    python -m reconstruction.measure --out /tmp/recon_measure [--frames 30] [--objects box can bottle]
        [--ycb ../shared/objects/ycb --ycb-objects cracker_box mug] [--scan-dirs DIR ...]

For every object: render a scan (reconstruction.synthetic, seeded), run `reconstruct`, compare
camera poses with ground truth and the mesh with the true mesh (reconstruction.evaluate).
`--scan-dirs` evaluates existing scan folders instead (e.g. from `synth --preset scan`), taking
the true mesh from SCAN_DIR/gt/mesh.* or --models and the board pose from gt/board_pose.json.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from app.bop import io as bop_io
from app.bop import layout
from app.geometry.board import DEFAULT_BOARD, T_up_board, load_board
from reconstruction.evaluate import reconstruction_errors
from reconstruction.scan import ScanOptions, reconstruct
from reconstruction.synthetic import procedural_object, standing, write_synthetic_scan


def _measure_one(scan_dir: Path, true_mesh_up, spec) -> dict:
    r = reconstruct(scan_dir, spec, ScanOptions(), progress=False)
    m = r.mesh
    v_up = m.vertices + m.T_up_obj[:3, 3]
    out = {"frames": r.report["frames"], "reprojection_error_px": {
        k: v for k, v in r.report["reprojection_error_px"].items() if k != "per_frame"},
        "timings_s": r.report["timings_s"], "fusion_frames_per_s": r.report["fusion_frames_per_s"],
        "mesh": r.report["mesh"], "gt_camera_pose_error": r.report.get("gt_camera_pose_error")}
    out.update(reconstruction_errors(v_up, m.faces, m.vertex_colors, true_mesh_up))
    true_size = (true_mesh_up.bounds[1] - true_mesh_up.bounds[0]).tolist()
    out["true_size_m"] = true_size
    return out


def true_pose_of_bop_scene(scene_dir: Path, obj_id: int = 1):
    """(T_up_obj, model PLY path, board spec): the GT object's pose in the board-up frame of a
    simulated scan scene."""
    scene_dir = Path(scene_dir)
    gt = bop_io.load_scene_gt(scene_dir / layout.SCENE_GT)
    cams = bop_io.load_scene_camera(scene_dir / layout.SCENE_CAMERA)
    key = min(gt)
    T_cam_obj = next(g["T_cam_obj"] for g in gt[key] if g["obj_id"] == obj_id)
    T_cam_world = cams[key]["T_cam_world"]
    T_world_board = np.asarray(json.loads((scene_dir / "gt" / "board_pose.json").read_text())["T_world_board"])
    spec = load_board(scene_dir / "board.json")
    T_up_obj = T_up_board(spec) @ np.linalg.inv(T_world_board) @ np.linalg.inv(T_cam_world) @ T_cam_obj
    return T_up_obj, layout.model_path(scene_dir.parent.parent, obj_id), spec


def true_mesh_of_bop_scene(scene_dir: Path, obj_id: int = 1):
    """The GT model of a simulated scan scene, placed in the board-up frame (trimesh, metres)."""
    import trimesh

    T_up_obj, model, spec = true_pose_of_bop_scene(scene_dir, obj_id)
    mesh = trimesh.load(model, force="mesh")
    mesh.apply_scale(0.001)
    mesh.apply_transform(T_up_obj)
    return mesh, spec


def main(argv=None) -> int:
    import trimesh

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--frames", type=int, default=30)
    ap.add_argument("--objects", nargs="*", default=["box", "can", "bottle"])
    ap.add_argument("--ycb", type=Path, default=None)
    ap.add_argument("--ycb-objects", nargs="*", default=[])
    ap.add_argument("--board", type=Path, default=DEFAULT_BOARD)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--bop-scenes", nargs="*", type=Path, default=[],
                    help="simulated scan scenes (DATASET/test/000000) from `synth --preset scan`")
    args = ap.parse_args(argv)
    if args.bop_scenes:
        results = {}
        for sd in args.bop_scenes:
            true_mesh, bspec = true_mesh_of_bop_scene(sd)
            res = _measure_one(sd, true_mesh, bspec)
            results[str(sd)] = res
            print(json.dumps({str(sd): {k: res[k] for k in ("gt_camera_pose_error", "chamfer_mm",
                                                            "colour_mae_rgb", "true_size_m")}}, indent=1), flush=True)
        args.out.mkdir(parents=True, exist_ok=True)
        (args.out / "measure_bop.json").write_text(json.dumps(results, indent=2))
        return 0
    spec = load_board(args.board)
    args.out.mkdir(parents=True, exist_ok=True)
    meshes = {k: procedural_object(k, seed=args.seed + i) for i, k in enumerate(args.objects)}
    for name in args.ycb_objects:
        if args.ycb is None:
            break
        meshes[name] = standing(trimesh.load(args.ycb / name / "textured.obj", force="mesh"))
    results = {}
    for i, (name, mesh) in enumerate(meshes.items()):
        scan_dir = args.out / name
        t = time.perf_counter()
        if not (scan_dir / "scene_camera.json").is_file():
            write_synthetic_scan(scan_dir, mesh, spec, n_frames=args.frames, seed=args.seed + i)
        render_s = time.perf_counter() - t
        res = _measure_one(scan_dir, mesh, spec)
        res["render_s"] = render_s
        results[name] = res
        print(json.dumps({name: {k: res[k] for k in ("gt_camera_pose_error", "chamfer_mm",
                                                     "chamfer_rec_to_true_mm", "chamfer_true_to_rec_mm",
                                                     "colour_mae_rgb")}}, indent=1), flush=True)
    summary = {
        "median_camera_error_mm": float(np.median([r["gt_camera_pose_error"]["median_mm"] for r in results.values()])),
        "median_camera_error_deg": float(np.median([r["gt_camera_pose_error"]["median_deg"] for r in results.values()])),
        "objects": results,
    }
    (args.out / "measure.json").write_text(json.dumps(summary, indent=2))
    print(json.dumps({k: v for k, v in summary.items() if k != "objects"}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
