"""The surface-fit re-score of PPF poses: votes say that a pose is consistent with some scene
pairs, the depth image says whether the whole visible model surface is where the pose puts it.
"""

from __future__ import annotations

import numpy as np

from app.core.types import ObjectModel, RGBDFrame


def rescore_poses(
    frame: RGBDFrame,
    obs_normals: np.ndarray,
    model: ObjectModel,
    T: np.ndarray,
    fit_tol: float,
    front_tol: float,
    normal_cos: float,
    front_weight: float = 1.0,
    exclude: np.ndarray | None = None,
    holes_neutral: bool = False,
) -> np.ndarray:
    """Share of camera-visible model points explained by the depth image minus the share in front.

    A model point is visible when its normal faces the camera and it projects into the image; it
    is explained when the observed depth there is within `fit_tol` and the observed normal agrees
    (cos >= `normal_cos`); it violates free space when it lies more than `front_tol` in front of
    the observed surface. Poses showing fewer than 5 % of the model points score 0.
    `exclude` (H, W) marks pixels that cannot explain a model point (the removed table plane):
    without it a box sunk into the table with one face flush to it fits perfectly.
    `holes_neutral`: the shares are of the visible points on observed depth, not of all visible
    ones, but never of fewer than half of them: sensors drop depth at a small object's rim, and a
    pose must not gain by lying over holes.
    """
    if len(T) == 0:
        return np.zeros(0)
    K = frame.K
    H, W = frame.depth.shape
    R = T[:, :3, :3].astype(np.float32)
    x = np.matmul(R, model.points.T.astype(np.float32)) + T[:, :3, 3:4].astype(np.float32)  # (M, 3, N)
    n = np.matmul(R, model.normals.T.astype(np.float32))
    z = x[:, 2]
    zs = np.where(z > 1e-3, z, 1.0)
    u = np.rint(K[0, 0] * x[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * x[:, 1] / zs + K[1, 2]).astype(np.int64)
    facing = (n * x).sum(1) < 0
    inside = (z > 1e-3) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    vis = facing & inside
    pix = np.clip(v, 0, H - 1) * W + np.clip(u, 0, W - 1)
    # np.take of flat rows: the values of depth[v, u], several times faster
    d_obs = np.take(frame.depth.reshape(-1), pix)
    n_obs = np.take(obs_normals.reshape(-1, 3), pix, axis=0)  # (M, N, 3)
    valid = vis & (d_obs > 0)
    diff = z - d_obs
    cos = np.einsum("mdn,mnd->mn", n, n_obs)
    fit = valid & (np.abs(diff) < fit_tol) & (cos >= normal_cos)
    if exclude is not None:
        fit &= ~np.take(exclude.reshape(-1), pix)
    front = valid & (diff < -front_tol)
    n_vis = vis.sum(1)
    denom = np.maximum(np.maximum(valid.sum(1), 0.5 * n_vis) if holes_neutral else n_vis, 1)
    score = fit.sum(1) / denom - front_weight * front.sum(1) / denom
    score[n_vis < 0.05 * len(model.points)] = 0.0
    return score
