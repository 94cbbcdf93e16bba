"""Small generated test objects shared by several test files."""

from __future__ import annotations

import numpy as np
import trimesh
from PIL import Image

SIDE_COLORS = np.array(
    [[220, 40, 40], [40, 200, 60], [40, 70, 220], [230, 210, 40], [200, 60, 200], [40, 200, 210]], np.uint8
)
EXTENTS = (0.08, 0.06, 0.05)


def textured_box(extents=EXTENTS, cell=32) -> trimesh.Trimesh:
    """A box with one flat colour per side, through a 3x2 texture atlas."""
    ex = np.asarray(extents) / 2
    verts, faces, uvs = [], [], []
    atlas = np.zeros((2 * cell, 3 * cell, 3), np.uint8)
    k = 0
    for axis in range(3):
        for sign in (-1, 1):
            a1, a2 = [i for i in range(3) if i != axis]
            quad = []
            for s1, s2 in ((-1, -1), (1, -1), (1, 1), (-1, 1)):
                p = np.zeros(3)
                p[axis], p[a1], p[a2] = sign * ex[axis], s1 * ex[a1], s2 * ex[a2]
                quad.append(p)
            quad = np.array(quad)
            n = np.cross(quad[1] - quad[0], quad[2] - quad[0])
            quad = quad[[0, 1, 2, 3] if n[axis] * sign > 0 else [0, 3, 2, 1]]
            r, c = divmod(k, 3)
            atlas[r * cell : (r + 1) * cell, c * cell : (c + 1) * cell] = SIDE_COLORS[k]
            u0, u1 = (c * cell + 4) / (3 * cell), ((c + 1) * cell - 4) / (3 * cell)
            vt, vb = 1 - (r * cell + 4) / (2 * cell), 1 - ((r + 1) * cell - 4) / (2 * cell)
            base = 4 * len(verts)
            verts.append(quad)
            uvs.append([[u0, vb], [u1, vb], [u1, vt], [u0, vt]])
            faces += [[base, base + 1, base + 2], [base, base + 2, base + 3]]
            k += 1
    img = Image.fromarray(atlas)
    vis = trimesh.visual.TextureVisuals(uv=np.concatenate(uvs), image=img)
    return trimesh.Trimesh(np.concatenate(verts), np.array(faces), visual=vis, process=False)


def box_on_plane(w: int = 160, h: int = 120):
    """(frame, model, T_cam_obj) of `textured_box` standing on a grey plane, ray-cast obliquely
    at ~0.36 m; the model is sampled from the same mesh as registration does."""
    from scipy.spatial.transform import Rotation

    from app.geometry.transforms import make_T

    T_world_obj = make_T(Rotation.from_euler("z", 25, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    return on_plane(textured_box(), "box", T_world_obj, -EXTENTS[2] / 2, (0.25, -0.15, 0.2), (150, 150, 150), w, h)


def on_plane(mesh: trimesh.Trimesh, name: str, T_world_obj: np.ndarray, plane_z: float, eye, grey, w: int, h: int):
    """(frame, model, T_cam_obj): `mesh` placed by `T_world_obj` above a grey plane at height
    `plane_z`, ray-cast with a 45-degree camera at `eye` looking at the origin (texture or vertex
    colours, no lighting); the model is sampled from the same mesh as registration does."""
    from app.core.types import CameraIntrinsics, ObjectModel, RGBDFrame
    from app.geometry.raycast import MeshRaycaster, TexturedRenderer
    from app.geometry.transforms import invert_T, look_at
    from app.library.mesh import mesh_diameter, sample_model_points

    cam = CameraIntrinsics.from_fov(w, h, 45.0)
    T_cam_world = invert_T(look_at(list(eye), [0, 0, 0], up=(0, 0, 1)))
    T_cam_obj = T_cam_world @ T_world_obj
    rgb, depth, _, _ = TexturedRenderer(mesh).render(cam.K, w, h, T_cam_obj)
    plane = trimesh.creation.box(extents=(1.0, 1.0, 0.01))
    plane.apply_translation([0, 0, plane_z - 0.005])
    pd = MeshRaycaster.from_trimesh(plane).render_depth(cam.K, w, h, T_cam_world)
    use_plane = (pd > 0) & ((depth == 0) | (pd < depth))
    depth = np.where(use_plane, pd, depth).astype(np.float32)
    rgb = rgb.copy()
    rgb[use_plane] = grey
    sp = sample_model_points(mesh, seed=0)
    model = ObjectModel(name, sp.points, sp.normals, sp.colors, mesh_diameter(mesh))
    return RGBDFrame(rgb, depth, cam), model, T_cam_obj

