"""`bop`: run the estimator on every target of a BOP dataset and write a BOP results CSV."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.core.validate import output_file, output_folder, positive_int

HELP = "run the estimator on a BOP dataset and write a BOP results CSV"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from app.commands.estimator_flags import add_estimator_flags
    from app.studies import parallel

    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset folder (real LM-O / YCB-V or synth output)")
    parser.add_argument("--split", default="test", help="dataset split (default: test)")
    parser.add_argument("--out", type=output_file, required=True, help="results CSV to write (resumed if it exists)")
    parser.add_argument("--library", type=output_folder, default=None,
                        help="object library folder (default: DATASET/library; missing objects are registered from "
                             "the dataset's models)")
    parser.add_argument("--limit", type=positive_int, default=None, help="only the first N target images")
    parser.add_argument("--overwrite", action="store_true", help="start again instead of resuming an existing --out")
    parser.add_argument("--record", type=output_file, default=None, help="write a rerun recording (.rrd) of the estimates")
    parser.add_argument("--single-instance", action="store_true",
                        help="one estimate per target object even where inst_count says there are several "
                             "(default: up to inst_count, one per instance, by pose-space suppression)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    add_estimator_flags(parser)
    parallel.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import sys

    from app.commands.estimator_flags import estimator_config, method_of, scorer_of
    from app.studies.bop_runner import run_bop
    from app.studies.parallel import pool_from_args, requested

    config, method = estimator_config(args), method_of(args)
    if args.record is not None and requested(args):
        from app.core.errors import AppError

        raise AppError("--record sees every estimate in this process; leave out --workers / --ray-address")
    scorer = None  # None: the runner loads the shipped weights where the method needs them
    if scorer_of(args) is not None and method.endswith("+zephyr"):
        from app.scoring.weights import load_scorer

        scorer = load_scorer(scorer_of(args))
    rec, on_estimate = None, None
    if args.record is not None:
        from app.viewers import rerun_log

        rec = rerun_log.open_recording(args.record, "zephyr-bop")

        def on_estimate(frame, obj, est, gt_T, index):
            rerun_log.log_estimate(rec, frame, obj.model, est, frame_index=index, gt=gt_T)
    try:
        with pool_from_args(args, progress=not args.quiet) as pool:
            s = run_bop(args.dataset, method, args.out, split=args.split, library_dir=args.library,
                        limit=args.limit, overwrite=args.overwrite, seed=config.seed, progress=not args.quiet,
                        on_estimate=on_estimate, config=config, pool=pool, scorer=scorer,
                        instances=not args.single_instance)
    except KeyboardInterrupt:
        print(f"interrupted; {args.out} holds every image finished so far; rerun the same command to resume",
              file=sys.stderr)
        return 130
    finally:
        if rec is not None:
            rerun_log.close(rec)
    print(f"{s.out}: {s.n_rows} rows; {s.n_images} images estimated now, {s.n_images_skipped} already done, "
          f"{s.n_failed} targets without an estimate; {s.seconds:.1f} s")
    if s.stage_seconds:
        print("mean seconds per image: " + ", ".join(f"{k} {v:.3f}" for k, v in sorted(s.stage_seconds.items())))
    return 0
