"""`bench hypotheses`: time per object and 640x480 image of PPF, SIFT, ICP, registration, OpenCV PPF.

The scene is generated deterministically (`app.studies.hypothesis_scenes.render_scene`): a procedural
textured box of ~1000 model points on a table with four distractors, ray-cast at 640x480 with
1 mm depth noise. Every figure is the median over `--repeats` runs, in seconds; `ppf_profile`
gives the stages of the median PPF run.
"""

from __future__ import annotations

import argparse

import numpy as np

from app.core.timing import time_calls
from app.geometry.transforms import rotation_error_deg
from app.hypotheses.icp import refine_pose
from app.hypotheses.ppf import ppf_hypotheses
from app.hypotheses.ppf_model import build_ppf_model
from app.hypotheses.sift import build_sift_model, sift_hypotheses
from app.studies.hypothesis_scenes import object_model_from_mesh, render_scene, textured_box


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--no-opencv", action="store_true", help="skip OpenCV's PPF (slow to train)")


def run(args: argparse.Namespace) -> dict:
    from scipy.spatial.transform import Rotation

    reps = max(1, int(args.repeats))
    cpu_s: dict[str, float] = {}

    def timed(fn, repeats: int, name: str):
        """(median wall time, last result) of `fn()`; the median process CPU time goes to
        `cpu_s[name]` (what the call costs without the waiting a shared, loaded machine adds)."""
        t = time_calls(fn, repeats)
        cpu_s[name] = t.cpu_s
        return t.wall_s, t.out

    seed = int(args.seed)
    mesh = textured_box((0.14, 0.10, 0.07), seed=seed)
    model = object_model_from_mesh(mesh, seed=seed)
    scene = render_scene(mesh, seed=seed, depth_noise=0.001)
    frame, T_gt = scene.frame, scene.T_cam_obj

    ppf_build_s, ppf = timed(lambda: build_ppf_model(model), reps, "register_ppf")
    sift_build_s, sift = timed(
        lambda: build_sift_model(mesh, model, n_views=60, seed=seed), max(1, reps // 2), "register_sift"
    )

    profiles = []

    def run_ppf():
        prof: dict = {}
        h = ppf_hypotheses(frame, ppf, model, top_k=100, profile=prof)
        profiles.append(prof)
        return h

    ppf_s, h_ppf = timed(run_ppf, reps, "ppf")
    sift_s, h_sift = timed(lambda: sift_hypotheses(frame, sift, max_hypotheses=1000, seed=seed), reps, "sift")

    rng = np.random.default_rng(seed)
    d = rng.normal(size=3)
    d /= np.linalg.norm(d)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(np.deg2rad(5.0) * d).as_matrix()
    P[:3, 3] = 0.01 * np.roll(d, 1)
    icp_s, icp = timed(lambda: refine_pose(frame, model, T_gt @ P), reps, "icp")

    def close(T):
        te = np.linalg.norm(T[:, :3, 3] - T_gt[:3, 3], axis=1)
        re = rotation_error_deg(T[:, :3, :3], T_gt[None, :3, :3])
        re = np.minimum(re, 180.0 - re)  # box: 180 deg flips look alike (crude, for a sanity flag)
        return bool(np.any((te < 0.01) & (re < 5.0)))

    out = {
        "ppf_s": ppf_s,
        "sift_s": sift_s,
        "icp_s": icp_s,
        "register_s": ppf_build_s + sift_build_s,
        "register_ppf_s": ppf_build_s,
        "register_sift_s": sift_build_s,
        "n_model_points": int(len(model.points)),
        "n_ppf_points": int(len(ppf.points)),
        "n_ppf_entries": int(len(ppf.keys)),
        "n_sift_features": int(len(sift)),
        "n_ppf_hypotheses": len(h_ppf),
        "n_sift_hypotheses": len(h_sift),
        "ppf_found_truth": close(h_ppf.T_cam_obj),
        "sift_found_truth": close(h_sift.T_cam_obj) if len(h_sift) else False,
        "icp_fitness": icp.fitness,
        "icp_error_mm": float(np.linalg.norm(icp.T_cam_obj[:3, 3] - T_gt[:3, 3]) * 1000),
        "ppf_profile": sorted(profiles, key=lambda p: p["total_s"])[len(profiles) // 2],
        "image": [frame.camera.width, frame.camera.height],
        "repeats": reps,
    }
    if not getattr(args, "no_opencv", False):
        from app.studies.opencv_ppf import opencv_ppf_hypotheses, train_opencv_ppf

        det, train_s = train_opencv_ppf(model)
        opencv_s, h_ocv = timed(lambda: opencv_ppf_hypotheses(frame, det, model, top_k=100), reps, "opencv_ppf")
        out.update(
            opencv_ppf_s=opencv_s,
            opencv_ppf_train_s=train_s,
            opencv_found_truth=close(h_ocv.T_cam_obj) if len(h_ocv) else False,
            speedup_vs_opencv=opencv_s / max(ppf_s, 1e-9),
        )
    out["cpu_s"] = cpu_s
    return out
