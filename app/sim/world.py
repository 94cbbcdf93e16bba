"""`SimWorld`: a PyBullet (DIRECT) world of meshes on a table, with an RGB-D camera.

Frames. Every object is added from a mesh file in its *object (mesh) frame*. PyBullet reports a
body's pose as its inertial frame; we make the link frame the inertial frame (zero inertial
offset) and place the mesh at `-com` inside it, so `T_world_mesh = T_world_link @ T(-com)`.
`object_pose(body)` hands back `T_world_mesh` (metres), the pose that BOP ground truth needs.

Cameras follow OpenCV (x right, y down, z forward): `render(camera, T_world_cam)`.

Two renderers, same outputs (rgb uint8, depth float32 metres, seg int32 body id or -1):
- 'tiny': PyBullet's CPU `ER_TINY_RENDERER`; renders any body (also robots loaded by others
  through `.client`). Metric depth from the z-buffer: far*near / (far - (far - near) * z).
- 'raycast': Open3D ray casting of the meshes we added, with mip-mapped texture lookup,
  Lambert + Phong shading and ray-cast shadows; exact depth and segmentation, but ~3x slower
  than 'tiny' at 640x480 on our CPUs (docs/notes/sim.md), so 'tiny' is the default. Falls back
  to 'tiny' when a body it does not know (e.g. a robot) is in the world.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.types import CameraIntrinsics
from app.geometry.raycast import pinhole_rays
from app.geometry.transforms import invert_T, make_T

_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


@dataclass(frozen=True)
class Lighting:
    """A directional light (world frame, pointing *from* the scene *towards* the light)."""

    direction: tuple[float, float, float] = (0.4, -0.3, 1.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.55
    diffuse: float = 0.5
    specular: float = 0.08
    shadows: bool = True


@dataclass(frozen=True)
class Render:
    rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth: np.ndarray
    """(H, W) float32 metres (z in the camera frame), 0 where nothing was hit."""
    seg: np.ndarray
    """(H, W) int32 PyBullet body id, -1 for background."""

    def __iter__(self):
        """`rgb, depth, seg = world.render(...)` works too."""
        return iter((self.rgb, self.depth, self.seg))


@dataclass
class MeshAsset:
    """What both renderers and the physics need of one mesh file (loaded once per path)."""

    path: Path
    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray
    """(V, 3) vertex normals."""
    uv: np.ndarray | None
    texture: np.ndarray | None
    """(H, W, 3) uint8 or None."""
    vertex_colors: np.ndarray | None
    """(V, 3) float32 in [0, 1] where there is no texture."""
    texture_file: Path | None
    com: np.ndarray
    """(3,) area-weighted surface centroid, used as the body's inertial origin."""
    hull: np.ndarray
    """(K, 3) convex-hull vertices (collision shape)."""
    mip: list = field(default_factory=list)
    """Texture pyramid (level 0 = texture), to avoid aliasing of distant prints."""


def _mtl_texture(obj_path: Path) -> Path | None:
    """The `map_Kd` image named by the OBJ's MTL, if any."""
    try:
        with open(obj_path, errors="ignore") as f:
            mtl = next((ln.split(None, 1)[1].strip() for ln in f if ln.startswith("mtllib")), None)
    except OSError:
        return None
    if not mtl or not (obj_path.parent / mtl).is_file():
        return None
    for ln in (obj_path.parent / mtl).read_text(errors="ignore").splitlines():
        if ln.strip().startswith("map_Kd"):
            tex = obj_path.parent / ln.strip().split(None, 1)[1].strip()
            return tex if tex.is_file() else None
    return None


@functools.lru_cache(maxsize=256)
def load_asset(path: str) -> MeshAsset:
    """Load a mesh once (cached by path); AppError for a missing or corrupt file."""
    import cv2
    import trimesh

    p = Path(path)
    if not p.is_file():
        raise AppError(f"mesh file {p} is missing; check the objects folder or cache")
    try:
        mesh = trimesh.load(p, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - any parser failure is a corrupt file to the user
        raise AppError(f"cannot read mesh {p} ({type(e).__name__}); the file is corrupt or not a mesh") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or not np.isfinite(mesh.vertices).all():
        raise AppError(f"mesh {p} has no valid triangles; the file is corrupt or empty")
    v = np.asarray(mesh.vertices, dtype=np.float64)
    f = np.asarray(mesh.faces, dtype=np.int64)
    uv, tex, vc = None, None, None
    vis = mesh.visual
    if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None and len(vis.uv) == len(v):
        img = getattr(vis.material, "image", None)
        if img is None:
            img = getattr(vis.material, "baseColorTexture", None)
        if img is not None:
            uv = np.asarray(vis.uv, dtype=np.float64)
            tex = np.ascontiguousarray(np.asarray(img.convert("RGB"), dtype=np.uint8))
    if tex is None:
        try:
            c = np.asarray(vis.to_color().vertex_colors if vis.kind == "texture" else vis.vertex_colors)
            vc = (c[:, :3].astype(np.float32) / 255.0) if len(c) == len(v) else None
        except Exception:  # noqa: BLE001 - colourless mesh renders grey
            vc = None
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    com = (tri.mean(1) * area[:, None]).sum(0) / max(area.sum(), 1e-12)
    try:
        hull = np.asarray(trimesh.convex.convex_hull(v).vertices)
    except Exception:  # noqa: BLE001 - degenerate (flat) meshes: use the points
        hull = v
    mip = []
    if tex is not None:
        level = tex
        while True:
            mip.append(level)
            if min(level.shape[:2]) < 8:
                break
            level = cv2.resize(level, (level.shape[1] // 2, level.shape[0] // 2), interpolation=cv2.INTER_AREA)
    normals = np.asarray(trimesh.Trimesh(v, f, process=False).vertex_normals, dtype=np.float64)
    return MeshAsset(p, v, f, normals, uv, tex, vc, _mtl_texture(p), com, hull, mip)


def projection_matrix_gl(camera: CameraIntrinsics, near: float, far: float) -> np.ndarray:
    """OpenGL projection of pinhole K for PyBullet (OpenCV pixel centres at integers, row 0 at the top).

    The textbook matrix (GL pixel centres at half integers) put PyBullet's tiny-renderer image
    half a pixel off in x and y; matching its depth against an Open3D ray cast of the same mesh
    gave the correction: use (cx - 0.5, cy + 0.5) in the textbook formula (median depth error
    0.0 mm with it, 0.2 mm at 640x480 and 0.9 mm at 160x120 without).
    """
    W, H = camera.width, camera.height
    cx_gl, cy_gl = camera.cx - 0.5, camera.cy + 0.5
    return np.array([
        [2 * camera.fx / W, 0.0, 1.0 - (2 * cx_gl + 1) / W, 0.0],
        [0.0, 2 * camera.fy / H, (2 * cy_gl + 1) / H - 1.0, 0.0],
        [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
        [0.0, 0.0, -1.0, 0.0],
    ])


@dataclass
class _Body:
    asset: MeshAsset
    name: str
    static: bool


class SimWorld:
    """A PyBullet DIRECT world; `.client` is the physics client id for anyone adding bodies."""

    def __init__(self, gravity: float = -9.81, time_step: float = 1.0 / 240.0):
        import pybullet as p

        self._p = p
        self.client = p.connect(p.DIRECT)
        p.setGravity(0, 0, gravity, physicsClientId=self.client)
        p.setTimeStep(time_step, physicsClientId=self.client)
        self.time_step = time_step
        self._bodies: dict[int, _Body] = {}
        self._textures: dict[Path, int] = {}
        self._scene_cache = None

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        if self.client is not None and self._p.isConnected(self.client):
            self._p.disconnect(self.client)
        self.client = None

    def __enter__(self) -> "SimWorld":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self) -> None:  # pragma: no cover - best effort
        try:
            self.close()
        except Exception:  # noqa: BLE001
            pass

    # ------------------------------------------------------------------ bodies
    def _texture_id(self, path: Path) -> int:
        if path not in self._textures:
            self._textures[path] = self._p.loadTexture(str(path), physicsClientId=self.client)
        return self._textures[path]

    def add_object(
        self,
        mesh_path: Path | str,
        T_world_obj: np.ndarray | None = None,
        mass: float = 0.2,
        friction: float = 0.8,
        name: str | None = None,
        static: bool = False,
        plane_collision: bool = False,
    ) -> int:
        """Add a mesh (OBJ with its texture, metres, object frame) at `T_world_obj`; returns the body id.

        Collision is the mesh's convex hull (or an infinite plane when `plane_collision`).
        """
        p, c = self._p, self.client
        asset = load_asset(str(Path(mesh_path).resolve()))
        if asset.path.suffix.lower() != ".obj":
            raise AppError(f"{asset.path}: the simulator loads OBJ meshes; materialize it first (app.sim.catalog)")
        T = np.eye(4) if T_world_obj is None else np.asarray(T_world_obj, dtype=np.float64)
        off = (-asset.com).tolist()
        vis = p.createVisualShape(p.GEOM_MESH, fileName=str(asset.path), visualFramePosition=off,
                                  rgbaColor=[1, 1, 1, 1], physicsClientId=c)
        if plane_collision:
            # An infinite plane through the link origin (the com of a flat quad lies on it).
            col = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=c)
        else:
            col = p.createCollisionShape(p.GEOM_MESH, vertices=asset.hull.tolist(), collisionFramePosition=off,
                                         physicsClientId=c)
        T_world_link = T @ make_T(np.eye(3), asset.com)
        pos, quat = _pos_quat(T_world_link)
        body = p.createMultiBody(baseMass=0.0 if static else float(mass), baseCollisionShapeIndex=col,
                                 baseVisualShapeIndex=vis, basePosition=pos, baseOrientation=quat,
                                 physicsClientId=c)
        if asset.texture_file is not None:
            p.changeVisualShape(body, -1, textureUniqueId=self._texture_id(asset.texture_file), physicsClientId=c)
        p.changeDynamics(body, -1, lateralFriction=friction, rollingFriction=0.001, spinningFriction=0.001,
                         linearDamping=0.05, angularDamping=0.15, physicsClientId=c)
        self._bodies[body] = _Body(asset, name or asset.path.stem, static)
        self._scene_cache = None
        return body

    def remove(self, body: int) -> None:
        self._p.removeBody(body, physicsClientId=self.client)
        self._bodies.pop(body, None)
        self._scene_cache = None

    @property
    def bodies(self) -> list[int]:
        """Bodies added through `add_object`, in order."""
        return list(self._bodies)

    def body_name(self, body: int) -> str:
        return self._bodies[body].name

    def body_mesh_path(self, body: int) -> Path:
        return self._bodies[body].asset.path

    def object_pose(self, body: int) -> np.ndarray:
        """T_world_obj (4x4, metres) of the mesh frame of `body`."""
        pos, quat = self._p.getBasePositionAndOrientation(body, physicsClientId=self.client)
        R = np.asarray(self._p.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return make_T(R, pos) @ make_T(np.eye(3), -self._bodies[body].asset.com)

    def set_object_pose(self, body: int, T_world_obj: np.ndarray) -> None:
        T_world_link = np.asarray(T_world_obj) @ make_T(np.eye(3), self._bodies[body].asset.com)
        pos, quat = _pos_quat(T_world_link)
        self._p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=self.client)
        self._p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=self.client)
        self._scene_cache = None

    def object_poses(self) -> dict[int, np.ndarray]:
        return {b: self.object_pose(b) for b in self._bodies}

    # ------------------------------------------------------------------ physics
    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self._p.stepSimulation(physicsClientId=self.client)
        self._scene_cache = None

    def settle(self, max_steps: int = 2400, check_every: int = 20, lin_tol: float = 0.005, ang_tol: float = 0.05) -> int:
        """Step until every dynamic body is (almost) at rest; returns the steps taken."""
        dyn = [b for b, info in self._bodies.items() if not info.static]
        steps = 0
        while steps < max_steps:
            self.step(check_every)
            steps += check_every
            vel = [self._p.getBaseVelocity(b, physicsClientId=self.client) for b in dyn]
            if all(np.linalg.norm(v) < lin_tol and np.linalg.norm(w) < ang_tol for v, w in vel):
                break
        return steps

    # ------------------------------------------------------------------ rendering
    def render(
        self,
        camera: CameraIntrinsics,
        T_world_cam: np.ndarray,
        lighting: Lighting | None = None,
        backend: str = "tiny",
        near: float = 0.02,
        far: float = 5.0,
    ) -> Render:
        """RGB, metric depth and body-id segmentation seen by an OpenCV camera at `T_world_cam`."""
        lighting = lighting or Lighting()
        if backend not in ("raycast", "tiny"):
            raise ValueError(f"backend must be 'raycast' or 'tiny', got {backend!r}")
        if backend == "raycast" and self._p.getNumBodies(physicsClientId=self.client) == len(self._bodies):
            return self._render_raycast(camera, np.asarray(T_world_cam, dtype=np.float64), lighting)
        return self._render_tiny(camera, np.asarray(T_world_cam, dtype=np.float64), lighting, near, far)

    def _render_tiny(self, camera, T_world_cam, lighting: Lighting, near: float, far: float) -> Render:
        p = self._p
        view = (_GL_FROM_CV @ invert_T(T_world_cam)).T.reshape(-1).tolist()
        proj = projection_matrix_gl(camera, near, far).T.reshape(-1).tolist()
        d = np.asarray(lighting.direction, dtype=np.float64)
        _, _, rgba, zbuf, seg = p.getCameraImage(
            camera.width, camera.height, view, proj, renderer=p.ER_TINY_RENDERER,
            lightDirection=(d / np.linalg.norm(d)).tolist(), lightColor=list(lighting.color),
            lightAmbientCoeff=lighting.ambient, lightDiffuseCoeff=lighting.diffuse,
            lightSpecularCoeff=lighting.specular, shadow=int(lighting.shadows), physicsClientId=self.client,
        )
        rgba = np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)
        z = np.asarray(zbuf, dtype=np.float64).reshape(camera.height, camera.width)
        depth = far * near / (far - (far - near) * z)
        depth[z >= 1.0 - 1e-7] = 0.0
        seg = np.asarray(seg, dtype=np.int64).reshape(camera.height, camera.width)
        seg = np.where(seg < 0, -1, seg & 0xFFFFFF).astype(np.int32)
        return Render(np.ascontiguousarray(rgba[..., :3]), depth.astype(np.float32), seg)

    def _raycast_scene(self):
        """Open3D scene of all bodies in the world frame, rebuilt only after something moved."""
        if self._scene_cache is None:
            import open3d as o3d

            scene = o3d.t.geometry.RaycastingScene()
            entries = []
            for body, info in self._bodies.items():
                T = self.object_pose(body)
                a = info.asset
                vw = a.vertices @ T[:3, :3].T + T[:3, 3]
                m = o3d.t.geometry.TriangleMesh()
                m.vertex.positions = o3d.core.Tensor(vw.astype(np.float32))
                m.triangle.indices = o3d.core.Tensor(a.faces.astype(np.int32))
                gid = scene.add_triangles(m)
                entries.append((gid, body, T))
            self._scene_cache = (scene, entries)
        return self._scene_cache

    def _render_raycast(self, camera: CameraIntrinsics, T_world_cam: np.ndarray, lighting: Lighting) -> Render:
        import open3d as o3d

        H, W = camera.height, camera.width
        scene, entries = self._raycast_scene()
        rays = pinhole_rays(camera.K, W, H, invert_T(T_world_cam)).reshape(-1, 6)
        ans = scene.cast_rays(o3d.core.Tensor(rays))
        t = ans["t_hit"].numpy()
        hit = np.isfinite(t)
        gid = ans["geometry_ids"].numpy().astype(np.int64)
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        bary = ans["primitive_uvs"].numpy().astype(np.float64)
        n_pix = H * W
        rgb = np.zeros((n_pix, 3), dtype=np.float32)
        normal_w = np.zeros((n_pix, 3), dtype=np.float64)
        seg = np.full(n_pix, -1, dtype=np.int32)
        pix_per_m = camera.fx / np.maximum(np.where(hit, t, 1.0), 1e-3)  # pixels per metre at the hit
        for g, body, T in entries:
            sel = np.nonzero(hit & (gid == g))[0]
            if sel.size == 0:
                continue
            a = self._bodies[body].asset
            f = a.faces[prim[sel]]
            w = np.stack([1.0 - bary[sel, 0] - bary[sel, 1], bary[sel, 0], bary[sel, 1]], axis=1)
            n = np.einsum("nk,nkd->nd", w, a.normals[f]) @ T[:3, :3].T
            normal_w[sel] = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
            seg[sel] = body
            if a.texture is not None:
                uv = np.einsum("nk,nkd->nd", w, a.uv[f])
                uv -= np.floor(uv)
                rgb[sel] = _sample_texture(a, uv, f, pix_per_m[sel])
            elif a.vertex_colors is not None:
                rgb[sel] = np.einsum("nk,nkd->nd", w, a.vertex_colors[f]) * 255.0
            else:
                rgb[sel] = 160.0
        # Shading: ambient + Lambert + Phong, with ray-cast shadows of the directional light.
        L = np.asarray(lighting.direction, dtype=np.float64)
        L /= np.linalg.norm(L)
        view_dir = -rays[:, 3:6].astype(np.float64)
        view_dir /= np.linalg.norm(view_dir, axis=1, keepdims=True)
        # Back-facing hits (inside of thin shells, mug interiors): flip the normal towards the viewer.
        flip = np.sum(normal_w * view_dir, axis=1) < 0
        normal_w[flip] *= -1
        ndl = np.clip(normal_w @ L, 0.0, None)
        lit = np.ones(n_pix, dtype=bool)
        if lighting.shadows:
            idx = np.nonzero(hit & (ndl > 0))[0]
            if idx.size:
                pts = rays[idx, :3] + rays[idx, 3:6] * t[idx, None] + 1e-3 * normal_w[idx]
                srays = np.concatenate([pts, np.broadcast_to(L, pts.shape)], axis=1).astype(np.float32)
                occ = scene.test_occlusions(o3d.core.Tensor(srays), tnear=1e-4, tfar=10.0).numpy().astype(bool)
                lit[idx[occ]] = False
        refl = 2.0 * ndl[:, None] * normal_w - L
        spec = np.clip(np.sum(refl * view_dir, axis=1), 0.0, None) ** 20
        shade = lighting.ambient + lit * (lighting.diffuse * ndl)
        col = rgb * shade[:, None] * np.asarray(lighting.color, dtype=np.float32) + (lit * lighting.specular * spec * 255.0)[:, None]
        col[~hit] = 0.0
        depth = np.where(hit, t, 0.0).astype(np.float32)
        return Render(np.clip(col, 0, 255).astype(np.uint8).reshape(H, W, 3), depth.reshape(H, W), seg.reshape(H, W))


def _sample_texture(a: MeshAsset, uv: np.ndarray, faces: np.ndarray, pix_per_m: np.ndarray) -> np.ndarray:
    """Nearest-texel colours from the mip level whose texel size matches the pixel footprint."""
    # Texels per metre of the mesh: texture size x (uv extent / world extent) of each triangle.
    tri = a.vertices[faces]
    tuv = a.uv[faces]
    e_w = np.linalg.norm(tri[:, 1] - tri[:, 0], axis=1) + np.linalg.norm(tri[:, 2] - tri[:, 0], axis=1)
    e_uv = np.linalg.norm(tuv[:, 1] - tuv[:, 0], axis=1) + np.linalg.norm(tuv[:, 2] - tuv[:, 0], axis=1)
    texels_per_m = max(a.texture.shape[:2]) * e_uv / np.maximum(e_w, 1e-9)
    lvl = np.clip(np.floor(np.log2(np.maximum(texels_per_m / np.maximum(pix_per_m, 1e-6), 1.0))), 0, len(a.mip) - 1)
    lvl = lvl.astype(np.int64)
    out = np.empty((len(uv), 3), dtype=np.float32)
    for k in np.unique(lvl):
        m = lvl == k
        img = a.mip[k]
        h, w = img.shape[:2]
        px = np.clip((uv[m, 0] * w).astype(np.int64), 0, w - 1)
        py = np.clip(((1.0 - uv[m, 1]) * h).astype(np.int64), 0, h - 1)
        out[m] = img[py, px]
    return out


def _pos_quat(T: np.ndarray) -> tuple[list[float], list[float]]:
    from scipy.spatial.transform import Rotation

    return T[:3, 3].tolist(), Rotation.from_matrix(T[:3, :3]).as_quat().tolist()
