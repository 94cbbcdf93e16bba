"""`grasp`: rehearse grasps of a library object in simulated cluttered scenes with the Panda.

Each trial drops the object and distractors on a table, renders the camera image, takes the
object's pose (estimated with both+ZePHyR, PPF-only, or ground truth), plans a reachable,
collision-free grasp from the library's annotations in the robot frame and executes it in
PyBullet (DIRECT). The estimator's flags (`--method`, `--preset`, ...) apply to `--pose-source
estimated`; `--seed` seeds the scenes too. Prints a markdown summary; `--json` writes the contract keys `trials`,
`successes`, `success_rate`, `time_per_trial_s` and `per_trial` (pose error and outcome).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from app.core.errors import AppError
from app.core.validate import (
    finite_float,
    fraction,
    non_negative_float,
    non_negative_int,
    output_file,
    positive_int,
)

HELP = "rehearse grasps of an object in simulated cluttered scenes"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--library", type=Path, required=True, help="object library folder")
    parser.add_argument("--object", required=True, help="object name in the library")
    parser.add_argument("--scenes", type=positive_int, default=10, help="number of scenes (one trial each)")
    parser.add_argument(
        "--pose-source",
        choices=("estimated", "gt", "ppf"),
        default="estimated",
        help="estimated: both+zephyr; ppf: PPF's own top pose; gt: ground truth",
    )
    parser.add_argument(
        "--distractors",
        type=non_negative_int,
        nargs=2,
        default=(2, 4),
        metavar=("MIN", "MAX"),
        help="clutter objects besides the target per scene",
    )
    parser.add_argument(
        "--camera-eye",
        type=finite_float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="camera position in the robot base frame, metres (default 0.85 -0.2 0.42)",
    )
    parser.add_argument(
        "--camera-target",
        type=finite_float,
        nargs=3,
        default=None,
        metavar=("X", "Y", "Z"),
        help="point the camera looks at, base frame (default 0.5 0 0.03)",
    )
    parser.add_argument(
        "--min-visib",
        type=fraction,
        default=0.1,
        metavar="FRACTION",
        help="draw a scene again while the camera sees less than this share of the target's "
        "silhouette (BOP's visib_fract rule for test targets; default 0.1, 0 keeps every scene)",
    )
    parser.add_argument(
        "--grasps",
        choices=("library", "hull", "both"),
        default="both",
        help="library: the object's annotations; hull: annotated on the convex hull, the "
        "simulator's collision shape; both (default): the library's whose contacts lie on the "
        "hull, and the hull's",
    )
    parser.add_argument(
        "--pose-noise",
        type=non_negative_float,
        nargs=2,
        default=(0.0, 0.0),
        metavar=("T_MM", "R_DEG"),
        help="add Gaussian pose noise (translation std mm, rotation std deg) before planning, "
        "to measure how much pose error the grasps tolerate",
    )
    parser.add_argument("--json", type=output_file, default=None, help="write the summary JSON here")
    parser.add_argument("--markdown", type=output_file, default=None, help="write the markdown summary here")
    parser.add_argument("--record", type=output_file, default=None, help="write a rerun recording (.rrd) of the trials")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    from app.commands.estimator_flags import add_estimator_flags

    add_estimator_flags(parser)


def run(args: argparse.Namespace) -> int:
    import numpy as np

    if args.distractors[0] > args.distractors[1]:
        raise AppError(f"--distractors MIN MAX: MIN {args.distractors[0]} is above MAX {args.distractors[1]}")
    if args.camera_eye is not None and args.camera_target is not None and \
            np.linalg.norm(np.subtract(args.camera_eye, args.camera_target)) < 1e-3:
        raise AppError(f"--camera-eye {args.camera_eye} and --camera-target {args.camera_target} are the same point; "
                       "the camera needs a direction to look in")
    if not Path(args.library).is_dir():
        raise AppError(f"object library {args.library} does not exist; create it with python -m app register")
    from app.library.library import ObjectLibrary

    ObjectLibrary(args.library).load(args.object)  # name and files judged before the simulator starts
    from app.commands.estimator_flags import estimator_config, given_method, scorer_of
    from app.studies.grasp_summary import summary_markdown
    from app.studies.grasp_trials import run_trials

    config = estimator_config(args)
    summary = run_trials(
        library_dir=args.library,
        object_name=args.object,
        n_scenes=args.scenes,
        pose_source=args.pose_source,
        seed=config.seed,
        distractors=tuple(args.distractors),
        camera_eye=args.camera_eye,
        camera_target=args.camera_target,
        min_visib_fract=args.min_visib,
        grasp_set=args.grasps,
        scorer_path=scorer_of(args),
        config=config,
        method=given_method(args),
        record=args.record,
        pose_noise=(args.pose_noise[0] / 1000.0, args.pose_noise[1]),
        progress=not args.quiet,
    )
    md = summary_markdown(summary)
    print(md)
    from app.core.io import atomic_write_json, atomic_write_text, to_jsonable

    if args.json:
        atomic_write_json(args.json, to_jsonable(summary))
    if args.markdown:
        atomic_write_text(args.markdown, md)
    if summary.get("record_note"):
        print(summary["record_note"], file=sys.stderr)
    return 0
