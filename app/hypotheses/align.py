"""Projective point-to-plane alignment of many pose hypotheses at once, before they are rated.

Why: a generated pose is a few millimetres and degrees off (PPF: the vote of one reference
point; SIFT: one match). At that error a printed label is misaligned as much as by a wrong turn
of a can, so the scorer cannot tell them apart by colour; and the depth fit of a near-right
pose looks worse than that of a wrong one lying flush against some surface. Open3D's ICP costs
tens of milliseconds per pose, too much for a thousand; this KinectFusion-style step pairs each
visible model point with the observed point at the pixel it projects to and solves one damped
6x6 point-to-plane system per hypothesis, all hypotheses batched (numpy), a few iterations with
a shrinking pairing distance. It is not a replacement for the final ICP of the chosen pose.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from app.core.cores import map_spare
from app.geometry.depth import backproject, normals_from_depth
from app.geometry.transforms import rotated_columns

TOLERANCES = (0.015, 0.010, 0.006)
"""Pairing distance along the viewing ray per iteration (metres); the last repeats."""
MIN_PAIRS = 12
"""A hypothesis with fewer pairs than this stays where it is (nothing to align to)."""
MAX_STEP_PAIRINGS = 2.0
"""A step that would move some model point farther than this many pairing distances is not a
small correction but a system the pairs leave free (one face, a cylinder, a few points): the
hypothesis stays where it is for that iteration. Unguarded, such steps sent real-frame
hypotheses metres away and behind the camera."""
NORMALS_STEP = 5
"""Pixel step of the observed normals (`normals_from_depth`), the PPF scene's: training
(`align_samples`) and the estimator must align alike."""


def align_to_depth(depth: np.ndarray, K: np.ndarray, points: np.ndarray, point_normals: np.ndarray, T: np.ndarray,
                   iterations: int = 3) -> np.ndarray:
    """`align_hypotheses` with the observed normals computed from `depth` here."""
    normals = normals_from_depth(depth, K, step=NORMALS_STEP)
    return align_hypotheses(depth, K, normals, points, point_normals, T, iterations)


def align_hypotheses(
    depth: np.ndarray,
    K: np.ndarray,
    normals: np.ndarray,
    points: np.ndarray,
    point_normals: np.ndarray,
    T: np.ndarray,
    iterations: int = 3,
    tolerances: tuple[float, ...] = TOLERANCES,
    chunk: int = 128,
) -> np.ndarray:
    """(M, 4, 4) poses `T` (camera <- object) moved onto the observed surface.

    `depth` (H, W) metres, `K` intrinsics, `normals` (H, W, 3) observed normals (any sign),
    `points` / `point_normals` (N, 3) the model in its frame.
    """
    T = np.array(T, dtype=np.float64, copy=True)
    if len(T) == 0 or iterations <= 0:
        return T
    obs = backproject(np.asarray(depth, np.float32), np.asarray(K, np.float64)).astype(np.float64)
    nobs = np.asarray(normals, np.float64)
    p = np.asarray(points, np.float64)
    pn = np.asarray(point_normals, np.float64)
    K = np.asarray(K, np.float64)
    starts = range(0, len(T), chunk)
    # independent chunks: on idle cores too (`app.core.cores`)
    done = map_spare(lambda s: _align_chunk(obs, nobs, K, p, pn, T[s:s + chunk], iterations, tolerances), starts)
    for s, Tc in zip(starts, done, strict=True):
        T[s:s + chunk] = Tc
    return T


def _align_chunk(obs, nobs, K, p, pn, T, iterations, tolerances):
    """Every array as coordinate columns (M, N): no reductions over a last axis of 3, which
    were a fifth of the stage; each sum keeps the order of terms of `.sum(-1)` and `np.cross`."""
    H, W = obs.shape[:2]
    radius = float(np.sqrt((p * p).sum(1).max(initial=0.0)))  # of the model about its origin
    obs_c = [np.ascontiguousarray(obs[..., k]).reshape(-1) for k in range(3)]
    nobs_c = [np.ascontiguousarray(nobs[..., k]).reshape(-1) for k in range(3)]
    for it in range(iterations):
        tau = tolerances[min(it, len(tolerances) - 1)]
        R, t = T[:, :3, :3], T[:, :3, 3]
        x = rotated_columns(R, p, t)  # einsum("mij,nj->mni")'s bits, as columns
        n = rotated_columns(R, pn)
        z = x[2]
        zs = np.where(z > 1e-3, z, 1.0)
        u = np.rint(K[0, 0] * x[0] / zs + K[0, 2]).astype(np.int64)
        v = np.rint(K[1, 1] * x[1] / zs + K[1, 2]).astype(np.int64)
        inside = (z > 1e-3) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
        pix = np.clip(v, 0, H - 1) * W + np.clip(u, 0, W - 1)
        q = [np.take(c, pix) for c in obs_c]
        nq = [np.take(c, pix) for c in nobs_c]
        facing = (n[0] * x[0] + n[1] * x[1]) + n[2] * x[2] < 0
        pair = inside & facing & (q[2] > 0) & (np.abs(z - q[2]) < tau)
        w = pair.astype(np.float64)
        r = ((x[0] - q[0]) * nq[0] + (x[1] - q[1]) * nq[1]) + (x[2] - q[2]) * nq[2]
        cross = (x[1] * nq[2] - x[2] * nq[1], x[2] * nq[0] - x[0] * nq[2], x[0] * nq[1] - x[1] * nq[0])
        J = np.stack([*cross, *nq], axis=-1)  # d r / d (rotation vector, translation)
        A = np.einsum("mni,mnj,mn->mij", J, J, w) + 1e-6 * np.eye(6)
        b = -np.einsum("mni,mn,mn->mi", J, r, w)
        xi = np.linalg.solve(A, b[..., None])[..., 0]
        xi[pair.sum(1) < MIN_PAIRS] = 0.0
        Rd = Rotation.from_rotvec(xi[:, :3]).as_matrix()
        # the farthest any model point moves is at most |rotation| * radius + the origin's move
        origin_move = np.linalg.norm(np.einsum("mij,mj->mi", Rd, t) + xi[:, 3:] - t, axis=1)
        free = np.linalg.norm(xi[:, :3], axis=1) * radius + origin_move > MAX_STEP_PAIRINGS * tau
        if free.any():
            xi[free] = 0.0
            Rd[free] = np.eye(3)
        T[:, :3, :3] = Rd @ R
        T[:, :3, 3] = np.einsum("mij,mj->mi", Rd, t) + xi[:, 3:]
    return T
