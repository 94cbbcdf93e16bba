"""File-level `load_*` / `save_*` pairs for the BOP formats (bop_toolkit `inout.py`).

Raw JSON becomes shaped arrays here and nowhere else. Inside the project everything is in
metres; BOP files hold millimetres, converted at this boundary.
"""

from __future__ import annotations

import io as _io
import json
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_bytes, atomic_write_json
from app.core.types import CameraIntrinsics, Symmetries
from app.core.validate import check_intrinsics, json_repr, mapping, number, numbers, require_keys, warn


def load_json(path: Path, keys_to_int: bool = False):
    path = Path(path)
    if not path.is_file():
        raise AppError(f"missing file {path}")
    try:
        with open(path, encoding="utf-8") as f:
            data = json.load(f)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise AppError(f"{path} is not valid JSON ({e})") from None
    if keys_to_int:
        mapping(data, str(path))
        try:
            data = {int(k): v for k, v in data.items()}
        except ValueError:
            bad = next(k for k in data if not k.strip().lstrip("-").isdigit())
            raise AppError(f"{path}: key {bad!r} is not an integer id; BOP files are keyed by image or object id") from None
    return data


def load_camera_json(path: Path) -> tuple[CameraIntrinsics, float | None]:
    """A BOP camera.json: the intrinsics (checked) and its depth_scale, None where it has none."""
    where = str(path)
    cam = mapping(load_json(path), where)
    require_keys(cam, ("fx", "fy", "cx", "cy", "width", "height"), where)
    fx, fy, cx, cy = (number(cam, k, where) for k in ("fx", "fy", "cx", "cy"))
    width, height = (number(cam, k, where, lo=1, integer=True) for k in ("width", "height"))
    camera = CameraIntrinsics(fx, fy, cx, cy, width, height)
    check_intrinsics(camera.K, width, height, where)
    scale = number(cam, "depth_scale", where, lo=0.0, lo_open=True) if "depth_scale" in cam else None
    return camera, scale


def save_json(path: Path, data) -> None:
    """BOP-style JSON with int keys turned to strings, sorted."""
    if isinstance(data, dict):
        data = {str(k): data[k] for k in sorted(data, key=lambda k: int(k) if str(k).isdigit() else str(k))}
    atomic_write_json(path, data, indent=2)


# ---------------------------------------------------------------- scene_camera.json
def load_scene_camera(path: Path) -> dict[int, dict]:
    """im_id -> {"K": (3,3), "depth_scale": float, optional "T_cam_world": (4,4) metres}.

    A missing depth_scale is taken as 1.0 (depth PNG in mm), with a warning: a dataset in
    0.1 mm read that way is ten times too far, and nothing later could tell.
    """
    raw = load_json(path, keys_to_int=True)
    out = {}
    no_scale = []
    for im_id, c in raw.items():
        where = f"{path}, image {im_id}"
        mapping(c, where)
        if "depth_scale" not in c:
            no_scale.append(im_id)
        entry = {"K": numbers(c, "cam_K", where, 9).reshape(3, 3),
                 "depth_scale": number(c, "depth_scale", where, lo=0.0, lo_open=True, default=1.0)}
        if "cam_R_w2c" in c and "cam_t_w2c" in c:
            T = np.eye(4)
            T[:3, :3] = numbers(c, "cam_R_w2c", where, 9).reshape(3, 3)
            T[:3, 3] = numbers(c, "cam_t_w2c", where, 3) / 1000.0
            entry["T_cam_world"] = T
        out[im_id] = entry
    if no_scale:
        warn(f"{path}: {len(no_scale)} of {len(raw)} images have no depth_scale (first: image {no_scale[0]}); "
             "taking 1.0, depth PNG values in millimetres; add \"depth_scale\" if not (0.1 for 0.1 mm)")
    return out


def save_scene_camera(path: Path, cameras: dict[int, dict]) -> None:
    """`cameras`: im_id -> {"K", "depth_scale", optional "T_cam_world" (metres)}."""
    raw = {}
    for im_id, c in cameras.items():
        e = {"cam_K": np.asarray(c["K"], dtype=float).reshape(-1).tolist(), "depth_scale": float(c["depth_scale"])}
        if c.get("T_cam_world") is not None:
            T = np.asarray(c["T_cam_world"], dtype=float)
            e["cam_R_w2c"] = T[:3, :3].reshape(-1).tolist()
            e["cam_t_w2c"] = (T[:3, 3] * 1000.0).tolist()
        raw[im_id] = e
    save_json(path, raw)


# ---------------------------------------------------------------- scene_gt.json
def load_scene_gt(path: Path) -> dict[int, list[dict]]:
    """im_id -> list of {"obj_id": int, "T_cam_obj": (4,4) metres}, in file order (= gt_id)."""
    raw = load_json(path, keys_to_int=True)
    out = {}
    for im_id, lst in raw.items():
        if not isinstance(lst, list):
            raise AppError(f"{path}, image {im_id}: expected a list of ground-truth poses, got {json_repr(lst)}")
        items = []
        for gt_id, g in enumerate(lst):
            where = f"{path}, image {im_id}, pose {gt_id}"
            mapping(g, where)
            T = np.eye(4)
            T[:3, :3] = numbers(g, "cam_R_m2c", where, 9).reshape(3, 3)
            T[:3, 3] = numbers(g, "cam_t_m2c", where, 3) / 1000.0
            items.append({"obj_id": number(g, "obj_id", where, lo=0, integer=True), "T_cam_obj": T})
        out[im_id] = items
    return out


def save_scene_gt(path: Path, gt: dict[int, list[dict]]) -> None:
    raw = {
        im_id: [
            {
                "cam_R_m2c": np.asarray(g["T_cam_obj"])[:3, :3].reshape(-1).tolist(),
                "cam_t_m2c": (np.asarray(g["T_cam_obj"])[:3, 3] * 1000.0).tolist(),
                "obj_id": int(g["obj_id"]),
            }
            for g in lst
        ]
        for im_id, lst in gt.items()
    }
    save_json(path, raw)


# ---------------------------------------------------------------- scene_gt_info.json
def load_scene_gt_info(path: Path) -> dict[int, list[dict]]:
    return load_json(path, keys_to_int=True)


def save_scene_gt_info(path: Path, info: dict[int, list[dict]]) -> None:
    save_json(path, info)


# ---------------------------------------------------------------- models_info.json
def load_models_info(path: Path) -> dict[int, dict]:
    """obj_id -> info with lengths converted to metres; symmetries as `Symmetries` under "symmetries"."""
    path = Path(path)
    if not path.is_file():
        raise AppError(f"missing {path}: a BOP dataset needs models/models_info.json (diameters, symmetries)")
    raw = load_json(path, keys_to_int=True)
    out = {}
    for obj_id, info in raw.items():
        where = f"{path}, object {obj_id}"
        mapping(info, where)
        number(info, "diameter", where, lo=0.0, lo_open=True)
        for k in ("min_x", "min_y", "min_z", "size_x", "size_y", "size_z"):
            if k in info:
                number(info, k, where)
        _check_symmetries(info, where)
        e = {k: (float(v) / 1000.0 if k in ("diameter", "min_x", "min_y", "min_z", "size_x", "size_y", "size_z") else v) for k, v in info.items()}
        e["symmetries"] = symmetries_from_bop(info)
        out[obj_id] = e
    return out


def _check_symmetries(info: dict, where: str) -> None:
    disc = info.get("symmetries_discrete", [])
    cont = info.get("symmetries_continuous", [])
    if not isinstance(disc, list) or not isinstance(cont, list):
        raise AppError(f"{where}: symmetries_discrete and symmetries_continuous must be lists")
    for i, s in enumerate(disc):
        numbers({"symmetries_discrete": s}, "symmetries_discrete", f"{where}, discrete symmetry {i}", 16)
    for i, c in enumerate(cont):
        w = f"{where}, continuous symmetry {i}"
        numbers(mapping(c, w), "axis", w, 3)
        if "offset" in c:
            numbers(c, "offset", w, 3)


def symmetries_from_bop(info: dict) -> Symmetries:
    """`Symmetries` (metres) of one models_info entry (mm): the one parser of the BOP symmetry
    keys (`app.library.symmetries.symmetries_from_bop` wraps it with the user's messages).
    A missing continuous `offset` is the origin; other keys are ignored."""
    disc = [np.asarray(s, dtype=np.float64).reshape(4, 4) for s in info.get("symmetries_discrete", [])]
    for T in disc:
        T[:3, 3] /= 1000.0
    cont = info.get("symmetries_continuous", [])
    return Symmetries(
        discrete=np.asarray(disc).reshape(-1, 4, 4),
        continuous_axes=np.asarray([c["axis"] for c in cont], dtype=np.float64).reshape(-1, 3),
        continuous_offsets=np.asarray([c.get("offset", [0, 0, 0]) for c in cont], dtype=np.float64).reshape(-1, 3) / 1000.0,
    )


def symmetries_to_bop(sym: Symmetries) -> dict:
    out = {}
    if len(sym.discrete):
        d = sym.discrete.copy()
        d[:, :3, 3] *= 1000.0
        out["symmetries_discrete"] = [T.reshape(-1).tolist() for T in d]
    if len(sym.continuous_axes):
        out["symmetries_continuous"] = [
            {"axis": a.tolist(), "offset": (o * 1000.0).tolist()} for a, o in zip(sym.continuous_axes, sym.continuous_offsets, strict=True)
        ]
    return out


def models_info_entry(vertices_m: np.ndarray, diameter_m: float, symmetries: Symmetries | None = None) -> dict:
    """A models_info.json entry (mm) from vertices and diameter in metres."""
    v = np.asarray(vertices_m) * 1000.0
    mn, mx = v.min(0), v.max(0)
    e = {
        "diameter": float(diameter_m * 1000.0),
        "min_x": float(mn[0]), "min_y": float(mn[1]), "min_z": float(mn[2]),
        "size_x": float(mx[0] - mn[0]), "size_y": float(mx[1] - mn[1]), "size_z": float(mx[2] - mn[2]),
    }
    if symmetries is not None:
        e.update(symmetries_to_bop(symmetries))
    return e


def save_models_info(path: Path, info: dict[int, dict]) -> None:
    save_json(path, info)


# ---------------------------------------------------------------- images
class _NativeStderr:
    """Captures what C libraries write to file descriptor 2 inside a `with` block.

    libpng and libjpeg print their own complaints ("libpng error: IDAT: CRC error") straight
    to fd 2, ahead of and unlike our one-line error; captured, they become part of our message.
    """

    text = ""

    def __enter__(self):
        self._saved = None
        try:
            sys.stderr.flush()
            self._tmp = tempfile.TemporaryFile()
            self._saved = os.dup(2)
            os.dup2(self._tmp.fileno(), 2)
        except (OSError, ValueError):  # no usable fd 2 (embedded interpreters): leave it alone
            self._saved = None
        return self

    def __exit__(self, *exc):
        if self._saved is not None:
            os.dup2(self._saved, 2)
            os.close(self._saved)
            self._tmp.seek(0)
            self.text = self._tmp.read().decode("utf-8", "replace").strip()
            self._tmp.close()
        return False


def read_image(path: Path, flags: int | None = None) -> np.ndarray:
    """`cv2.imread` with a clear error for a folder, a missing or an undecodable file."""
    import cv2

    path = Path(path)
    if path.is_dir():
        raise AppError(f"{path} is a folder, not an image file; give a PNG or JPG")
    if not path.is_file():
        raise AppError(f"image {path} does not exist")
    with _NativeStderr() as native:
        img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED if flags is None else flags)
    said = native.text.splitlines()[-1] if native.text else ""
    if img is None:
        raise AppError(f"cannot read image {path}: corrupt or not an image{f' ({said})' if said else ''}; "
                       "give a PNG or JPG")
    if said:
        warn(f"{path}: the image decoder said '{said}'")
    return img


def load_image(path: Path) -> np.ndarray:
    import cv2

    img = read_image(path)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else cv2.COLOR_BGR2RGB)
    return img


def save_image(path: Path, img: np.ndarray) -> None:
    import cv2

    path = Path(path)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if path.suffix.lower() in (".jpg", ".jpeg") else []
    ok, buf = cv2.imencode(path.suffix, img, params)
    if not ok:
        raise AppError(f"cannot encode image for {path}")
    atomic_write_bytes(path, buf.tobytes())


def load_rgb(path: Path) -> np.ndarray:
    img = load_image(path)
    if img.ndim == 2:
        img = np.repeat(img[..., None], 3, axis=2)
    if img.dtype != np.uint8:
        img = (img / 256).astype(np.uint8) if img.dtype == np.uint16 else img.astype(np.uint8)
    return img


def load_depth(path: Path, depth_scale: float) -> np.ndarray:
    """16-bit PNG (depth x depth_scale = mm) -> float32 metres, 0 = missing."""
    d = load_image(path)
    if d.ndim != 2:
        raise AppError(f"{path}: depth must be a single-channel 16-bit PNG, got shape {d.shape}")
    return (d.astype(np.float32) * np.float32(depth_scale / 1000.0)).astype(np.float32)


def save_depth(path: Path, depth_m: np.ndarray, depth_scale: float) -> None:
    """Float metres -> uint16 PNG with depth x depth_scale = mm (values beyond range -> 0)."""
    d = np.round(np.asarray(depth_m, dtype=np.float64) * 1000.0 / depth_scale)
    d[(d < 0) | (d > 65535) | ~np.isfinite(d)] = 0
    save_image(Path(path), d.astype(np.uint16))


def load_mask(path: Path) -> np.ndarray:
    return load_image(path) > 0


def save_mask(path: Path, mask: np.ndarray) -> None:
    save_image(Path(path), (np.asarray(mask) > 0).astype(np.uint8) * 255)


# ---------------------------------------------------------------- targets
def load_targets(path: Path) -> list[dict]:
    raw = load_json(path)
    if not isinstance(raw, list):
        raise AppError(f"{path}: expected a list of targets (scene_id, im_id, obj_id, inst_count)")
    out = []
    for i, t in enumerate(raw):
        where = f"{path}, target {i}"
        require_keys(mapping(t, where), ("scene_id", "im_id", "obj_id"), where)
        out.append({k: number(t, k, where, lo=0, integer=True) for k in t})
    return out


def save_targets(path: Path, targets: list[dict]) -> None:
    atomic_write_json(path, [{k: int(v) for k, v in t.items()} for t in targets], indent=None)


# ---------------------------------------------------------------- models (PLY, mm)
def save_ply_model(path: Path, mesh) -> None:
    """Write a trimesh mesh in metres as a BOP PLY model in millimetres with vertex colours.

    Where the mesh has a texture, its image is written beside the PLY with the BOP
    `TextureFile` comment and per-vertex `texture_u/texture_v`, as BOP's YCB-V models do.
    """
    import trimesh

    path = Path(path)
    m = mesh.copy()
    v = np.asarray(m.vertices, dtype=np.float64) * 1000.0
    f = np.asarray(m.faces, dtype=np.int64)
    uv = None
    tex_name = None
    visual = m.visual
    if getattr(visual, "kind", None) == "texture" and getattr(visual, "uv", None) is not None:
        uv = np.asarray(visual.uv, dtype=np.float64)
        img = getattr(visual.material, "image", None)
        if img is None:
            img = getattr(visual.material, "baseColorTexture", None)
        if img is not None:
            tex_name = path.with_suffix(".png").name
            buf = _io.BytesIO()
            img.convert("RGB").save(buf, format="PNG")
            atomic_write_bytes(path.with_suffix(".png"), buf.getvalue())
        try:
            colors = visual.to_color().vertex_colors[:, :3]
        except Exception:  # noqa: BLE001
            colors = np.full((len(v), 3), 128, dtype=np.uint8)
    else:
        try:
            colors = np.asarray(visual.vertex_colors)[:, :3]
        except Exception:  # noqa: BLE001
            colors = np.full((len(v), 3), 128, dtype=np.uint8)
    n = np.asarray(trimesh.Trimesh(vertices=m.vertices, faces=m.faces, process=False).vertex_normals)
    header = ["ply", "format binary_little_endian 1.0"]
    if tex_name:
        header.append(f"comment TextureFile {tex_name}")
    header += [f"element vertex {len(v)}", "property float x", "property float y", "property float z",
               "property float nx", "property float ny", "property float nz",
               "property uchar red", "property uchar green", "property uchar blue"]
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("nx", "<f4"), ("ny", "<f4"), ("nz", "<f4"),
              ("red", "u1"), ("green", "u1"), ("blue", "u1")]
    if uv is not None:
        header += ["property float texture_u", "property float texture_v"]
        fields += [("texture_u", "<f4"), ("texture_v", "<f4")]
    header += [f"element face {len(f)}", "property list uchar int vertex_indices", "end_header"]
    vert = np.zeros(len(v), dtype=fields)
    vert["x"], vert["y"], vert["z"] = v[:, 0], v[:, 1], v[:, 2]
    vert["nx"], vert["ny"], vert["nz"] = n[:, 0], n[:, 1], n[:, 2]
    vert["red"], vert["green"], vert["blue"] = colors[:, 0], colors[:, 1], colors[:, 2]
    if uv is not None:
        vert["texture_u"], vert["texture_v"] = uv[:, 0], uv[:, 1]
    face = np.zeros(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    face["n"] = 3
    face["i"] = f
    data = ("\n".join(header) + "\n").encode("ascii") + vert.tobytes() + face.tobytes()
    atomic_write_bytes(path, data)


def load_ply_model(path: Path):
    """BOP PLY (mm) -> trimesh in metres, with vertex colours, or the texture where one is named."""
    import trimesh

    path = Path(path)
    if not path.is_file():
        raise AppError(f"missing model file {path}")
    try:
        mesh = trimesh.load(path, process=False, force="mesh")
    except Exception as e:  # noqa: BLE001 - any parser failure is a corrupt file to the user
        raise AppError(f"cannot read model {path}: {e}") from None
    mesh.apply_scale(0.001)
    return mesh
