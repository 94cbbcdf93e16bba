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
normals that agree (mean cosine > 0.95), and every product of those (a turn of a turn maps the
shape onto itself too). A bottle gets its 23 turns about the axis, a can 47 (each of its 24 about
the axis, flipped end over end or not), a box its half turns (and quarter turns about a square
section), a mug or a blob none.

A mug is the other case: a body of revolution with a part. Turned about its axis its body stays
where it was and only the handle moves, and both raters, which average over the visible points,
see little difference when the turn hides the handle behind the body (docs/notes/scorer.md,
nineteenth session). So a model without shape turns whose points mostly map onto themselves
about an axis of revolution (`near_turns`) has its pose compared with its turns about that axis
by depth (`choose_near_turn`): the count of rendered pixels the observation confirms, less
those it sees through, wins; the count, not the share, so that the handle's pixels count.

A scanned model is the third case: a scanned box's two halves are never alike point for point, so
it has no shape turn, yet its half turn puts its surface back within a millimetre or two, and
depth barely tells them apart (`twin_turns`). Among such twins the colour chooses as among shape
turns, but only where depth does not speak against the twin (`choose_twin_turn`): a plain
banana's ends look alike to the colour test, and its flip, which depth sees, must not be taken
on a hair of colour (docs/notes/scorer.md, eighteenth and twenty-first sessions).
"""

from __future__ import annotations

import hashlib

import numpy as np

from app.core.types import PoseHypotheses
from app.geometry.depth import project
from app.scoring.features import CHANNELS, COLOUR_FLOOR, point_differences

STEP_DEG = 15
MAX_GAP = 0.55
"""Mean nearest-neighbour distance of the turned points, in units of the points' own spacing
(cans and bottles: 0.2-0.52; the nearest non-symmetric turn of a blob or the duck: 0.62)."""
MIN_NORMAL_COS = 0.95
GROUP_TOL_DEG = 1.0
"""Two turns closer than this are one (products of the 15-degree turns land on one another up to
rounding, distinct turns are 7.5 degrees apart or more)."""
MAX_TURNS = 96
"""A can's turns closed under composition are 47 (24 about the axis, each flipped or not)."""

MIN_COLOUR_POINTS = 10
"""A pose whose depth agrees on fewer points has no colour verdict (inf)."""
COLOUR_WINDOW = 1
"""Pixels either way the observed colour of a model point may be taken from (3 x 3): depth and
colour of a structured-light camera are registered to 1-3 px (docs/notes/scorer.md, twenty-fourth
session)."""
TURNS_VERSION = 6
"""In the benchmark's run names and the calibration's evidence key: the same settings choose other
turns than before (2: the colour test with the lighting taken out, `balanced_colour_residual`;
3: the near turns of a body of revolution with a part, `near_turns`; 4: the turns closed under
composition, and the oracle's turn by the least ADD under the declared symmetries; 5: the twin
turns of a scanned model, `twin_turns`; 6: each point's colour from the 3 x 3 pixels about it,
`COLOUR_WINDOW`)."""

NEAR_SHARE = 0.5
"""A model is a body of revolution with a part (a mug and its handle) when every 15-degree turn
about its axis of revolution puts at least this share of its points within one point spacing of
a model point with an agreeing normal (cos > `NEAR_NORMAL_COS`). Set on the YCB catalogue and
the simulator's test objects (docs/notes/scorer.md, nineteenth session): mugs 0.56-0.80, the
nearest model that is no body of revolution (a sponge) 0.46, the simulator's blobs
0.15-0.44, the duck 0.36 (its scans 0.32)."""
NEAR_NORMAL_COS = 0.9
NEAR_MARGIN = 0.02
"""A near turn replaces the pose only when its depth verdict is better by this share of the
pose's rendered area: the part is a small share of it, and noise must not turn a pose."""

TWIN_GAP = 0.015
"""A twin turn's turned points lie, on average, within this share of the diameter of the model's
surface (point to plane) ... """
TWIN_MOVED = 0.03
"""... and within this share of how far the turn moved them, so that a small turn of a blob,
which lands close only because it hardly moved, is no twin."""
TWIN_NORMAL_COS = 0.9
"""Set on the models, not on frames (docs/notes/scorer.md, eighteenth and twenty-first sessions):
YCB scans of boxes and bottles get their half turns, no catalogue test object without shape turns,
true or scanned, gets any."""

_CACHE: dict[str, np.ndarray] = {}


def shape_turns(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(J, 4, 4) object-frame rotations (about axes through the centroid) other than the
    identity that map the point set onto itself; cached by the points' bytes."""
    P, N, key = _keyed("", points, normals)
    if key in _CACHE:
        return _CACHE[key]
    c = P.mean(axis=0)
    X = P - c
    R = _principal_turns(X)
    dist, cos, spacing = _turned_onto_itself(X, N, R)
    ok = (dist.mean(axis=1) < MAX_GAP * spacing) & (cos.mean(axis=1) > MIN_NORMAL_COS)
    return _kept(key, _about(_closed(R[ok]), c))


def _keyed(kind: str, points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray, str]:
    """(points, normals) as contiguous float64 and the cache key of `kind`'s turns of them."""
    P = np.ascontiguousarray(points, dtype=np.float64)
    N = np.ascontiguousarray(normals, dtype=np.float64)
    return P, N, kind + hashlib.sha1(P.tobytes() + N.tobytes()).hexdigest()


def _principal_turns(X: np.ndarray) -> np.ndarray:
    """(3A, 3, 3): the turns in `STEP_DEG` steps about each principal axis of the points `X`
    (about their centroid), axis by axis."""
    from scipy.spatial.transform import Rotation

    _, axes = np.linalg.eigh(np.cov(X.T))
    angles = np.deg2rad(np.arange(STEP_DEG, 360, STEP_DEG))
    return Rotation.from_rotvec((axes.T[:, None, :] * angles[None, :, None]).reshape(-1, 3)).as_matrix()


def _about(R: np.ndarray, pivot: np.ndarray) -> np.ndarray:
    """(K, 4, 4): the rotations `R` (K, 3, 3) about the point `pivot`."""
    T = np.tile(np.eye(4), (len(R), 1, 1))
    T[:, :3, :3] = R
    T[:, :3, 3] = pivot - R @ pivot
    return T


def _kept(key: str, T: np.ndarray) -> np.ndarray:
    """`T`, cached under `key` (the cache emptied when it grows past 256 models)."""
    if len(_CACHE) > 256:
        _CACHE.clear()
    _CACHE[key] = T
    return T


def _closed(R: np.ndarray, max_turns: int = MAX_TURNS) -> np.ndarray:
    """The rotations `R` (K, 3, 3) and every product of them, the identity left out: a turn of a
    turn maps the shape onto itself too, and a pose may be off by one (a can flipped end over
    end and turned about its axis is neither turn alone). Products within `GROUP_TOL_DEG` of a
    rotation already found are the same turn; at most `max_turns`. Breadth first: `R` in its
    order, then each layer's products (turn by turn, generator by generator) in order."""
    cos_tol = np.cos(np.deg2rad(GROUP_TOL_DEG))
    found = np.eye(3)[None]

    def first_new(C: np.ndarray) -> np.ndarray:
        """Of candidates C (n, 3, 3), in order, those not within the tolerance of a rotation found
        or of an earlier one of C (cos of the angle between A and B: (trace(A^T B) - 1) / 2)."""
        keep = ((np.einsum("fij,nij->nf", found, C) - 1) / 2).max(axis=1) < cos_tol
        same = (np.einsum("mij,nij->mn", C, C) - 1) / 2 >= cos_tol
        for j in range(len(C)):
            if keep[j]:
                keep[j + 1:] &= ~same[j, j + 1:]
        return C[keep]

    layer = first_new(np.asarray(R, dtype=np.float64).reshape(-1, 3, 3))
    found = np.concatenate([found, layer[: max_turns]])
    while len(layer) and len(found) <= max_turns:
        layer = first_new((layer[:, None] @ R[None]).reshape(-1, 3, 3))
        layer = layer[: max_turns + 1 - len(found)]
        found = np.concatenate([found, layer])
    return found[1:]


def _turned_onto_itself(X: np.ndarray, N: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """For points `X` (about the turns' pivot) with normals `N`, each turned by each of `R`
    (K, 3, 3): the distance to the nearest unturned point and the cosine between the turned
    normal and that point's, both (K, N), and the points' mean spacing."""
    from scipy.spatial import cKDTree

    tree = cKDTree(X)
    spacing = float(tree.query(X, k=2)[0][:, 1].mean())
    Y = np.einsum("rij,nj->rni", R, X)
    dist, idx = tree.query(Y.reshape(-1, 3))
    dist, idx = dist.reshape(len(R), -1), idx.reshape(len(R), -1)
    return dist, np.einsum("rij,nj,rni->rn", R, N, N[idx]), spacing


def revolution_axis(points: np.ndarray, normals: np.ndarray, keep: float = 0.8) -> tuple[np.ndarray, np.ndarray] | None:
    """(unit direction, a point on it) of the line that the points' normal lines meet best, or
    None: on a surface of revolution every normal line meets the axis (Pottmann and Randrup
    1998: the normals form a linear line complex), so the axis is the smallest eigenvector of
    one 6 x 6 moment matrix of the normals' Pluecker coordinates. The normals that miss it most
    (a mug's handle) are dropped and the fit repeated, keeping `keep` of them."""
    P = np.asarray(points, dtype=np.float64)
    N = np.asarray(normals, dtype=np.float64)
    c = P.mean(axis=0)
    scale = float(np.linalg.norm(P - c, axis=1).max()) or 1.0
    X = (P - c) / scale
    lines = np.concatenate([np.cross(X, N), N], axis=1)  # (moment, direction): a . m + abar . n = 0
    use = np.ones(len(X), dtype=bool)
    for _ in range(4):
        _, v = np.linalg.eigh(lines[use].T @ lines[use])
        a, abar = v[:3, 0], v[3:, 0]
        if np.linalg.norm(a) < 1e-6:
            return None
        r = np.abs(lines @ v[:, 0]) / np.linalg.norm(a)
        use = r <= np.quantile(r, keep)
    direction = a / np.linalg.norm(a)
    # the line's point nearest the centroid: abar = x0 x a, so x0 = a x abar / |a|^2
    x0 = np.cross(a, abar) / float(a @ a)
    return direction, c + scale * x0


def near_turns(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(23, 4, 4) object-frame turns in 15-degree steps about the model's axis of revolution
    when it is a body of revolution with a part (`NEAR_SHARE`) and has no shape turn; else
    (0, 4, 4). Cached by the points' bytes."""
    P, N, key = _keyed("near", points, normals)
    if key in _CACHE:
        return _CACHE[key]
    from scipy.spatial.transform import Rotation

    T = np.zeros((0, 4, 4))
    axis = revolution_axis(P, N) if len(shape_turns(P, N)) == 0 else None
    if axis is not None:
        direction, x0 = axis
        angles = np.deg2rad(np.arange(STEP_DEG, 360, STEP_DEG))
        R = Rotation.from_rotvec(direction[None] * angles[:, None]).as_matrix()
        dist, cos, spacing = _turned_onto_itself(P - x0, N, R)
        share = ((dist < spacing) & (cos > NEAR_NORMAL_COS)).mean(axis=1)
        if share.min() >= NEAR_SHARE:
            T = _about(R, x0)
    return _kept(key, T)


def twin_turns(points: np.ndarray, normals: np.ndarray) -> np.ndarray:
    """(J, 4, 4) turns about the principal axes that put a model's surface back onto itself
    (`TWIN_GAP`, `TWIN_MOVED`, `TWIN_NORMAL_COS`) when it has neither shape nor near turns; else
    (0, 4, 4). Cached by the points' bytes. A scanned box's two halves are never alike point for
    point, so `shape_turns` finds none, yet depth may barely tell a half turn from the pose."""
    P, N, key = _keyed("twin", points, normals)
    if key in _CACHE:
        return _CACHE[key]
    from scipy.spatial.distance import pdist

    T = np.zeros((0, 4, 4))
    if len(shape_turns(P, N)) == 0 and len(near_turns(P, N)) == 0:
        c = P.mean(axis=0)
        X = P - c
        R = _principal_turns(X)
        gap, moved, cos = _surface_gap(X, N, R)
        diameter = float(pdist(X).max())
        ok = (gap < TWIN_GAP * diameter) & (gap < TWIN_MOVED * moved) & (cos > TWIN_NORMAL_COS)
        if ok.any():
            T = _about(_closed(R[ok]), c)
    return _kept(key, T)


def _surface_gap(X: np.ndarray, N: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For points `X` (about the pivot) with normals `N`, each turned by each of `R` (K, 3, 3):
    the mean point-to-plane distance to the nearest unturned point, the mean distance the turn
    moved them and the mean cosine of the normals, each (K,)."""
    from scipy.spatial import cKDTree

    Y = np.einsum("rij,nj->rni", R, X)
    _, idx = cKDTree(X).query(Y.reshape(-1, 3))
    idx = idx.reshape(len(R), -1)
    gap = np.abs(np.einsum("rni,rni->rn", Y - X[idx], N[idx])).mean(axis=1)
    moved = np.linalg.norm(Y - X[None], axis=2).mean(axis=1)
    cos = np.einsum("rij,nj,rni->rn", R, N, N[idx]).mean(axis=1)
    return gap, moved, cos


def depth_verdict(depth: np.ndarray, K: np.ndarray, renderer, diameter: float, T_cam_obj: np.ndarray) -> np.ndarray:
    """(M,) per pose: of the pixels where its rendered surface (`renderer`, an
    `app.geometry.depth_render.DepthRenderer` of the model's mesh) meets observed depth, the
    count within max(5 mm, 0.02 d) of it less twice the count where the observation lies behind
    it by more (free space), over the pixels the first pose renders (the first that renders any,
    if it renders none). Counts, not shares of the visible surface: a mug turned so that its
    handle hides behind the body agrees as well, per visible pixel, as the right pose, and only
    the count of what it explains (the handle's pixels) tells them apart; rendered, not the
    model's points, since only a z-buffer knows what the body hides (points gave no peak at the
    right turn: docs/notes/scorer.md)."""
    depth = np.asarray(depth, dtype=np.float32)
    H, W = depth.shape
    tol = max(0.005, 0.02 * float(diameter))
    seen = depth > 0
    out, area = np.zeros(len(T_cam_obj)), 0
    for j, T in enumerate(T_cam_obj):
        r = renderer.render_depth(K, W, H, T)
        on = (r > 0) & seen
        out[j] = float((on & (np.abs(depth - r) < tol)).sum()) - 2.0 * float((on & (depth > r + tol)).sum())
        area = area or int((r > 0).sum())
    return out / max(area, 1)


def choose_near_turn(depth: np.ndarray, K: np.ndarray, renderer, diameter: float, T_cam_obj: np.ndarray,
                     turns: np.ndarray) -> tuple[int, np.ndarray]:
    """(j, pose) as `choose_turn`, among the near turns by `depth_verdict`: the pose is kept
    unless a turn explains more of the observation by `NEAR_MARGIN` of its rendered area."""
    cand = turn_candidates(T_cam_obj, turns)
    score = depth_verdict(depth, K, renderer, diameter, cand)
    j = int(np.argmax(score))
    if score[j] < score[0] + NEAR_MARGIN:
        j = 0
    return j, cand[j]


def choose_twin_turn(obs, depth: np.ndarray, model, renderer, T_cam_obj: np.ndarray, turns: np.ndarray,
                     refine=None) -> tuple[int, np.ndarray]:
    """(j, pose) as `choose_turn`, among the twin turns, each first moved by `refine` (a pose ->
    pose callable, ICP) where given: by colour (`balanced_colour_residual`), but only among the
    candidates whose `depth_verdict` is within `NEAR_MARGIN` of the pose's. A twin is not the same
    surface: turned, a refined pose lies a few millimetres off (ICP brings it onto the
    observation), and depth has a say: where the twin explains less than the pose, the colour,
    which cannot tell a plain banana's ends apart, must not turn it."""
    cand = turn_candidates(T_cam_obj, turns)
    if refine is not None:
        cand[1:] = np.stack([refine(t) for t in cand[1:]])
    explained = depth_verdict(depth, obs.K, renderer, model.diameter, cand)
    colour = balanced_colour_residual(obs, model, cand)
    colour[explained < explained[0] - NEAR_MARGIN] = np.inf
    j = int(np.argmin(colour))  # all inf: 0
    return j, cand[j]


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


def balanced_colour_residual(obs, model, T_cam_obj: np.ndarray, depth_tol: float = 0.01,
                             window: int | None = None) -> np.ndarray:
    """(M,) per pose: the mean over its points whose depth agrees within `depth_tol` of the
    summed absolute log-RGB difference to the model's colours once the point's shading and one
    gain per channel are taken out (inf on fewer than `MIN_COLOUR_POINTS`). The observed colour
    is the 5x5 Gaussian-blurred image's, as the HSV features' is, at the pixel within `window`
    (default `COLOUR_WINDOW`) of the point's whose chromaticity is nearest the model's: a real
    camera's colour image is registered to its depth only to a pixel or three, and a can's
    bands, a pixel off, favoured the can upside down."""
    window = COLOUR_WINDOW if window is None else int(window)
    M = len(T_cam_obj)
    f, valid = point_differences(obs, model, PoseHypotheses(T_cam_obj, np.zeros(M), np.zeros(M, np.int8)),
                                 return_valid=True)
    agree = valid.numpy() & (np.abs(f.numpy()[..., CHANNELS.index("D_diff")]) < depth_tol)
    chroma = obs.log_chromaticity
    H, W = chroma.shape[:2]
    pose, point = np.nonzero(agree)  # pose by pose, as the per-pose segments below need
    T = np.asarray(T_cam_obj, dtype=np.float64)[pose]
    p = np.asarray(model.points, dtype=np.float64)[point]
    cam = np.stack([T[:, i, 0] * p[:, 0] + T[:, i, 1] * p[:, 1] + T[:, i, 2] * p[:, 2] + T[:, i, 3] for i in range(3)], axis=1)
    uv = np.floor(project(cam, np.asarray(obs.K, dtype=np.float64)) + 0.5)  # the nearest pixel
    u0, v0 = uv[:, 0].astype(np.intp), uv[:, 1].astype(np.intp)
    own = np.log(np.maximum(np.asarray(model.colors, np.float32), COLOUR_FLOOR))
    own = (own - own.mean(axis=1, keepdims=True))[point]
    flat = chroma.reshape(-1, 3)
    d = cost = None
    offsets = sorted(((du, dv) for du in range(-window, window + 1) for dv in range(-window, window + 1)),
                     key=lambda o: o[0] ** 2 + o[1] ** 2)  # the point's own pixel first: ties keep it
    for du, dv in offsets:
        here = flat[np.clip(v0 + dv, 0, H - 1) * W + np.clip(u0 + du, 0, W - 1)]
        here -= own
        c = np.abs(here).sum(axis=1)
        if d is None:
            d, cost = here, c
        else:
            np.copyto(d, here, where=(c < cost)[:, None])
            np.minimum(cost, c, out=cost)
    out = np.full(M, np.inf)
    counts = agree.sum(axis=1)
    ends = np.cumsum(counts)
    for j in np.flatnonzero(counts >= MIN_COLOUR_POINTS):
        dj = d[ends[j] - counts[j]:ends[j]]
        out[j] = float(np.abs(dj - np.median(dj, axis=0)).sum(axis=1).mean())
    return out


def turn_candidates(T_cam_obj: np.ndarray, turns: np.ndarray) -> np.ndarray:
    """(J + 1, 4, 4): the pose itself first, then the pose turned by each of `turns`."""
    return np.concatenate([T_cam_obj[None], T_cam_obj[None] @ turns])


def choose_turn(obs, model, T_cam_obj: np.ndarray, turns: np.ndarray) -> tuple[int, np.ndarray]:
    """(j, pose): j = 0 keeps `T_cam_obj`, j > 0 is its turn by turns[j - 1], whichever has the
    least colour disagreement with the lighting taken out (ties, and no verdict, keep the pose)."""
    j, T = choose_turns(obs, model, np.asarray(T_cam_obj)[None], turns)
    return int(j[0]), T[0]


def choose_turns(obs, model, T_cam_obj: np.ndarray, turns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """`choose_turn` of each of the (k, 4, 4) poses, their colour residuals in one pass (each
    pose's residual is its own: the choices are the one-by-one ones)."""
    cand = np.stack([turn_candidates(T, turns) for T in T_cam_obj])  # (k, J + 1, 4, 4)
    residual = balanced_colour_residual(obs, model, cand.reshape(-1, 4, 4)).reshape(len(cand), -1)
    j = np.argmin(residual, axis=1)  # all inf: 0
    return j, cand[np.arange(len(cand)), j]
