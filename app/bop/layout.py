"""Path templates of the BOP layout (bop_toolkit `dataset_params.py`): the layout known once."""

from __future__ import annotations

from pathlib import Path

MODELS_DIR = "models"
MODELS_INFO = "models_info.json"
MODEL_FILE = "obj_{obj_id:06d}.ply"
TARGETS_FILE = "test_targets_bop19.json"
CAMERA_FILE = "camera.json"

SCENE_DIR = "{split}/{scene_id:06d}"
SCENE_CAMERA = "scene_camera.json"
SCENE_GT = "scene_gt.json"
SCENE_GT_INFO = "scene_gt_info.json"
RGB_STEM = "rgb/{im_id:06d}"
RGB_EXTS = (".png", ".jpg", ".jpeg", ".tif")
GRAY_STEM = "gray/{im_id:06d}"
DEPTH_FILE = "depth/{im_id:06d}.png"
MASK_FILE = "mask/{im_id:06d}_{gt_id:06d}.png"
MASK_VISIB_FILE = "mask_visib/{im_id:06d}_{gt_id:06d}.png"


def scene_dir(root: Path, split: str, scene_id: int) -> Path:
    return Path(root) / SCENE_DIR.format(split=split, scene_id=scene_id)


def model_path(root: Path, obj_id: int, models_dir: str = MODELS_DIR) -> Path:
    return Path(root) / models_dir / MODEL_FILE.format(obj_id=obj_id)
