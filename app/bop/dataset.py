"""A read-only view of one BOP dataset folder (a real LM-O / YCB-V download or our synth output)."""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.bop import io, layout
from app.core.errors import AppError
from app.core.types import CameraIntrinsics, RGBDFrame, Symmetries
from app.core.validate import check_intrinsics, json_repr, mapping, number


@dataclass(frozen=True)
class GtInstance:
    obj_id: int
    gt_id: int
    """Index in scene_gt.json's list for the image (used in mask file names)."""
    T_cam_obj: np.ndarray
    """(4, 4) metres."""
    visib_fract: float | None = None


@dataclass(frozen=True)
class Target:
    scene_id: int
    im_id: int
    obj_id: int
    inst_count: int


def rgb_path_in(scene_dir: Path, im_id: int) -> Path:
    """The image of `im_id` in one scene folder: rgb/ (png, jpg, ...) or gray/."""
    for stem in (layout.RGB_STEM, layout.GRAY_STEM):
        base = Path(scene_dir) / stem.format(im_id=im_id)
        for ext in layout.RGB_EXTS:
            if base.with_suffix(ext).is_file():
                return base.with_suffix(ext)
    raise AppError(f"no rgb image for image {im_id} in {scene_dir}/rgb (looked for .png/.jpg)")


def load_scene_frame(scene_dir: Path, im_id: int, cameras: dict[int, dict], scene_id: int = 0) -> RGBDFrame:
    """One RGB-D frame of a BOP scene folder (any folder name: a user's own frames too).

    `cameras` is the folder's scene_camera.json as `io.load_scene_camera` returns it.
    """
    scene_dir = Path(scene_dir)
    if im_id not in cameras:
        raise AppError(f"image {im_id} is not in {scene_dir}/scene_camera.json")
    cam = cameras[im_id]
    rgb = io.load_rgb(rgb_path_in(scene_dir, im_id))
    depth_path = scene_dir / layout.DEPTH_FILE.format(im_id=im_id)
    depth = io.load_depth(depth_path, cam["depth_scale"])
    if depth.shape != rgb.shape[:2]:
        raise AppError(f"{depth_path}: depth is {depth.shape[::-1]} but rgb is {rgb.shape[1::-1]}; they must match")
    h, w = depth.shape
    check_intrinsics(cam["K"], w, h, f"{scene_dir / layout.SCENE_CAMERA}, image {im_id} (cam_K)")
    return RGBDFrame(rgb, depth, CameraIntrinsics.from_K(cam["K"], w, h), scene_id=scene_id, im_id=im_id)


class BopDataset:
    def __init__(self, root: Path | str, models_dir: str = layout.MODELS_DIR):
        self.root = Path(root)
        if not self.root.is_dir():
            raise AppError(f"dataset folder {self.root} does not exist")
        self.models_dir = models_dir

    # ------------------------------------------------------------ models
    @functools.cached_property
    def models_info(self) -> dict[int, dict]:
        return io.load_models_info(self.root / self.models_dir / layout.MODELS_INFO)

    @property
    def obj_ids(self) -> list[int]:
        return sorted(self.models_info)

    def model_path(self, obj_id: int) -> Path:
        return layout.model_path(self.root, obj_id, self.models_dir)

    def load_model_mesh(self, obj_id: int):
        return io.load_ply_model(self.model_path(obj_id))

    def diameter(self, obj_id: int) -> float:
        return float(self._info(obj_id)["diameter"])

    def symmetries(self, obj_id: int) -> Symmetries:
        return self._info(obj_id)["symmetries"]

    def _info(self, obj_id: int) -> dict:
        if obj_id not in self.models_info:
            raise AppError(f"object {obj_id} is not in {self.root}/{self.models_dir}/models_info.json")
        return self.models_info[obj_id]

    # ------------------------------------------------------------ scenes
    def split_dir(self, split: str) -> Path:
        d = self.root / split
        if not d.is_dir():
            have = sorted(p.name for p in self.root.iterdir() if p.is_dir() and p.name != self.models_dir)
            raise AppError(f"split '{split}' not found in {self.root} (have: {', '.join(have) or 'none'})")
        return d

    def scene_ids(self, split: str) -> list[int]:
        return sorted(int(p.name) for p in self.split_dir(split).iterdir() if p.is_dir() and p.name.isdigit())

    def scene_dir(self, split: str, scene_id: int) -> Path:
        return layout.scene_dir(self.root, split, scene_id)

    def _cached(self, kind: str, split: str, scene_id: int, load):
        """Scene JSON files are read once per dataset object (a per-instance cache)."""
        cache = self.__dict__.setdefault("_scene_cache", {})
        key = (kind, split, scene_id)
        if key not in cache:
            cache[key] = load()
        return cache[key]

    def scene_camera(self, split: str, scene_id: int) -> dict[int, dict]:
        return self._cached("camera", split, scene_id,
                            lambda: io.load_scene_camera(self.scene_dir(split, scene_id) / layout.SCENE_CAMERA))

    def scene_gt(self, split: str, scene_id: int) -> dict[int, list[dict]]:
        p = self.scene_dir(split, scene_id) / layout.SCENE_GT
        return self._cached("gt", split, scene_id, lambda: io.load_scene_gt(p) if p.is_file() else {})

    def scene_gt_info(self, split: str, scene_id: int) -> dict[int, list[dict]]:
        p = self.scene_dir(split, scene_id) / layout.SCENE_GT_INFO
        return self._cached("gt_info", split, scene_id, lambda: io.load_scene_gt_info(p) if p.is_file() else {})

    def image_ids(self, split: str, scene_id: int) -> list[int]:
        return sorted(self.scene_camera(split, scene_id))

    def rgb_path(self, split: str, scene_id: int, im_id: int) -> Path:
        return rgb_path_in(self.scene_dir(split, scene_id), im_id)

    def load_frame(self, split: str, scene_id: int, im_id: int) -> RGBDFrame:
        return load_scene_frame(self.scene_dir(split, scene_id), im_id, self.scene_camera(split, scene_id), scene_id)

    def gt(self, split: str, scene_id: int, im_id: int) -> list[GtInstance]:
        gts = self.scene_gt(split, scene_id).get(im_id, [])
        infos = self.scene_gt_info(split, scene_id).get(im_id, [])
        out = []
        where = f"{self.scene_dir(split, scene_id) / layout.SCENE_GT_INFO}, image {im_id}"
        if not isinstance(infos, list):
            raise AppError(f"{where}: expected a list of per-pose entries, got {json_repr(infos)}")
        for i, g in enumerate(gts):
            vf = None
            if i < len(infos) and "visib_fract" in mapping(infos[i], f"{where}, pose {i}"):
                vf = number(infos[i], "visib_fract", f"{where}, pose {i}", lo=0.0, hi=1.0)
            out.append(GtInstance(g["obj_id"], i, g["T_cam_obj"], vf))
        return out

    def load_mask(self, split: str, scene_id: int, im_id: int, gt_id: int, visib: bool = True) -> np.ndarray:
        tmpl = layout.MASK_VISIB_FILE if visib else layout.MASK_FILE
        return io.load_mask(self.scene_dir(split, scene_id) / tmpl.format(im_id=im_id, gt_id=gt_id))

    def targets(self, split: str = "test", min_visib_fract: float = 0.1) -> list[Target]:
        """BOP19 targets: test_targets_bop19.json when present, else GT with visib_fract >= 0.1."""
        p = self.root / layout.TARGETS_FILE
        if p.is_file():
            return [Target(t["scene_id"], t["im_id"], t["obj_id"], t.get("inst_count", 1)) for t in io.load_targets(p)]
        out = []
        for scene_id in self.scene_ids(split):
            for im_id in self.image_ids(split, scene_id):
                counts: dict[int, int] = {}
                for g in self.gt(split, scene_id, im_id):
                    if g.visib_fract is None or g.visib_fract >= min_visib_fract:
                        counts[g.obj_id] = counts.get(g.obj_id, 0) + 1
                out += [Target(scene_id, im_id, o, c) for o, c in sorted(counts.items())]
        return out
