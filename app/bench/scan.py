"""`bench scan`: TSDF fusion throughput at 2 mm voxels (target >= 20 frames/s), plus board poses.

Frames are ray-cast once (reconstruction.synthetic: a procedural box on the default board,
640x480, realistic depth noise); the timed part is what `scan` does per accepted frame: depth
masking to the working box + VoxelBlockGrid block allocation + integration. Board detection and
pose per frame are timed separately. Medians over --repeats.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from app.geometry.board import DEFAULT_BOARD, board_size_m, load_board
from reconstruction.detect import BoardDetector, Camera
from reconstruction.fusion import TsdfFusion, mask_depth, object_footprint
from reconstruction.poses import frame_pose
from reconstruction.synthetic import ScanCamera, ScanRenderer, orbit_poses, procedural_object


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=int, default=12, help="frames per repeat")
    parser.add_argument("--voxel-mm", type=float, default=2.0, help="TSDF voxel size in mm")
    parser.add_argument("--object", default="box", choices=("box", "can", "bottle"))


def run(args: argparse.Namespace) -> dict:
    spec = load_board(DEFAULT_BOARD)
    mesh = procedural_object(args.object, seed=args.seed)
    cam = ScanCamera()
    renderer = ScanRenderer(mesh, spec, cam, supersample=1)
    rng = np.random.default_rng(args.seed)
    poses = orbit_poses(args.frames, target_z=0.05, seed=args.seed)
    t0 = time.perf_counter()
    frames = [renderer.render(T, rng) for T in poses]
    render_s = (time.perf_counter() - t0) / len(frames)
    K = cam.K

    detector = BoardDetector(spec)
    camera = Camera(K, np.zeros(0), cam.width, cam.height)
    det_times = []
    fps = []
    for p_rgb, _ in frames:
        t = time.perf_counter()
        frame_pose(detector, p_rgb, camera)
        det_times.append(time.perf_counter() - t)
    T_up_cams = list(poses)  # world = board-up frame in the synthetic scan
    box = object_footprint([d for _, d in frames], [K] * len(frames), T_up_cams,
                           np.array(board_size_m(spec)) / 2)
    per_frame = []
    n_vertices = 0
    for _ in range(max(1, args.repeats)):
        fusion = TsdfFusion(args.voxel_mm / 1000.0)
        t = time.perf_counter()
        for (rgb, depth), T in zip(frames, T_up_cams, strict=False):
            fusion.integrate(rgb, mask_depth(depth, K, T, box), K, np.linalg.inv(T))
        dt = time.perf_counter() - t
        per_frame.append(dt / len(frames))
        fps.append(len(frames) / dt)
        n_vertices = len(fusion.extract_mesh(1.0)[0])
    return {
        "benchmark": "scan",
        "voxel_mm": args.voxel_mm,
        "frames": len(frames),
        "image": [cam.width, cam.height],
        "repeats": args.repeats,
        "frames_per_s": float(np.median(fps)),
        "fusion_ms_per_frame_median": float(np.median(per_frame) * 1000),
        "board_pose_ms_per_frame_median": float(np.median(det_times) * 1000),
        "render_s_per_frame": render_s,
        "fused_vertices": int(n_vertices),
        "target_frames_per_s": 20.0,
        "note": "fusion = depth masking to the object's box + block allocation + integration (CPU)",
    }
