"""`bop`: run the estimator on every target of a BOP dataset and write a BOP results CSV."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.core.validate import non_negative_int, output_file, output_folder, positive_int, seed_value

HELP = "run the estimator on a BOP dataset and write a BOP results CSV"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from app.estimation.estimator import METHODS
    from app.studies import parallel

    parser.add_argument("--dataset", type=Path, required=True, help="BOP dataset folder (real LM-O / YCB-V or synth output)")
    parser.add_argument("--split", default="test", help="dataset split (default: test)")
    parser.add_argument("--method", required=True, choices=METHODS, help="hypotheses + rating")
    parser.add_argument("--out", type=output_file, required=True, help="results CSV to write (resumed if it exists)")
    parser.add_argument("--library", type=output_folder, default=None,
                        help="object library folder (default: DATASET/library; missing objects are registered from "
                             "the dataset's models)")
    parser.add_argument("--limit", type=positive_int, default=None, help="only the first N target images")
    parser.add_argument("--overwrite", action="store_true", help="start again instead of resuming an existing --out")
    parser.add_argument("--seed", type=seed_value, default=0)
    parser.add_argument("--refine-top-k", type=positive_int, default=None, metavar="K",
                        help="ICP-refine the K best-rated hypotheses and keep the best re-rated one "
                             "(default 5; 1 = the paper's single refinement)")
    parser.add_argument("--align", type=non_negative_int, default=None, metavar="ITERS",
                        help="projective alignment iterations for every hypothesis before rating "
                             "(default 3; 0 = the paper)")
    parser.add_argument("--exact-top", type=non_negative_int, default=None, metavar="N",
                        help="rate the N best again with the exact (per-hypothesis grouping) network "
                             "(default 16; 0 = fast only)")
    parser.add_argument("--exact-subsets", type=non_negative_int, default=None, metavar="R",
                        help="average each exact score over all points and R random 3/4 subsets "
                             "(default 4; 0 = all points once, ~4x faster exact stage)")
    parser.add_argument("--no-support-plane", action="store_true",
                        help="keep poses that sink into the scene's dominant plane (for scenes where the "
                             "objects do not stand on it)")
    parser.add_argument("--no-turns", action="store_true",
                        help="keep the refined pose instead of choosing among its shape turns by colour")
    parser.add_argument("--record", type=output_file, default=None, help="write a rerun recording (.rrd) of the estimates")
    parser.add_argument("--single-instance", action="store_true",
                        help="one estimate per target object even where inst_count says there are several "
                             "(default: up to inst_count, one per instance, by pose-space suppression)")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parallel.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import sys

    from app.studies.bop_runner import run_bop
    from app.studies.parallel import pool_from_args, requested

    rec, on_estimate = None, None
    if args.record is not None and requested(args):
        from app.core.errors import AppError

        raise AppError("--record sees every estimate in this process; leave out --workers / --ray-address")
    if args.record is not None:
        from app.viewers import rerun_log

        rec = rerun_log.open_recording(args.record, "zephyr-bop")

        def on_estimate(frame, obj, est, gt_T, index):
            rerun_log.log_estimate(rec, frame, obj.model, est, frame_index=index, gt=gt_T)
    config = None
    if any(v is not None for v in (args.refine_top_k, args.align, args.exact_top, args.exact_subsets)) or \
            args.no_support_plane or args.no_turns:
        from app.estimation.estimator import EstimatorConfig

        d = EstimatorConfig()
        config = EstimatorConfig(seed=args.seed, refine_top_k=args.refine_top_k or d.refine_top_k,
                                 align_iterations=d.align_iterations if args.align is None else args.align,
                                 exact_top_n=d.exact_top_n if args.exact_top is None else args.exact_top,
                                 exact_subsets=d.exact_subsets if args.exact_subsets is None else args.exact_subsets,
                                 support_plane_threshold=None if args.no_support_plane else d.support_plane_threshold,
                                 turn_by_colour=d.turn_by_colour and not args.no_turns)
    try:
        with pool_from_args(args, progress=not args.quiet) as pool:
            s = run_bop(args.dataset, args.method, args.out, split=args.split, library_dir=args.library,
                        limit=args.limit, overwrite=args.overwrite, seed=args.seed, progress=not args.quiet,
                        on_estimate=on_estimate, config=config, pool=pool,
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
