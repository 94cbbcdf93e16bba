"""The Franka hand as a few boxes, in the grasp frame of the architecture page.

Why boxes: the annotation needs a collision test of thousands of candidate grasps against an
object's surface points; point-in-box tests batch into one numpy expression, and the boxes below
are the bounding boxes of pybullet_data's `franka_panda/meshes/collision/{hand,finger}.obj`
(measured, see `docs/notes/grasping.md`), which is tight for the palm and fingers.

Grasp frame (contract): origin between the finger pads, approach along +z, fingers close along
+-x. It is PyBullet's `panda_grasptarget` (link 11, 0.105 m in front of the hand frame) turned by
+90 degrees about z, because the URDF's fingers slide along the hand's y axis.
"""

from __future__ import annotations

import numpy as np

MAX_OPENING = 0.08
"""Largest distance between the finger pads, metres (two 0.04 m prismatic joints)."""

GRASP_DEPTH_IN_HAND = 0.105
"""Distance of the grasp origin (link 11) from the hand frame along z."""

# Measured from the collision meshes (hand frame): hand.obj x +-0.0316, y +-0.104,
# z -0.026..0.066; finger.obj x +-0.0105, y 0..0.0264, z 0..0.0538 from the finger joint at
# z = 0.0584. In the grasp frame x and y swap and z shifts by -0.105.
PALM_BOX = np.array([[-0.1040, -0.0316, -0.1310], [0.1040, 0.0316, -0.0390]])
"""(2, 3) min/max corner of the palm in the grasp frame."""
WRIST_BOX = np.array([[-0.0600, -0.0600, -0.2600], [0.0600, 0.0600, -0.1310]])
"""Flange and link 7 behind the palm (a generous box)."""
FINGER_THICKNESS = 0.0264
"""Finger extent along the closing axis, from its pad outwards."""
FINGER_HALF_WIDTH = 0.0105
FINGER_Z = (0.0584 - GRASP_DEPTH_IN_HAND, 0.0584 + 0.0538 - GRASP_DEPTH_IN_HAND)
"""Finger extent along the approach axis in the grasp frame (its tip is 7 mm past the origin)."""

# Rotation from PyBullet's grasp-target link to our grasp frame (+90 deg about z).
R_LINK_GRASP = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def opening_for(width: float | np.ndarray, clearance: float = 0.02) -> np.ndarray:
    """Opening used before closing on an object of `width`: some clearance, capped at the max."""
    return np.minimum(MAX_OPENING, np.asarray(width, dtype=np.float64) + clearance)


def _in_grasp_frames(points: np.ndarray, R: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """(N, M, 3) float32: every point in every grasp frame, with one (N, 3) @ (3, 3M) GEMM."""
    m = len(R)
    P = np.asarray(points, dtype=np.float32)
    Rf = np.asarray(R, dtype=np.float32)
    local = (P @ Rf.transpose(1, 0, 2).reshape(3, 3 * m)).reshape(len(P), m, 3)
    local -= np.einsum("mji,mj->mi", Rf, np.asarray(origin, dtype=np.float32))[None]
    return local


def hand_collides(
    points: np.ndarray,
    R: np.ndarray,
    origin: np.ndarray,
    opening: np.ndarray,
    margin: float = 0.003,
    min_hits: int = 1,
    finger_margin: float | None = None,
) -> np.ndarray:
    """(M,) True where the hand of grasp m (R (M,3,3) columns x,y,z; origin (M,3); opening (M,))
    has any of `points` (N, 3), expressed in the same frame, inside its palm, wrist or fingers.

    One GEMM puts every point in every grasp frame ((N, 3) @ (3, 3M)); the box tests then run on
    (N, M) float32 coordinate planes. `min_hits` > 1 makes the test robust to stray points of a
    noisy depth cloud. `finger_margin` (default `margin`) applies to the fingers alone: negative,
    they may press that far into the points (a loose neighbour they nudge aside).
    """
    local = _in_grasp_frames(points, R, origin)
    x, y, z = np.abs(local[..., 0]), np.abs(local[..., 1]), local[..., 2]
    hit = (z < PALM_BOX[1, 2] + margin) & (z > WRIST_BOX[0, 2] - margin)
    palm = (x < PALM_BOX[1, 0] + margin) & (y < PALM_BOX[1, 1] + margin) & (z > PALM_BOX[0, 2] - margin)
    # the wrist box ends where the palm begins: it is twice as thick as the palm
    wrist = (x < WRIST_BOX[1, 0] + margin) & (y < WRIST_BOX[1, 1] + margin) & (z < WRIST_BOX[1, 2] + margin)
    hit &= palm | wrist
    half = (np.asarray(opening, dtype=np.float32) / 2.0)[None]
    fm = margin if finger_margin is None else finger_margin
    finger = (y < FINGER_HALF_WIDTH + fm) & (z > FINGER_Z[0] - fm) & (z < FINGER_Z[1] + fm)
    finger &= (x > half - fm) & (x < half + FINGER_THICKNESS + fm)
    return (hit | finger).sum(axis=0) >= min_hits


def hand_corners(opening: np.ndarray) -> np.ndarray:
    """(M, 24, 3) corners of the palm and both fingers (grasp frame) for openings (M,).

    Used for the quick 'does the hand go below the table top' test before any IK.
    """
    opening = np.atleast_1d(np.asarray(opening, dtype=np.float64))
    m = len(opening)
    signs = np.array([[sx, sy, sz] for sx in (0, 1) for sy in (0, 1) for sz in (0, 1)], dtype=np.float64)
    palm = PALM_BOX[0] + signs * (PALM_BOX[1] - PALM_BOX[0])  # (8, 3)
    out = np.zeros((m, 24, 3))
    out[:, :8] = palm
    half = opening[:, None] / 2.0
    for k, sign in ((1, 1.0), (2, -1.0)):
        xs = np.where(signs[None, :, 0] > 0, half + FINGER_THICKNESS, half) * sign  # (m, 8)
        ys = np.where(signs[:, 1] > 0, FINGER_HALF_WIDTH, -FINGER_HALF_WIDTH)
        zs = np.where(signs[:, 2] > 0, FINGER_Z[1], FINGER_Z[0])
        out[:, 8 * k : 8 * k + 8, 0] = xs
        out[:, 8 * k : 8 * k + 8, 1] = ys
        out[:, 8 * k : 8 * k + 8, 2] = zs
    return out


def _closing_region(local: np.ndarray, half: np.ndarray) -> np.ndarray:
    """(N, M) True where point n, in grasp m's frame (`local` (N, M, 3)), lies between its open
    fingers (`half` (M,) the half opening) within the pads' width and length."""
    inside = (np.abs(local[..., 0]) < half[None]) & (np.abs(local[..., 1]) < FINGER_HALF_WIDTH)
    return inside & (local[..., 2] > FINGER_Z[0]) & (local[..., 2] < FINGER_Z[1])


def points_between_fingers(points: np.ndarray, R: np.ndarray, origin: np.ndarray, opening: np.ndarray) -> np.ndarray:
    """(M,) how many of `points` (N, 3) lie in the closing region of grasp m: between the open
    fingers, within the pads' width and length. Chunked over grasps so that the (N, M, 3)
    coordinates stay below ~2M points (the planner asks this of thousands of variants)."""
    out = np.zeros(len(R), dtype=np.int64)
    if len(R) == 0 or len(points) == 0:
        return out
    half_all = np.broadcast_to(np.asarray(opening, dtype=np.float32) / 2.0, (len(R),))
    chunk = max(1, 2_000_000 // len(points))
    for s in range(0, len(R), chunk):
        sl = slice(s, s + chunk)
        out[sl] = _closing_region(_in_grasp_frames(points, R[sl], origin[sl]), half_all[sl]).sum(axis=0)
    return out


def pad_contact_cosines(
    points: np.ndarray, normals: np.ndarray, R: np.ndarray, origin: np.ndarray, opening: np.ndarray,
    edge: float = 0.002,
) -> np.ndarray:
    """(M, 2) for grasp m and each finger (+x, -x): the cosine between the outward surface normal
    where the closing pad first meets the object and the direction the pad pushes from.

    Why: an annotation's contacts are where its ray met the surface, on the grasp axis; a pad is
    2 cm wide and 5 cm long, and closes on whatever of the object lies furthest out within its
    footprint. On a duck the pad met the slope of its back first (a normal 57 degrees from the
    closing axis) and the duck squeezed out of the hand (docs/notes/grasping.md). Where the first
    points (within `edge` of the furthest out) lie on an edge, the best-aligned of them counts:
    a pad on a box's top edge rests on its side face. With no point in a pad's footprint
    (closing on air) the cosine is -1. `points` (N, 3) and unit `normals` (N, 3) sample the
    surface in the frame of R (M, 3, 3) and origin (M, 3).
    """
    out = np.full((len(R), 2), -1.0)
    if len(R) == 0 or len(points) == 0:
        return out
    half_all = np.broadcast_to(np.asarray(opening, dtype=np.float32) / 2.0, (len(R),))
    n_all = np.asarray(normals, dtype=np.float32)
    chunk = max(1, 2_000_000 // len(points))
    for s in range(0, len(R), chunk):
        sl = slice(s, s + chunk)
        local = _in_grasp_frames(points, R[sl], origin[sl])
        foot = _closing_region(local, half_all[sl])
        nx = n_all @ np.asarray(R[sl][:, :, 0], dtype=np.float32).T  # (N, m): normals along each closing axis
        for k, sign in enumerate((1.0, -1.0)):
            reach = np.where(foot, sign * local[..., 0], -np.inf)  # how far out towards this pad
            first = reach >= reach.max(axis=0, keepdims=True) - edge
            best = np.where(first & foot, sign * nx, -np.inf).max(axis=0)
            out[sl, k] = np.where(np.isfinite(best), best, -1.0)
    return out
