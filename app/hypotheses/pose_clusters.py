"""Pose clustering: many accumulator peaks agree on one pose; their vote-weighted average is
steadier than any one peak, and one cluster per pose keeps the hypothesis list diverse.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def cluster_poses(
    T: np.ndarray, votes: np.ndarray, center: np.ndarray, max_dist: float, max_angle_deg: float, max_clusters: int
) -> tuple[np.ndarray, np.ndarray]:
    """Vote-weighted pose clustering by true rotation and translation distance.

    Each pose's support is the vote sum of the poses within (max_dist, max_angle) of it; clusters
    are taken greedily by support (non-maximum suppression) and averaged over their members,
    weighted by votes (quaternions sign-aligned to the centre). Returns (K, 4, 4), (K,) support.
    """
    if len(T) == 0:
        return np.zeros((0, 4, 4)), np.zeros(0)
    c = np.einsum("pij,j->pi", T[:, :3, :3], center) + T[:, :3, 3]
    Rf = T[:, :3, :3].reshape(len(T), 9)
    cos_thr = 1.0 + 2.0 * np.cos(np.deg2rad(max_angle_deg))  # trace threshold
    w = votes.astype(np.float64)
    support = np.zeros(len(T))
    for s in range(0, len(T), 1024):  # chunks of rows keep the (rows, P) masks small
        near = (((c[s : s + 1024, None, :] - c[None]) ** 2).sum(-1) < max_dist**2) & (Rf[s : s + 1024] @ Rf.T > cos_thr)
        support[s : s + 1024] = near @ w
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    alive = np.ones(len(T), dtype=bool)
    out_T, out_s = [], []
    for _ in range(max_clusters):  # one iteration per output cluster, vectorised over poses
        cand = np.where(alive, support, -1.0)
        i = int(np.argmax(cand))
        if cand[i] < 0:
            break
        near = alive & (((c - c[i]) ** 2).sum(-1) < max_dist**2) & (Rf @ Rf[i] > cos_thr)
        near[i] = True
        qs = quat[near]
        qs = qs * np.sign(qs @ quat[i] + 1e-12)[:, None]
        ww = w[near]
        qm = (qs * ww[:, None]).sum(0)
        Tm = np.eye(4)
        Tm[:3, :3] = Rotation.from_quat(qm / np.linalg.norm(qm)).as_matrix()
        cm = (c[near] * ww[:, None]).sum(0) / ww.sum()
        Tm[:3, 3] = cm - Tm[:3, :3] @ center
        out_T.append(Tm)
        out_s.append(ww.sum())
        alive &= ~near
    return np.stack(out_T), np.array(out_s)
