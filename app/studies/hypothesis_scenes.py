"""Small deterministic test scenes for the hypothesis generators (tests and `bench hypotheses`).

A procedural textured box (UV-mapped atlas of random shapes, so SIFT has something to find),
lying on a table plane with untextured distractors, ray-cast with `app.geometry.raycast`.
Independent of the simulator so the generators can be tested alone; `evaluate_recall` uses the
simulator's BOP datasets when they are given.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.core.types import CameraIntrinsics, ObjectModel, RGBDFrame
from app.geometry.raycast import MeshRaycaster, TexturedRenderer
from app.geometry.transforms import invert_T, look_at
from app.library.mesh import mesh_diameter, sample_model_points


def procedural_texture(seed: int, size: int = 512) -> np.ndarray:
    """(size, size, 3) uint8 image of random coloured shapes and text (rich in SIFT corners)."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.full((size, size, 3), rng.integers(60, 200, 3), dtype=np.uint8)
    for _ in range(60):
        c = tuple(int(x) for x in rng.integers(0, 256, 3))
        kind = rng.integers(3)
        p = rng.integers(0, size, 2)
        if kind == 0:
            cv2.circle(img, (int(p[0]), int(p[1])), int(rng.integers(4, size // 10)), c, -1)
        elif kind == 1:
            q = p + rng.integers(-size // 6, size // 6, 2)
            cv2.rectangle(img, (int(p[0]), int(p[1])), (int(q[0]), int(q[1])), c, -1)
        else:
            txt = "".join(chr(int(x)) for x in rng.integers(65, 91, 4))
            cv2.putText(img, txt, (int(p[0]), int(p[1])), cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.6, 1.6)), c, 2)
    return img


def textured_box(extents=(0.12, 0.08, 0.05), seed: int = 0, textured: bool = True):
    """A box mesh centred at the origin, each face mapped to its own tile of a texture atlas."""
    import trimesh
    from PIL import Image

    ex = np.asarray(extents, dtype=np.float64) / 2
    verts, faces, uvs = [], [], []
    tile = 1.0 / 3.0
    for f, (axis, sign) in enumerate([(a, s) for a in range(3) for s in (1, -1)]):
        u_ax, v_ax = [a for a in range(3) if a != axis]
        corners = []
        for cu, cv in [(-1, -1), (1, -1), (1, 1), (-1, 1)]:
            p = np.zeros(3)
            p[axis] = sign * ex[axis]
            p[u_ax] = cu * ex[u_ax]
            p[v_ax] = cv * ex[v_ax]
            corners.append(p)
        base = len(verts)
        verts += corners
        tu, tv = (f % 3) * tile, (f // 3) * 0.5
        uvs += [[tu + (cu + 1) / 2 * tile, tv + (cv + 1) / 2 * 0.5] for cu, cv in [(-1, -1), (1, -1), (1, 1), (-1, 1)]]
        tri = [[0, 1, 2], [0, 2, 3]]
        # outward winding: normal of (c1-c0) x (c2-c0) must point along sign * axis
        n = np.cross(corners[1] - corners[0], corners[2] - corners[0])
        if n[axis] * sign < 0:
            tri = [[0, 2, 1], [0, 3, 2]]
        faces += [[base + a, base + b, base + c] for a, b, c in tri]
    mesh = trimesh.Trimesh(np.array(verts), np.array(faces), process=False)
    if textured:
        img = Image.fromarray(procedural_texture(seed, 768))
        mesh.visual = trimesh.visual.TextureVisuals(uv=np.array(uvs), image=img)
    return mesh


def object_model_from_mesh(mesh, name: str = "box", seed: int = 0) -> ObjectModel:
    """ObjectModel the way registration builds it (library sampling, 7 mm voxels)."""
    sp = sample_model_points(mesh, seed=seed)
    return ObjectModel(name, sp.points, sp.normals, sp.colors, mesh_diameter(mesh), has_color=sp.has_color)


@dataclass(frozen=True)
class TestScene:
    frame: RGBDFrame
    T_cam_obj: np.ndarray
    """(4, 4) ground-truth pose of the target object."""
    visible_fraction: float


def render_scene(
    mesh,
    seed: int = 0,
    width: int = 640,
    height: int = 480,
    n_distractors: int = 4,
    distance: float = 0.6,
    with_object: bool = True,
    depth_noise: float = 0.0,
) -> TestScene:
    """The object lying on a table (random yaw, on one of its faces) with distractors around it.

    The camera looks down at the object from `distance` at 35-65 degrees elevation.
    """
    import trimesh

    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics.from_fov(width, height, 45.0)
    K = cam.K
    # object pose in the world (table z = 0): a random face down, random yaw, random spot
    lo = mesh.bounds[0]
    R0 = trimesh.transformations.rotation_matrix(rng.choice([0, np.pi / 2, np.pi, -np.pi / 2]), [1, 0, 0])
    R1 = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1])
    T_world_obj = R1 @ R0
    z_min = (trimesh.transform_points(mesh.vertices, T_world_obj))[:, 2].min()
    T_world_obj[:3, 3] = [rng.uniform(-0.05, 0.05), rng.uniform(-0.05, 0.05), -z_min]
    del lo
    meshes = [mesh.copy().apply_transform(T_world_obj)] if with_object else []
    table = trimesh.creation.box((1.5, 1.5, 0.02))
    table.apply_translation([0, 0, -0.01])
    meshes.append(table)
    for i in range(n_distractors):
        ang = 2 * np.pi * i / max(1, n_distractors) + rng.uniform(-0.4, 0.4)
        rad = rng.uniform(0.12, 0.2)
        if i % 2:
            d = trimesh.creation.cylinder(radius=rng.uniform(0.02, 0.04), height=rng.uniform(0.06, 0.14))
        else:
            d = trimesh.creation.box(rng.uniform(0.03, 0.1, 3))
        d.apply_translation([rad * np.cos(ang), rad * np.sin(ang), -d.bounds[0][2]])
        meshes.append(d)
    elev = np.deg2rad(rng.uniform(35, 65))
    az = rng.uniform(0, 2 * np.pi)
    eye = distance * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    target = T_world_obj[:3, 3] + rng.normal(0, 0.02, 3)
    T_cam_world = invert_T(look_at(eye, target, up=(0.0, 0.0, 1.0)))
    hits = MeshRaycaster.from_trimesh(meshes).render(K, width, height, T_cam_world)
    depth = hits.depth.copy()
    rgb = np.zeros((height, width, 3), dtype=np.uint8)
    shades = rng.integers(60, 230, (len(meshes), 3))
    m_any = hits.geometry >= 0
    rgb[m_any] = shades[hits.geometry[m_any]]
    T_cam_obj = T_cam_world @ T_world_obj
    vis = 0.0
    if with_object:
        m_obj = hits.geometry == 0
        if m_obj.any():
            tex = TexturedRenderer(mesh)
            rgb[m_obj] = tex.colors_at(hits.triangle[m_obj], hits.barycentric[m_obj])
        alone = MeshRaycaster.from_trimesh(mesh).render_depth(K, width, height, T_cam_obj)
        vis = float(m_obj.sum() / max(1, (alone > 0).sum()))
    # simple shading so the image is not flat colour
    shade = np.clip(-hits.normals_cam[..., 2], 0.3, 1.0)
    rgb = np.clip(rgb * (0.5 + 0.5 * shade[..., None]), 0, 255).astype(np.uint8)
    if depth_noise > 0:
        depth = np.where(depth > 0, depth + rng.normal(0, depth_noise, depth.shape), 0).astype(np.float32)
    return TestScene(RGBDFrame(rgb, depth.astype(np.float32), cam), T_cam_obj, vis)


@dataclass(frozen=True)
class ClutterTarget:
    index: int
    """Index of the object in the mesh list given to `render_clutter`."""
    T_cam_obj: np.ndarray
    visible_fraction: float


def render_clutter(
    meshes: list,
    seed: int = 0,
    n_objects: int = 5,
    width: int = 640,
    height: int = 480,
    distance=(0.55, 0.8),
    depth_noise: float = 0.001,
) -> tuple[RGBDFrame, list[ClutterTarget]]:
    """`n_objects` of `meshes` (drawn without replacement) upright or lying on a table, touching-ish.

    Objects stand upright with a random yaw (30 % lie on their side), at random spots of a
    30 cm disc; the camera looks at the clutter from 30-70 deg elevation. Returns the frame and
    every placed object with its visible fraction (ray-cast with and without the others).
    """
    import trimesh

    rng = np.random.default_rng(seed)
    cam = CameraIntrinsics.from_fov(width, height, 45.0)
    K = cam.K
    chosen = rng.choice(len(meshes), size=min(n_objects, len(meshes)), replace=False)
    placed, poses, xy_used = [], [], []
    for idx in chosen:
        m = meshes[idx]
        T = np.eye(4)
        if rng.random() < 0.3:
            T = trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0])
        T = trimesh.transformations.rotation_matrix(rng.uniform(0, 2 * np.pi), [0, 0, 1]) @ T
        v = trimesh.transform_points(m.vertices, T)
        r = 0.5 * np.linalg.norm(v[:, :2].max(0) - v[:, :2].min(0))
        for _ in range(50):  # rejection sampling of a free spot (few tries, per object)
            xy = rng.uniform(-0.15, 0.15, 2)
            if all(np.linalg.norm(xy - q) > 0.8 * (r + rq) for q, rq in xy_used):
                break
        xy_used.append((xy, r))
        c = 0.5 * (v[:, :2].max(0) + v[:, :2].min(0))
        T[:3, 3] = [xy[0] - c[0], xy[1] - c[1], -v[:, 2].min()]
        placed.append(m.copy().apply_transform(T))
        poses.append((int(idx), T))
    table = trimesh.creation.box((1.5, 1.5, 0.02))
    table.apply_translation([0, 0, -0.01])
    elev = np.deg2rad(rng.uniform(30, 70))
    az = rng.uniform(0, 2 * np.pi)
    dist = rng.uniform(*distance)
    eye = dist * np.array([np.cos(elev) * np.cos(az), np.cos(elev) * np.sin(az), np.sin(elev)])
    T_cam_world = invert_T(look_at(eye, np.array([0.0, 0.0, 0.04]) + rng.normal(0, 0.02, 3), up=(0.0, 0.0, 1.0)))
    hits = MeshRaycaster.from_trimesh(placed + [table]).render(K, width, height, T_cam_world)
    rgb = np.zeros((height, width, 3), dtype=np.uint8)
    tcol = rng.integers(90, 200, 3)
    rgb[hits.geometry == len(placed)] = tcol
    targets = []
    for i, (idx, T_world_obj) in enumerate(poses):
        m_obj = hits.geometry == i
        T_cam_obj = T_cam_world @ T_world_obj
        if m_obj.any():
            rgb[m_obj] = TexturedRenderer(meshes[idx]).colors_at(hits.triangle[m_obj], hits.barycentric[m_obj])
        alone = MeshRaycaster.from_trimesh(meshes[idx]).render_depth(K, width, height, T_cam_obj)
        targets.append(ClutterTarget(idx, T_cam_obj, float(m_obj.sum() / max(1, (alone > 0).sum()))))
    shade = np.clip(-hits.normals_cam[..., 2], 0.3, 1.0)
    rgb = np.clip(rgb * (0.55 + 0.45 * shade[..., None]) + rng.normal(0, 3, rgb.shape), 0, 255).astype(np.uint8)
    depth = hits.depth
    if depth_noise > 0:
        depth = np.where(depth > 0, depth + rng.normal(0, depth_noise, depth.shape) * depth / 0.6, 0)
    return RGBDFrame(rgb, depth.astype(np.float32), cam), targets
