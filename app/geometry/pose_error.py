"""ADD and ADD-S, metres: the one home of the model-point distance between two poses.

ADD (Hinterstoisser 2012): the mean distance between the model points under the two poses.
ADD-S: the mean distance from each point of one posed set to the closest point of the other
(exact, a KD-tree). Which set comes first matters: the BOP toolkit's `adi` walks the ground
truth's points (`app.evaluation.metrics.adds`), the oracle and the quick reports walk the
hypothesis's (`adds_or_add`, `app.viewers._common.pose_errors`).

`adds_or_add_torch` is the training labels' form (torch float64, `torch.cdist`): its values
differ from `adds_or_add`'s in the last bits (up to ~6e-16 m measured), and the cached
training samples and the shipped scorer were made with it, so `train` keeps it to stay
reproducible bit for bit.
"""

from __future__ import annotations

import numpy as np

from app.geometry.transforms import transform_points


def add_distance(p_a: np.ndarray, p_b: np.ndarray) -> np.ndarray:
    """ADD of posed point sets: (..., N, 3) and (N, 3) or (..., N, 3) -> (...) mean ||a - b||."""
    return np.linalg.norm(p_a - p_b, axis=-1).mean(-1)


def adds_distance(p_from: np.ndarray, p_to: np.ndarray) -> np.ndarray:
    """ADD-S of posed point sets: (..., N, 3) and (N', 3) -> (...) mean over `p_from` of the
    distance to the closest point of `p_to`."""
    from scipy.spatial import cKDTree

    d, _ = cKDTree(p_to).query(p_from.reshape(-1, 3))
    return d.reshape(p_from.shape[:-1]).mean(-1)


def point_subset(points: np.ndarray, max_points: int = 500) -> np.ndarray:
    """At most `max_points` of the points, evenly spaced in their order (all when fewer)."""
    if len(points) > max_points:
        return points[np.linspace(0, len(points) - 1, max_points).astype(int)]
    return points


def adds_or_add(model, T_hyps: np.ndarray, T_gt: np.ndarray, max_points: int = 500) -> np.ndarray:
    """(M,) ADD (asymmetric) or ADD-S (symmetric `model.symmetries`) of (M, 4, 4) hypotheses
    against one ground truth, metres, over `point_subset(model.points, max_points)`: the oracle's
    and the studies' pose error."""
    pts = point_subset(model.points, max_points)
    gt = transform_points(T_gt, pts)
    est = transform_points(np.asarray(T_hyps), pts)  # (M, N, 3)
    if model.symmetries.is_symmetric:
        return adds_distance(est, gt)
    return add_distance(est, gt)


def add_under_symmetries(points: np.ndarray, T_hyps: np.ndarray, T_gt: np.ndarray, syms: np.ndarray,
                         max_points: int = 500) -> np.ndarray:
    """(M,) the least ADD of (M, 4, 4) hypotheses against the ground truth moved by any of the
    symmetry transforms `syms` (S, 4, 4), metres: the error the BOP metrics see, where ADD-S
    cannot tell a can from the can flipped end over end."""
    pts = point_subset(points, max_points)
    gt = transform_points(np.asarray(T_gt) @ np.asarray(syms), pts)  # (S, N, 3)
    est = transform_points(np.asarray(T_hyps), pts)  # (M, N, 3)
    # one hypothesis at a time: a can's 48 turns times its 630 symmetries at once is 0.4 GB
    return np.array([np.linalg.norm(e[None] - gt, axis=-1).mean(-1).min() for e in est])


def adds_or_add_torch(model, T_hyps: np.ndarray, T_gt: np.ndarray, max_points: int = 500) -> np.ndarray:
    """`adds_or_add` as the training labels compute it (torch float64; see the module note)."""
    import torch

    pts = point_subset(model.points, max_points)
    p = torch.as_tensor(pts, dtype=torch.float64)
    T = torch.as_tensor(np.asarray(T_hyps), dtype=torch.float64)
    Tg = torch.as_tensor(np.asarray(T_gt), dtype=torch.float64)
    est = p @ T[:, :3, :3].transpose(1, 2) + T[:, None, :3, 3]
    gt = p @ Tg[:3, :3].T + Tg[:3, 3]
    if model.symmetries.is_symmetric:
        d = torch.cdist(est, gt[None].expand(est.shape[0], -1, -1)).amin(-1)
    else:
        d = (est - gt).norm(dim=-1)
    return d.mean(1).numpy()
