"""`bench TARGET`: a microbenchmark, printed and written as JSON (medians over repeats)."""

from __future__ import annotations

import argparse
import importlib
import json

from app.core.errors import AppError
from app.core.io import atomic_write_json, to_jsonable
from app.core.validate import output_file, positive_int, seed_value

HELP = "microbenchmarks (synth, features, scoring, hypotheses, scan, workers, estimate), JSON out"
TARGETS = ("synth", "features", "scoring", "hypotheses", "scan", "workers", "estimate")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name in TARGETS:
        p = sub.add_parser(name, help=f"benchmark {name}")
        p.add_argument("--json", type=output_file, default=None, help="also write the JSON here")
        p.add_argument("--repeats", type=positive_int, default=5, help="repeats; medians are reported")
        try:
            mod = importlib.import_module(f"app.bench.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"app.bench.{name}":
                raise
            mod = None
        if getattr(mod, "ESTIMATOR_FLAGS", False):  # the estimator's flags bring their own --seed
            from app.commands.estimator_flags import add_estimator_flags

            add_estimator_flags(p)
        else:
            p.add_argument("--seed", type=seed_value, default=0)
        if mod is not None:
            mod.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    try:
        mod = importlib.import_module(f"app.bench.{args.target}")
    except ModuleNotFoundError as e:
        if e.name != f"app.bench.{args.target}":
            raise
        raise AppError(f"the '{args.target}' benchmark is not built yet in this version") from None
    if getattr(mod, "ESTIMATOR_FLAGS", False):
        from app.commands.estimator_flags import estimator_config, method_of, scorer_of

        args.config, args.method, args.scorer = estimator_config(args), method_of(args), scorer_of(args)
    result = to_jsonable(mod.run(args))
    print(json.dumps(result, indent=2))
    if args.json:
        atomic_write_json(args.json, result)
    return 0
