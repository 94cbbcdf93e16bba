"""PNG overlays of scored hypotheses, like Figure 1 of the ZePHyR paper.

Each of the top-k hypotheses is drawn as the outline of the model's projected silhouette,
coloured by its score (red = highest, blue = lowest); the chosen pose is filled. The projection
of all hypotheses is one vectorised numpy expression; OpenCV then turns each hypothesis's
projected points into a silhouette (points splatted into a mask, closed over about one model-point
spacing so the surface has no holes, outer contour) - a convex hull is available for speed but hides
concave shapes such as a mug's handle.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_bytes
from app.geometry.depth import project
from app.viewers._common import score_colors, transform_points


def _point_spacing(points: np.ndarray) -> float:
    """Median nearest-neighbour distance of the model points (metres)."""
    from scipy.spatial import cKDTree

    if len(points) < 2:
        return 0.005
    d, _ = cKDTree(points).query(points, k=2)
    return float(np.median(d[:, 1]))


def _silhouette_contours(
    uv: np.ndarray, valid: np.ndarray, radius_px: float, shape: tuple[int, int], hull: bool
) -> list[np.ndarray]:
    """Outer contours (OpenCV int32 (P,1,2) arrays) of one hypothesis's projected points."""
    import cv2

    h, w = shape
    pts = uv[valid]
    if len(pts) == 0:
        return []
    if hull:
        inside = (pts[:, 0] > -w) & (pts[:, 0] < 2 * w) & (pts[:, 1] > -h) & (pts[:, 1] < 2 * h)
        pts = pts[inside]
        if len(pts) < 3:
            return []
        return [cv2.convexHull(np.round(pts).astype(np.int32).reshape(-1, 1, 2))]
    r = int(np.ceil(max(radius_px, 1.0)))
    pad = r + 2
    ui = np.round(pts).astype(np.int64)
    keep = (ui[:, 0] >= -pad) & (ui[:, 0] < w + pad) & (ui[:, 1] >= -pad) & (ui[:, 1] < h + pad)
    ui = ui[keep]
    if len(ui) == 0:
        return []
    x0, y0 = ui.min(axis=0) - pad
    x1, y1 = ui.max(axis=0) + pad + 1
    mask = np.zeros((y1 - y0, x1 - x0), np.uint8)
    mask[ui[:, 1] - y0, ui[:, 0] - x0] = 255
    # Closing (dilate then erode) bridges the gaps between neighbouring splats but keeps the
    # outline on the outermost points instead of a point spacing outside them.
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, k)
    small = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * (r // 3) + 1, 2 * (r // 3) + 1))
    mask = cv2.dilate(mask, small)
    contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    # Keep the blobs that matter (drop specks from stray points).
    areas = np.array([cv2.contourArea(c) for c in contours]) if contours else np.zeros(0)
    if len(areas) == 0:
        return []
    big = [
        c + np.array([x0, y0], dtype=np.int32) for c, a in zip(contours, areas, strict=True) if a >= 0.05 * areas.max()
    ]
    return big


def _draw_colorbar(img: np.ndarray) -> None:
    """A small red (high) to blue (low) bar in the top-right corner."""
    import cv2

    h, w = img.shape[:2]
    bh, bw = max(20, min(100, h // 4)), max(4, w // 80)
    x0, y0 = w - bw - 6, 6
    cols = score_colors(np.linspace(1.0, 0.0, bh))  # top = high
    img[y0 : y0 + bh, x0 : x0 + bw] = cols[:, None, :]
    cv2.rectangle(img, (x0 - 1, y0 - 1), (x0 + bw, y0 + bh), (255, 255, 255), 1)


def hypotheses_overlay(
    rgb: np.ndarray,
    K: np.ndarray,
    model_points: np.ndarray,
    hyps_T: np.ndarray,
    scores: np.ndarray,
    chosen_T: np.ndarray | None = None,
    top_k: int = 10,
    out_path: str | Path | None = None,
    *,
    outline: str = "silhouette",
    thickness: int = 2,
    fill_alpha: float = 0.45,
    max_points: int = 1500,
    colorbar: bool = True,
    seed: int = 0,
    label: str | None = None,
) -> np.ndarray:
    """Draw the top-k hypotheses' outlines coloured by score and the chosen pose filled.

    Args:
        rgb: (H, W, 3) uint8 image.
        K: (3, 3) intrinsics.
        model_points: (N, 3) object-frame points, metres.
        hyps_T: (M, 4, 4) T_cam_obj of the hypotheses.
        scores: (M,) ratings; higher is better. Colours are min-max over the drawn top-k.
        chosen_T: (4, 4) chosen pose, drawn filled in the colour of the highest score (red) with
            a white rim; None draws no filled pose.
        top_k: how many of the best-scored hypotheses to outline (0 = none).
        out_path: where to write a PNG (atomically), or None.
        outline: "silhouette" (dilated splat contour, follows concave shapes) or "hull".
        label: text for the top-left corner (`confidence_text`: found or not, the confidence).
    Returns:
        (H, W, 3) uint8 RGB picture.
    """
    import cv2

    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be (H, W, 3) uint8, got {rgb.shape} {rgb.dtype}")
    K = np.asarray(K, dtype=np.float64).reshape(3, 3)
    pts = np.asarray(model_points, dtype=np.float64).reshape(-1, 3)
    hyps_T = np.asarray(hyps_T, dtype=np.float64).reshape(-1, 4, 4)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(hyps_T):
        raise ValueError(f"{len(hyps_T)} hypotheses but {len(scores)} scores")
    if outline not in ("silhouette", "hull"):
        raise ValueError(f"outline must be 'silhouette' or 'hull', got {outline!r}")
    if len(pts) == 0:
        raise AppError("the object model has no points; re-register the object")
    if len(pts) > max_points:
        pts = pts[np.random.default_rng(seed).choice(len(pts), max_points, replace=False)]
    h, w = rgb.shape[:2]
    spacing = _point_spacing(pts)
    img = rgb.copy()

    order = np.argsort(-scores, kind="stable")[: max(0, int(top_k))]
    sel_T, sel_s = hyps_T[order], scores[order]
    colors = score_colors(sel_s)
    if len(order):
        cam = transform_points(sel_T, pts)  # (k, N, 3)
        uv, front = project(cam, K), cam[..., 2] > 1e-6  # only the points in front are drawn
        z = np.where(front, cam[..., 2], np.inf)
        radius = 1.5 * spacing * K[0, 0] / np.maximum(np.median(np.where(front, z, np.nan), axis=1), 1e-3)
        radius = np.nan_to_num(radius, nan=2.0)
        # Lowest first, so the best-scored outlines end on top.
        for i in range(len(order) - 1, -1, -1):
            contours = _silhouette_contours(uv[i], front[i], float(radius[i]), (h, w), outline == "hull")
            if contours:
                cv2.drawContours(img, contours, -1, tuple(int(c) for c in colors[i]), thickness, cv2.LINE_AA)

    if chosen_T is not None:
        cam = transform_points(np.asarray(chosen_T, dtype=np.float64).reshape(4, 4), pts)
        uv, front = project(cam, K), cam[..., 2] > 1e-6  # only the points in front are drawn
        zmed = float(np.median(cam[front, 2])) if front.any() else 1.0
        contours = _silhouette_contours(uv, front, 1.5 * spacing * K[0, 0] / max(zmed, 1e-3), (h, w), outline == "hull")
        if contours:
            fill = np.zeros((h, w), np.uint8)
            cv2.drawContours(fill, contours, -1, 255, -1)
            m = fill > 0
            red = np.array([255, 0, 0], np.float64)
            img[m] = np.round((1 - fill_alpha) * img[m] + fill_alpha * red).astype(np.uint8)
            cv2.drawContours(img, contours, -1, (255, 255, 255), thickness + 2, cv2.LINE_AA)
            cv2.drawContours(img, contours, -1, (255, 0, 0), thickness, cv2.LINE_AA)
    if colorbar:
        _draw_colorbar(img)
    if label:
        for col, th in (((0, 0, 0), 4), ((255, 255, 255), 1)):
            cv2.putText(img, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.55, col, th, cv2.LINE_AA)
    if out_path is not None:
        save_png(out_path, img)
    return img


def save_png(path: str | Path, rgb: np.ndarray) -> None:
    """Write an RGB uint8 image as PNG atomically."""
    import cv2

    ok, buf = cv2.imencode(".png", cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2BGR))
    if not ok:
        raise AppError(f"could not encode a PNG for {path}")
    atomic_write_bytes(Path(path), buf.tobytes())
