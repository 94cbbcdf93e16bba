"""`board`: write a printable fiducial board at true scale, or detect a board in one image.

    python -m app board --out board.png --dpi 300 [--board board.json] [--pdf board.pdf]
    python -m app board detect IMAGE --board board.json [--camera camera.json] [--overlay out.png]

`board detect` is the first debugging tool for a scan: it runs the same detector and pose code
as `scan` and prints JSON (marker_ids, marker_corners, charuco_ids, charuco_corners, and with a
camera T_cam_board and reprojection_error_px).
"""

from __future__ import annotations

import argparse
import io
import json
import sys
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.validate import check_intrinsics, float_in, output_file

HELP = "write a printable fiducial board (board --out), or detect it in an image (board detect)"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=output_file, default=None, help="PNG to write (with DPI metadata)")
    parser.add_argument("--dpi", type=float_in(30.0, 2400.0), default=300.0, help="print resolution (dots per inch)")
    parser.add_argument("--board", type=Path, default=None,
                        help="board JSON (default: assets/boards/charuco_5x7.json)")
    parser.add_argument("--pdf", type=output_file, default=None, help="also write a true-scale PDF here")
    parser.add_argument("--margin-mm", type=float_in(0.0, 100.0), default=10.0,
                        help="white border around the board (quiet zone and a scale caption)")
    sub = parser.add_subparsers(dest="action", metavar="detect")
    d = sub.add_parser("detect", help="detect the board in one image and print JSON")
    d.add_argument("image", type=Path, help="photo or rendered image (PNG/JPG)")
    d.add_argument("--board", type=Path, default=argparse.SUPPRESS, required=True,
                   help="board JSON with the printed board's true sizes (metres)")
    d.add_argument("--camera", type=Path, default=None,
                   help="BOP camera.json (fx, fy, cx, cy, width, height[, dist]) or OpenCV "
                        "calibration YAML (camera_matrix, distortion_coefficients)")
    d.add_argument("--overlay", type=output_file, default=None, help="write a PNG with the detections drawn")


def run(args: argparse.Namespace) -> int:
    if getattr(args, "action", None) == "detect":
        return _detect(args)
    if args.out is None:
        raise AppError("give --out board.png to write a board, or use 'board detect IMAGE --board B'")
    return _write(args)


def _write(args: argparse.Namespace) -> int:
    import cv2
    from PIL import Image

    from app.core.io import atomic_write_bytes
    from app.geometry.board import DEFAULT_BOARD, board_image, board_size_m, load_board

    spec = load_board(args.board or DEFAULT_BOARD)
    ppm = args.dpi / 0.0254
    img = board_image(spec, ppm)
    m = int(round(args.margin_mm / 1000.0 * ppm))
    if m > 0:
        img = cv2.copyMakeBorder(img, m, m, m, m, cv2.BORDER_CONSTANT, value=255)
        w, h = board_size_m(spec)
        length = spec.square_length if spec.type == "charuco" else spec.marker_length
        what = "square" if spec.type == "charuco" else "marker"
        caption = (f"{spec.type} {spec.dictionary} {w * 1000:.0f} x {h * 1000:.0f} mm, "
                   f"{what} {length * 1000:.1f} mm: print at 100% and check with a ruler")
        scale = max(0.3, 0.35 * m / 30.0)
        thick = max(1, int(round(scale * 1.5)))
        (tw, th), _ = cv2.getTextSize(caption, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
        if th < 0.7 * m and tw < img.shape[1] - 2 * m:
            cv2.putText(img, caption, (m, img.shape[0] - (m - th) // 2), cv2.FONT_HERSHEY_SIMPLEX,
                        scale, 0, thick, cv2.LINE_AA)
    pil = Image.fromarray(img)
    buf = io.BytesIO()
    pil.save(buf, format="PNG", dpi=(args.dpi, args.dpi))
    atomic_write_bytes(args.out, buf.getvalue())
    out = {"png": str(args.out), "dpi": args.dpi, "width_px": img.shape[1], "height_px": img.shape[0],
           "board_size_mm": [round(v * 1000, 2) for v in board_size_m(spec)], "board": spec.to_json()}
    if args.pdf is not None:
        buf = io.BytesIO()
        pil.convert("RGB").save(buf, format="PDF", resolution=args.dpi)
        atomic_write_bytes(args.pdf, buf.getvalue())
        out["pdf"] = str(args.pdf)
    print(json.dumps(out, indent=2))
    return 0


def _detect(args: argparse.Namespace) -> int:
    import cv2

    from app.bop.io import read_image
    from app.geometry.board import load_board
    from reconstruction.detect import BoardDetector, load_camera

    spec = load_board(args.board)
    img = read_image(args.image, cv2.IMREAD_GRAYSCALE)
    detector = BoardDetector(spec)
    det = detector.detect(img)
    out = det.to_json()
    if args.camera is not None:
        cam = load_camera(args.camera)
        if cam.width and cam.height and (cam.width, cam.height) != (img.shape[1], img.shape[0]):
            raise AppError(f"camera file is for {cam.width}x{cam.height} images but {args.image} is "
                           f"{img.shape[1]}x{img.shape[0]}; use the matching calibration")
        check_intrinsics(cam.K, img.shape[1], img.shape[0], str(args.camera))
        pose = detector.pose(det, cam)
        out["T_cam_board"] = None if pose is None else pose.T_cam_board.tolist()
        out["reprojection_error_px"] = None if pose is None else pose.reprojection_error_px
        out["n_points"] = 0 if pose is None else pose.n_points
    if args.overlay is not None:
        from app.core.io import atomic_write_bytes

        vis = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if len(det.marker_ids):
            cv2.aruco.drawDetectedMarkers(vis, [c.reshape(1, 4, 2).astype(np.float32) for c in det.marker_corners],
                                          det.marker_ids.reshape(-1, 1).astype(np.int32))
        if len(det.charuco_ids):
            cv2.aruco.drawDetectedCornersCharuco(vis, det.charuco_corners.reshape(-1, 1, 2).astype(np.float32),
                                                 det.charuco_ids.reshape(-1, 1).astype(np.int32))
        ok, png = cv2.imencode(".png", vis)
        atomic_write_bytes(args.overlay, png.tobytes())
    print(json.dumps(out))
    if not len(det.marker_ids):
        print(f"no markers of this board ({spec.dictionary}) found in {args.image}; check the "
              "dictionary and that the board is in focus and large enough", file=sys.stderr)
    return 0
