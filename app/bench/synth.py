"""`bench synth`: images/s of `synthesize` at 640x480 with a per-part breakdown.

Each repeat renders a fresh dataset (one scene, `--images-per-scene` images, a different seed
per repeat) into a temporary folder, timing the parts inside `synthesize`: physics (building
and settling the scene), render, masks (lone-object ray casts + BOP gt_info), noise (sensor
model) and writing (PNGs, JSON, models). The mesh cache is warmed first so that generating
the procedural objects (once per machine) is not counted. Reported: medians over repeats.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
from pathlib import Path

from app.sim.synth import PARTS, synthesize


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--preset", default="ycbv-like")
    parser.add_argument("--images-per-scene", type=int, default=10)
    parser.add_argument("--width", type=int, default=640)
    parser.add_argument("--height", type=int, default=480)
    parser.add_argument("--renderer", choices=("tiny", "raycast"), default="tiny")


def run(args: argparse.Namespace) -> dict:
    repeats = max(1, int(args.repeats))
    with tempfile.TemporaryDirectory(prefix="bench_synth_") as tmp:
        # Warm-up: materialises the catalogue meshes and imports everything.
        synthesize(args.preset, Path(tmp) / "warm", scenes=1, images_per_scene=1, seed=args.seed,
                   width=args.width, height=args.height, backend=args.renderer, progress=False)
        runs = []
        for r in range(repeats):
            rep = synthesize(args.preset, Path(tmp) / f"run{r}", scenes=1, images_per_scene=args.images_per_scene,
                             seed=args.seed + 1 + r, width=args.width, height=args.height, backend=args.renderer,
                             progress=False)
            runs.append(rep)
    ips = [r.images_per_s for r in runs]
    per_image = {p: statistics.median(r.part_seconds[p] / r.n_images for r in runs) for p in PARTS}
    return {
        "benchmark": "synth",
        "preset": args.preset,
        "renderer": args.renderer,
        "width": args.width,
        "height": args.height,
        "images_per_scene": args.images_per_scene,
        "repeats": repeats,
        "images_per_s": statistics.median(ips),
        "images_per_s_all": ips,
        "images_per_cpu_s": statistics.median(r.n_images / max(r.cpu_seconds, 1e-9) for r in runs),
        "seconds_per_image_by_part": per_image,
        "seconds_per_image_total": statistics.median(r.seconds / r.n_images for r in runs),
        "machine": {"cpus": os.cpu_count(), "load_avg_1min": os.getloadavg()[0], "python": platform.python_version()},
        "note": ("images_per_s is wall-clock on a shared machine (load_avg shows how busy it was); "
                 "images_per_cpu_s divides by this process's CPU time, a load-independent figure; "
                 "'writing' is the time the main loop waited for the writer thread plus models/JSON"),
    }
