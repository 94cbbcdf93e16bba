"""`bench TARGET`: a microbenchmark, printed and written as JSON (medians over repeats)."""

from __future__ import annotations

import argparse
import importlib
import json

from app.core.errors import AppError
from app.core.io import atomic_write_json, to_jsonable
from app.core.validate import output_file, positive_int, seed_value

HELP = "microbenchmarks (synth, features, scoring, hypotheses, scan, workers), JSON out"
TARGETS = ("synth", "features", "scoring", "hypotheses", "scan", "workers")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    sub = parser.add_subparsers(dest="target", metavar="TARGET", required=True)
    for name in TARGETS:
        p = sub.add_parser(name, help=f"benchmark {name}")
        p.add_argument("--json", type=output_file, default=None, help="also write the JSON here")
        p.add_argument("--repeats", type=positive_int, default=5, help="repeats; medians are reported")
        p.add_argument("--seed", type=seed_value, default=0)
        try:
            mod = importlib.import_module(f"app.bench.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"app.bench.{name}":
                raise
            continue
        mod.add_arguments(p)


def run(args: argparse.Namespace) -> int:
    try:
        mod = importlib.import_module(f"app.bench.{args.target}")
    except ModuleNotFoundError as e:
        if e.name != f"app.bench.{args.target}":
            raise
        raise AppError(f"the '{args.target}' benchmark is not built yet in this version") from None
    result = to_jsonable(mod.run(args))
    print(json.dumps(result, indent=2))
    if args.json:
        atomic_write_json(args.json, result)
    return 0
