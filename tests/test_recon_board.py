"""Board definition, board image, detection accuracy on a synthetic photo, and the `board` command."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.core.errors import AppError
from app.geometry.board import (
    DEFAULT_BOARD,
    T_up_board,
    board_image,
    board_size_m,
    charuco_object_corners,
    load_board,
    marker_object_corners,
    to_cv_board,
)
from reconstruction.detect import BoardDetector, Camera, load_camera

ROOT = Path(__file__).resolve().parents[1]
CONTRACT = {"type": "charuco", "squares_x": 5, "squares_y": 7, "square_length": 0.04,
            "marker_length": 0.02, "dictionary": "DICT_6X6_250"}


def test_contract_example_loads_and_round_trips():
    spec = load_board(CONTRACT)
    assert spec.to_json() == CONTRACT
    assert board_size_m(spec) == pytest.approx((0.2, 0.28))
    assert load_board(DEFAULT_BOARD).type == "charuco"
    grid = load_board(ROOT / "assets" / "boards" / "grid_4x5.json")
    assert board_size_m(grid) == pytest.approx((4 * 0.04 + 3 * 0.01, 5 * 0.04 + 4 * 0.01))


@pytest.mark.parametrize("bad, words", [
    ({"type": "hexagon"}, "type"),
    ({**CONTRACT, "squares_x": "five"}, "integers"),
    ({k: v for k, v in CONTRACT.items() if k != "square_length"}, "missing"),
    ({**CONTRACT, "square_length": 40, "marker_length": 20}, "millimetres"),
    ({**CONTRACT, "marker_length": 0.05}, "smaller than square_length"),
    ({**CONTRACT, "dictionary": "DICT_9X9_1"}, "dictionary"),
    ({**CONTRACT, "dictionary": "DICT_4X4_50", "squares_x": 11, "squares_y": 11}, "larger dictionary"),
    ({**CONTRACT, "colour": "red"}, "unknown keys"),
])
def test_bad_board_definitions_say_what_to_fix(bad, words):
    with pytest.raises(AppError, match=words):
        load_board(bad)


def test_bad_board_file(tmp_path):
    p = tmp_path / "b.json"
    p.write_text("{not json")
    with pytest.raises(AppError, match="not valid JSON"):
        load_board(p)
    with pytest.raises(AppError, match="does not exist"):
        load_board(tmp_path / "missing.json")


def test_board_image_extent_and_corners_exact():
    spec = load_board(CONTRACT)
    ppm = 3000.0
    img = board_image(spec, ppm)
    assert img.dtype == np.uint8 and img.shape == (840, 600)
    pad = 40
    big = cv2.copyMakeBorder(img, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=255)
    det = BoardDetector(spec).detect(big)
    assert len(det.marker_ids) == 17 and len(det.charuco_ids) == 24
    truth = charuco_object_corners(spec)[det.charuco_ids][:, :2] * ppm - 0.5 + pad
    assert np.abs(det.charuco_corners - truth).max() < 0.05
    # The top-left square is black and the first marker sits in the second square of row 0.
    assert img[5, 5] == 0
    ids, corners = marker_object_corners(spec)
    assert ids[0] == 0 and corners[0, 0, 0] == pytest.approx(0.04 + 0.01)
    T = T_up_board(spec)
    assert np.allclose(T[:3, :3], np.diag([1, -1, -1])) and np.allclose(T[:3, 3], [-0.1, 0.14, 0])


def _photo(spec, H_board_to_photo, size, ss=4, blur=1.0, occlude=True, seed=0):
    """Warp the printed board into a photo (supersampled) and return it with true corners."""
    ppm = 4000.0
    img = board_image(spec, ppm)
    img = cv2.copyMakeBorder(img, 200, 200, 200, 200, cv2.BORDER_CONSTANT, value=255)
    # board metres -> padded board-image pixels
    A = np.array([[ppm, 0, 200 - 0.5], [0, ppm, 200 - 0.5], [0, 0, 1]])
    S = np.array([[ss, 0, (ss - 1) / 2], [0, ss, (ss - 1) / 2], [0, 0, 1]])  # photo -> supersampled
    Hs = S @ H_board_to_photo @ np.linalg.inv(A)
    w, h = size
    hi = cv2.warpPerspective(img, Hs, (w * ss, h * ss), flags=cv2.INTER_LINEAR, borderValue=90)
    photo = cv2.resize(hi, (w, h), interpolation=cv2.INTER_AREA).astype(np.float32)
    photo = cv2.GaussianBlur(photo, (0, 0), blur)
    rng = np.random.default_rng(seed)
    photo += rng.normal(0, 2.0, photo.shape)
    if occlude:
        photo[int(h * 0.35):int(h * 0.6), int(w * 0.4):int(w * 0.62)] = 140.0  # an object in front
    photo = np.clip(photo, 0, 255).astype(np.uint8)
    obj = charuco_object_corners(spec)
    p = np.c_[obj[:, :2], np.ones(len(obj))] @ H_board_to_photo.T
    return photo, p[:, :2] / p[:, 2:]


@pytest.mark.parametrize("angle", [25.0, 150.0])
def test_detection_on_rotated_blurred_occluded_photo_within_half_pixel(angle):
    spec = load_board(CONTRACT)
    K = np.array([[700.0, 0, 319.5], [0, 700.0, 239.5], [0, 0, 1]])
    a = np.deg2rad(angle)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    tilt = np.deg2rad(30)
    Rx = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
    R = Rx @ Rz
    centre = np.array([0.1, 0.14, 0.0])
    t = np.array([0, 0, 0.55]) - R @ centre
    H = K @ np.c_[R[:, 0], R[:, 1], t]
    photo, truth = _photo(spec, H, (640, 480))
    det = BoardDetector(spec).detect(photo)
    assert len(det.charuco_ids) >= 10, "most corners must be found despite the occluder"
    err = np.linalg.norm(det.charuco_corners - truth[det.charuco_ids], axis=1)
    assert err.max() < 0.5, f"corner error {err.max():.3f} px"
    pose = BoardDetector(spec).pose(det, Camera(K, np.zeros(0), 640, 480))
    assert pose is not None and pose.reprojection_error_px < 0.5
    T_true = np.eye(4)
    T_true[:3, :3], T_true[:3, 3] = R, t
    assert np.linalg.norm(pose.T_cam_board[:3, 3] - t) < 0.002
    assert np.rad2deg(np.arccos(np.clip((np.trace(pose.T_cam_board[:3, :3].T @ R) - 1) / 2, -1, 1))) < 0.5


def test_grid_board_detects():
    spec = load_board(ROOT / "assets" / "boards" / "grid_4x5.json")
    img = board_image(spec, 3000.0)
    big = cv2.copyMakeBorder(img, 40, 40, 40, 40, cv2.BORDER_CONSTANT, value=255)
    d = BoardDetector(spec)
    det = d.detect(big)
    assert len(det.marker_ids) == 20 and len(det.charuco_ids) == 0
    K = np.array([[3000.0, 0, 39.5], [0, 3000.0, 39.5], [0, 0, 1]])
    pose = d.pose(det, Camera(K, np.zeros(0), big.shape[1], big.shape[0]))
    assert np.allclose(pose.T_cam_board[:3, 3], [0, 0, 1], atol=2e-3)
    assert to_cv_board(spec).getIds().size == 20


def test_camera_files(tmp_path):
    (tmp_path / "camera.json").write_text(json.dumps(
        {"fx": 600, "fy": 601, "cx": 320, "cy": 240, "width": 640, "height": 480, "dist": [0.1, 0, 0, 0, 0]}))
    cam = load_camera(tmp_path / "camera.json")
    assert cam.K[1, 1] == 601 and cam.dist.size == 5 and cam.width == 640
    fs = cv2.FileStorage(str(tmp_path / "calib.yaml"), cv2.FILE_STORAGE_WRITE)
    fs.write("camera_matrix", np.array([[500.0, 0, 300], [0, 500, 200], [0, 0, 1]]))
    fs.write("distortion_coefficients", np.zeros((1, 5)))
    fs.release()
    assert load_camera(tmp_path / "calib.yaml").K[0, 2] == 300
    (tmp_path / "bad.json").write_text(json.dumps({"f": 1}))
    with pytest.raises(AppError, match="fx, fy"):
        load_camera(tmp_path / "bad.json")


def _cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "app", *map(str, args)], cwd=cwd, capture_output=True,
                          text=True, env={"PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "PATH": "/usr/bin:/bin"})


def test_board_command_writes_true_scale_png_and_pdf_and_detects(tmp_path):
    from PIL import Image

    bj = tmp_path / "board.json"
    bj.write_text(json.dumps(CONTRACT))
    r = _cli("board", "--out", tmp_path / "board.png", "--dpi", 150, "--board", bj, "--pdf",
             tmp_path / "board.pdf", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    im = Image.open(tmp_path / "board.png")
    assert im.info["dpi"][0] == pytest.approx(150, abs=0.1)
    ppm = 150 / 0.0254
    margin = round(0.01 * ppm)
    assert im.size == (round(0.2 * ppm) + 2 * margin, round(0.28 * ppm) + 2 * margin)
    assert (tmp_path / "board.pdf").read_bytes()[:4] == b"%PDF"
    # detect on a down-scaled "photo" of the printed page
    page = cv2.imread(str(tmp_path / "board.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(tmp_path / "photo.png"), cv2.resize(page, None, fx=0.6, fy=0.6, interpolation=cv2.INTER_AREA))
    (tmp_path / "camera.json").write_text(json.dumps({"fx": 800, "fy": 800, "cx": 200, "cy": 260,
                                                      "width": 0, "height": 0}))
    r = _cli("board", "detect", tmp_path / "photo.png", "--board", bj, "--camera", tmp_path / "camera.json",
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    for key in ("marker_ids", "marker_corners", "charuco_ids", "charuco_corners", "T_cam_board",
                "reprojection_error_px"):
        assert key in out
    assert len(out["marker_ids"]) == 17 and np.asarray(out["marker_corners"]).shape == (17, 4, 2)
    assert np.asarray(out["T_cam_board"]).shape == (4, 4) and out["reprojection_error_px"] < 0.5
    r = _cli("board", "detect", tmp_path / "photo.png", "--board", tmp_path / "nope.json", cwd=tmp_path)
    assert r.returncode == 2 and "does not exist" in r.stderr
