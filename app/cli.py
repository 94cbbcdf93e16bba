"""`python -m app COMMAND`: one module per command under `app.commands`, imported lazily.

Lazy imports keep `--help` fast: a command's module, and what it pulls in (torch, Open3D,
PyBullet), loads only when that command runs.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from app.core.errors import AppError
from app.core.flags import OneLineParser

# name -> one-line help; the module app.commands.<name> (dashes -> underscores) implements it.
COMMANDS: dict[str, str] = {
    "synth": "render a BOP-format dataset of simulated scenes (presets lmo-like, ycbv-like, scan)",
    "board": "write a printable fiducial board, or detect it in an image (board detect)",
    "scan": "reconstruct a textured mesh from a scan folder",
    "register": "add a mesh to an object library (points, PPF table, SIFT features, grasps)",
    "estimate": "estimate an object's pose in one RGB-D image; JSON out, optional pictures",
    "bop": "run the estimator on a BOP dataset and write a BOP results CSV",
    "evaluate": "AR report (VSD/MSSD/MSPD) of a results CSV against a BOP dataset",
    "calibrate": "fit the pose confidence on simulated datasets (with absent queries), or check it on a dataset",
    "train": "train the zero-shot scorer on simulated scenes of training objects",
    "grasp": "rehearse grasps of an object in simulated cluttered scenes",
    "view": "serve the viser page for a run folder",
    "bench": "microbenchmarks (synth, features, scoring, hypotheses, scan, workers), JSON out",
    "benchmark": "regenerate the benchmark datasets and the report with the paper's tables",
}


def _load(name: str):
    return importlib.import_module(f"app.commands.{name.replace('-', '_')}")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m app",
        description="Zero-shot 6D pose estimation and scan-to-grasp (ZePHyR).",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        sub.add_parser(name, help=help_text, add_help=False)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    if not argv or argv[0] in ("-h", "--help"):
        parser.print_help()
        return 0 if argv else 2
    name = argv[0]
    if name not in COMMANDS:
        parser.print_usage(sys.stderr)
        print(f"error: unknown command {name!r}; choose one of: {', '.join(COMMANDS)}", file=sys.stderr)
        return 2
    module = _load(name)
    cmd_parser = OneLineParser(prog=f"python -m app {name}", description=module.HELP)
    module.add_arguments(cmd_parser)
    try:
        args = cmd_parser.parse_args(argv[1:])
    except SystemExit as e:  # --help (0) or a bad flag (2): a code for in-process callers too
        return int(e.code or 0)
    try:
        return int(module.run(args) or 0)
    except AppError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; partial outputs were removed", file=sys.stderr)
        return 130
