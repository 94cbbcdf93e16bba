"""`scan SCAN_DIR [SCAN_DIR2 ...] --board board.json --out OUT_DIR`: reconstruct a textured mesh.

A scan folder is one BOP scene folder (rgb/, depth/, scene_camera.json) plus the board
definition (`--board`, or SCAN_DIR/board.json when present). Several folders are passes over
one object turned over between them (standing, then on its side or upside down): they are
aligned by their shared surface and fused into one model in the first pass's frame, so that
the underside is closed too; report.json's "passes" gives each alignment's fitness and RMSE. Writes OUT_DIR/mesh.obj (+ .mtl and
mesh_texture.png), mesh.ply (vertex colours), report.json and preview.png; with --register NAME
also adds the mesh to an object library (--library DIR).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from app.core.errors import AppError
from app.core.validate import check_object_name, float_in, int_in, output_folder, positive_float, positive_int

HELP = "reconstruct a textured mesh from a scan folder"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("scan_dir", type=Path, nargs="+",
                        help="BOP scene folder(s): rgb/, depth/, scene_camera.json; one per pass, the object "
                        "turned over between passes")
    parser.add_argument("--board", type=Path, default=None,
                        help="board JSON (default: the first SCAN_DIR's board.json)")
    parser.add_argument("--out", type=output_folder, required=True, help="output folder (written atomically)")
    parser.add_argument("--force", action="store_true", help="replace an existing output folder")
    parser.add_argument("--voxel-mm", type=float_in(0.5, 20.0), default=2.0, help="TSDF voxel size in mm (1-3; 0.5-20 accepted)")
    parser.add_argument("--min-frames", type=positive_int, default=5, help="accepted frames needed")
    parser.add_argument("--min-corners", type=int_in(4), default=8, help="board corners a frame needs")
    parser.add_argument("--max-reproj-px", type=positive_float, default=1.5,
                        help="reject frames whose board reprojection error is above this")
    parser.add_argument("--max-height", type=positive_float, default=0.4, help="tallest object expected (m)")
    parser.add_argument("--faces", type=int_in(4), default=20000, help="simplify to about this many triangles")
    parser.add_argument("--stride", type=positive_int, default=1, help="use every N-th frame")
    parser.add_argument("--register", metavar="NAME", default=None,
                        help="also register the mesh under NAME in --library")
    parser.add_argument("--library", type=output_folder, default=None, help="object library folder for --register")
    parser.add_argument("--quiet", action="store_true", help="no progress bars")


def run(args: argparse.Namespace) -> int:
    from app.geometry.board import load_board
    from reconstruction.scan import ScanOptions, reconstruct, write_outputs

    if args.register is not None:  # judged now, not after minutes of reconstruction
        if args.library is None:
            raise AppError("--register NAME needs --library DIR (the object library folder)")
        from app.library.library import ObjectLibrary

        check_object_name(args.register)
        if args.register in ObjectLibrary(args.library):
            raise AppError(f"object '{args.register}' is already in the library {args.library}; choose another "
                           "--register NAME, or register the mesh later with 'python -m app register ... --force'")
    board = args.board
    if board is None:
        board = args.scan_dir[0] / "board.json"
        if not board.is_file():
            raise AppError(f"no --board given and {board} does not exist; pass --board board.json "
                           "with the printed board's definition")
    spec = load_board(board)
    if args.out.exists() and any(args.out.iterdir()) and not args.force:
        raise AppError(f"{args.out} already exists and is not empty; remove it or pass --force")
    opts = ScanOptions(voxel_size=args.voxel_mm / 1000.0, min_corners=args.min_corners,
                       max_reproj_px=args.max_reproj_px, min_frames=args.min_frames,
                       max_height=args.max_height, target_faces=args.faces, stride=args.stride)
    result = reconstruct(args.scan_dir, spec, opts, progress=not args.quiet)
    out = write_outputs(result, args.out, overwrite=args.force)
    summary = {
        "out": str(out), "mesh": str(out / "mesh.obj"),
        "frames_used": result.report["frames"]["used"], "frames_total": result.report["frames"]["total"],
        "median_reprojection_error_px": result.report["reprojection_error_px"]["median"],
        "size_m": result.report["mesh"]["size_m"], "total_s": result.report["timings_s"]["total_s"],
    }
    if "passes" in result.report:
        summary["passes"] = [{"scan_dir": a["scan_dir"], "alignment_fitness": a["fitness"],
                              "alignment_rmse_mm": a["rmse_mm"]} for a in result.report["passes"]]
    if "gt_camera_pose_error" in result.report:
        summary["gt_camera_pose_error"] = result.report["gt_camera_pose_error"]
    if args.register:
        try:
            from app.registration import register_object
        except ModuleNotFoundError as e:
            raise AppError(f"registration is not available in this version ({e.name} missing); the "
                           f"mesh is in {out}; register it later with 'python -m app register'") from None
        rep = register_object(out / "mesh.obj", args.register, args.library)
        summary["registered"] = {"name": args.register, "library": str(args.library),
                                 "report": getattr(rep, "__dict__", str(rep))}
    print(json.dumps(summary, indent=2, default=str))
    return 0
