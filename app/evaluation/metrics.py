"""Pose error functions of the BOP toolkit (`bop_toolkit_lib/pose_error.py`), our own code.

Pure functions over arrays, no I/O. Units: metres for lengths, pixels for MSPD, degrees for `re`
(as the toolkit). Poses are 4x4 `T_cam_obj`. Each function follows the toolkit's definition
exactly (the same visibility rule, the same symmetry discretisation, the same strict
inequalities), so our AR figures can be compared with published BOP numbers; the only change is
that everything is vectorised over model points and symmetry transforms.

Depth rendering (for VSD) lives in `app.geometry.depth_render`; `vsd` itself takes depth images so
that importing the metrics never pulls in a renderer.
"""

from __future__ import annotations

import numpy as np

from app.geometry.depth import project_homogeneous
from app.geometry.pose_error import add_distance, adds_distance
from app.library.symmetries import MAX_SYM_DISC_STEP, symmetry_transforms  # noqa: F401 (the metrics' API)

VSD_DELTA = 0.015
"""Visibility tolerance of VSD in metres (the toolkit's 15 mm for LM-O and YCB-V)."""
VSD_TAUS = list(np.arange(0.05, 0.51, 0.05))
"""Misalignment tolerances of VSD as fractions of the diameter (the toolkit's exact floats)."""
# ------------------------------------------------------------------------------- helpers
def _transform(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """(..., 4, 4) x (N, 3) -> (..., N, 3)."""
    return np.einsum("...ij,nj->...ni", T[..., :3, :3], pts) + T[..., None, :3, 3]


def depth_to_distance(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(H, W) z-depth -> (H, W) float64 distance from the camera centre (0 stays 0).

    As `misc.depth_im_to_dist_im_fast`: pixel (u, v) is at integer coordinates.
    """
    h, w = depth.shape
    xs = (np.arange(w, dtype=np.float64) - K[0, 2]) / np.float64(K[0, 0])
    ys = (np.arange(h, dtype=np.float64) - K[1, 2]) / np.float64(K[1, 1])
    d = depth.astype(np.float64)
    return np.sqrt((xs[None, :] * d) ** 2 + (ys[:, None] * d) ** 2 + d**2)


# ------------------------------------------------------------------------------- point errors
def mssd(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, syms: np.ndarray) -> float:
    """Maximum Symmetry-aware Surface Distance (metres).

    T_est, T_gt: (4, 4) poses; pts: (N, 3) model vertices (metres, object frame);
    syms: (S, 4, 4) from `symmetry_transforms`. min over S of max over N of
    ||T_est p - T_gt S p||.
    """
    p_est = _transform(T_est, pts)  # (N, 3)
    p_gt = _transform(np.asarray(T_gt) @ syms, pts)  # (S, N, 3)
    return float(np.sqrt(((p_est[None] - p_gt) ** 2).sum(-1).max(-1)).min())


def mspd(T_est: np.ndarray, T_gt: np.ndarray, K: np.ndarray, pts: np.ndarray, syms: np.ndarray) -> float:
    """Maximum Symmetry-aware Projection Distance (pixels, not yet scaled by 640 / width).

    As `mssd` but on the projections with the 3x3 intrinsics K.
    """
    q_est = project_homogeneous(_transform(T_est, pts), K)  # (N, 2)
    q_gt = project_homogeneous(_transform(np.asarray(T_gt) @ syms, pts), K)  # (S, N, 2)
    return float(np.sqrt(((q_est[None] - q_gt) ** 2).sum(-1).max(-1)).min())


def add(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    """Average Distance of model points (ADD, Hinterstoisser 2012), metres."""
    return float(add_distance(_transform(T_est, pts), _transform(T_gt, pts)))


def adds(T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray) -> float:
    """ADD-S (the toolkit's `adi`): mean distance from each GT-posed point to the nearest
    estimate-posed point, metres."""
    return float(adds_distance(_transform(T_gt, pts), _transform(T_est, pts)))


adi = adds


def re(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Rotational error in degrees (as the toolkit): arccos((tr(R_est R_gt^-1) - 1) / 2)."""
    c = 0.5 * (np.trace(np.asarray(R_est)[:3, :3] @ np.linalg.inv(np.asarray(R_gt)[:3, :3])) - 1.0)
    return float(np.degrees(np.arccos(min(1.0, max(-1.0, c)))))


def te(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Translational error ||t_gt - t_est|| (metres when given metres)."""
    return float(np.linalg.norm(np.asarray(t_gt).reshape(3) - np.asarray(t_est).reshape(3)))


# ------------------------------------------------------------------------------- VSD
def estimate_visib_mask(d_test: np.ndarray, d_model: np.ndarray, delta: float) -> np.ndarray:
    """BOP19 visibility (`visibility._estimate_visib_mask`, mode 'bop19').

    Visible where the model is rendered and either lies at most `delta` behind the observed
    surface or the observation has no depth (so shiny objects with holes still count).
    d_test, d_model: (H, W) distance images, same units as delta.
    """
    d_diff = d_model.astype(np.float32) - d_test.astype(np.float32)
    return ((d_diff <= delta) | (d_test == 0)) & (d_model > 0)


def estimate_visib_mask_gt(d_test: np.ndarray, d_gt: np.ndarray, delta: float) -> np.ndarray:
    return estimate_visib_mask(d_test, d_gt, delta)


def estimate_visib_mask_est(d_test: np.ndarray, d_est: np.ndarray, visib_gt: np.ndarray, delta: float) -> np.ndarray:
    """Visible part of the estimate, plus where the estimate covers the visible GT (Hodan 2016
    eq. 14), so that an estimate is not rewarded for hiding behind an occluder."""
    return estimate_visib_mask(d_test, d_est, delta) | (visib_gt & (d_est > 0))


def vsd_from_distances(
    dist_est: np.ndarray,
    dist_gt: np.ndarray,
    dist_test: np.ndarray,
    delta: float,
    taus,
    diameter: float,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
) -> np.ndarray:
    """VSD on distance images (`pose_error.vsd` after its rendering step); (T,) errors in [0, 1].

    dist_*: (H, W) distances (metres) of the estimate's render, the GT's render and the test
    depth; delta (metres); taus: misalignment tolerances (fractions of the diameter when
    `normalized_by_diameter`, else metres). Step cost: a pixel of the visible intersection
    costs 1 when |dist_gt - dist_est| >= tau; pixels in the union but not the intersection
    cost 1; error = cost sum / union size (1 where the union is empty).
    """
    visib_gt = estimate_visib_mask_gt(dist_test, dist_gt, delta)
    visib_est = estimate_visib_mask_est(dist_test, dist_est, visib_gt, delta)
    inter = visib_gt & visib_est
    union_count = int((visib_gt | visib_est).sum())
    comp_count = union_count - int(inter.sum())
    taus = np.asarray(list(taus), dtype=np.float64)
    if union_count == 0:
        return np.ones(len(taus))
    dists = np.abs(dist_gt[inter] - dist_est[inter])
    if normalized_by_diameter:
        dists = dists / diameter
    if cost_type == "step":
        costs = (dists[None, :] >= taus[:, None]).sum(1)
    elif cost_type == "tlinear":
        costs = np.minimum(dists[None, :] / taus[:, None], 1.0).sum(1)
    else:
        raise ValueError(f"unknown VSD cost type {cost_type!r}; use 'step' or 'tlinear'")
    return (costs + comp_count) / float(union_count)


def vsd(
    depth_est: np.ndarray,
    depth_gt: np.ndarray,
    depth_test: np.ndarray,
    K: np.ndarray,
    diameter: float,
    delta: float = VSD_DELTA,
    taus=VSD_TAUS,
    normalized_by_diameter: bool = True,
    cost_type: str = "step",
) -> np.ndarray:
    """Visible Surface Discrepancy for each tau, (T,) in [0, 1].

    depth_est, depth_gt: (H, W) float z-depth (metres, 0 = no surface) of the model rendered in
    the estimated and the GT pose (`app.geometry.depth_render.DepthRenderer`); depth_test: (H, W)
    observed depth (metres, 0 = missing); K: (3, 3); diameter, delta in metres.
    """
    K = np.asarray(K, dtype=np.float64)
    return vsd_from_distances(
        depth_to_distance(depth_est, K),
        depth_to_distance(depth_gt, K),
        depth_to_distance(depth_test, K),
        delta,
        taus,
        diameter,
        normalized_by_diameter,
        cost_type,
    )


def overlapping_sphere_projections(radius: float, p1: np.ndarray, p2: np.ndarray) -> bool:
    """The toolkit's shortcut before VSD: do the projected bounding spheres overlap (approx.)?"""
    p1 = np.asarray(p1, dtype=np.float64).reshape(3)
    p2 = np.asarray(p2, dtype=np.float64).reshape(3)
    if p1[2] == 0 or p2[2] == 0:
        return False
    dist = np.linalg.norm(p1[:2] / p1[2] - p2[:2] / p2[2])
    return bool(dist < radius * (1.0 / p1[2] + 1.0 / p2[2]))
