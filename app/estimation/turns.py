"""Shape turns: rotations that map the model's points onto themselves, and the colour test
that chooses among them.

A labelled can turned about its axis, or a printed box turned half way about one of its axes,
puts the same surface in the same place: depth and normals cannot tell the turns apart, only
the print can. The network was trained with colour jitter on the observation and gives the print
too little weight for that (docs/notes/scorer.md, ninth session): given the ground truth and its
turns, it ranks the truth first in 0.64 of the ycbv-like targets, a plain comparison of hue and
saturation on the points whose depth agrees in 0.87. So after the best pose is chosen and
refined, its turns are compared by colour alone (`choose_turn`); the geometry, which the
network and ICP settled, stays.

The comparison takes the lighting out first (`balanced_colour_residual`): a real camera's white
balance and a room's light tint every colour of a frame alike, and a model's colours were
captured under other light, so raw hue and saturation differences can favour the wrong turn by
more than the print separates them (docs/notes/scorer.md, eighteenth session). Per point, log
RGB of the observation minus the model's, less its mean over the channels, is free of the
point's shading; less, per channel, its median over the pose's points, it is free of one gain
per channel too (von Kries' model of a change of light). What is left is the print's
disagreement.

The turns are found from the model points, not from declared symmetries (a printed can has
none): every rotation in 15-degree steps about each principal axis through the centroid whose
turned points lie, on average, within 0.55 of the point spacing of the model's points, with
normals that agree (mean cosine > 0.95). A can or bottle gets its 23 turns about the axis
(plus the half turns that flip a can end over end), a box its half turns (and quarter turns
about a square section), a mug or a blob none.
"""

from __future__ import annotations

import hashlib

import numpy as np

from app.core.types import PoseHypotheses
from app.geometry.depth import project
from app.geometry.transforms import transform_points
from app.scoring.features import CHANNELS, point_differences

STEP_DEG = 15
MAX_GAP = 0.55
"""Mean nearest-neighbour distance of the turned points, in units of the points' own spacing
(cans and bottles: 0.2-0.52; the nearest non-symmetric turn of a blob or the duck: 0.62)."""
MIN_NORMAL_COS = 0.95

COLOUR_FLOOR = 5.0 / 255.0
"""Smallest channel value the logarithm takes: below it a channel is sensor noise, not colour."""
MIN_COLOUR_POINTS = 10
"""A pose whose depth agrees on fewer points has no colour verdict (inf)."""
TURNS_VERSION = 2
"""In the benchmark's run names and the calibration's evidence key: the same settings choose other
turns than before (2: the colour test with the lighting taken out, `balanced_colour_residual`)."""

_CACHE: dict[str, np.ndarray] = {}


def shape_turns(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(J, 4, 4) object-frame rotations (about axes through the centroid) other than the
    identity that map the point set onto itself; cached by the points' bytes."""
    P = np.ascontiguousarray(points, dtype=np.float64)
    key = hashlib.sha1(P.tobytes() + np.ascontiguousarray(normals, dtype=np.float64).tobytes()).hexdigest()
    if key in _CACHE:
        return _CACHE[key]
    from scipy.spatial import cKDTree
    from scipy.spatial.transform import Rotation

    N = np.asarray(normals, dtype=np.float64)
    c = P.mean(axis=0)
    X = P - c
    _, axes = np.linalg.eigh(np.cov(X.T))
    tree = cKDTree(X)
    spacing = float(tree.query(X, k=2)[0][:, 1].mean())
    angles = np.deg2rad(np.arange(STEP_DEG, 360, STEP_DEG))
    R = Rotation.from_rotvec((axes.T[:, None, :] * angles[None, :, None]).reshape(-1, 3)).as_matrix()  # (3A, 3, 3)
    Y = np.einsum("rij,nj->rni", R, X)
    dist, idx = tree.query(Y.reshape(-1, 3))
    dist, idx = dist.reshape(len(R), -1), idx.reshape(len(R), -1)
    cos = np.einsum("rij,nj,rni->rn", R, N, N[idx])
    ok = (dist.mean(axis=1) < MAX_GAP * spacing) & (cos.mean(axis=1) > MIN_NORMAL_COS)
    T = np.tile(np.eye(4), (int(ok.sum()), 1, 1))
    T[:, :3, :3] = R[ok]
    T[:, :3, 3] = c - R[ok] @ c
    if len(_CACHE) > 256:
        _CACHE.clear()
    _CACHE[key] = T
    return T


def colour_disagreement_of(f: np.ndarray, valid: np.ndarray, depth_tol: float = 0.01) -> np.ndarray:
    """(M,) mean |H_diff| + |S_diff| over each pose's points (of already computed point
    differences (M, N, 7) and validity (M, N)) that project into the image with a depth within
    `depth_tol` of the observed one (inf where none does); the confidence's `colour_gap`. V is
    left out: shading moves it by 0.2-0.4 even at the true pose."""
    H, S, D = (CHANNELS.index(c) for c in ("H_diff", "S_diff", "D_diff"))
    m = valid & (np.abs(f[..., D]) < depth_tol)
    n = m.sum(axis=1)
    total = np.where(m, np.abs(f[..., H]) + np.abs(f[..., S]), 0.0).sum(axis=1)
    return np.where(n > 0, total / np.maximum(n, 1), np.inf)


def balanced_colour_residual(obs, model, T_cam_obj: np.ndarray, depth_tol: float = 0.01) -> np.ndarray:
    """(M,) per pose: the mean over its points whose depth agrees within `depth_tol` of the
    summed absolute log-RGB difference to the model's colours once the point's shading and one
    gain per channel are taken out (inf on fewer than `MIN_COLOUR_POINTS`). The observed colour
    is the 5x5 Gaussian-blurred image's, as the HSV features' is."""
    import cv2

    M = len(T_cam_obj)
    f, valid = point_differences(obs, model, PoseHypotheses(T_cam_obj, np.zeros(M), np.zeros(M, np.int8)),
                                 return_valid=True)
    agree = valid.numpy() & (np.abs(f.numpy()[..., CHANNELS.index("D_diff")]) < depth_tol)
    rgb = cv2.GaussianBlur(np.ascontiguousarray(obs.rgb, dtype=np.float32), (5, 5), 0)
    cam = transform_points(np.asarray(T_cam_obj, dtype=np.float64), np.asarray(model.points, dtype=np.float64))
    uv = np.floor(project(cam, np.asarray(obs.K, dtype=np.float64)) + 0.5)  # the nearest pixel
    u = np.clip(uv[..., 0], 0, obs.width - 1).astype(np.intp)
    v = np.clip(uv[..., 1], 0, obs.height - 1).astype(np.intp)
    d = np.log(np.maximum(rgb[v, u], COLOUR_FLOOR)) - np.log(np.maximum(np.asarray(model.colors, np.float32), COLOUR_FLOOR))
    d -= d.mean(axis=2, keepdims=True)
    out = np.full(M, np.inf)
    for j in range(M):
        if agree[j].sum() >= MIN_COLOUR_POINTS:
            dj = d[j][agree[j]]
            out[j] = float(np.abs(dj - np.median(dj, axis=0)).sum(axis=1).mean())
    return out


def turn_candidates(T_cam_obj: np.ndarray, turns: np.ndarray) -> np.ndarray:
    """(J + 1, 4, 4): the pose itself first, then the pose turned by each of `turns`."""
    return np.concatenate([T_cam_obj[None], T_cam_obj[None] @ turns])


def choose_turn(obs, model, T_cam_obj: np.ndarray, turns: np.ndarray) -> tuple[int, np.ndarray]:
    """(j, pose): j = 0 keeps `T_cam_obj`, j > 0 is its turn by turns[j - 1], whichever has the
    least colour disagreement with the lighting taken out (ties, and no verdict, keep the pose)."""
    cand = turn_candidates(T_cam_obj, turns)
    j = int(np.argmin(balanced_colour_residual(obs, model, cand)))  # all inf: 0
    return j, cand[j]
