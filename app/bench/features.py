"""`bench features`: point-difference features for 100 and 1100 hypotheses x 1000 points.

Target (issue 4): 1100 hypotheses <= 0.03 s. The frame is 640x480 (a plane at 0.7 m with
textured noise) and the model 1000 points on a 5 cm sphere; hypotheses are random rotations
with translations scattered by 5 cm around the object, like the PPF/SIFT output of one image.
The timed call is `point_differences` exactly as the estimator calls it (fresh output tensor);
the observation is prepared once, outside the timing, and reported separately. `features_cpu_s`
is the CPU time of the same calls: on the shared 2-core machine it separates the work from the
time spent waiting for a core.
"""

from __future__ import annotations

import argparse
import os

import numpy as np

from app.core.timing import median_time, time_calls
from app.core.types import CameraIntrinsics, ObjectModel, PoseHypotheses, RGBDFrame
from app.scoring import features as F
from app.scoring.handcrafted import handcrafted_scores


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--points", type=int, default=1000, help="model points per hypothesis")
    parser.add_argument("--counts", default="100,1100", help="hypothesis counts, comma-separated")
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's choice)")
    parser.add_argument("--chunk", type=int, default=None, help="hypotheses per inner block (default: the module's)")
    parser.add_argument(
        "--feature-threads",
        type=int,
        default=None,
        help="threads inside the feature kernels (default: the module's, 1)",
    )


def make_inputs(n_points: int, n_hyps: int, width: int, height: int, seed: int):
    """(frame, model, hypotheses) of the benchmark, reproducible from `seed`."""
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics.from_fov(width, height, 45.0)
    depth = (0.7 + rng.normal(0, 0.001, (height, width))).astype(np.float32)
    rgb = rng.integers(0, 256, (height, width, 3), dtype=np.uint8)
    frame = RGBDFrame(rgb, depth, cam)
    p = rng.normal(size=(n_points, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    model = ObjectModel(
        "bench_sphere",
        (0.05 * p).astype(np.float32),
        p.astype(np.float32),
        rng.random((n_points, 3)).astype(np.float32),
        0.1,
    )
    T = np.zeros((n_hyps, 4, 4))
    T[:, :3, :3] = Rotation.random(n_hyps, random_state=seed).as_matrix()
    T[:, :3, 3] = np.array([0.0, 0.0, 0.6]) + rng.normal(0, 0.05, (n_hyps, 3))
    T[:, 3, 3] = 1.0
    return frame, model, PoseHypotheses(T, np.zeros(n_hyps), np.zeros(n_hyps, dtype=np.int8))


def run(args: argparse.Namespace) -> dict:
    import torch

    if args.threads:
        torch.set_num_threads(args.threads)
    chunk = args.chunk or F.DEFAULT_CHUNK
    ft = args.feature_threads or F.DEFAULT_THREADS
    counts = [int(c) for c in str(args.counts).split(",") if c.strip()]
    frame, model, hyps_all = make_inputs(args.points, max(counts), args.width, args.height, args.seed)
    prep = median_time(lambda: F.prepare_observation(frame), args.repeats, warmup=True)
    obs = F.prepare_observation(frame)
    out: dict = {
        "features_s": {},
        "features_cpu_s": {},
        "features_with_mask_s": {},
        "free_space_s": {},
        "handcrafted_s": {},
        "prepare_observation_s": prep,
    }
    for m in counts:
        h = hyps_all.subset(np.arange(m))
        calls = {
            "features_s": lambda h=h: F.point_differences(obs, model, h, chunk=chunk, threads=ft),
            "features_with_mask_s": lambda h=h: F.point_differences(
                obs, model, h, return_valid=True, chunk=chunk, threads=ft
            ),
            "free_space_s": lambda h=h: F.free_space_violation(obs, model, h, chunk=chunk, threads=ft),
            "handcrafted_s": lambda h=h: handcrafted_scores(obs, model, h, threads=ft),
        }
        for key, fn in calls.items():
            # warm-up: the first call allocates the workspace and caches the model tensors
            t = time_calls(fn, args.repeats, warmup=True)
            out[key][str(m)] = t.wall_s
            if key == "features_s":
                out["features_cpu_s"][str(m)] = t.cpu_s
    out["target_features_1100_s"] = 0.03
    out["setup"] = {
        "points": args.points,
        "image": [args.width, args.height],
        "chunk": chunk,
        "torch_threads": torch.get_num_threads(),
        "feature_threads": ft,
        "repeats": args.repeats,
        "seed": args.seed,
        "load_average_1min": os.getloadavg()[0],
    }
    return out
