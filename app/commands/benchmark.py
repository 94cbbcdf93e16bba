"""`benchmark`: regenerate lmo-like / ycbv-like and write the report with the paper's tables.

The estimator's flags (`--preset`, `--align`, ..., `--scorer`/`--weights`) apply to every method;
each run's CSV is named by its settings and weights (`app.studies.run_names`), so other settings
or weights re-rate the cached hypotheses instead of reusing another run's CSV.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from app.core.validate import output_folder, positive_float, positive_int, seed_value

HELP = "regenerate the benchmark datasets and the report with the paper's tables"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from app.commands.estimator_flags import add_estimator_flags
    from app.studies import parallel

    parser.add_argument("--out", type=output_folder, required=True, help="report folder (report.md, report.json, runs/, pictures/)")
    parser.add_argument("--quick", action="store_true", help="a few images per benchmark: a smoke test of the whole chain")
    parser.add_argument("--datasets", type=Path, default=None,
                        help="where the benchmark datasets live (default: OUT/datasets); existing ones are reused")
    parser.add_argument("--regenerate", action="store_true", help="render the datasets again even if present")
    parser.add_argument("--only", choices=("lmo-like", "ycbv-like"), default=None, help="run one benchmark only")
    parser.add_argument("--methods", default=None,
                        help="comma-separated subset of methods (default: the Table 1 methods + ablation extras)")
    parser.add_argument("--budget-minutes", type=positive_float, default=None,
                        help="stop adding images when this much time is spent (methods advance together, so the "
                             "report covers the same first images for all); a rerun resumes")
    parser.add_argument("--models", choices=("true", "scanned", "both"), default="true",
                        help="rate with the datasets' true meshes (default), with each object's own simulated "
                             "two-sided scan (the demo's, built once into DATASET/library-scanned-KEY), or both side "
                             "by side; poses are always scored against the true models' ground truth")
    parser.add_argument("--scan-frames", type=positive_int, default=None,
                        help="with --models scanned|both: simulated scan frames per pass (default: the demo's 24)")
    parser.add_argument("--scan-seed", type=seed_value, default=None,
                        help="with --models scanned|both: seed of the simulated scans (default 0); another seed scans "
                             "the same objects again, to see how far the scanned rows move with the scan alone")
    parser.add_argument("--report-only", action="store_true",
                        help="only rewrite OUT/report.md (and the plot) from OUT/report.json")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    add_estimator_flags(parser, method=False)
    parallel.add_arguments(parser)


def run(args: argparse.Namespace) -> int:
    import sys

    from app.studies import benchmark as B

    if args.report_only:
        import json

        from app.core.errors import AppError

        src = args.out / "report.json"
        if not src.is_file():
            raise AppError(f"{src} not found; run the benchmark first")
        B._write_report(args.out, json.loads(src.read_text()))
        print((args.out / "report.md").read_text())
        return 0
    kw = {}
    if args.only:
        kw["benchmarks"] = tuple(b for b in B.BENCHMARKS if b.name == args.only)
    if args.methods:
        from app.core.errors import AppError
        from app.estimation.estimator import METHODS

        ms = tuple(m.strip() for m in args.methods.split(",") if m.strip())
        bad = [m for m in ms if m not in METHODS]
        if bad:
            raise AppError(f"unknown method(s) {', '.join(bad)}; choose from: {', '.join(METHODS)}")
        kw["methods"] = ms
    if args.scan_frames is not None or args.scan_seed is not None:
        from app.studies.scanned_library import ScanSettings

        default = ScanSettings()
        kw["scan_settings"] = ScanSettings(frames=default.frames if args.scan_frames is None else args.scan_frames,
                                           seed=default.seed if args.scan_seed is None else args.scan_seed)
    from app.commands.estimator_flags import estimator_config, scorer_of
    from app.studies.parallel import pool_from_args

    try:
        with pool_from_args(args, progress=not args.quiet) as pool:
            report = B.run_benchmark(args.out, quick=args.quick, datasets_dir=args.datasets,
                                     regenerate=args.regenerate,
                                     time_budget_s=args.budget_minutes * 60 if args.budget_minutes else None,
                                     progress=not args.quiet, weights=scorer_of(args), pool=pool,
                                     config=estimator_config(args), models=args.models, **kw)
    except KeyboardInterrupt:
        print(f"interrupted; runs finished so far are kept under {args.out}/runs and resume on the next call",
              file=sys.stderr)
        return 130
    print((args.out / "report.md").read_text())
    print(f"wrote {args.out / 'report.md'} and {args.out / 'report.json'} in {report['seconds']:.0f} s")
    return 0
