"""SIFT single-match pose hypotheses for textured objects (method.md, "A pose from one SIFT match").

Registration renders the textured model from `n_views` directions on a sphere (Open3D ray casting
+ texture lookup, `app.geometry.raycast.TexturedRenderer`), runs `cv2.SIFT` and keeps, per
keypoint, its descriptor, 3D point, outward normal and the 3D direction of its orientation in the
tangent plane (all in the object frame). At estimation the same is done on the observation with
points and camera-facing normals from the depth image; each ratio-test match gives one pose by
aligning the bases B = [n, t, n x t]: R = B_o B_m^T, t = p_o - R p_m.

Why the ratio test is "3D-aware": the model holds the same surface patch seen from several views,
so the two nearest descriptors are often the same physical point; the second neighbour used for
the ratio is the first whose 3D point lies farther than `distinct_dist` x diameter from the best.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_bytes
from app.core.types import SOURCE_SIFT, ObjectModel, PoseHypotheses, RGBDFrame
from app.geometry.depth import backproject_pixels
from app.geometry.raycast import TexturedRenderer
from app.geometry.scene import Scene
from app.geometry.sphere import fibonacci_sphere
from app.geometry.transforms import invert_T, look_at

FORMAT_VERSION = 1


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def keypoint_angle_direction(angle_deg: np.ndarray) -> np.ndarray:
    """OpenCV keypoint angle -> (N, 2) image direction (du, dv).

    Checked on a rotated image: `(cos a, sin a)` in pixel coordinates (v down) turns with the
    image, the mirrored choice does not.
    """
    a = np.deg2rad(np.asarray(angle_deg, dtype=np.float64))
    return np.stack([np.cos(a), np.sin(a)], axis=1)


def lift_tangents(
    uv: np.ndarray, direction: np.ndarray, points: np.ndarray, normals: np.ndarray, K: np.ndarray
) -> np.ndarray:
    """3D unit orientation directions in the tangent planes at `points`.

    SIFT's orientation is the dominant *gradient* direction, a covector: under the projection's
    Jacobian J (2x3 at the point) it pulls back as J^T g, not as a pushed-forward tangent vector.
    Lifting it as a tangent vector gave 10-25 deg errors on slanted faces; the pull-back gives
    a few degrees (docs/notes/hypotheses.md). uv (N, 2), direction (N, 2), points/normals (N, 3)
    camera frame; the result is orthogonal to the normal.
    """
    del uv  # the Jacobian depends on the 3D point only
    X, Y, Z = points[:, 0], points[:, 1], np.maximum(points[:, 2], 1e-9)
    fx, fy = K[0, 0], K[1, 1]
    g0, g1 = direction[:, 0], direction[:, 1]
    # J^T g with J = [[fx/Z, 0, -fx X/Z^2], [0, fy/Z, -fy Y/Z^2]]
    t = np.stack([fx / Z * g0, fy / Z * g1, -(fx * X * g0 + fy * Y * g1) / Z**2], axis=1)
    t -= np.einsum("ij,ij->i", t, normals)[:, None] * normals
    return _unit(t)


def bases(normals: np.ndarray, tangents: np.ndarray) -> np.ndarray:
    """(N, 3, 3) orthonormal bases with columns [n, t, n x t] (t re-orthogonalised against n)."""
    n = _unit(normals)
    t = _unit(tangents - np.einsum("ij,ij->i", tangents, n)[:, None] * n)
    return np.stack([n, t, np.cross(n, t)], axis=2)


def poses_from_matches(p_m, n_m, t_m, p_o, n_o, t_o) -> np.ndarray:
    """One pose per match: R = B_o B_m^T, t = p_o - R p_m. Returns (N, 4, 4) T_cam_obj."""
    Bm = bases(np.asarray(n_m, np.float64), np.asarray(t_m, np.float64))
    Bo = bases(np.asarray(n_o, np.float64), np.asarray(t_o, np.float64))
    R = np.einsum("nij,nkj->nik", Bo, Bm)
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = np.asarray(p_o, np.float64) - np.einsum("nij,nj->ni", R, np.asarray(p_m, np.float64))
    T[:, 3, 3] = 1.0
    return T


@dataclass
class SiftModel:
    """SIFT features of rendered views of one object (saved as `sift.npz`)."""

    descriptors: np.ndarray
    """(K, 128) uint8 (OpenCV's SIFT values are integers in 0..255)."""
    points: np.ndarray
    """(K, 3) float32 object frame."""
    normals: np.ndarray
    """(K, 3) float32 outward unit normals."""
    tangents: np.ndarray
    """(K, 3) float32 unit orientation directions in the tangent plane."""
    view: np.ndarray
    """(K,) int16 index of the rendered view."""
    diameter: float
    n_views: int
    note: str = ""
    """Why the model is empty (untextured mesh), or empty string."""
    build_s: float = 0.0

    def __len__(self) -> int:
        return int(len(self.descriptors))

    @classmethod
    def empty(cls, diameter: float, note: str) -> "SiftModel":
        z3 = np.zeros((0, 3), np.float32)
        return cls(np.zeros((0, 128), np.uint8), z3, z3, z3, np.zeros(0, np.int16), float(diameter), 0, note)

    def save(self, path: Path) -> None:
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            version=FORMAT_VERSION,
            descriptors=self.descriptors,
            points=self.points,
            normals=self.normals,
            tangents=self.tangents,
            view=self.view,
            params=np.array([self.diameter, self.n_views, self.build_s]),
            note=np.array(self.note),
        )
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> "SiftModel":
        path = Path(path)
        if not path.is_file():
            raise AppError(f"SIFT model {path} not found; register the object again (python -m app register)")
        try:
            z = np.load(path)
            if int(z["version"]) != FORMAT_VERSION:
                raise AppError(f"{path} has SIFT format {int(z['version'])}, expected {FORMAT_VERSION}; re-register")
            p = z["params"]
            return cls(
                z["descriptors"],
                z["points"],
                z["normals"],
                z["tangents"],
                z["view"],
                float(p[0]),
                int(p[1]),
                str(z["note"]),
                float(p[2]),
            )
        except (KeyError, ValueError, OSError) as e:
            raise AppError(f"{path} is not a valid SIFT model ({e}); re-register the object") from None


def local_plane_normals(depth: np.ndarray, K: np.ndarray, ui: np.ndarray, vi: np.ndarray, half: int = 5) -> np.ndarray:
    """Camera-facing normals by a plane fit to the (2 half + 1)^2 depth window of each pixel.

    Why not the per-pixel normal image: its 2-pixel central differences turn 1 mm of depth noise
    into tens of degrees at 0.6 m, and a single-match pose inherits the normal error directly.
    Pixels of the window more than 3 % of the depth away from the centre (other surfaces) are
    left out. Returns (N, 3), zeros where fewer than 6 window pixels remain. Vectorised over
    keypoints with a batched 3x3 eigen-decomposition.
    """
    H, W = depth.shape
    off = np.arange(-half, half + 1)
    du, dv = np.meshgrid(off, off)
    uu = np.clip(ui[:, None] + du.ravel()[None], 0, W - 1)
    vv = np.clip(vi[:, None] + dv.ravel()[None], 0, H - 1)
    z = depth[vv, uu].astype(np.float64)
    zc = depth[vi, ui].astype(np.float64)[:, None]
    w = ((z > 0) & (np.abs(z - zc) < 0.03 * zc)).astype(np.float64)
    P = backproject_pixels(uu, vv, z, K)
    cnt = w.sum(1)
    mu = (P * w[..., None]).sum(1) / np.maximum(cnt, 1)[:, None]
    D = (P - mu[:, None]) * np.sqrt(w)[..., None]
    C = np.einsum("nki,nkj->nij", D, D)
    _, vecs = np.linalg.eigh(C)
    n = vecs[:, :, 0]
    n *= -np.sign(np.einsum("ij,ij->i", n, mu) + 1e-12)[:, None]  # face the camera
    n[cnt < 6] = 0.0
    return n


def _sift(n_features: int = 0):
    import cv2

    return cv2.SIFT_create(nfeatures=n_features)


def _keypoints_3d(gray, mask, depth, normal_img, K, sift, min_cos: float):
    """SIFT on `gray` inside `mask`; keypoints with valid depth and a non-grazing normal.

    Returns (descriptors (k,128) float32, points (k,3), normals (k,3), tangents (k,3)) camera frame.
    """
    kps, desc = sift.detectAndCompute(gray, mask.astype(np.uint8) * 255)
    if desc is None or len(kps) == 0:
        z = np.zeros((0, 3))
        return np.zeros((0, 128), np.float32), z, z, z
    uv = np.array([k.pt for k in kps], dtype=np.float64)
    ang = np.array([k.angle for k in kps], dtype=np.float64)
    H, W = depth.shape
    ui = np.clip(np.rint(uv[:, 0]).astype(int), 0, W - 1)
    vi = np.clip(np.rint(uv[:, 1]).astype(int), 0, H - 1)
    z = depth[vi, ui].astype(np.float64)
    n = normal_img[vi, ui].astype(np.float64) if normal_img is not None else local_plane_normals(depth, K, ui, vi)
    p = backproject_pixels(uv[:, 0], uv[:, 1], z, K)
    ray = _unit(p)
    ok = (z > 0) & (np.abs(n).sum(1) > 0)
    ok &= -np.einsum("ij,ij->i", ray, n) >= min_cos
    if not ok.any():
        z0 = np.zeros((0, 3))
        return np.zeros((0, 128), np.float32), z0, z0, z0
    t = lift_tangents(uv[ok], keypoint_angle_direction(ang[ok]), p[ok], n[ok], K)
    return desc[ok], p[ok], n[ok], t


def build_sift_model(
    mesh,
    model: ObjectModel,
    n_views: int = 60,
    seed: int = 0,
    image_size: int = 400,
    object_px: float = 220.0,
    max_per_view: int = 400,
    min_cos: float = 0.3,
) -> SiftModel:
    """SIFT features of `n_views` renders of the textured `mesh` (object frame, metres).

    Views look at the object's centre from a Fibonacci sphere of directions (deterministic; the
    seed rotates the sphere), at a distance where the diameter spans `object_px` pixels, close
    to how a household object appears at 0.5-1 m in a 640x480 image. An untextured mesh gives an
    empty model with a note instead of an error.
    """
    import cv2

    t0 = time.perf_counter()
    renderer = TexturedRenderer(mesh)
    if not renderer.has_color or not model.has_color:
        return SiftModel.empty(model.diameter, "the mesh has no texture or vertex colours: no SIFT features")
    f = image_size * 1.1
    K = np.array([[f, 0, (image_size - 1) / 2], [0, f, (image_size - 1) / 2], [0, 0, 1.0]])
    dist = f * model.diameter / object_px
    center = 0.5 * (mesh.bounds[0] + mesh.bounds[1])
    rng = np.random.default_rng(seed)
    from scipy.spatial.transform import Rotation

    dirs = fibonacci_sphere(n_views) @ Rotation.random(random_state=rng).as_matrix().T
    sift = _sift(max_per_view)
    out = {k: [] for k in ("d", "p", "n", "t", "v")}
    kernel = np.ones((5, 5), np.uint8)
    for i, d in enumerate(dirs):  # one render per view (a handful of views, not per point)
        up = (0.0, 0.0, 1.0) if abs(d[2]) < 0.95 else (0.0, 1.0, 0.0)
        T_obj_cam = look_at(center + dist * d, center, up=up)
        T_cam_obj = invert_T(T_obj_cam)
        rgb, depth, normals, _ = renderer.render(K, image_size, image_size, T_cam_obj)
        mask = cv2.erode((depth > 0).astype(np.uint8), kernel) > 0
        gray = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        desc, p, n, t = _keypoints_3d(gray, mask, depth, normals, K, sift, min_cos)
        if len(desc) == 0:
            continue
        R, tr = T_obj_cam[:3, :3], T_obj_cam[:3, 3]
        out["d"].append(np.clip(np.rint(desc), 0, 255).astype(np.uint8))
        out["p"].append((p @ R.T + tr).astype(np.float32))
        out["n"].append((n @ R.T).astype(np.float32))
        out["t"].append((t @ R.T).astype(np.float32))
        out["v"].append(np.full(len(desc), i, np.int16))
    if not out["d"]:
        return SiftModel.empty(model.diameter, "no SIFT keypoints on the rendered views (texture too plain)")
    return SiftModel(
        np.concatenate(out["d"]),
        np.concatenate(out["p"]),
        np.concatenate(out["n"]),
        np.concatenate(out["t"]),
        np.concatenate(out["v"]),
        float(model.diameter),
        int(n_views),
        "",
        time.perf_counter() - t0,
    )


def frame_keypoints(frame: RGBDFrame | Scene, max_keypoints: int = 3000, min_cos: float = 0.2):
    """(descriptors, points, normals, tangents) of the frame's SIFT keypoints with depth, found
    once per scene: they do not depend on the object."""
    import cv2

    scene = Scene.of(frame)

    def build():
        gray = cv2.cvtColor(scene.rgb, cv2.COLOR_RGB2GRAY)
        return _keypoints_3d(gray, scene.depth > 0, scene.depth, None, scene.K, _sift(max_keypoints), min_cos)

    return scene.memo(("sift_keypoints", max_keypoints, min_cos), build)


def sift_hypotheses(
    frame: RGBDFrame,
    sift: SiftModel,
    max_hypotheses: int = 1000,
    seed: int = 0,
    ratio: float = 0.8,
    knn: int = 6,
    distinct_dist: float = 0.05,
    min_cos: float = 0.2,
    max_keypoints: int = 3000,
    profile: dict | None = None,
) -> PoseHypotheses:
    """Up to `max_hypotheses` poses from single SIFT matches, scored by match quality (1 - ratio).

    When more matches pass the ratio test than `max_hypotheses`, they are drawn without
    replacement with probability proportional to quality (seeded). Normals come from a local
    plane fit around each keypoint (`local_plane_normals`), not from the scene's normal image:
    the plane fit is steadier under depth noise (docs/notes/hypotheses.md).
    """
    import cv2

    prof = profile if profile is not None else {}
    t0 = time.perf_counter()
    frame.check_depth()
    if len(sift) == 0:
        prof["note"] = sift.note or "empty SIFT model"
        return PoseHypotheses.empty()
    t1 = time.perf_counter()
    desc, p_o, n_o, t_o = frame_keypoints(frame, max_keypoints, min_cos)
    t2 = time.perf_counter()
    prof.update(normals_s=t1 - t0, detect_s=t2 - t1, n_keypoints=len(desc))
    if len(desc) == 0:
        return PoseHypotheses.empty()
    k = int(min(knn, len(sift)))
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    matches = matcher.knnMatch(desc.astype(np.float32), sift.descriptors.astype(np.float32), k=k)
    idx = np.full((len(desc), k), -1, np.int64)
    dist = np.full((len(desc), k), np.inf)
    for i, ms in enumerate(matches):  # unpack OpenCV's DMatch lists (no vector form exists)
        idx[i, : len(ms)] = [m.trainIdx for m in ms]
        dist[i, : len(ms)] = [m.distance for m in ms]
    t3 = time.perf_counter()
    best = idx[:, 0]
    far = (
        np.linalg.norm(sift.points[np.maximum(idx, 0)] - sift.points[best][:, None], axis=2)
        > distinct_dist * sift.diameter
    )
    far[:, 0] = False
    far &= idx >= 0
    has = far.any(1)
    second = np.where(has, dist[np.arange(len(desc)), np.argmax(far, axis=1)], dist[:, -1])
    r = dist[:, 0] / np.maximum(second, 1e-9)
    keep = np.nonzero((r < ratio) & (best >= 0))[0]
    prof.update(match_s=t3 - t2, n_matches=len(keep))
    if len(keep) == 0:
        prof["total_s"] = time.perf_counter() - t0
        return PoseHypotheses.empty()
    quality = 1.0 - r[keep]
    if len(keep) > max_hypotheses:
        pr = quality / quality.sum()
        pick = np.random.default_rng(seed).choice(len(keep), max_hypotheses, replace=False, p=pr)
        keep, quality = keep[pick], quality[pick]
    order = np.argsort(-quality, kind="stable")
    keep, quality = keep[order], quality[order]
    m = best[keep]
    T = poses_from_matches(sift.points[m], sift.normals[m], sift.tangents[m], p_o[keep], n_o[keep], t_o[keep])
    prof["total_s"] = time.perf_counter() - t0
    return PoseHypotheses(T, quality.astype(np.float64), np.full(len(T), SOURCE_SIFT, dtype=np.int8))
