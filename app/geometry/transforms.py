"""4x4 rigid transforms, batched where it matters.

Poses are named `T_to_from`: `T_cam_obj @ p_obj = p_cam`.
"""

from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(..., 3, 3) and (..., 3) -> (..., 4, 4)."""
    R = np.asarray(R, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    T = np.zeros(R.shape[:-2] + (4, 4))
    T[..., :3, :3] = R
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


def invert_T(T: np.ndarray) -> np.ndarray:
    """Inverse of rigid transforms (..., 4, 4) using R^T, exact for orthonormal R."""
    T = np.asarray(T, dtype=np.float64)
    R = np.swapaxes(T[..., :3, :3], -1, -2)
    t = -np.einsum("...ij,...j->...i", R, T[..., :3, 3])
    return make_T(R, t)


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(4,4) x (N,3) -> (N,3); (M,4,4) x (N,3) -> (M,N,3)."""
    T = np.asarray(T)
    p = np.asarray(points)
    if T.ndim == 2:
        return p @ T[:3, :3].T + T[:3, 3]
    return rotated(T[:, :3, :3], p) + T[:, None, :3, 3]


def rotate_vectors(T: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotation part only: (4,4) x (N,3) -> (N,3); (M,4,4) x (N,3) -> (M,N,3)."""
    T = np.asarray(T)
    if T.ndim == 2:
        return np.asarray(v) @ T[:3, :3].T
    return rotated(T[:, :3, :3], v)


def rotated(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """(M, N, 3): each of the rotations R (M, 3, 3) applied to each of the points p (N, 3), as
    `np.einsum("mij,nj->mni", R, p)` gives it, bit for bit, 5-10x faster in double precision
    (einsum's generic loop was a tenth of an estimate: docs/notes/speed.md, twenty-fourth
    session): `rotated_columns` stacked; other precisions go to einsum itself, whose order of
    terms for them differs."""
    R = np.asarray(R)
    p = np.asarray(p)
    if np.result_type(R, p) != np.float64 or R.ndim != 3 or p.ndim != 2:
        return np.einsum("mij,nj->mni", R, p)
    out = np.empty((len(R), len(p), 3))
    for i, xi in enumerate(rotated_columns(R.astype(np.float64, copy=False), p.astype(np.float64, copy=False))):
        out[..., i] = xi
    return out


def rotated_columns(R: np.ndarray, p: np.ndarray, t: np.ndarray | None = None) -> list[np.ndarray]:
    """The three coordinates (M, N) of R_m p_n (+ t_m), written out as columns with the terms
    added in einsum's order for doubles ((x + z) + y), so that they are its bits."""
    out = []
    for i in range(3):
        xi = R[:, i, 0:1] * p[:, 0]
        xi += R[:, i, 2:3] * p[:, 2]
        xi += R[:, i, 1:2] * p[:, 1]
        if t is not None:
            xi += t[:, i : i + 1]
        out.append(xi)
    return out


def look_at(eye: np.ndarray, target: np.ndarray, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """T_world_cam of an OpenCV camera (z forward, y down) at `eye` looking at `target`."""
    eye = np.asarray(eye, dtype=np.float64)
    z = np.asarray(target, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking along `up`: pick any perpendicular
        x = np.cross(z, [1.0, 0.0, 0.0] if abs(z[0]) < 0.9 else [0.0, 1.0, 0.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.stack([x, y, z], axis=1), eye)


def rotation_error_deg(R_a: np.ndarray, R_b: np.ndarray) -> np.ndarray:
    """Geodesic angle between rotations, degrees; broadcasts over leading dims."""
    R_rel = np.einsum("...ji,...jk->...ik", R_a, R_b)
    cos = (np.trace(R_rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))


def random_rotation(rng: np.random.Generator, n: int | None = None) -> np.ndarray:
    """Uniform random rotation(s) via scipy, seeded by `rng`."""
    from scipy.spatial.transform import Rotation

    R = Rotation.random(1 if n is None else n, random_state=rng).as_matrix()
    return R[0] if n is None else R
