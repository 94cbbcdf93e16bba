"""Pose clustering: many accumulator peaks agree on one pose; their vote-weighted average is
steadier than any one peak, and one cluster per pose keeps the hypothesis list diverse.
"""

from __future__ import annotations

import numpy as np
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

TRACE_MARGIN = 1e-6
"""Added to the trace threshold: pose pairs exactly at the angle threshold count as apart (`_neighbours`)."""


def _neighbours(c: np.ndarray, Rf: np.ndarray, max_dist: float, cos_thr: float) -> csr_matrix:
    """(P, P) boolean CSR: pose j is within (max_dist, trace threshold) of pose i, i included.

    Why a KD-tree: peaks pile up at few places, so the close pairs are a small share of P^2;
    testing every pair was most of PPF's time (docs/notes/speed.md). The tree only proposes
    candidates (within a slightly larger radius); each is accepted by the same float test
    as the dense one, so the neighbourhoods are exactly the dense ones.

    Peaks of one reference point a single alpha bin apart (12 degrees at 30 bins) sit exactly on
    the default angle threshold, where the float rounding of the trace decided (and differed
    between a matrix product and a dot product, between CPUs). `cos_thr` is therefore raised
    by a margin far below any real difference: the threshold is strict, "less than
    max_angle", whatever the rounding.
    """
    n = len(c)
    pairs = cKDTree(c).query_pairs(max_dist * 1.001 + 1e-12, output_type="ndarray")
    i = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    j = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    d = c[i] - c[j]
    ok = ((d**2).sum(-1) < max_dist**2) & (np.einsum("pk,pk->p", Rf[i], Rf[j]) > cos_thr)
    near = csr_matrix((np.ones(int(ok.sum()), dtype=bool), (i[ok], j[ok])), shape=(n, n))
    near.sort_indices()  # each row's members in index order, as a boolean mask gives them (`cluster_poses`)
    return near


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
    cos_thr = 1.0 + 2.0 * np.cos(np.deg2rad(max_angle_deg)) + TRACE_MARGIN  # trace threshold
    w = votes.astype(np.float64)
    near_all = _neighbours(c, Rf, max_dist, cos_thr)
    support = near_all @ w
    ptr, idx = near_all.indptr, near_all.indices
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    cand = support.copy()  # support of the poses not yet in a cluster, -1 once they are
    q_out, c_out, out_s = [], [], []
    for _ in range(max_clusters):  # one iteration per output cluster
        i = int(np.argmax(cand))
        if cand[i] < 0:
            break
        members = idx[ptr[i] : ptr[i + 1]]
        members = members[cand[members] >= 0]  # sorted: the same order as a boolean mask's
        qs = quat[members]
        qs = qs * np.sign(qs @ quat[i] + 1e-12)[:, None]
        ww = w[members]
        qm = (qs * ww[:, None]).sum(0)
        q_out.append(qm / np.linalg.norm(qm))
        c_out.append((c[members] * ww[:, None]).sum(0) / ww.sum())
        out_s.append(ww.sum())
        cand[members] = -1.0
    out_T = np.tile(np.eye(4), (len(q_out), 1, 1))
    out_T[:, :3, :3] = Rotation.from_quat(np.array(q_out)).as_matrix()  # one call: scipy's overhead per call
    for k in range(len(q_out)):
        out_T[k, :3, 3] = c_out[k] - out_T[k, :3, :3] @ center
    return out_T, np.array(out_s)


def place_quota_order(centres: np.ndarray, order: np.ndarray, radius: float, quota: int, free: int = 0) -> np.ndarray:
    """`order` (best first) with every pose that finds `quota` better poses already taken within
    `radius` of its centre moved behind the others, both parts in their own order. The first
    `free` poses are taken whatever their place (and count towards the quota).

    Why: the surface-fit re-score gives a pose flush against a large face as much as it gives a
    small, half-hidden object at its true place, and one face holds many such poses; without a
    quota they fill the kept list and the small object's place gets none."""
    order = np.asarray(order)
    if quota <= 0 or len(order) == 0:
        return order
    c = np.asarray(centres, np.float64)[order]
    near = cKDTree(c).query_ball_point(c, radius)
    taken = np.zeros(len(order), dtype=np.int64)  # kept poses within `radius`, per pose
    keep = np.zeros(len(order), dtype=bool)
    for i in range(len(order)):
        if i < free or taken[i] < quota:
            keep[i] = True
            taken[near[i]] += 1
    return np.concatenate([order[keep], order[~keep]])
