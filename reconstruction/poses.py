"""Camera poses of a scan from the board: one PnP per frame, with rejection of weak frames.

A frame is rejected (and counted, with the reason) when the board is not found, when fewer than
`min_corners` corners are found, or when the RMS reprojection error exceeds `max_reproj_px`.
Joint refinement over frames is not done: each frame's pose is independent given the board, and
on our synthetic scans the per-frame error was already far below the targets (see the note).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.geometry.board import BoardSpec
from reconstruction.detect import BoardDetector, Camera

REJECT_NO_BOARD = "no_board"
REJECT_FEW_CORNERS = "few_corners"
REJECT_REPROJECTION = "reprojection_error"


@dataclass
class FramePose:
    """The board pose in one frame, or why the frame was rejected."""

    index: int
    T_cam_board: np.ndarray | None
    reprojection_error_px: float | None
    n_corners: int
    n_markers: int
    rejected: str | None = None
    corners_px: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    """(P, 2) image points used (for the depth scale check)."""
    corners_board: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(P, 3) their board-frame coordinates."""

    @property
    def accepted(self) -> bool:
        return self.rejected is None


def frame_pose(detector: BoardDetector, image: np.ndarray, camera: Camera, index: int = 0,
               min_corners: int = 8, max_reproj_px: float = 1.5) -> FramePose:
    """Detect the board in one image and classify the frame."""
    det = detector.detect(image)
    obj, img = detector.correspondences(det)
    n_m = int(len(det.marker_ids))
    if n_m == 0:
        return FramePose(index, None, None, 0, 0, REJECT_NO_BOARD)
    if len(obj) < min_corners:
        return FramePose(index, None, None, int(len(obj)), n_m, REJECT_FEW_CORNERS)
    pose = detector.pose(det, camera, min_points=min_corners)
    if pose is None:
        return FramePose(index, None, None, int(len(obj)), n_m, REJECT_FEW_CORNERS)
    rejected = REJECT_REPROJECTION if pose.reprojection_error_px > max_reproj_px else None
    return FramePose(index, pose.T_cam_board, pose.reprojection_error_px, pose.n_points, n_m,
                     rejected, img, obj)


def rejection_counts(poses: list[FramePose]) -> dict[str, int]:
    out = {REJECT_NO_BOARD: 0, REJECT_FEW_CORNERS: 0, REJECT_REPROJECTION: 0}
    for p in poses:
        if p.rejected:
            out[p.rejected] += 1
    return out


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(translation error m, rotation error deg) between batches (N, 4, 4) of camera poses.

    Translation error of T_cam_board is the camera-frame position error of the board origin;
    we report the camera centre error instead (invariant to where the board origin lies).
    """
    T_est, T_gt = np.asarray(T_est).reshape(-1, 4, 4), np.asarray(T_gt).reshape(-1, 4, 4)
    c_est = -np.einsum("nji,nj->ni", T_est[:, :3, :3], T_est[:, :3, 3])
    c_gt = -np.einsum("nji,nj->ni", T_gt[:, :3, :3], T_gt[:, :3, 3])
    dR = np.einsum("nji,njk->nik", T_est[:, :3, :3], T_gt[:, :3, :3])
    cos = np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1, 1)
    return np.linalg.norm(c_est - c_gt, axis=1), np.rad2deg(np.arccos(cos))


__all__ = ["FramePose", "frame_pose", "rejection_counts", "pose_errors", "BoardSpec"]
