"""`register MESH --name NAME --library DIR`: add a mesh to an object library.

Prints the time of every step: registration is the whole cost of a new object (no training).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from app.core.errors import AppError
from app.core.validate import json_repr, output_folder, seed_value

HELP = "add a mesh to an object library (points, PPF table, SIFT features, grasps)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("mesh", type=Path, help="OBJ, PLY or GLB mesh (texture or vertex colours), metres")
    parser.add_argument("--name", required=True, help="object name in the library")
    parser.add_argument("--library", required=True, type=output_folder, help="library folder (created if missing)")
    parser.add_argument(
        "--symmetries",
        default=None,
        help="one BOP models_info entry (mm) as inline JSON or a .json file, e.g. "
        '\'{"symmetries_continuous": [{"axis": [0,0,1], "offset": [0,0,0]}]}\'',
    )
    parser.add_argument("--grasps", type=Path, default=None, help="grasps JSON to store instead of annotating")
    parser.add_argument("--units", choices=("m", "mm"), default="m", help="units of the mesh file (default m)")
    parser.add_argument("--force", action="store_true", help="replace an object of the same name")
    parser.add_argument("--seed", type=seed_value, default=0, help="seed of the surface sampling and grasp annotation")
    parser.add_argument(
        "--skip", default="", help="extras not to build now, comma-separated: ppf,sift,grasps (default: none)"
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _parse_symmetries(text: str | None) -> dict | None:
    if text is None:
        return None
    p = Path(text)
    if not text.lstrip().startswith("{") and p.suffix == ".json":
        if not p.is_file():
            raise AppError(f"symmetries file {p} does not exist")
        text = p.read_text()
    try:
        sym = json.loads(text)
    except json.JSONDecodeError as e:
        raise AppError(f"--symmetries is not valid JSON ({e}); give a BOP models_info entry or a .json file") from None
    if not isinstance(sym, dict):
        raise AppError(f"--symmetries must be a JSON object (one BOP models_info entry), got {json_repr(sym)}")
    return sym


def run(args: argparse.Namespace) -> int:
    from app.registration import register_object

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s: %(message)s")
    report = register_object(
        args.mesh,
        args.name,
        args.library,
        symmetries=_parse_symmetries(args.symmetries),
        force=args.force,
        grasps_file=args.grasps,
        seed=args.seed,
        progress=not args.quiet,
        units=args.units,
        skip=tuple(s.strip() for s in args.skip.split(",") if s.strip()),
    )
    print(
        f"registered '{report.name}' in {report.dir}: {report.n_points} points, "
        f"diameter {report.diameter * 1000:.1f} mm, colour {'yes' if report.has_color else 'no'}"
    )
    for step, sec in report.timings_s.items():
        if step == "total":
            continue
        note = f"  (skipped: {report.skipped[step]})" if step in report.skipped else ""
        print(f"  {step:<9s} {sec:8.3f} s{note}")
    print(f"  {'total':<9s} {report.timings_s['total']:8.3f} s  (no training needed)")
    for w in report.warnings:
        print(f"warning: {w}")
    return 0
