"""Small shared helpers of the viewers: the score colour map, pose errors, glyphs.

Kept here (not in app.geometry) because they are presentation details: a score -> colour scale
that all three viewers share so a hypothesis looks the same in the browser, in rerun and in a PNG.
"""

from __future__ import annotations

import numpy as np

from app.geometry.depth import depth_to_points
from app.geometry.pose_error import add_distance, adds_distance
from app.geometry.transforms import rotation_error_deg, transform_points  # noqa: F401 - re-exported

# Score colour scale, low -> high: blue, cyan, green, yellow, red (the paper's Figure 1 reads
# red = high score, blue = low).
_STOPS = np.array([0.0, 0.25, 0.5, 0.75, 1.0])
_STOP_RGB = np.array([[0, 0, 255], [0, 200, 255], [0, 220, 0], [255, 220, 0], [255, 0, 0]], dtype=np.float64)


def finite_range(scores: np.ndarray) -> tuple[float, float]:
    """(lo, hi) of the finite scores; pruned hypotheses are rated -inf and stay out of the scale."""
    s = np.asarray(scores, dtype=np.float64)
    fin = s[np.isfinite(s)]
    return (float(fin.min()), float(fin.max())) if len(fin) else (0.0, 1.0)


def normalise_scores(scores: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """Min-max scale to [0, 1] (all 1 when the scores are equal); NaN scores map to 0."""
    s = np.asarray(scores, dtype=np.float64)
    if s.size == 0:
        return s
    finite = np.isfinite(s)
    if not finite.any():
        return np.zeros_like(s)
    lo = float(np.min(s[finite])) if lo is None else lo
    hi = float(np.max(s[finite])) if hi is None else hi
    if hi - lo < 1e-12:
        return np.where(finite, 1.0, 0.0)
    with np.errstate(invalid="ignore"):  # -inf (pruned) entries are masked by `finite`
        return np.where(finite, np.clip((s - lo) / (hi - lo), 0.0, 1.0), 0.0)


def score_colors(scores: np.ndarray, lo: float | None = None, hi: float | None = None) -> np.ndarray:
    """(M,) scores -> (M, 3) uint8 RGB, red for the highest score, blue for the lowest."""
    t = normalise_scores(scores, lo, hi)
    rgb = np.stack([np.interp(t, _STOPS, _STOP_RGB[:, c]) for c in range(3)], axis=-1)
    return np.round(rgb).astype(np.uint8).reshape(-1, 3)


def backproject_colored(
    rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, stride: int = 1, max_points: int | None = None, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Depth + RGB -> (N, 3) camera-frame points and (N, 3) uint8 colours of valid pixels."""
    pts, pix = depth_to_points(depth, K, stride=stride)
    pts = pts.astype(np.float64)
    cols = rgb[pix[:, 1], pix[:, 0]]
    if max_points is not None and len(pts) > max_points:
        idx = np.random.default_rng(seed).choice(len(pts), max_points, replace=False)
        pts, cols = pts[idx], cols[idx]
    return pts, cols


def pose_errors(T_est: np.ndarray, T_gt: np.ndarray, points: np.ndarray) -> dict[str, np.ndarray]:
    """Errors of (M,4,4) or (4,4) estimates against one GT pose: rotation (deg), translation
    (mm), ADD (mean model-point distance, mm) and ADD-S (mean closest-point distance, mm).

    ADD / ADD-S of `app.geometry.pose_error` (ADD-S: each estimate-posed point to the closest
    GT-posed point).
    """
    T_est = np.asarray(T_est, dtype=np.float64)
    single = T_est.ndim == 2
    T_est = T_est[None] if single else T_est
    p_gt = transform_points(T_gt, points)
    p_est = transform_points(T_est, points)
    add = add_distance(p_est, p_gt) * 1000.0
    adds = adds_distance(p_est, p_gt) * 1000.0
    out = {
        "rot_deg": rotation_error_deg(T_est[:, :3, :3], T_gt[None, :3, :3]),
        "trans_mm": np.linalg.norm(T_est[:, :3, 3] - T_gt[None, :3, 3], axis=-1) * 1000.0,
        "add_mm": add,
        "adds_mm": adds,
    }
    return {k: (v[0] if single else v) for k, v in out.items()}


FINGER_Z = (-0.0466, 0.0072)
"""Finger extent along the approach axis in the grasp frame (grasping.hand.FINGER_Z)."""


def gripper_glyph_segments(width: float, stem_len: float = 0.06) -> np.ndarray:
    """Franka hand glyph as (5, 2, 3) line segments in the grasp frame.

    The grasp frame (grasping/hand.py, contract) has its origin between the finger pads,
    approach along +z and fingers closing along +-x; the fingers span FINGER_Z along z at
    x = +-width/2, joined by a palm bar at their base, with a wrist stem behind it along -z and
    a short bar across the fingertips' line at the origin so the grasp point reads.
    """
    h = max(float(width), 0.005) / 2.0
    zb, zt = FINGER_Z
    return np.array(
        [
            [[-h, 0, zb], [-h, 0, zt]],  # left finger
            [[h, 0, zb], [h, 0, zt]],  # right finger
            [[-h, 0, zb], [h, 0, zb]],  # palm
            [[0, 0, zb], [0, 0, zb - stem_len]],  # wrist
            [[-0.3 * h, 0, 0], [0.3 * h, 0, 0]],  # grasp point
        ],
        dtype=np.float64,
    )


def grasp_segments_batch(T_ref_grasp: np.ndarray, widths: np.ndarray) -> np.ndarray:
    """(G,4,4) grasp poses in some frame + (G,) widths -> (G*5, 2, 3) segments in that frame."""
    T = np.asarray(T_ref_grasp, dtype=np.float64).reshape(-1, 4, 4)
    w = np.asarray(widths, dtype=np.float64).reshape(-1)
    if len(T) == 0:
        return np.zeros((0, 2, 3))
    # One template per width (vectorised by scaling x of a unit template).
    unit = gripper_glyph_segments(1.0)  # x in +-0.5
    seg = np.broadcast_to(unit, (len(T),) + unit.shape).copy()
    seg[..., 0] *= np.maximum(w, 0.005)[:, None, None]
    flat = seg.reshape(len(T), -1, 3)  # (G, 10, 3)
    out = flat @ np.swapaxes(T[:, :3, :3], -1, -2) + T[:, None, :3, 3]
    return out.reshape(-1, 2, 3)


def confidence_text(estimate) -> str:
    """How the viewers and pictures state an estimate's trust: found or not, and the confidence."""
    if estimate.confidence is None:
        return f"score {estimate.score:.4g} (no calibrated confidence)"
    return f"{'found' if estimate.found else 'NOT FOUND'}, confidence {estimate.confidence:.2f} (score {estimate.score:.4g})"
