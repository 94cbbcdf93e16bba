"""`estimate`: the poses of library objects in one RGB-D image, as JSON (+ pictures, run folder).

One `--object` prints that object's JSON; several (or `--all`) print {"objects": [...]}, one
entry per object in the order asked, every object estimated on the one shared scene
(`app.estimation.scene_estimate`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_json
from app.core.validate import non_negative_int, output_file, output_folder, positive_float, warn

HELP = "estimate the poses of library objects in one RGB-D image; JSON out, optional pictures"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from app.commands.estimator_flags import add_estimator_flags

    p.add_argument("--library", type=Path, required=True, help="object library folder (python -m app register)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--object", nargs="+", metavar="NAME", help="name(s) of objects in the library")
    which.add_argument("--all", action="store_true", help="every object of the library")
    src = p.add_argument_group("input: a BOP dataset image, or image files")
    src.add_argument("--dataset", type=Path, help="BOP dataset folder")
    src.add_argument("--split", default="test")
    src.add_argument("--scene", type=non_negative_int, help="scene id (with --dataset)")
    src.add_argument("--image", type=non_negative_int, help="image id (with --dataset)")
    src.add_argument("--rgb", type=Path, help="RGB image file")
    src.add_argument("--depth", type=Path, help="16-bit depth PNG")
    src.add_argument("--camera", type=Path, help="BOP camera.json (fx, fy, cx, cy, width, height, depth_scale)")
    src.add_argument("--depth-scale", type=positive_float, default=None, help="depth x scale = mm (default: camera.json or 1.0)")
    p.add_argument("--json", type=output_file, default=None, help="write the result JSON here (default: stdout only)")
    p.add_argument("--picture", type=output_file, default=None, help="PNG overlay of the hypotheses coloured by score")
    p.add_argument("--out", type=output_folder, default=None, help="run folder for `python -m app view`")
    p.add_argument("--record", type=output_file, default=None, help="write a rerun recording (.rrd)")
    p.add_argument("--instances", default="1", metavar="N|auto",
                   help="poses of up to N instances of the object (auto: as many as are found), one per instance, "
                        "best first; the first is the top-level pose of the JSON")
    add_estimator_flags(p)


def load_input(args):
    from app.bop import BopDataset
    from app.bop import io as bio
    from app.core.types import RGBDFrame

    if args.dataset is not None:
        if args.scene is None or args.image is None:
            raise AppError("with --dataset, give --scene and --image")
        ds = BopDataset(args.dataset)
        frame = ds.load_frame(args.split, args.scene, args.image)
        gt = [g.T_cam_obj for g in ds.gt(args.split, args.scene, args.image)]
        return frame, gt
    if not (args.rgb and args.depth and args.camera):
        raise AppError("give either --dataset/--scene/--image or --rgb, --depth and --camera")
    camera, file_scale = bio.load_camera_json(args.camera)
    scale = args.depth_scale if args.depth_scale is not None else file_scale
    if scale is None:
        warn(f"{args.camera} has no depth_scale and no --depth-scale was given; taking 1.0 "
             "(depth PNG values in millimetres)")
        scale = 1.0
    rgb = bio.load_rgb(args.rgb)
    depth = bio.load_depth(args.depth, scale)
    if rgb.shape[:2] != depth.shape or depth.shape != (camera.height, camera.width):
        raise AppError(f"{args.rgb} is {rgb.shape[1]}x{rgb.shape[0]}, {args.depth} is {depth.shape[1]}x{depth.shape[0]} "
                       f"and {args.camera} says {camera.width}x{camera.height}; they must be the same size")
    return RGBDFrame(rgb, depth, camera), []


def not_found_json(name: str) -> dict:
    """The answer when no generator produced a hypothesis: the object is not here."""
    return {"object": name, "T_cam_obj": None, "score": None, "found": False, "confidence": 0.0, "n_hypotheses": 0}


def estimate_to_json(est, gt_T=None, diameter=None) -> dict:
    from app.core.types import SOURCE_NAMES

    out = {
        "object": est.obj_name,
        "T_cam_obj": est.T_cam_obj.tolist(),
        "score": est.score,
        "found": bool(est.found),
        "confidence": None if est.confidence is None else float(est.confidence),
        "chosen_source": SOURCE_NAMES.get(int(est.hypotheses.source[est.chosen_index]), "other"),
        "n_hypotheses": len(est.hypotheses),
        "timings_s": est.timings_s,
    }
    if gt_T is not None:
        from app.geometry.transforms import rotation_error_deg

        out["translation_error_mm"] = float(np.linalg.norm(est.T_cam_obj[:3, 3] - gt_T[:3, 3]) * 1000)
        out["rotation_error_deg"] = float(rotation_error_deg(est.T_cam_obj[:3, :3], gt_T[:3, :3]))
    return out


def closest_gt(est_T, gts):
    if not gts:
        return None
    d = [np.linalg.norm(est_T[:3, 3] - g[:3, 3]) for g in gts]
    return gts[int(np.argmin(d))]


def _objects(args):
    from app.library.library import ObjectLibrary

    lib = ObjectLibrary(args.library)
    names = lib.names() if args.all else list(dict.fromkeys(args.object))
    if not names:
        raise AppError(f"the library {args.library} holds no object; register one (python -m app register)")
    return [lib.load(n) for n in names]


def run(args) -> int:
    from app.commands.estimator_flags import estimator_config, method_of, scorer_of
    from app.estimation.estimator import estimate_poses, parse_instances
    from app.estimation.scene_estimate import estimate_scene, for_each_object, object_cost
    from app.geometry.scene import Scene

    config, method = estimator_config(args), method_of(args)
    objs = _objects(args)
    instances = parse_instances(args.instances)
    frame, gts = load_input(args)
    scorer = None
    if "zephyr" in method:
        from app.scoring.weights import load_scorer

        scorer = load_scorer(scorer_of(args))
    gt_for_oracle = None
    if "oracle" in method:
        if not gts:
            raise AppError("the oracle needs ground truth (a --dataset image with scene_gt.json)")
        if len(objs) > 1:
            raise AppError("the oracle is told one object's ground truth; give one --object")
        gt_for_oracle = gts[0]
    scene = Scene(frame)
    started = time.perf_counter()
    if instances == 1:
        got = estimate_scene(scene, objs, method, scorer=scorer, config=config,
                             gt_T_cam_obj=None if gt_for_oracle is None else {objs[0].name: gt_for_oracle})
        per_object = [[] if got[o.name] is None else [got[o.name]] for o in objs]
    else:
        per_object = for_each_object(objs, lambda o: estimate_poses(scene, o, method, instances, scorer=scorer,
                                                                    config=config, gt_T_cam_obj=gt_for_oracle),
                                     config.threads, object_cost)
    seconds = time.perf_counter() - started
    results = [_object_json(o, ests, gts, instances) for o, ests in zip(objs, per_object, strict=True)]
    result = results[0] if len(objs) == 1 and not args.all else {
        "objects": results, "found": [r["object"] for r in results if r["found"]], "seconds": seconds}
    print(json.dumps(result, indent=2))
    if args.json:
        atomic_write_json(args.json, result)
    drawn = [(o, ests[0]) for o, ests in zip(objs, per_object, strict=True) if ests]
    if args.picture:
        _picture(args.picture, frame, drawn, several=len(objs) > 1 or args.all)
    if args.out:
        from app.viewers.run_folder import save_run_frame

        for o, est in drawn:
            save_run_frame(args.out, frame, o.model, est, gt_T_cam_obj=closest_gt(est.T_cam_obj, gts))
    if args.record:
        from app.viewers import rerun_log

        rec = rerun_log.open_recording(args.record, "zephyr-estimate")
        for i, (o, est) in enumerate(drawn):
            rerun_log.log_estimate(rec, frame, o.model, est, frame_index=i, gt=closest_gt(est.T_cam_obj, gts))
        rerun_log.close(rec)
    for o, ests in zip(objs, per_object, strict=True):
        print(_summary(o.name, ests), file=sys.stderr)
    if len(objs) > 1:
        print(f"{len(objs)} objects in {seconds:.2f} s ({seconds / len(objs):.2f} s per object)", file=sys.stderr)
    return 0


def _object_json(obj, ests: list, gts: list, instances) -> dict:
    if not ests:
        return not_found_json(obj.name)
    out = estimate_to_json(ests[0], closest_gt(ests[0].T_cam_obj, gts))
    if instances != 1:
        out["instances"] = [estimate_to_json(e, closest_gt(e.T_cam_obj, gts)) for e in ests]
    return out


def _summary(name: str, ests: list) -> str:
    if not ests:
        return f"{name}: not found (no pose hypotheses in this image)"
    est = ests[0]
    conf = "n/a" if est.confidence is None else f"{est.confidence:.2f}"
    return (f"pose of {name}: {'found' if est.found else 'NOT FOUND'} (confidence {conf}), score {est.score:.3f}, "
            f"{len(ests)} instance(s), {len(est.hypotheses)} hypotheses, {est.timings_s.get('total', 0):.2f} s")


def _picture(path, frame, drawn: list, several: bool) -> None:
    """One overlay: one object's best hypotheses and its pose (labelled found or not), or, for
    several objects, the poses of those found only (a pose not trusted is not drawn as one)."""
    from app.viewers._common import confidence_text
    from app.viewers.pictures import hypotheses_overlay, save_png

    img = np.asarray(frame.rgb)
    shown = [(o, e) for o, e in drawn if e.found] if several else drawn
    label = (f"{len(shown)} of {len(drawn)} objects found" + (": " + ", ".join(o.name for o, _ in shown) if shown else "")
             if several else None)
    for i, (o, est) in enumerate(shown):
        last = i == len(shown) - 1
        img = hypotheses_overlay(img, frame.K, o.model.points, est.hypotheses.T_cam_obj, est.hypothesis_scores,
                                 chosen_T=est.T_cam_obj, top_k=3 if several else 10, colorbar=last,
                                 label=(label if last else None) if several else confidence_text(est))
    if several and not shown:  # nothing found: the frame with the label
        img = hypotheses_overlay(img, frame.K, np.zeros((1, 3)), np.zeros((0, 4, 4)), np.zeros(0), top_k=0,
                                 colorbar=False, label=label)
    save_png(path, img)
