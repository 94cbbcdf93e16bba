"""The object catalogue with a FIXED train/test split.

The scorer is zero-shot only if the objects it is tested on never appear in its training set.
That is decided here, once: procedural test objects use names `test_*` and seeds 10000+,
training ones `train_*` and seeds 20000+; the pybullet_data duck is the demo's novel object and
is test-only; a folder of meshes given with `--objects DIR` (e.g. the YCB subset) is train-only.
`is_training_object(name)` is the one question every training path must ask.

`materialize(spec, cache_dir)` turns a spec into an OBJ (metres, object frame, texture beside it)
in a cache folder, so the simulator, the BOP writer and the library all read the same file.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import tempfile
import xml.etree.ElementTree as ET
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.sim import procedural
from app.sim import procedural as pr

SOURCES = ("procedural", "pybullet_data", "folder")
_CACHE_VERSION = "1"
MESH_EXTS = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


@dataclass(frozen=True)
class ObjectSpec:
    """One catalogue object; `params` say how to make or find its mesh."""

    name: str
    source: str
    """'procedural' | 'pybullet_data' | 'folder'."""
    textured: bool
    symmetries: dict | None = None
    """BOP-style (`symmetries_discrete` 16-number lists / `symmetries_continuous` axis+offset, mm)
    of the object's appearance, or None when it has none (or they are unknown)."""
    params: dict = field(default_factory=dict)
    """procedural: kind, seed, style; pybullet_data: file, scale (3), rgb; folder: path, scale."""
    split: str = "train"
    """'train' or 'test'."""
    mass: float = 0.2
    """kg, for the simulator."""


# ----------------------------------------------------------------------------- fixed lists
# (name, kind, style) of the procedural test objects. Textured ones form the YCB-V-like set
# (with one can and one box whose print keeps their symmetry), plain/low-texture ones the
# LM-O-like set.
_TEST_PROCEDURAL = [
    ("test_can_label_0", "can", "label"),
    ("test_can_label_1", "can", "label"),
    ("test_can_bands_0", "can", "bands"),
    ("test_box_label_0", "box", "label"),
    ("test_box_pattern_0", "box", "pattern"),
    ("test_box_plain_0", "box", "plain"),
    ("test_bottle_label_0", "bottle", "label"),
    ("test_mug_pattern_0", "mug", "pattern"),
    ("test_blob_noise_0", "blob", "noise"),
    ("test_can_lowtex_0", "can", "lowtex"),
    ("test_box_lowtex_0", "box", "lowtex"),
    ("test_bottle_plain_0", "bottle", "plain"),
    ("test_mug_plain_0", "mug", "plain"),
    ("test_mug_lowtex_1", "mug", "lowtex"),
    ("test_blob_plain_0", "blob", "plain"),
    ("test_blob_lowtex_1", "blob", "lowtex"),
]
_TRAIN_KINDS = ("box", "can", "bottle", "mug", "blob")
_TRAIN_TEXTURED_STYLES = ("label", "pattern", "noise", "bands")
_N_TRAIN_TEXTURED_PER_KIND = 5
_N_TRAIN_PLAIN_PER_KIND = 3

# pybullet_data objects: (name, file, scale xyz, rgb or None for the file's texture, split).
_PYBULLET_DATA = [
    ("duck", "duck.obj", (0.05, 0.05, 0.05), None, "test"),
    ("pb_mug", "objects/mug.obj", (1.0, 1.0, 1.0), (0.85, 0.2, 0.2), "train"),
    ("pb_lego", "lego/lego.obj", (0.1, 0.1, 0.1), (0.95, 0.85, 0.2), "train"),
    ("pb_jenga", "jenga/jenga.obj", (0.15, 0.05, 0.03), None, "train"),
]
_PLAIN_STYLES = ("plain", "lowtex")


def _procedural_spec(name: str, kind: str, style: str, seed: int, split: str) -> ObjectSpec:
    textured = style not in _PLAIN_STYLES
    # Symmetries follow from (kind, style) alone, so listing the catalogue generates nothing.
    sym = _procedural_symmetry(kind, style)
    return ObjectSpec(name=name, source="procedural", textured=textured, symmetries=sym,
                      params={"kind": kind, "seed": seed, "style": style}, split=split,
                      mass=0.15 if kind != "box" else 0.25)


def _procedural_symmetry(kind: str, style: str) -> dict | None:
    """The same rule as app.sim.procedural.generate, without generating the mesh. Exact for
    cans and bottles; for a box it is the set of distinct extents (180 deg about x, y, z):
    one whose drawn extents nearly agree has more (`object_symmetries`)."""
    plain = style in _PLAIN_STYLES
    if kind == "box":
        return pr._sym_box(np.ones(3)) if plain else None
    if kind in ("can", "bottle"):
        if plain:
            return pr._sym_cont_z(flip=(kind == "can"))
        return pr._sym_cont_z(flip=False) if style == "bands" else None
    return None


def object_symmetries(spec: ObjectSpec) -> tuple[dict | None, dict | None]:
    """(visual, geometric) BOP-style symmetries of a catalogue object: the visual ones are what
    models_info gets (shape and print unchanged), the geometric ones ignore the print.

    A procedural box's symmetries depend on its drawn extents (two that agree within
    `procedural.BOX_SYMMETRY_TOL_M` add quarter turns), so a box is generated to read them;
    everything else follows from the spec.
    """
    if spec.source != "procedural":
        return spec.symmetries, None
    if spec.params["kind"] == "box":
        from app.sim import procedural

        po = procedural.generate("box", int(spec.params["seed"]), spec.params["style"])
        return po.visual_symmetry, po.geometric_symmetry or None
    return spec.symmetries, _procedural_symmetry(spec.params["kind"], "plain")


def _builtin_specs() -> list[ObjectSpec]:
    specs = [_procedural_spec(n, k, s, 10000 + i, "test") for i, (n, k, s) in enumerate(_TEST_PROCEDURAL)]
    seed = 20000
    for kind in _TRAIN_KINDS:
        for i in range(_N_TRAIN_TEXTURED_PER_KIND):
            style = _TRAIN_TEXTURED_STYLES[i % len(_TRAIN_TEXTURED_STYLES)]
            specs.append(_procedural_spec(f"train_{kind}_{style}_{i}", kind, style, seed, "train"))
            seed += 1
        for i in range(_N_TRAIN_PLAIN_PER_KIND):
            style = _PLAIN_STYLES[i % 2]
            specs.append(_procedural_spec(f"train_{kind}_{style}_{i}", kind, style, seed, "train"))
            seed += 1
    for name, file, scale, rgb, split in _PYBULLET_DATA:
        specs.append(ObjectSpec(name=name, source="pybullet_data", textured=rgb is None, symmetries=None,
                                params={"file": file, "scale": list(scale), "rgb": list(rgb) if rgb else None},
                                split=split, mass=0.1))
    return specs


# ----------------------------------------------------------------------------- folders
def _urdf_visual_mesh(urdf: Path) -> tuple[Path, list[float]]:
    try:
        root = ET.parse(urdf).getroot()
    except (ET.ParseError, OSError) as e:
        raise AppError(f"cannot read {urdf}: {e}; fix or remove the URDF") from None
    mesh = root.find(".//visual/geometry/mesh")
    if mesh is None or not mesh.get("filename"):
        raise AppError(f"{urdf} has no <visual><geometry><mesh filename=...>; give a mesh-based URDF")
    fn = mesh.get("filename").replace("package://", "")
    scale = [float(x) for x in (mesh.get("scale") or "1 1 1").split()]
    if len(scale) == 1:
        scale = scale * 3
    return (urdf.parent / fn).resolve(), scale


def folder_specs(objects_dir: Path | str) -> list[ObjectSpec]:
    """Training objects from a folder: `<name>.urdf` (mesh-based), `<name>/textured.obj`, or
    top-level mesh files. Raises AppError when the folder is missing or holds no objects."""
    d = Path(objects_dir)
    if not d.is_dir():
        raise AppError(f"objects folder {d} does not exist; pass a folder of meshes or URDFs with --objects")
    specs: dict[str, ObjectSpec] = {}
    for urdf in sorted(d.glob("*.urdf")):
        mesh, scale = _urdf_visual_mesh(urdf)
        specs[urdf.stem] = ObjectSpec(name=urdf.stem, source="folder", textured=True, symmetries=None,
                                      params={"path": str(mesh), "scale": scale, "urdf": str(urdf.resolve())},
                                      split="train")
    for sub in sorted(p for p in d.iterdir() if p.is_dir()):
        if sub.name in specs:
            continue
        cand = [sub / "textured.obj"] + sorted(q for q in sub.iterdir() if q.suffix.lower() in MESH_EXTS)
        cand = [c for c in cand if c.is_file()]
        if cand:
            specs[sub.name] = ObjectSpec(name=sub.name, source="folder", textured=True, symmetries=None,
                                         params={"path": str(cand[0].resolve()), "scale": [1.0, 1.0, 1.0]},
                                         split="train")
    for f in sorted(d.iterdir()):
        if f.is_file() and f.suffix.lower() in MESH_EXTS and f.stem not in specs:
            specs[f.stem] = ObjectSpec(name=f.stem, source="folder", textured=True, symmetries=None,
                                       params={"path": str(f.resolve()), "scale": [1.0, 1.0, 1.0]}, split="train")
    if not specs:
        raise AppError(f"objects folder {d} holds no meshes or URDFs (looked for *.urdf, NAME/textured.obj, "
                       f"{', '.join('*' + e for e in MESH_EXTS)})")
    builtin = {s.name for s in _builtin_specs()}
    clash = sorted(set(specs) & builtin)
    if clash:
        raise AppError(f"objects in {d} reuse built-in names {clash}; rename them")
    return list(specs.values())


# ----------------------------------------------------------------------------- public API
def list_objects(split: str = "all", textured: bool | None = None, objects_dir: Path | str | None = None) -> list[ObjectSpec]:
    """Catalogue objects of `split` ('train' | 'test' | 'all'), optionally filtered by texture.

    Objects from `objects_dir` are always training objects.
    """
    if split not in ("train", "test", "all"):
        raise ValueError(f"split must be 'train', 'test' or 'all', got {split!r}")
    specs = _builtin_specs()
    if objects_dir is not None:
        specs += folder_specs(objects_dir)
    out = [s for s in specs if split == "all" or s.split == split]
    if textured is not None:
        out = [s for s in out if s.textured == textured]
    return out


def get_object(name: str, objects_dir: Path | str | None = None) -> ObjectSpec:
    for s in list_objects("all", objects_dir=objects_dir):
        if s.name == name:
            return s
    raise AppError(f"unknown object {name!r}; see app.sim.catalog.list_objects() for the names")


def is_training_object(name: str) -> bool:
    """True unless `name` is a test object (any `test_*` name, the duck, or a built-in test spec).

    Names not in the catalogue (e.g. folder objects) count as training objects: folders are
    train-only by design.
    """
    if name.startswith("test_") or name.split("/")[-1].startswith("duck"):
        return False
    return not any(s.name == name and s.split == "test" for s in _builtin_specs())


def is_test_procedural(kind: str, seed: int, style: str) -> bool:
    """True when `app.sim.procedural.generate(kind, seed, style)` would make a catalogue TEST
    object (for code that generates procedural objects itself, e.g. training-data builders)."""
    return any(s.source == "procedural" and s.split == "test" and s.params == {"kind": kind, "seed": seed, "style": style}
               for s in _builtin_specs())


def default_cache_dir() -> Path:
    base = os.environ.get("ZEPHYR_CACHE") or os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "zephyr")
    return Path(base) / "sim_objects"


def _spec_key(spec: ObjectSpec) -> str:
    raw = json.dumps({"v": _CACHE_VERSION, **asdict(spec)}, sort_keys=True, default=str)
    return hashlib.sha1(raw.encode()).hexdigest()[:10]


def check_mesh_file(path: Path) -> None:
    """Cheap validation of a mesh file (exists, non-empty, right signature, OBJ has v and f
    records), so a bad file in a folder fails before any rendering starts."""
    path = Path(path)
    if not path.is_file():
        raise AppError(f"mesh file {path} is missing; check the objects folder")
    size = path.stat().st_size
    ext = path.suffix.lower()
    with open(path, "rb") as f:
        head = f.read(4096)
        data = head + f.read() if ext == ".obj" else head
    ok = size > 0
    if ext == ".obj":
        ok = ok and b"\nv " in b"\n" + data and b"\nf " in data and b"\x00" not in head
    elif ext == ".ply":
        ok = ok and head.startswith(b"ply")
    elif ext == ".glb":
        ok = ok and head.startswith(b"glTF")
    elif ext == ".stl":
        ok = ok and size >= 84
    if not ok:
        raise AppError(f"mesh {path} is corrupt or empty (not a valid {ext[1:].upper()} file); fix or remove it")


def _load_mesh(path: Path):
    import trimesh

    if not path.is_file():
        raise AppError(f"mesh file {path} is missing; check the objects folder")
    try:
        mesh = trimesh.load(path, force="mesh", process=False)
    except Exception as e:  # noqa: BLE001 - any parser failure is a corrupt file to the user
        raise AppError(f"cannot read mesh {path} ({type(e).__name__}: {e}); the file is corrupt or not a mesh") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or not np.all(np.isfinite(mesh.vertices)):
        raise AppError(f"mesh {path} has no valid triangles; the file is corrupt or empty")
    return mesh


def _mesh_texture(mesh) -> np.ndarray | None:
    vis = mesh.visual
    if getattr(vis, "kind", None) == "texture" and getattr(vis, "uv", None) is not None:
        img = getattr(vis.material, "image", None)
        if img is None:
            img = getattr(vis.material, "baseColorTexture", None)
        if img is not None:
            return np.asarray(img.convert("RGB"))
    return None


def materialize(spec: ObjectSpec, cache_dir: Path | str | None = None) -> Path:
    """The object's mesh as OBJ (+MTL+PNG) in metres in its object frame; made once, cached.

    Folder meshes at unit scale are used in place (their texture is beside them); everything
    else is written to `cache_dir/<name>-<hash>/<name>.obj`. A `<name>.urdf` is written beside
    cached meshes for tools that want one (PyBullet computes a convex collision hull).
    """
    if spec.source == "folder" and np.allclose(spec.params.get("scale", [1, 1, 1]), 1.0):
        path = Path(spec.params["path"])
        check_mesh_file(path)  # the full parse (app.sim.world.load_asset) raises on deeper damage
        return path
    cache = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    target = cache / f"{spec.name}-{_spec_key(spec)}"
    obj = target / f"{spec.name}.obj"
    if (target / "done").is_file() and obj.is_file():
        return obj
    try:
        cache.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{spec.name}.", dir=cache))
    except OSError as e:
        raise AppError(f"cannot write the object cache {cache}: {e.strerror or e}; set ZEPHYR_CACHE to a writable folder") from None
    try:
        from app.sim import procedural

        if spec.source == "procedural":
            po = procedural.generate(spec.params["kind"], int(spec.params["seed"]), spec.params["style"])
            procedural.export_obj(po.mesh, po.texture, tmp, spec.name)
        elif spec.source in ("pybullet_data", "folder"):
            if spec.source == "pybullet_data":
                import pybullet_data

                src = Path(pybullet_data.getDataPath()) / spec.params["file"]
            else:
                src = Path(spec.params["path"])
            mesh = _load_mesh(src)
            mesh.apply_transform(np.diag(list(spec.params.get("scale", [1, 1, 1])) + [1.0]))
            tex = _mesh_texture(mesh)
            rgb = spec.params.get("rgb")
            if tex is None or rgb is not None:
                col = np.asarray(rgb if rgb is not None else (0.6, 0.6, 0.6)) * 255
                tex = np.broadcast_to(col.astype(np.uint8), (16, 16, 3)).copy()
                import trimesh
                from PIL import Image

                mesh.visual = trimesh.visual.TextureVisuals(uv=np.full((len(mesh.vertices), 2), 0.5),
                                                            image=Image.fromarray(tex))
            procedural.export_obj(mesh, tex, tmp, spec.name)
        else:
            raise AppError(f"object {spec.name}: unknown source {spec.source!r}; use one of {SOURCES}")
        _write_urdf(tmp / f"{spec.name}.urdf", f"{spec.name}.obj", spec.mass)
        (tmp / "done").write_text("ok\n")
        if target.exists():
            shutil.rmtree(target, ignore_errors=True)
        try:
            os.replace(tmp, target)
        except OSError:  # another process won the race; use its copy
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return obj


def _write_urdf(path: Path, mesh_file: str, mass: float) -> None:
    path.write_text(
        f"""<?xml version="1.0"?>
<robot name="{re.sub(r'[^A-Za-z0-9_]', '_', path.stem)}">
  <link name="base_link">
    <contact><lateral_friction value="0.8"/></contact>
    <inertial><origin xyz="0 0 0"/><mass value="{mass}"/><inertia ixx="1e-4" ixy="0" ixz="0" iyy="1e-4" iyz="0" izz="1e-4"/></inertial>
    <visual><origin xyz="0 0 0"/><geometry><mesh filename="{mesh_file}"/></geometry></visual>
    <collision><origin xyz="0 0 0"/><geometry><mesh filename="{mesh_file}"/></geometry></collision>
  </link>
</robot>
"""
    )


# ----------------------------------------------------------------------------- extra objects
def export_procedural_objects(out_dir: Path | str, kinds: tuple[str, ...] = ("can", "bottle", "box"),
                              style: str = "label", per_kind: int = 8, seed: int = 30000) -> list[Path]:
    """More procedural TRAINING objects, written as `OUT/NAME/NAME.obj` for `synth --objects OUT`.

    The catalogue holds two label-style objects per kind; the scorer's hardest unseen cases are
    labelled cans and bottles turned about their axis, where only the print tells the truth
    apart, so run 15 trained with 24 more (`x{style}_{kind}_{i}`, seeds `seed` upward, one per
    object). A (kind, seed, style) of a catalogue test object is refused.
    """
    bad = [k for k in kinds if k not in procedural.KINDS]
    if bad or style not in procedural.STYLES:
        raise AppError(f"kinds must be among {procedural.KINDS} and style among {procedural.STYLES}; "
                       f"got kinds {list(kinds)}, style {style!r}")
    out, paths, s = Path(out_dir), [], int(seed)
    for kind in kinds:
        for i in range(int(per_kind)):
            if is_test_procedural(kind, s, style):
                taken = [sp.params["seed"] for sp in _builtin_specs() if sp.source == "procedural" and sp.split == "test"]
                raise AppError(f"seed {s} makes the test object {kind}/{style}; choose seeds outside "
                               f"{min(taken)}-{max(taken)}")
            name = f"x{style}_{kind}_{i}"
            po = procedural.generate(kind, s, style)
            paths.append(procedural.export_obj(po.mesh, po.texture, out / name, name))
            s += 1
    return paths

