"""`view RUN_DIR`: serve the viser page of a run folder (see app.viewers.run_folder)."""

from __future__ import annotations

import argparse
from pathlib import Path

from app.core.validate import port_number

HELP = "serve the viser page for a run folder"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "run_dir",
        type=Path,
        metavar="RUN_DIR",
        help="run folder written by `estimate --out` or run_demo.py (holds frames/)",
    )
    parser.add_argument(
        "--port", type=port_number, default=8080, help="port to serve on; the next free one is used (and said) if it is taken"
    )
    parser.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind; 127.0.0.1 keeps the page local, 0.0.0.0 shares it on the network",
    )
    parser.add_argument("--no-robot", action="store_true", help="do not load the Panda model")


def run(args: argparse.Namespace) -> int:
    from app.viewers.viser_page import serve

    serve(args.run_dir, port=args.port, host=args.host, block=True, load_robot=not args.no_robot)
    return 0
