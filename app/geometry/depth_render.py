"""Depth rendering of an object model (for VSD, and the near turns of `app.estimation.turns`), on
Open3D's CPU ray casting (headless).

Wraps `app.geometry.raycast.MeshRaycaster` but casts rays only inside the image box that the
model's 3D bounding box projects to: VSD needs a full-size depth image, yet an object covers a
small part of it, so this is ~10x cheaper than casting every pixel and gives the same image
(pixels outside the projected box cannot hit the mesh). Pixel (u, v) has its centre at integer
(u, v), as the BOP toolkit's distance images assume.
"""

from __future__ import annotations

import numpy as np

from app.geometry.depth import project_homogeneous
from app.geometry.raycast import MeshRaycaster


class DepthRenderer:
    """z-depth images of one mesh (object frame, metres) in given poses."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        self.vertices = np.asarray(vertices, dtype=np.float64)
        self._raycaster = MeshRaycaster(self.vertices, np.asarray(faces))
        lo, hi = self.vertices.min(0), self.vertices.max(0)
        self._corners = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    @classmethod
    def from_trimesh(cls, mesh) -> "DepthRenderer":
        return cls(np.asarray(mesh.vertices), np.asarray(mesh.faces))

    def _roi(self, K: np.ndarray, width: int, height: int, T_cam_obj: np.ndarray):
        """(u0, v0, u1, v1) inclusive-exclusive pixel box covering the model, or None if empty."""
        c = self._corners @ T_cam_obj[:3, :3].T + T_cam_obj[:3, 3]
        if (c[:, 2] <= 1e-6).any():  # straddles or is behind the camera: no tight projection
            return (0, 0, width, height) if (c[:, 2] > 0).any() else None
        uv = project_homogeneous(c, K)
        u0 = max(int(np.floor(uv[:, 0].min())) - 1, 0)
        v0 = max(int(np.floor(uv[:, 1].min())) - 1, 0)
        u1 = min(int(np.ceil(uv[:, 0].max())) + 2, width)
        v1 = min(int(np.ceil(uv[:, 1].max())) + 2, height)
        if u1 <= u0 or v1 <= v0:
            return None
        return u0, v0, u1, v1

    def render_depth(self, K: np.ndarray, width: int, height: int, T_cam_obj: np.ndarray) -> np.ndarray:
        """(height, width) float32 z-depth in metres, 0 where the model is not hit."""
        K = np.asarray(K, dtype=np.float64)
        T = np.asarray(T_cam_obj, dtype=np.float64)
        depth = np.zeros((height, width), dtype=np.float32)
        roi = self._roi(K, width, height, T)
        if roi is None:
            return depth
        u0, v0, u1, v1 = roi
        uu, vv = np.meshgrid(np.arange(u0, u1, dtype=np.float64), np.arange(v0, v1, dtype=np.float64))
        d_cam = np.stack([(uu - K[0, 2]) / K[0, 0], (vv - K[1, 2]) / K[1, 1], np.ones_like(uu)], axis=-1)
        R_obj_cam = T[:3, :3].T
        o = -R_obj_cam @ T[:3, 3]
        d_obj = d_cam @ R_obj_cam.T  # rigid: t along the ray stays the camera z-depth
        rays = np.concatenate([np.broadcast_to(o, d_obj.shape), d_obj], axis=-1).astype(np.float32)
        t = self._raycaster.cast(rays)["t_hit"]
        depth[v0:v1, u0:u1] = np.where(np.isfinite(t), t, 0.0)
        return depth
