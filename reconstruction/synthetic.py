"""Synthetic scans by Open3D ray casting: a coloured mesh standing on a printed board.

Used by the tests (fast, no PyBullet) and for the measurements in docs/notes/reconstruction.md
until/besides the simulator's `synth --preset scan`. The world frame is the board-up frame
(`board.T_up_board`): origin at the board centre, z up; the object stands at the origin.

Sensor model (seeded): colour is albedo x (0.8 + 0.2 |cos|) headlight shading, 2x2 supersampled
(area filter, like a real lens/sensor), plus Gaussian noise (sigma 2 grey levels). Depth is the
ray-cast z-depth plus axial Gaussian noise sigma(z) = 1.2 mm + 1.9 mm * (z - 0.4 m)^2 (Nguyen et
al. 2012, Kinect-like), dropped where the surface is seen at a grazing angle (cos < 0.15) and at
0.5 % random pixels, quantised to 0.1 mm (BOP depth_scale 0.1).

Output: one BOP scene folder (rgb/, depth/, scene_camera.json with cam_R_w2c/cam_t_w2c,
scene_gt.json with obj_id 1) + board.json + gt/{mesh.ply, board_pose.json (T_world_board)}.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.geometry.board import BoardSpec, T_up_board, board_image, board_size_m
from app.geometry.transforms import look_at


def orbit_poses(n: int, distance=(0.45, 0.65), elevation_deg=(35.0, 70.0), target_z: float = 0.05,
                seed: int = 0) -> np.ndarray:
    """(n, 4, 4) T_world_cam on a jittered spiral around the origin (two turns, rising)."""
    rng = np.random.default_rng(seed)
    k = np.arange(n)
    az = 4 * np.pi * k / max(n, 1) + rng.uniform(-0.1, 0.1, n)
    el = np.deg2rad(np.interp(k, [0, max(n - 1, 1)], elevation_deg) + rng.uniform(-3, 3, n))
    r = rng.uniform(*distance, n)
    eyes = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], 1)
    targets = np.stack([rng.normal(0, 0.01, n), rng.normal(0, 0.01, n), np.full(n, target_z)], 1)
    return np.stack([look_at(e, t) for e, t in zip(eyes, targets, strict=False)])


def procedural_object(kind: str, seed: int = 0):
    """A coloured trimesh in the object frame (bottom centre at the origin, z up, metres).

    kinds: 'box' (12 x 8 x 16 cm, painted stripes), 'can' (7 cm x 12 cm cylinder, checker),
    'bottle' (a revolved profile, 9 x 20 cm, colour bands), 'overhang' (a 10 x 6 x 3 cm
    arm on a 4 x 6 x 7 cm column: the arm's underside faces the board, which no camera of an upright
    scan sees). Vertex colours carry the pattern.
    """
    import trimesh

    rng = np.random.default_rng(seed)
    if kind == "box":
        m = trimesh.creation.box(extents=(0.12, 0.08, 0.16))
        m.apply_translation((0, 0, 0.08))
        m = m.subdivide_to_size(0.004)
    elif kind == "can":
        m = trimesh.creation.cylinder(radius=0.035, height=0.12, sections=96)
        m.apply_translation((0, 0, 0.06))
        m = m.subdivide_to_size(0.004)
    elif kind == "bottle":
        z = np.linspace(0.0, 0.2, 60)
        r = 0.045 - 0.02 * np.clip((z - 0.13) / 0.05, 0, 1) ** 2
        r[z > 0.18] = 0.016
        profile = np.concatenate([[[0, 0]], np.stack([r, z], 1), [[0, 0.2]]])
        m = trimesh.creation.revolve(profile, sections=96)
        m = m.subdivide_to_size(0.004)
    elif kind == "overhang":
        from shapely.geometry import Polygon

        # Profile in (x, z), extruded along y: a column (x -4.5..-1 cm) under an arm (z 7..10 cm)
        # of another thickness (else the block is symmetric about its diagonal), the outer walls
        # leaning, so that the sides both passes see fix the height too (no sliding along planes).
        profile = Polygon([(-0.045, 0), (-0.01, 0), (-0.01, 0.07), (0.05, 0.07), (0.04, 0.10), (-0.055, 0.10)])
        m = trimesh.creation.extrude_polygon(profile, 0.06)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        m.apply_translation((0, 0.03, 0))
        m = m.subdivide_to_size(0.004)
    else:
        raise ValueError(f"unknown procedural object {kind!r}")
    v = m.vertices
    base = rng.uniform(40, 215, (3, 3))
    ang = np.arctan2(v[:, 1], v[:, 0])
    if kind in ("box", "overhang"):
        band = (np.floor(v[:, 2] / 0.02).astype(int) + np.floor((v[:, 0] + v[:, 1]) / 0.03).astype(int)) % 3
    elif kind == "can":
        band = (np.floor(v[:, 2] / 0.015).astype(int) + np.floor(ang / (np.pi / 8)).astype(int)) % 2
    else:
        band = np.floor(v[:, 2] / 0.025).astype(int) % 3
    colours = base[band]
    m.visual = trimesh.visual.ColorVisuals(m, vertex_colors=np.concatenate(
        [colours, np.full((len(v), 1), 255)], 1).astype(np.uint8))
    return m


def standing(mesh):
    """Copy of a mesh translated so it stands on z = 0, centred in x/y (its scan frame kept)."""
    m = mesh.copy()
    lo, hi = m.bounds
    m.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    return m


def surface_colours(mesh, tri_ids: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """(N, 3) float RGB 0-255 of surface points given triangle ids and (N, 3) barycentrics.

    Handles trimesh TextureVisuals (uv + image, nearest texel) and ColorVisuals (vertex colours).
    """
    faces = mesh.faces[tri_ids]
    vis = mesh.visual
    if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None:
        uv = np.einsum("nk,nkj->nj", bary, vis.uv[faces])
        mat = vis.material
        img = getattr(mat, "image", None) or getattr(mat, "baseColorTexture", None)
        if img is not None:
            tex = np.asarray(img.convert("RGB"), np.float64)
            h, w = tex.shape[:2]
            col = np.clip(((uv[:, 0] % 1.0) * w).astype(int), 0, w - 1)
            row = np.clip(((1.0 - uv[:, 1] % 1.0) * h).astype(int), 0, h - 1)
            return tex[row, col]
    vc = np.asarray(mesh.visual.vertex_colors, np.float64)[:, :3]
    return np.einsum("nk,nkj->nj", bary, vc[faces])


@dataclass(frozen=True)
class ScanCamera:
    width: int = 640
    height: int = 480
    fov_y_deg: float = 50.0

    @property
    def K(self) -> np.ndarray:
        f = 0.5 * self.height / np.tan(np.deg2rad(self.fov_y_deg) / 2)
        return np.array([[f, 0, (self.width - 1) / 2], [0, f, (self.height - 1) / 2], [0, 0, 1.0]])


class ScanRenderer:
    """Ray-casts RGB-D frames of `mesh` (object frame = world) on the board (z = 0)."""

    def __init__(self, mesh, spec: BoardSpec, camera: ScanCamera = ScanCamera(), px_per_metre=4000.0,
                 table_grey: float = 110.0, margin_m: float = 0.02, supersample: int = 2):
        import open3d as o3d

        self.mesh, self.spec, self.camera = mesh, spec, camera
        self.ppm = px_per_metre
        self.tex = board_image(spec, px_per_metre).astype(np.float32)
        self.T_board_up = np.linalg.inv(T_up_board(spec))
        self.w, self.h = board_size_m(spec)
        self.margin, self.table_grey, self.ss = margin_m, table_grey, int(supersample)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.obj_id = self.scene.add_triangles(np.asarray(mesh.vertices, np.float32),
                                               np.asarray(mesh.faces, np.uint32))
        s = 2.0  # the table: a big plane at z = 0 (the board is painted on it)
        self.scene.add_triangles(np.array([[-s, -s, 0], [s, -s, 0], [s, s, 0], [-s, s, 0]], np.float32),
                                 np.array([[0, 1, 2], [0, 2, 3]], np.uint32))

    def _cast(self, T_world_cam: np.ndarray, K: np.ndarray, width: int, height: int):
        import open3d as o3d

        # Open3D casts pixel u along (u + 0.5 - cx) / fx; OpenCV's along (u - cx) / fx.
        K = np.array(K, np.float64)
        K[0, 2] += 0.5
        K[1, 2] += 0.5
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(
            K, np.linalg.inv(T_world_cam), width, height)
        ans = self.scene.cast_rays(rays, nthreads=1)
        r = rays.numpy().reshape(-1, 6)
        t = ans["t_hit"].numpy().reshape(-1)
        return r, t, ans["geometry_ids"].numpy().reshape(-1), ans["primitive_ids"].numpy().reshape(-1), \
            ans["primitive_uvs"].numpy().reshape(-1, 2), ans["primitive_normals"].numpy().reshape(-1, 3)

    def _colour(self, r, t, gid, pid, puv, nrm) -> np.ndarray:
        hit = np.isfinite(t)
        pts = r[:, :3] + r[:, 3:] * np.where(hit, t, 0)[:, None]
        col = np.full((len(t), 3), 60.0)
        obj = hit & (gid == self.obj_id)
        if obj.any():
            b = np.stack([1 - puv[obj].sum(1), puv[obj, 0], puv[obj, 1]], 1)
            col[obj] = surface_colours(self.mesh, pid[obj], b)
        tab = hit & (gid != self.obj_id)
        if tab.any():
            pb = pts[tab] @ self.T_board_up[:3, :3].T + self.T_board_up[:3, 3]
            u, v = pb[:, 0] * self.ppm - 0.5, pb[:, 1] * self.ppm - 0.5
            H, W = self.tex.shape
            inside = (u >= 0) & (v >= 0) & (u <= W - 1) & (v <= H - 1)
            c = np.where(
                (pb[:, 0] > -self.margin) & (pb[:, 0] < self.w + self.margin)
                & (pb[:, 1] > -self.margin) & (pb[:, 1] < self.h + self.margin), 250.0, self.table_grey)
            u0 = np.clip(np.floor(u).astype(int), 0, W - 2)
            v0 = np.clip(np.floor(v).astype(int), 0, H - 2)
            fu, fv = np.clip(u - u0, 0, 1), np.clip(v - v0, 0, 1)
            bil = (self.tex[v0, u0] * (1 - fu) * (1 - fv) + self.tex[v0, u0 + 1] * fu * (1 - fv)
                   + self.tex[v0 + 1, u0] * (1 - fu) * fv + self.tex[v0 + 1, u0 + 1] * fu * fv)
            c = np.where(inside, bil * (250.0 / 255.0), c)
            col[tab] = c[:, None]
        cos = np.abs(np.sum(nrm * r[:, 3:], 1)) / np.maximum(np.linalg.norm(r[:, 3:], axis=1), 1e-12)
        return col * np.where(hit, 0.8 + 0.2 * cos, 1.0)[:, None]

    def render(self, T_world_cam: np.ndarray, rng: np.random.Generator, noise: bool = True):
        """(rgb uint8 HxWx3, depth float32 metres HxW) for one camera pose."""
        cam = self.camera
        K = cam.K
        W, H = cam.width, cam.height
        # Colour: s x s supersampling (area filter) so the printed board does not alias.
        s = self.ss
        K2 = K.copy()
        K2[:2] *= s
        K2[0, 2], K2[1, 2] = (K[0, 2] + 0.5) * s - 0.5, (K[1, 2] + 0.5) * s - 0.5
        col = self._colour(*self._cast(T_world_cam, K2, s * W, s * H)).reshape(H, s, W, s, 3).mean((1, 3))
        r, t, gid, pid, puv, nrm = self._cast(T_world_cam, K, W, H)
        dirs = r[:, 3:]
        # create_rays_pinhole directions have unit z in the camera frame, so t_hit is z-depth.
        depth = np.where(np.isfinite(t), t, 0.0).reshape(H, W)
        if noise:
            col = col + rng.normal(0, 2.0, col.shape)
            cos = np.abs(np.sum(nrm * dirs, 1)) / np.linalg.norm(dirs, axis=1)
            sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
            depth = depth + rng.normal(0, 1, depth.shape) * sigma
            drop = (cos.reshape(H, W) < 0.15) | (rng.random((H, W)) < 0.005)
            depth[drop] = 0.0
        depth = np.round(np.clip(depth, 0, 6.5) * 1e4) / 1e4
        return np.clip(np.round(col), 0, 255).astype(np.uint8), depth.astype(np.float32)


def write_synthetic_scan(out_dir: Path, mesh, spec: BoardSpec, n_frames: int = 30, seed: int = 0,
                         camera: ScanCamera = ScanCamera(), noise: bool = True, supersample: int = 2,
                         T_world_obj: np.ndarray | None = None, **orbit) -> Path:
    """Render `n_frames` around `mesh` into a scan folder.

    `T_world_obj` places the object on the board (default: object frame = board-up frame), e.g.
    turned over for a second pass; scene_gt.json holds that pose and gt/mesh.obj the object.
    """
    import cv2

    out_dir = Path(out_dir)
    for sub in ("rgb", "depth", "gt"):
        (out_dir / sub).mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    T_world_obj = np.eye(4) if T_world_obj is None else np.asarray(T_world_obj, np.float64)
    placed = mesh.copy()
    placed.apply_transform(T_world_obj)
    height = float(placed.bounds[1][2])
    orbit.setdefault("target_z", 0.35 * height)
    poses = orbit_poses(n_frames, seed=seed, **orbit)
    renderer = ScanRenderer(placed, spec, camera, supersample=supersample)
    scene_camera, scene_gt = {}, {}
    for i, T_world_cam in enumerate(poses):
        rgb, depth = renderer.render(T_world_cam, rng, noise=noise)
        cv2.imwrite(str(out_dir / "rgb" / f"{i:06d}.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
        cv2.imwrite(str(out_dir / "depth" / f"{i:06d}.png"), np.round(depth * 1e4).astype(np.uint16))
        T_cam_world = np.linalg.inv(T_world_cam)
        scene_camera[str(i)] = {"cam_K": camera.K.reshape(-1).tolist(), "depth_scale": 0.1,
                                "cam_R_w2c": T_cam_world[:3, :3].reshape(-1).tolist(),
                                "cam_t_w2c": (T_cam_world[:3, 3] * 1000).tolist()}
        T_cam_obj = T_cam_world @ T_world_obj
        scene_gt[str(i)] = [{"obj_id": 1, "cam_R_m2c": T_cam_obj[:3, :3].reshape(-1).tolist(),
                             "cam_t_m2c": (T_cam_obj[:3, 3] * 1000).tolist()}]
    (out_dir / "scene_camera.json").write_text(json.dumps(scene_camera))
    (out_dir / "scene_gt.json").write_text(json.dumps(scene_gt))
    (out_dir / "board.json").write_text(json.dumps(spec.to_json()))
    (out_dir / "gt" / "board_pose.json").write_text(json.dumps({"T_world_board": T_up_board(spec).tolist()}))
    mesh.export(out_dir / "gt" / "mesh.obj")
    return out_dir
