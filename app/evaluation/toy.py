"""A tiny rendered BOP dataset with known ground truth (tests and smoke runs of the evaluation).

Two objects (an asymmetric box, obj 1; a cylinder with a continuous symmetry about z, obj 2)
in front of a back wall, depth by ray casting, visib_fract from the per-object renders. Written
through `app.bop.io`, so it reads back like a BOP download. Deterministic for a seed.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.bop import io as bop_io
from app.bop import layout
from app.core.types import Symmetries
from app.geometry.raycast import MeshRaycaster
from app.geometry.transforms import make_T

WIDTH, HEIGHT = 128, 96
K_TOY = np.array([[120.0, 0.0, 63.5], [0.0, 120.0, 47.5], [0.0, 0.0, 1.0]])


def toy_meshes():
    """obj_id -> (trimesh mesh in metres, Symmetries)."""
    import trimesh

    box = trimesh.creation.box((0.06, 0.04, 0.03))
    cyl = trimesh.creation.cylinder(radius=0.025, height=0.08, sections=48)
    cont = Symmetries(continuous_axes=np.array([[0.0, 0.0, 1.0]]), continuous_offsets=np.zeros((1, 3)))
    return {1: (box, Symmetries()), 2: (cyl, cont)}


def _rot(rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(random_state=rng).as_matrix()


def write_toy_dataset(root: Path | str, n_images: int = 4, seed: int = 0, occluder: bool = True) -> Path:
    """Write the toy dataset under `root` (split `test`, scene 1) and return `root`.

    Each image shows both objects (obj 1 left, obj 2 right) at about 0.5 m; with `occluder`
    image 0 also hides most of obj 2 behind a wall piece so its visib_fract drops below 0.1.
    """
    import trimesh

    root = Path(root)
    rng = np.random.default_rng(seed)
    meshes = toy_meshes()
    (root / layout.MODELS_DIR).mkdir(parents=True, exist_ok=True)
    info = {}
    for obj_id, (mesh, sym) in meshes.items():
        bop_io.save_ply_model(layout.model_path(root, obj_id), mesh)
        v = np.asarray(mesh.vertices)
        diam = float(np.max(np.linalg.norm(v[:, None] - v[None], axis=-1)))
        info[obj_id] = bop_io.models_info_entry(v, diam, sym)
    bop_io.save_models_info(root / layout.MODELS_DIR / layout.MODELS_INFO, info)

    sd = layout.scene_dir(root, "test", 1)
    (sd / "rgb").mkdir(parents=True, exist_ok=True)
    (sd / "depth").mkdir(parents=True, exist_ok=True)
    wall = trimesh.creation.box((2.0, 2.0, 0.01))
    blocker = trimesh.creation.box((0.09, 0.12, 0.01))
    cams, gts, gt_infos = {}, {}, {}
    for im_id in range(n_images):
        poses = {
            1: make_T(_rot(rng), [-0.05 + rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.5 + rng.uniform(-0.03, 0.03)]),
            2: make_T(_rot(rng), [0.05 + rng.uniform(-0.01, 0.01), rng.uniform(-0.01, 0.01), 0.5 + rng.uniform(-0.03, 0.03)]),
        }
        world = [(m.copy().apply_transform(poses[o])) for o, (m, _) in meshes.items()]
        world.append(wall.copy().apply_translation([0.0, 0.0, 0.8]))
        if occluder and im_id == 0:
            world.append(blocker.copy().apply_translation([poses[2][0, 3], poses[2][1, 3], 0.38]))
        depth = MeshRaycaster.from_trimesh(world).render_depth(K_TOY, WIDTH, HEIGHT, np.eye(4))
        gts[im_id], gt_infos[im_id] = [], []
        for obj_id, (mesh, _) in meshes.items():
            alone = MeshRaycaster.from_trimesh(mesh).render_depth(K_TOY, WIDTH, HEIGHT, poses[obj_id])
            px_all = int((alone > 0).sum())
            visib = (alone > 0) & (np.abs(alone - depth) < 1e-4)
            gts[im_id].append({"obj_id": obj_id, "T_cam_obj": poses[obj_id]})
            gt_infos[im_id].append({"px_count_all": px_all, "px_count_visib": int(visib.sum()),
                                    "visib_fract": float(visib.sum() / max(px_all, 1))})
        cams[im_id] = {"K": K_TOY, "depth_scale": 0.1}
        shade = np.clip(255 - depth * 250, 0, 255).astype(np.uint8)
        bop_io.save_image(sd / (layout.RGB_STEM.format(im_id=im_id) + ".png"), np.repeat(shade[..., None], 3, axis=2))
        bop_io.save_depth(sd / layout.DEPTH_FILE.format(im_id=im_id), depth, 0.1)
    bop_io.save_scene_camera(sd / layout.SCENE_CAMERA, cams)
    bop_io.save_scene_gt(sd / layout.SCENE_GT, gts)
    bop_io.save_scene_gt_info(sd / layout.SCENE_GT_INFO, gt_infos)
    return root
