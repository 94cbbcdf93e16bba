"""`calibrate`: fit the pose confidence on simulated BOP datasets, or check it on any dataset.

Fit (the one command to rerun when the rater changes):
  python -m app calibrate --data /tmp/cal/fit --out assets/scorer/calibration.json
Check (never fits, never chooses a constant):
  python -m app calibrate --check DIR --library LIB --figure docs/notes/reliability.png
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import tempfile
from pathlib import Path

from app.commands.estimator_flags import add_min_confidence
from app.core.errors import AppError
from app.core.validate import output_file

HELP = "fit the pose confidence on simulated datasets (with absent queries), or check it on a dataset"


def add_arguments(p: argparse.ArgumentParser) -> None:
    from app.estimation.confidence import FEATURES
    from app.studies import calibration as cal

    p.add_argument("--data", type=Path, nargs="+", help="simulated BOP datasets to fit on (synth --absent N)")
    p.add_argument("--check", type=Path, nargs="+", help="datasets to measure the shipped (or --calibration) fit on")
    p.add_argument("--out", type=output_file, default=None, help="calibration JSON to write (with --data)")
    p.add_argument("--calibration", type=Path, default=None, help="calibration JSON to check (default: the shipped one)")
    p.add_argument("--library", type=Path, default=None, help="object library (default: DATASET/library)")
    p.add_argument("--method", default="both+zephyr", help="estimator method whose rater is calibrated")
    p.add_argument("--absent", choices=("auto", "side", "all", "none"), default="auto",
                   help="absent-object queries: the simulator's side file, every other model of the dataset, "
                        "or none (auto: side file when present, else all)")
    p.add_argument("--features", default=",".join(cal.FIT_FEATURES),
                   help=f"evidence to fit on, comma-separated, of: {', '.join(FEATURES)}")
    p.add_argument("--cache-dir", type=Path, default=None,
                   help="where the per-dataset evidence caches go (default: the system temp folder)")
    p.add_argument("--hypotheses-cache", type=Path, default=None, metavar="DIR",
                   help="keep the generated hypotheses here (one folder per dataset), so a refit after the "
                        "rater changes only rates them again")
    p.add_argument("--figure", type=output_file, default=None, help="reliability diagram PNG (with --check)")
    p.add_argument("--report", type=output_file, default=None, help="figures as JSON (with --check)")
    p.add_argument("--limit", type=int, default=None, help="only the first N images of each dataset")
    add_min_confidence(p)


def _cache_path(args, dataset: Path) -> Path:
    root = args.cache_dir or Path(tempfile.gettempdir()) / "zephyr_calibration"
    tag = hashlib.sha1(f"{dataset.resolve()}|{args.method}|{args.absent}".encode()).hexdigest()[:12]
    return root / f"{dataset.name}_{tag}.npz"


def _hypotheses_dir(args, dataset: Path) -> Path | None:
    if args.hypotheses_cache is None:
        return None
    tag = hashlib.sha1(str(dataset.resolve()).encode()).hexdigest()[:12]
    return args.hypotheses_cache / f"{dataset.name}_{tag}"


def run(args) -> int:
    import numpy as np

    from app.core.io import atomic_write_json
    from app.estimation.confidence import CALIBRATION_PATH, NO_COLOUR, load_calibration
    from app.estimation.estimator import parse_method
    from app.studies import calibration as cal

    if bool(args.data) == bool(args.check):
        raise AppError("give either --data (fit) or --check (measure)")
    _, rater = parse_method(args.method)

    def gather(dirs, chosen_by=None):
        return [cal.collect(d, _cache_path(args, d), args.library, args.method, absent=args.absent, limit=args.limit,
                            hypotheses_dir=_hypotheses_dir(args, d), chosen_by=chosen_by)
                for d in dirs]

    if args.data:
        from app.estimation.confidence import FEATURES

        unknown = [f for f in args.features.split(",") if f not in FEATURES]
        if unknown:
            raise AppError(f"unknown --features {', '.join(unknown)}; choose from {', '.join(FEATURES)}")
        out = args.out or CALIBRATION_PATH
        parts = gather(args.data)
        data = cal.merge(parts)
        # one group per scene of each dataset: the isotonic map's folds leave out whole scenes
        groups = np.concatenate([k * 100_000 + part["scene_id"].astype(np.int64) for k, part in enumerate(parts)])
        features = args.features.split(",")
        model = cal.fit_calibration(data["x"], data["right"], groups, features=features)
        plain = cal.fit_calibration(data["x"], data["right"], groups, features=cal.without_colour(features))
        p = cal.probabilities(model, data, plain)
        fig = cal.check(p, data, args.min_confidence)
        old = json.loads(Path(out).read_text()) if Path(out).is_file() else {}
        raters = {**old.get("raters", {}), rater: model.to_json(), rater + NO_COLOUR: plain.to_json()}
        fitted = {**old.get("fitted", {}), rater: {"method": args.method, "data": [str(d) for d in args.data],
                                                    "n_queries": fig["n_queries"], "n_right": fig["n_right"],
                                                    "n_absent": fig["n_absent"], "ece_on_fit": fig["ece"]}}
        atomic_write_json(out, {"raters": raters, "fitted": fitted,
                                "refit": "python -m app calibrate --data DIR... --out " + str(out)})
        print(json.dumps(fig, indent=2))
        print(f"wrote {out} ({fig['n_queries']} queries, {fig['n_right']} right)", file=sys.stderr)
        return 0
    model = load_calibration(rater, args.calibration)
    if model is None:
        raise AppError(f"no calibration for rater '{rater}'; fit one with --data")
    data = cal.merge(gather(args.check, args.calibration))  # the poses the checked fit chooses
    p = cal.probabilities(model, data, load_calibration(rater + NO_COLOUR, args.calibration))
    fig = cal.check(p, data, args.min_confidence)
    print(json.dumps(fig, indent=2))
    if args.report:
        atomic_write_json(args.report, fig)
    if args.figure:
        cal.reliability_diagram(p, data["right"].astype(float), args.figure,
                                ", ".join(d.name for d in args.check))
    return 0
