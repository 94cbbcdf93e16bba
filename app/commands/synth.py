"""`synth`: render a BOP-format dataset of simulated scenes (see app/sim/synth.py for presets)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.core.validate import int_in, output_folder, positive_int, seed_value

HELP = "render a BOP-format dataset of simulated scenes (presets lmo-like, ycbv-like, scan, train)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from app.sim.sensor import RANDOM_SENSORS, SENSOR_PRESETS
    from app.sim.synth import PRESETS

    parser.add_argument("--preset", choices=list(PRESETS), default="ycbv-like",
                        help="; ".join(f"{k}: {v.description}" for k, v in PRESETS.items()))
    parser.add_argument("--out", type=output_folder, required=True, help="output dataset folder (BOP layout)")
    parser.add_argument("--scenes", type=positive_int, default=1, help="number of scenes")
    parser.add_argument("--images-per-scene", type=positive_int, default=None,
                        help="images per scene (default 5; 48 for --preset scan)")
    parser.add_argument("--seed", type=seed_value, default=0)
    parser.add_argument("--objects", type=Path, default=None,
                        help="folder of extra TRAINING objects (<name>.urdf, <name>/textured.obj or mesh files), "
                             "e.g. ../shared/objects/ycb; used by --preset train (and as distractors)")
    parser.add_argument("--width", type=int_in(16, 4096), default=640)
    parser.add_argument("--height", type=int_in(16, 4096), default=480)
    parser.add_argument("--split", default=None, help="split folder name (default: test; train for --preset train)")
    parser.add_argument("--board", default=None, help="board JSON for --preset scan (default assets/boards/charuco_5x7.json)")
    parser.add_argument("--scan-object", default="duck", help="catalogue object for --preset scan")
    parser.add_argument("--scan-pose", default="upright", choices=("upright", "side", "flipped"),
                        help="--preset scan: the object standing, or turned over (a two-sided scan's second pass)")
    parser.add_argument("--renderer", choices=("tiny", "raycast"), default="tiny",
                        help="PyBullet's CPU renderer (default) or Open3D ray casting")
    parser.add_argument("--sensor", choices=[*SENSOR_PRESETS, "random"], default="default",
                        help="sensor preset: default (the model every set so far used), ideal (no noise), "
                             "kinect1, xtion, d435 (docs/notes/sim.md), or random: one of "
                             f"{'/'.join(RANDOM_SENSORS)} per scene")
    parser.add_argument("--noise-free", action="store_true", help="switch the sensor model off (= --sensor ideal)")
    parser.add_argument("--room", action="store_true",
                        help="walls, floor and clutter around the table, cameras that cut objects at the border")
    parser.add_argument("--absent", type=int_in(0, 100), default=0, metavar="N",
                        help="also query N objects per image that are NOT in the scene (inst_count 0, in "
                             "test_targets_absent.json), for the confidence's calibration and checks")
    parser.add_argument("--copies", type=int_in(1, 5), default=1, metavar="N",
                        help="each drawn object stands 1..N times in its scene (several instances)")
    parser.add_argument("--force", action="store_true", help="replace an existing non-empty --out")


def run(args: argparse.Namespace) -> int:
    from app.sim.synth import synthesize

    report = synthesize(
        args.preset, args.out, scenes=args.scenes, images_per_scene=args.images_per_scene, seed=args.seed,
        width=args.width, height=args.height, objects_dir=args.objects, split_name=args.split, board=args.board,
        scan_object=args.scan_object, scan_pose=args.scan_pose, sensor="ideal" if args.noise_free else args.sensor,
        backend=args.renderer, room=args.room, overwrite=args.force, absent=args.absent, copies=args.copies,
    )
    print(f"wrote {report.n_images} images in {report.n_scenes} scenes to {report.out_dir} "
          f"({report.images_per_s:.2f} images/s; objects: {', '.join(report.obj_ids.values())})")
    return 0
