"""Ray casting of meshes with Open3D's CPU `RaycastingScene` (headless, ~13 ms at 640x480).

Rays are built here rather than with `create_rays_pinhole`, which shoots through pixel
corners + 0.5; we follow OpenCV/BOP, where pixel (u, v) has its centre at integer (u, v).
Returned depth is the z coordinate in the camera frame (our rays have unit z), 0 where missed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.geometry.transforms import invert_T


@dataclass(frozen=True)
class RayHits:
    depth: np.ndarray
    """(H, W) float32 z-depth in metres, 0 where no hit."""
    triangle: np.ndarray
    """(H, W) int64 triangle index, -1 where no hit."""
    barycentric: np.ndarray
    """(H, W, 2) float32 Open3D primitive_uvs: weights of the triangle's 2nd and 3rd vertex."""
    normals_cam: np.ndarray
    """(H, W, 3) float32 face normals rotated into the camera frame (zeros where no hit)."""
    geometry: np.ndarray
    """(H, W) int64 index of the mesh hit (for multi-mesh scenes), -1 where no hit."""


def pinhole_rays(K: np.ndarray, width: int, height: int, T_cam_world: np.ndarray) -> np.ndarray:
    """(H, W, 6) float32 rays (origin, direction) in the world frame, direction with unit z in camera."""
    u = np.arange(width, dtype=np.float64)
    v = np.arange(height, dtype=np.float64)
    uu, vv = np.meshgrid(u, v)
    d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
    T_world_cam = invert_T(T_cam_world)
    d_world = d_cam @ T_world_cam[:3, :3].T
    o = np.broadcast_to(T_world_cam[:3, 3], d_world.shape)
    return np.concatenate([o, d_world], axis=-1).astype(np.float32)


class MeshRaycaster:
    """One or several triangle meshes in a shared frame (e.g. an object frame or the world)."""

    def __init__(self, vertices: np.ndarray | list, faces: np.ndarray | list):
        import open3d as o3d

        if isinstance(vertices, np.ndarray):
            vertices, faces = [vertices], [faces]
        self._scene = o3d.t.geometry.RaycastingScene()
        self._ids = []
        for v, f in zip(vertices, faces, strict=True):
            mesh = o3d.t.geometry.TriangleMesh()
            mesh.vertex.positions = o3d.core.Tensor(np.ascontiguousarray(v, dtype=np.float32))
            mesh.triangle.indices = o3d.core.Tensor(np.ascontiguousarray(f, dtype=np.int32))
            self._ids.append(self._scene.add_triangles(mesh))
        self._id_to_index = {gid: i for i, gid in enumerate(self._ids)}

    @classmethod
    def from_trimesh(cls, meshes) -> "MeshRaycaster":
        if not isinstance(meshes, (list, tuple)):
            meshes = [meshes]
        return cls([np.asarray(m.vertices) for m in meshes], [np.asarray(m.faces) for m in meshes])

    def cast(self, rays: np.ndarray) -> dict:
        import open3d as o3d

        return {k: v.numpy() for k, v in self._scene.cast_rays(o3d.core.Tensor(rays)).items()}

    def render(self, K: np.ndarray, width: int, height: int, T_cam_mesh: np.ndarray) -> RayHits:
        """Render the meshes (in their shared frame) seen from a camera at `T_cam_mesh`."""
        rays = pinhole_rays(np.asarray(K), width, height, np.asarray(T_cam_mesh))
        ans = self.cast(rays)
        t = ans["t_hit"]
        hit = np.isfinite(t)
        depth = np.where(hit, t, 0.0).astype(np.float32)
        tri = np.where(hit, ans["primitive_ids"].astype(np.int64), -1)
        gid = ans["geometry_ids"].astype(np.int64)
        geom = np.full(gid.shape, -1, dtype=np.int64)
        for g, i in self._id_to_index.items():
            geom[hit & (gid == g)] = i
        n = ans["primitive_normals"] @ np.asarray(T_cam_mesh)[:3, :3].T
        n = np.where(hit[..., None], n, 0.0).astype(np.float32)
        return RayHits(depth, tri, ans["primitive_uvs"].astype(np.float32), n, geom)

    def render_depth(self, K: np.ndarray, width: int, height: int, T_cam_mesh: np.ndarray) -> np.ndarray:
        return self.render(K, width, height, T_cam_mesh).depth


class TexturedRenderer:
    """Colour + depth + normals of one trimesh mesh (texture or vertex colours), no lighting.

    Used where we need what the object *looks like* from a viewpoint (SIFT features of the
    model, colours of model points, test scenes); shading-free colours are what the model's
    texture says, which is what the scorer compares against.
    """

    def __init__(self, mesh):
        self.mesh = mesh
        self._raycaster = MeshRaycaster.from_trimesh(mesh)
        self._faces = np.asarray(mesh.faces)
        self._uv = None
        self._image = None
        self._vcolors = None
        visual = mesh.visual
        if getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
            img = getattr(visual.material, "image", None)
            if img is None and hasattr(visual.material, "baseColorTexture"):
                img = visual.material.baseColorTexture
            if img is not None:
                self._uv = np.asarray(visual.uv, dtype=np.float64)
                self._image = np.asarray(img.convert("RGB"), dtype=np.uint8)
        if self._image is None:
            try:
                vc = np.asarray(visual.to_color().vertex_colors if visual.kind == "texture" else visual.vertex_colors)
                if vc.shape[0] == len(mesh.vertices):
                    self._vcolors = vc[:, :3].astype(np.float32)
            except Exception:  # noqa: BLE001 - colourless mesh renders grey
                self._vcolors = None

    @property
    def has_color(self) -> bool:
        return self._image is not None or self._vcolors is not None

    def colors_at(self, triangle: np.ndarray, bary: np.ndarray) -> np.ndarray:
        """RGB uint8 for hits given triangle ids (N,) and Open3D barycentrics (N,2)."""
        f = self._faces[triangle]
        w = np.stack([1.0 - bary[:, 0] - bary[:, 1], bary[:, 0], bary[:, 1]], axis=1)
        if self._image is not None:
            uv = np.einsum("nk,nkd->nd", w, self._uv[f])
            h, wd = self._image.shape[:2]
            uv = uv - np.floor(uv)  # wrap like GL_REPEAT
            px = np.clip(np.round(uv[:, 0] * (wd - 1)).astype(int), 0, wd - 1)
            py = np.clip(np.round((1.0 - uv[:, 1]) * (h - 1)).astype(int), 0, h - 1)
            return self._image[py, px]
        if self._vcolors is not None:
            return np.clip(np.round(np.einsum("nk,nkd->nd", w, self._vcolors[f])), 0, 255).astype(np.uint8)
        return np.full((len(triangle), 3), 128, dtype=np.uint8)

    def render(self, K: np.ndarray, width: int, height: int, T_cam_obj: np.ndarray):
        """Returns (rgb uint8 (H,W,3), depth float32 (H,W), normals_cam (H,W,3), hits RayHits)."""
        hits = self._raycaster.render(K, width, height, T_cam_obj)
        rgb = np.zeros((height, width, 3), dtype=np.uint8)
        m = hits.triangle >= 0
        if m.any():
            rgb[m] = self.colors_at(hits.triangle[m], hits.barycentric[m])
        return rgb, hits.depth, hits.normals_cam, hits
