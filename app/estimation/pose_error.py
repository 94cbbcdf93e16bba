"""ADD / ADD-S of many hypotheses against one ground truth, for the oracle and quick reports.

The BOP metrics proper live in `app.evaluation.metrics`; this is the batched form the oracle
and the training loss need (all hypotheses at once).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from app.geometry.transforms import transform_points


def adds_or_add(model, T_hyps: np.ndarray, T_gt: np.ndarray, max_points: int = 500) -> np.ndarray:
    """(M,) ADD (asymmetric) or ADD-S (symmetric objects) in metres."""
    pts = model.points
    if len(pts) > max_points:
        pts = pts[np.linspace(0, len(pts) - 1, max_points).astype(int)]
    gt = transform_points(T_gt, pts)
    est = transform_points(np.asarray(T_hyps), pts)  # (M, N, 3)
    if model.symmetries.is_symmetric:
        tree = cKDTree(gt)
        d, _ = tree.query(est.reshape(-1, 3))
        return d.reshape(est.shape[:2]).mean(1)
    return np.linalg.norm(est - gt[None], axis=-1).mean(1)
