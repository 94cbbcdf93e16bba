"""Board detection and the board's pose in one image; the same code the scan and `board detect` use.

Detection uses OpenCV's >= 4.7 objects (`CharucoDetector` for ChArUco boards, `ArucoDetector`
for grids) with sub-pixel corner refinement; the pose comes from `board.matchImagePoints`,
`cv2.solvePnP` (IPPE for a plane, which has no initial-guess problems) and `solvePnPRefineLM`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.geometry.board import (
    BoardSpec,
    charuco_black_squares,
    charuco_object_corners,
    marker_object_corners,
    to_cv_board,
)


@dataclass(frozen=True)
class Camera:
    """Intrinsics K (3x3) and OpenCV distortion coefficients (may be empty) of an image size."""

    K: np.ndarray
    dist: np.ndarray
    width: int
    height: int


@dataclass(frozen=True)
class Detection:
    """Board features found in one image (pixel coordinates, OpenCV sub-pixel convention)."""

    marker_ids: np.ndarray
    """(N,) int."""
    marker_corners: np.ndarray
    """(N, 4, 2) float, each marker's corners in OpenCV order (clockwise from top-left)."""
    charuco_ids: np.ndarray
    """(M,) int chessboard corner ids (empty for grid boards)."""
    charuco_corners: np.ndarray
    """(M, 2) float."""

    def to_json(self) -> dict:
        return {
            "marker_ids": self.marker_ids.tolist(),
            "marker_corners": self.marker_corners.tolist(),
            "charuco_ids": self.charuco_ids.tolist(),
            "charuco_corners": self.charuco_corners.tolist(),
        }


@dataclass(frozen=True)
class BoardPose:
    """Pose of the board in the camera from one image, with its quality figures."""

    T_cam_board: np.ndarray
    """(4, 4) float64, maps board-frame points (metres) into the camera frame."""
    reprojection_error_px: float
    """RMS reprojection error over the points used."""
    n_points: int
    """How many 2D-3D correspondences were used (inliers)."""


class BoardDetector:
    """Reusable detector for one board (building the OpenCV objects once per scan)."""

    min_charuco_only = 12

    def __init__(self, spec: BoardSpec) -> None:
        import cv2

        self.spec = spec
        self.board = to_cv_board(spec)
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
        params.cornerRefinementWinSize = 3
        if spec.type == "charuco":
            cparams = cv2.aruco.CharucoParameters()
            cparams.tryRefineMarkers = True
            cparams.minMarkers = 1  # a corner next to one found marker (the other may be occluded)
            self._charuco = cv2.aruco.CharucoDetector(self.board, cparams, params)
        else:
            self._aruco = cv2.aruco.ArucoDetector(self.board.getDictionary(), params,
                                                  cv2.aruco.RefineParameters())
        ids, corners = marker_object_corners(spec)
        self._marker_ids = ids
        self._marker_obj = dict(zip(ids.tolist(), corners, strict=False))
        self._charuco_obj = charuco_object_corners(spec)
        self._black = charuco_black_squares(spec) if spec.type == "charuco" else None
        # A plain Board with the same marker layout: its matchImagePoints pairs marker corners
        # (a CharucoBoard's pairs ChArUco corners instead).
        self._marker_board = cv2.aruco.Board(
            [c.astype(np.float32) for c in corners], self.board.getDictionary(), ids.astype(np.int32))

    def detect(self, image: np.ndarray) -> Detection:
        """Find markers (and ChArUco corners) in an RGB or grayscale uint8 image."""
        import cv2

        if image.ndim == 3:
            image = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
        image = np.ascontiguousarray(image)
        if self.spec.type == "charuco":
            cc, ci, mc, mi = self._charuco.detectBoard(image)
        else:
            mc, mi, rejected = self._aruco.detectMarkers(image)
            if mi is not None and len(mi):
                mc, mi, _, _ = self._aruco.refineDetectedMarkers(image, self.board, mc, mi, rejected)
            cc, ci = None, None
        marker_ids = np.zeros(0, np.int64) if mi is None else np.asarray(mi).reshape(-1).astype(np.int64)
        marker_corners = (np.zeros((0, 4, 2)) if mi is None or not len(mc)
                          else np.asarray(mc, dtype=np.float64).reshape(-1, 4, 2))
        # Keep only markers that belong to this board (another board or a stray marker may be seen).
        keep = np.isin(marker_ids, self._marker_ids)
        marker_ids, marker_corners = marker_ids[keep], marker_corners[keep]
        charuco_ids = np.zeros(0, np.int64) if ci is None else np.asarray(ci).reshape(-1).astype(np.int64)
        charuco_corners = np.zeros((0, 2)) if ci is None else np.asarray(cc, dtype=np.float64).reshape(-1, 2)
        if len(charuco_ids):
            keep = self._saddle_check(image, marker_ids, marker_corners, charuco_ids, charuco_corners)
            charuco_ids, charuco_corners = charuco_ids[keep], charuco_corners[keep]
        return Detection(marker_ids, marker_corners, charuco_ids, charuco_corners)

    def _saddle_check(self, image, marker_ids, marker_corners, charuco_ids, charuco_corners) -> np.ndarray:
        """Keep ChArUco corners whose four quadrants still show the chessboard pattern.

        A corner hidden by an object in front of the board is "found" by interpolation and then
        pulled onto the occluder's edge by the sub-pixel refinement (errors of 1-10 px seen). We
        map 8 points near each corner (two along each diagonal) into the image
        with the board homography from the markers and require every expected-white sample to
        be brighter than every expected-black one by a margin.
        """
        import cv2

        n = len(charuco_ids)
        if len(marker_ids) == 0:
            return np.ones(n, bool)
        obj = np.concatenate([self._marker_obj[int(i)][:, :2] for i in marker_ids])
        H, _ = cv2.findHomography(obj, marker_corners.reshape(-1, 2), cv2.RANSAC if len(obj) > 4 else 0, 3.0)
        if H is None:
            return np.ones(n, bool)
        s = self.spec.square_length
        margin = (s - self.spec.marker_length) / 2  # white border between a marker and its square
        c = self._charuco_obj[charuco_ids][:, :2]
        d = np.array([[1, 1], [1, -1], [-1, 1], [-1, -1]], np.float64)
        quad = np.floor((c[:, None, :] + 0.25 * s * d[None]) / s).astype(int)  # (n, 4, 2) squares
        qblack = self._black[np.clip(quad[..., 1], 0, self._black.shape[0] - 1),
                             np.clip(quad[..., 0], 0, self._black.shape[1] - 1)]
        # Black squares are solid: sample them at 0.15 and 0.35 squares; white squares hold a
        # marker, so sample only their white border (0.5 and 0.85 of it).
        near = np.where(qblack, 0.15 * s, 0.5 * margin)
        far = np.where(qblack, 0.35 * s, 0.85 * margin)
        pts = np.concatenate([c[:, None, :] + near[..., None] * d[None], c[:, None, :] + far[..., None] * d[None]], 1)
        black = np.concatenate([qblack, qblack], 1)
        img_pts = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), H).reshape(n, 8, 2)
        u = np.clip(np.round(img_pts[..., 0]).astype(int), 0, image.shape[1] - 1)
        v = np.clip(np.round(img_pts[..., 1]).astype(int), 0, image.shape[0] - 1)
        val = image[v, u].astype(np.float64)
        white_min = np.where(black, np.inf, val).min(1)
        black_max = np.where(black, val, -np.inf).max(1)
        contrast = float(np.median(val[~black]) - np.median(val[black]))
        return white_min > black_max + max(15.0, 0.3 * contrast)

    def correspondences(self, det: Detection) -> tuple[np.ndarray, np.ndarray]:
        """(object points (P, 3), image points (P, 2)) for the pose, via `board.matchImagePoints`.

        ChArUco: the chessboard corners (saddle points, the most accurate: 0.26 mm / 0.03 deg
        median on our synthetic scans vs 0.40 mm / 0.05 deg with marker corners added); when
        fewer than `min_charuco_only` are found (an object hides much of the board) the marker
        corners are added so that the frame still gives a well-conditioned pose.
        Grid: the marker corners.
        """
        objs, imgs = [np.zeros((0, 3))], [np.zeros((0, 2))]
        if self.spec.type == "charuco" and len(det.charuco_ids):
            obj, img = self.board.matchImagePoints(
                det.charuco_corners.reshape(-1, 1, 2).astype(np.float32),
                det.charuco_ids.reshape(-1, 1).astype(np.int32))
            if obj is not None and len(obj):
                objs.append(np.asarray(obj, np.float64).reshape(-1, 3))
                imgs.append(np.asarray(img, np.float64).reshape(-1, 2))
        use_markers = self.spec.type != "charuco" or sum(len(o) for o in objs) < self.min_charuco_only
        if len(det.marker_ids) and use_markers:
            obj, img = self._marker_board.matchImagePoints(
                [c.reshape(1, 4, 2).astype(np.float32) for c in det.marker_corners],
                det.marker_ids.reshape(-1, 1).astype(np.int32))
            if obj is not None and len(obj):
                objs.append(np.asarray(obj, np.float64).reshape(-1, 3))
                imgs.append(np.asarray(img, np.float64).reshape(-1, 2))
        return np.concatenate(objs), np.concatenate(imgs)

    def pose(self, det: Detection, camera: Camera, min_points: int = 6) -> BoardPose | None:
        """Board pose from a detection, or None when fewer than `min_points` corners were found."""
        import cv2

        obj, img = self.correspondences(det)
        if len(obj) < max(4, min_points):
            return None
        obj32 = obj.astype(np.float64).reshape(-1, 1, 3)
        img32 = img.astype(np.float64).reshape(-1, 1, 2)
        dist = camera.dist if camera.dist.size else None
        # Collinear ChArUco corners (a single row) give no pose.
        centred = obj[:, :2] - obj[:, :2].mean(0)
        if np.linalg.svd(centred, compute_uv=False)[-1] < 1e-6:
            return None
        # Iterative trimming rejects corners displaced by an occluding object (the object stands
        # on the board, so partly hidden markers and corners are the rule). RANSAC over minimal
        # sets was tried and failed on the regular grid (degenerate samples); IPPE on all points
        # then trimming at max(2 px, 3 x median residual) is robust to the few outliers left by
        # the saddle check.
        ok, rvec, tvec = cv2.solvePnP(obj32, img32, camera.K, dist, flags=cv2.SOLVEPNP_IPPE)
        if not ok:
            return None
        keep = np.arange(len(obj))
        for thresh in (4.0, 2.0, 1.5):
            rvec, tvec = cv2.solvePnPRefineLM(obj32[keep], img32[keep], camera.K, dist, rvec, tvec)
            proj, _ = cv2.projectPoints(obj32, rvec, tvec, camera.K, dist)
            res = np.linalg.norm(proj.reshape(-1, 2) - img, axis=1)
            keep = np.nonzero(res < max(thresh, 3.0 * float(np.median(res))))[0]
            if len(keep) < max(4, min_points):
                return None
        rvec, tvec = cv2.solvePnPRefineLM(obj32[keep], img32[keep], camera.K, dist, rvec, tvec)
        proj, _ = cv2.projectPoints(obj32[keep], rvec, tvec, camera.K, dist)
        err = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img[keep]) ** 2, axis=1))))
        T = np.eye(4)
        T[:3, :3] = cv2.Rodrigues(rvec)[0]
        T[:3, 3] = tvec.reshape(3)
        if T[2, 3] <= 0:
            return None
        return BoardPose(T, err, int(len(keep)))


def load_camera(path: str | Path) -> Camera:
    """Read BOP `camera.json` (fx, fy, cx, cy, width, height[, dist]) or an OpenCV calibration YAML.

    A BOP `scene_camera.json` is accepted too (its first entry's cam_K; no image size).
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise AppError(f"camera file {path} does not exist; pass a BOP camera.json or an OpenCV YAML")
    if path.suffix.lower() in (".yaml", ".yml", ".xml"):
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        if not fs.isOpened():
            raise AppError(f"camera file {path} could not be read as OpenCV YAML")
        K = fs.getNode("camera_matrix").mat()
        dist = fs.getNode("distortion_coefficients").mat()
        w, h = fs.getNode("image_width").real(), fs.getNode("image_height").real()
        fs.release()
        if K is None or np.shape(K) != (3, 3):
            raise AppError(f"camera file {path}: no 3x3 'camera_matrix'; write an OpenCV calibration "
                           "YAML with camera_matrix and distortion_coefficients")
        dist = np.zeros(0) if dist is None else np.asarray(dist, np.float64).reshape(-1)
        return Camera(np.asarray(K, np.float64), dist, int(w or 0), int(h or 0))
    try:
        d = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise AppError(f"camera file {path} is not valid JSON ({e})") from None
    if isinstance(d, dict) and "cam_K" not in d and all(isinstance(v, dict) for v in d.values()) and d:
        d = next(iter(d.values()))  # scene_camera.json: {im_id: {cam_K, depth_scale}}
    try:
        if "cam_K" in d:
            K = np.asarray(d["cam_K"], np.float64).reshape(3, 3)
        else:
            K = np.array([[d["fx"], 0, d["cx"]], [0, d["fy"], d["cy"]], [0, 0, 1]], np.float64)
        dist = np.asarray(d.get("dist", []), np.float64).reshape(-1)
        w, h = int(d.get("width", 0)), int(d.get("height", 0))
    except (KeyError, TypeError, ValueError):
        raise AppError(f"camera file {path}: expected BOP camera.json keys fx, fy, cx, cy, width, "
                       "height (optional dist)") from None
    if dist.size not in (0, 4, 5, 8, 12, 14):
        raise AppError(f"camera file {path}: 'dist' must have 4, 5, 8, 12 or 14 OpenCV coefficients")
    return Camera(K, dist, w, h)
