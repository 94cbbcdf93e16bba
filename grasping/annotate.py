"""Automatic antipodal grasp annotation for any mesh (a scan included), plus manual overrides.

Why antipodal sampling: a parallel-jaw grasp holds when the two contact normals lie inside the
friction cones around the closing axis; sampling a surface point, casting a ray through the
object inside the first contact's cone and testing the exit normal finds such pairs directly,
without an object-specific model. Every step is batched over all samples (Open3D ray casting,
numpy box tests of the hand against the object's surface points).

Pipeline: sample surface points -> ray into the object within the friction cone -> keep pairs
whose exit normal is inside the opposite cone and whose width fits the Panda -> several approach
directions about each grasp axis and two contact depths -> drop candidates whose hand boxes
(grasping.hand) contain object points -> quality (antipodal alignment, distance of the grasp axis
from the centre of mass, contact depth) -> the best `max_grasps`.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from app.core.errors import AppError
from app.core.types import Grasp
from grasping import hand


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def _perpendicular(a: np.ndarray) -> np.ndarray:
    """(N, 3) unit vectors perpendicular to unit vectors a (N, 3)."""
    ref = np.where(np.abs(a[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    return _unit(np.cross(a, ref))


def _cast(mesh: trimesh.Trimesh, origins: np.ndarray, dirs: np.ndarray):
    """First hits of rays: (t (N,), triangle normal (N, 3)); t = inf where nothing is hit."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.asarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)),
    )
    rays = np.concatenate([origins, dirs], axis=1).astype(np.float32)
    ans = scene.cast_rays(o3d.core.Tensor(rays))
    t = ans["t_hit"].numpy().astype(np.float64)
    prim = ans["primitive_ids"].numpy().astype(np.int64)
    ok = np.isfinite(t)
    normals = np.zeros((len(t), 3))
    normals[ok] = mesh.face_normals[prim[ok]]
    return t, normals


def _prepare(mesh) -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        if isinstance(mesh, trimesh.Scene):
            mesh = mesh.to_geometry() if hasattr(mesh, "to_geometry") else mesh.dump(concatenate=True)
        else:
            raise AppError(f"grasp annotation needs a triangle mesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0 or mesh.area <= 0:
        raise AppError("the mesh has no triangles; cannot annotate grasps (check the mesh file)")
    mesh = trimesh.Trimesh(vertices=np.asarray(mesh.vertices), faces=np.asarray(mesh.faces), process=True)
    if mesh.is_watertight and mesh.volume < 0:  # inside-out: outward normals are what we test
        mesh.invert()
    return mesh


def _diverse_order(quality: np.ndarray, axis: np.ndarray, centre: np.ndarray, cell: float = 0.015,
                   axis_cell: float = 0.35) -> np.ndarray:
    """Indices in round-robin order over cells of (grasp centre, closing axis): the best grasp of
    every cell first, then every cell's second best, and so on, each round by quality.

    Why: quality alone puts nearly all of a cap on one closing direction (a duck: 275 of 300
    across its 5.8 cm thickness). Lying on its side that direction is vertical and no grasp is
    left that a top-down hand can take; a cluttered scene needs the other parts (head, tail) too.
    """
    a = np.where(axis[:, 2:3] < 0, -axis, axis)  # the axis has no sign
    keys = np.concatenate([np.floor(centre / cell), np.floor(a / axis_cell)], axis=1).astype(np.int64)
    _, group = np.unique(keys, axis=0, return_inverse=True)
    group = group.ravel()
    by_group = np.lexsort((-quality, group))
    g_sorted = group[by_group]
    first = np.r_[0, np.flatnonzero(np.diff(g_sorted)) + 1]
    rank = np.empty(len(quality), dtype=np.int64)
    rank[by_group] = np.arange(len(quality)) - np.repeat(first, np.diff(np.r_[first, len(quality)]))
    return np.lexsort((-quality, rank))


def annotate_grasps(
    mesh: trimesh.Trimesh,
    seed: int = 0,
    n_samples: int = 3000,
    n_rotations: int = 12,
    depths: tuple[float, ...] = (0.0,),
    friction: float = 0.5,
    max_width: float = hand.MAX_OPENING - 0.002,
    max_grasps: int = 300,
    n_collision_points: int = 1500,
    max_candidates: int = 6000,
    manual: str | Path | None = None,
    manual_mode: str = "add",
    finger_margin: float = 0.001,
) -> list[Grasp]:
    """Antipodal grasps of `mesh` (object frame, metres), best first.

    `friction` is the Coulomb coefficient that sets the friction cone (half-angle atan(mu));
    rays are cast inside half that cone so both contacts keep a margin. `manual` is a grasps JSON
    (grasping.io format) whose grasps are added (`manual_mode='add'`) or replace the automatic
    ones (`'override'`). The hand's boxes keep 3 mm from the object's surface, the open fingers
    `finger_margin`: an object nearly as wide as the opening (a duck's 78 mm body in the
    Panda's 80 mm) is grasped across it, as it holds in the simulator, instead of only by its
    narrower, less central parts (`max_width` leaves the same margin); the planner checks the
    fingers against the object at its pose again. Raises AppError when the mesh is unusable;
    returns [] when no grasp fits (callers report that as "no feasible grasp").
    """
    if manual_mode not in ("add", "override"):
        raise AppError(f"manual_mode must be 'add' or 'override', got {manual_mode!r}")
    manual_grasps = []
    if manual is not None:
        from grasping.io import load_grasps

        manual_grasps = load_grasps(manual)
        if manual_mode == "override":
            return sorted(manual_grasps, key=lambda g: -g.quality)

    mesh = _prepare(mesh)
    rng = np.random.default_rng(seed)
    cos_cone = np.cos(np.arctan(friction))

    # 1. surface samples and rays into the object, inside half the friction cone
    p, face = trimesh.sample.sample_surface(mesh, n_samples, seed=int(rng.integers(2**31)))
    n_p = mesh.face_normals[face]
    half = np.arctan(friction) / 2.0
    u = _perpendicular(n_p)
    v = np.cross(n_p, u)
    phi = rng.uniform(0, 2 * np.pi, len(p))
    tilt = np.tan(half) * np.sqrt(rng.uniform(0, 1, len(p)))
    d = _unit(-n_p + tilt[:, None] * (np.cos(phi)[:, None] * u + np.sin(phi)[:, None] * v))
    eps = 1e-4
    t, n_q = _cast(mesh, p + eps * d, d)
    width = t + eps
    ok = np.isfinite(t) & (width <= max_width) & (width > 1e-3)
    cos_p = -np.einsum("ij,ij->i", n_p, d)
    cos_q = np.einsum("ij,ij->i", n_q, d)
    ok &= (cos_p > cos_cone) & (cos_q > cos_cone)
    if not ok.any():
        return manual_grasps
    p, d, width = p[ok], d[ok], width[ok]
    cos_p, cos_q = cos_p[ok], cos_q[ok]
    centre = p + d * width[:, None] / 2.0

    # quality terms of the contact pair
    antipodal = np.clip((np.minimum(cos_p, cos_q) - cos_cone) / (1.0 - cos_cone), 0.0, 1.0)
    com = mesh.center_mass if mesh.is_watertight else mesh.centroid
    rel = com - centre
    axis_dist = np.linalg.norm(rel - np.einsum("ij,ij->i", rel, d)[:, None] * d, axis=1)
    scale = max(float(np.linalg.norm(mesh.extents)) / 2.0, 1e-3)
    centred = np.clip(1.0 - axis_dist / scale, 0.0, 1.0)

    # 2. approach directions about each axis, and contact depths
    n_pairs = len(p)
    per_pair = n_rotations * len(depths)
    if n_pairs * per_pair > max_candidates:
        keep = rng.choice(n_pairs, max_candidates // per_pair, replace=False)
        p, d, width, centre, antipodal, centred = (a[keep] for a in (p, d, width, centre, antipodal, centred))
        n_pairs = len(p)
    b0 = _perpendicular(d)
    c0 = np.cross(d, b0)
    ang = (np.arange(n_rotations) + rng.uniform()) * (2 * np.pi / n_rotations)
    z = np.cos(ang)[None, :, None] * b0[:, None] + np.sin(ang)[None, :, None] * c0[:, None]  # (P, K, 3)
    x = np.broadcast_to(d[:, None], z.shape)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)  # (P, K, 3, 3) columns x, y, z
    depth_arr = np.asarray(depths, dtype=np.float64)
    R = np.broadcast_to(R[:, :, None], (n_pairs, n_rotations, len(depths), 3, 3)).reshape(-1, 3, 3)
    zz = np.broadcast_to(z[:, :, None], (n_pairs, n_rotations, len(depths), 3)).reshape(-1, 3)
    dd = np.broadcast_to(depth_arr[None, None, :], (n_pairs, n_rotations, len(depths))).reshape(-1)
    pair = np.repeat(np.arange(n_pairs), per_pair)
    origin = centre[pair] + zz * dd[:, None]  # the contacts sit `depth` behind the origin
    w = width[pair]

    # 3. collision of the hand boxes with the object's surface points
    pts, _ = trimesh.sample.sample_surface_even(mesh, n_collision_points, seed=int(rng.integers(2**31)))
    pts = np.concatenate(
        [pts, mesh.vertices[rng.choice(len(mesh.vertices), min(len(mesh.vertices), 300), replace=False)]]
    )
    opening = hand.opening_for(w)
    free = np.zeros(len(R), dtype=bool)
    chunk = max(1, 3_000_000 // max(len(pts), 1))
    for s in range(0, len(R), chunk):  # chunks over candidates keep memory flat
        sl = slice(s, s + chunk)
        free[sl] = ~hand.hand_collides(pts, R[sl], origin[sl], opening[sl], finger_margin=finger_margin)
    if not free.any():
        return manual_grasps

    # 4. quality and ranking
    depth_bonus = dd / max(float(depth_arr.max()), 1e-9) if depth_arr.max() > 0 else np.zeros_like(dd)
    quality = 0.5 * antipodal[pair] + 0.4 * centred[pair] + 0.1 * depth_bonus
    idx = np.flatnonzero(free)
    idx = idx[_diverse_order(quality[idx], R[idx, :, 0], origin[idx])][:max_grasps]
    idx = idx[np.argsort(-quality[idx], kind="stable")]
    T = np.zeros((len(idx), 4, 4))
    T[:, :3, :3] = R[idx]
    T[:, :3, 3] = origin[idx]
    T[:, 3, 3] = 1.0
    grasps = [
        Grasp(T_obj_grasp=T[i], width=float(w[j]), quality=float(np.clip(quality[j], 0, 1))) for i, j in enumerate(idx)
    ]
    if manual_grasps:
        grasps = sorted(manual_grasps + grasps, key=lambda g: -g.quality)
    return grasps


def grasps_to_arrays(grasps: list[Grasp]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G, 4, 4) poses, (G,) widths, (G,) qualities: the batched form the planner works on."""
    if not grasps:
        return np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0)
    return (
        np.stack([g.T_obj_grasp for g in grasps]),
        np.array([g.width for g in grasps], dtype=np.float64),
        np.array([g.quality for g in grasps], dtype=np.float64),
    )
