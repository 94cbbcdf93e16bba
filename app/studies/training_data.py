"""Training data for the scorer: samples (`app.scoring.samples`) made from images of TRAINING objects.

What one sample is: one (image, object) pair with H hypotheses (always one ground-truth-like,
then perturbed ground truth from near to far, plus PPF hypotheses when asked for), their ADD /
ADD-S errors in metres, and a fixed seeded subset of P model points. Samples are cached on disk
(one small .npz each: the raw RGB-D arrays, not the features) so that every epoch can redo the
augmentations (colour jitter, joint colour jitter, depth noise) and the features cheaply.

Where images come from:
* `--data DIR`: a cache folder written by this module, or a BOP dataset (e.g. `python -m app
  synth --preset train`); BOP images are turned into samples on first use. Only objects that
  the simulator's catalogue calls training objects are used when the catalogue is present.
* `--generate N`: N scenes rendered here with the ray-casting test-scene renderer
  (`app.studies.hypothesis_scenes.render_scene`) around procedural objects of `app.sim.procedural`
  (or meshes of `--objects DIR`), with seeds in a range reserved for training
  (`TRAIN_SEED_BASE`); the held-out objects for ablations use `TEST_SEED_BASE`.

Split: the last `val_fraction` of the images of every object are the validation set (seen
objects, unseen images); test objects never enter a training cache.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.bop.dataset import BopDataset
from app.bop.io import symmetries_from_bop
from app.core.errors import AppError
from app.core.io import atomic_dir, atomic_write_json
from app.core.types import SOURCE_PPF, SOURCE_SIFT, CameraIntrinsics, ObjectModel, RGBDFrame
from app.estimation.config import EstimatorConfig, PPFConfig
from app.estimation.estimator import active_sources, generate_hypotheses
from app.geometry.pose_error import adds_or_add_torch
from app.hypotheses.align import align_to_depth
from app.hypotheses.ppf import ppf_hypotheses
from app.hypotheses.ppf_model import build_ppf_model
from app.library.mesh import load_mesh, mesh_diameter, sample_model_points
from app.scoring.samples import (
    Sample,
    cache_folders,
    load_objects,
    load_samples,
    perturbed_poses,
    save_object,
    save_sample,
)
from app.sim.procedural import generate
from app.studies.bop_runner import prepare_library
from app.studies.hypothesis_scenes import render_scene

TRAIN_SEED_BASE = 100_000
"""Procedural objects with seeds from here are training objects (disjoint from TEST_SEED_BASE)."""
TEST_SEED_BASE = 200_000
KIND_STYLES = [
    ("box", "label"),
    ("can", "label"),
    ("bottle", "pattern"),
    ("mug", "noise"),
    ("blob", "pattern"),
    ("box", "lowtex"),
    ("can", "plain"),
    ("blob", "noise"),
    ("box", "pattern"),
    ("can", "bands"),
    ("bottle", "lowtex"),
    ("mug", "label"),
]
CACHE_VERSION = 1
TRAIN_PPF = PPFConfig(ref_step=10)
"""PPF for training hypotheses: every 10th scene point as a reference instead of every 5th,
3x faster (0.3 vs 0.7-1.2 s per object at 640x480) with the same kind of wrong poses."""


# ----------------------------------------------------------------------------- objects
@dataclass
class TrainObject:
    name: str
    model: ObjectModel
    mesh: object = field(repr=False, default=None)


def procedural_objects(n: int, seed_base: int) -> list[TrainObject]:
    """n procedural objects (kinds and styles cycled) with seeds seed_base, seed_base + 1, ..."""
    out = []
    for i in range(n):
        kind, style = KIND_STYLES[i % len(KIND_STYLES)]
        po = generate(kind, seed_base + i, style)
        sp = sample_model_points(po.mesh, seed=i)
        name = f"{kind}_{style}_{seed_base + i}"
        model = ObjectModel(
            name,
            sp.points,
            sp.normals,
            sp.colors,
            mesh_diameter(po.mesh),
            symmetries=symmetries_from_bop(po.visual_symmetry or {}),
            has_color=sp.has_color,
        )
        out.append(TrainObject(name, model, po.mesh))
    return out


def mesh_objects(folder: Path) -> list[TrainObject]:
    """Objects from a folder of meshes (OBJ/PLY/GLB/OFF) or an object library (NAME/manifest.json)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise AppError(f"--objects {folder} is not a folder; give a folder of meshes or an object library")
    paths = sorted(p for p in folder.rglob("*") if p.suffix.lower() in (".obj", ".ply", ".glb", ".off"))
    if not paths:
        raise AppError(f"no meshes (.obj/.ply/.glb/.off) under {folder}")
    out = []
    for i, p in enumerate(paths):
        mesh = load_mesh(p)
        sp = sample_model_points(mesh, seed=i)
        name = p.parent.name if p.stem == "mesh" else p.stem
        out.append(
            TrainObject(
                name,
                ObjectModel(
                    name,
                    sp.points,
                    sp.normals,
                    sp.colors,
                    mesh_diameter(mesh),
                    has_color=sp.has_color,
                    mesh_path=str(p),
                ),
                mesh,
            )
        )
    return out


def align_samples(samples: list[Sample], models: dict[str, ObjectModel], iterations: int, progress: bool = False) -> int:
    """Move every sample's hypotheses onto its observed surface as the estimator does before
    rating (`EstimatorConfig.rating.align_iterations`), in place, and recompute their errors, so the
    scorer learns on what it will see. Returns the number of hypotheses aligned."""
    from tqdm import tqdm

    if iterations <= 0:
        return 0
    n = 0
    for s in tqdm(samples, desc="aligning hypotheses", disable=not progress):
        m = models[s.obj]
        T = align_to_depth(s.depth, s.K, m.points, m.normals, s.T_hyps, iterations)
        s.T_hyps = T.astype(s.T_hyps.dtype)
        s.errors = adds_or_add_torch(m, T, s.T_gt).astype(s.errors.dtype)
        n += len(T)
    return n


def _point_subset(n_model: int, n: int, rng: np.random.Generator) -> np.ndarray:
    if n_model <= n:
        return np.arange(n_model)
    return np.sort(rng.choice(n_model, n, replace=False))


def generate_cache(
    out: Path,
    n_images: int,
    seed: int,
    hyps_per_image: int,
    points: int,
    objects_dir: Path | None = None,
    n_objects: int = 24,
    val_fraction: float = 0.15,
    seed_base: int = TRAIN_SEED_BASE,
    size: tuple[int, int] = (320, 240),
    progress: bool = True,
) -> Path:
    """Render n_images scenes (one target object each) and write a sample cache to `out`."""
    from tqdm import tqdm

    if n_images < 2:
        raise AppError("--generate needs at least 2 images (one for validation)")
    objs = mesh_objects(objects_dir) if objects_dir else procedural_objects(n_objects, seed_base)
    rng = np.random.default_rng(seed)
    with atomic_dir(Path(out), overwrite=True) as tmp:
        for o in objs:
            save_object(o.name, o.model, tmp)
        per_obj: dict[str, int] = {}
        assign = [i % len(objs) for i in range(n_images)]
        n_per = {j: assign.count(j) for j in set(assign)}
        for i in tqdm(range(n_images), desc="rendering training scenes", disable=not progress):
            o = objs[assign[i]]
            k = per_obj.get(o.name, 0)
            per_obj[o.name] = k + 1
            is_val = (
                k >= n_per[assign[i]] - max(1, round(val_fraction * n_per[assign[i]]))
                if n_per[assign[i]] > 1
                else False
            )
            sc = render_scene(
                o.mesh,
                seed=int(rng.integers(2**31)),
                width=size[0],
                height=size[1],
                n_distractors=int(rng.integers(1, 5)),
                distance=float(rng.uniform(0.35, 0.75)),
                depth_noise=float(rng.uniform(0.0, 0.002)),
            )
            if sc.visible_fraction < 0.1:
                sc = render_scene(
                    o.mesh, seed=int(rng.integers(2**31)), width=size[0], height=size[1], n_distractors=1, distance=0.5
                )
            T = perturbed_poses(sc.T_cam_obj, hyps_per_image, o.model.diameter, rng)
            err = adds_or_add_torch(o.model, T, sc.T_cam_obj)
            s = Sample(
                sc.frame.rgb,
                sc.frame.depth,
                sc.frame.K,
                T,
                err.astype(np.float32),
                sc.T_cam_obj,
                o.name,
                _point_subset(len(o.model.points), points, rng),
                f"gen/{i}",
                bool(is_val),
            )
            save_sample(s, tmp, i)
        atomic_write_json(
            tmp / "cache.json",
            {
                "version": CACHE_VERSION,
                "kind": "generated",
                "n_images": n_images,
                "seed": seed,
                "hypotheses_per_image": hyps_per_image,
                "points": points,
                "objects": [o.name for o in objs],
                "objects_source": str(objects_dir) if objects_dir else f"app.sim.procedural seeds {seed_base}+",
                "val_fraction": val_fraction,
                "image_size": list(size),
            },
        )
    return Path(out)


def _val_scenes(scene_ids: list[int], val_fraction: float, seed: int) -> set[int]:
    """Whole scenes go to validation: the images of one scene show the same layout from
    nearby viewpoints, so splitting inside a scene would validate on near-copies."""
    if len(scene_ids) < 2 or val_fraction <= 0:
        return set()
    n = min(len(scene_ids) - 1, max(1, int(round(val_fraction * len(scene_ids)))))
    rng = np.random.default_rng(seed + 7)
    return {int(x) for x in rng.choice(sorted(scene_ids), n, replace=False)}


def object_names(root: Path) -> dict[int, str]:
    """obj_id -> catalogue name from the simulator's objects.json (names are unique across
    datasets, obj_ids are not); obj_XXXXXX where a dataset has none."""
    p = Path(root) / "objects.json"
    if not p.is_file():
        return {}
    try:
        return {int(k): str(v["name"]) for k, v in json.loads(p.read_text()).items() if "name" in v}
    except (ValueError, KeyError, TypeError, AttributeError):
        return {}


def _object_name(ds, names: dict[int, str], obj_id: int) -> str:
    """The sample name of a dataset object: catalogue name, else models_info's, else obj_XXXXXX."""
    return names.get(obj_id, ds.models_info.get(obj_id, {}).get("name", f"obj_{obj_id:06d}"))


def _training_items(ds, split: str, max_images: int | None) -> list:
    is_train = None
    try:
        from app.sim.catalog import is_training_object as is_train  # type: ignore
    except ImportError:
        pass
    names = object_names(ds.root)
    items = []
    for sid in ds.scene_ids(split):
        for im in ds.image_ids(split, sid):
            for g in ds.gt(split, sid, im):
                if g.visib_fract is not None and g.visib_fract < 0.1:
                    continue
                if is_train is not None and not is_train(_object_name(ds, names, g.obj_id)):
                    continue
                items.append((sid, im, g))
    if max_images:
        keys = set(sorted({(s, i) for s, i, _ in items})[:max_images])
        items = [it for it in items if (it[0], it[1]) in keys]
    return items


def _bop_split(root: Path) -> str:
    splits = [s for s in ("train", "train_pbr", "val", "test") if (Path(root) / s).is_dir()]
    if not splits:
        raise AppError(f"{root} has no train/ train_pbr/ val/ or test/ split folder; is it a BOP dataset?")
    return splits[0]


def real_hypotheses(frame, obj, n_ppf: int, n_sift: int, rng: np.random.Generator, seed: int = 0) -> np.ndarray:
    """(K, 4, 4) hypotheses of the estimator's own generators for one training sample: the
    top `n_ppf` PPF poses and `n_sift` random SIFT poses (the set the scorer ranks at test time:
    flips, poses slid along a face, poses on the wrong object)."""
    cfg = EstimatorConfig(seed=seed, ppf=TRAIN_PPF)
    sources = active_sources(obj, ("ppf", "sift") if n_sift > 0 else ("ppf",))
    hyps = generate_hypotheses(frame, obj, sources, cfg, {})
    out = []
    ppf = np.flatnonzero(hyps.source == SOURCE_PPF)
    if n_ppf > 0 and len(ppf):
        out.append(hyps.T_cam_obj[ppf[np.argsort(-hyps.scores[ppf], kind="stable")[:n_ppf]]])
    sift = np.flatnonzero(hyps.source == SOURCE_SIFT)
    if n_sift > 0 and len(sift):
        out.append(hyps.T_cam_obj[np.sort(rng.choice(sift, min(n_sift, len(sift)), replace=False))])
    return np.concatenate(out) if out else np.zeros((0, 4, 4))


def cache_from_bop(
    root: Path,
    out: Path,
    seed: int,
    hyps_per_image: int,
    points: int,
    max_images: int | None = None,
    val_fraction: float = 0.15,
    progress: bool = True,
    real: tuple[int, int] | None = None,
    library_dir: Path | None = None,
    part: tuple[int, int] = (0, 1),
) -> Path:
    """Samples from a BOP dataset of training objects (every GT instance with >= 10 % visible).

    Each sample gets `hyps_per_image` perturbed ground-truth poses (index 0 ground-truth-like);
    with `real = (n_ppf, n_sift)` also the estimator's own PPF / SIFT hypotheses, generated
    with the objects of the library at `library_dir` (registered by `register_training_library`).
    `part = (i, n)`: only every n-th scene from the i-th, so n processes can share the work.
    """
    from tqdm import tqdm

    ds = BopDataset(root)
    split = _bop_split(root)
    rng = np.random.default_rng(seed + 1000 * part[0])
    models: dict[int, ObjectModel] = {}
    names = object_names(root)
    items = _training_items(ds, split, max_images)
    val = _val_scenes(sorted({sid for sid, _, _ in items}), val_fraction, seed)
    scenes = sorted({sid for sid, _, _ in items})[part[0]::part[1]]
    items = [it for it in items if it[0] in set(scenes)]
    lib = None
    if real is not None:
        from app.library import ObjectLibrary

        if library_dir is None:
            raise AppError("real hypotheses need the registered training objects (library_dir)")
        lib = ObjectLibrary(library_dir)
    lib_objs: dict[int, object] = {}
    frame_key, frame = None, None
    with atomic_dir(Path(out), overwrite=True) as tmp:
        n = 0
        for sid, im, g in tqdm(items, desc=f"samples from {Path(root).name}", disable=not progress):
            name = _object_name(ds, names, g.obj_id)
            if g.obj_id not in models:
                mesh = ds.load_model_mesh(g.obj_id)
                sp = sample_model_points(mesh, seed=g.obj_id)
                models[g.obj_id] = ObjectModel(
                    name,
                    sp.points,
                    sp.normals,
                    sp.colors,
                    ds.diameter(g.obj_id),
                    symmetries=ds.symmetries(g.obj_id),
                    has_color=sp.has_color,
                )
                save_object(name, models[g.obj_id], tmp)
            m = models[g.obj_id]
            if frame_key != (sid, im):
                frame_key, frame = (sid, im), ds.load_frame(split, sid, im)
            T = perturbed_poses(g.T_cam_obj, hyps_per_image, m.diameter, rng)
            if lib is not None:
                if g.obj_id not in lib_objs:
                    from app.studies.bop_runner import library_name

                    lib_objs[g.obj_id] = lib.load(library_name(g.obj_id))
                extra = real_hypotheses(frame, lib_objs[g.obj_id], real[0], real[1], rng, seed)
                T = np.concatenate([T, extra])
            err = adds_or_add_torch(m, T, g.T_cam_obj)
            s = Sample(
                frame.rgb,
                frame.depth,
                frame.K,
                T,
                err.astype(np.float32),
                g.T_cam_obj,
                name,
                _point_subset(len(m.points), points, rng),
                f"{sid}/{im}",
                sid in val,
            )
            save_sample(s, tmp, n)
            n += 1
        if n == 0 and part[1] == 1:
            raise AppError(f"no usable training instances in {root} (all hidden, or no training objects)")
        atomic_write_json(
            tmp / "cache.json",
            {
                "version": CACHE_VERSION,
                "kind": "bop",
                "source": str(root),
                "split": split,
                "n_samples": n,
                "seed": seed,
                "hypotheses_per_image": hyps_per_image,
                "real_hypotheses": list(real) if real else None,
                "points": points,
                "part": list(part),
                "val_scenes": sorted(val),
            },
        )
    return Path(out)


def register_training_library(root: Path, library_dir: Path, pool=None, progress: bool = True) -> Path:
    """Register the dataset's training objects (PPF table and SIFT views, no grasps) so the
    estimator's generators can make hypotheses on the training images; with a `pool` (anything
    with `workers` and `map(fn, items)`, e.g. `app.studies.parallel.WorkerPool`) one share
    of the objects per worker."""
    ds = BopDataset(root)
    obj_ids = sorted({g.obj_id for _, _, g in _training_items(ds, _bop_split(root), None)})
    if pool is None:
        _register_ids(root, library_dir, obj_ids, progress)
    else:
        n = pool.workers
        pool.map(_register_part, [(root, library_dir, obj_ids[i::n], False) for i in range(n)],
                 desc="registering training objects" if progress else None)
    return Path(library_dir)


def _register_part(args: tuple) -> None:
    _register_ids(*args)


def _register_ids(root: Path, library_dir: Path, obj_ids: list[int], progress: bool) -> None:
    import torch as _torch

    _torch.set_num_threads(1)
    prepare_library(BopDataset(root), obj_ids, Path(library_dir), progress=progress, skip=("grasps",))


def _cache_part(args: tuple) -> Path:
    import torch as _torch

    _torch.set_num_threads(1)
    root, out, seed, hyps, points, real, library_dir, part, progress = args
    return cache_from_bop(root, out, seed, hyps, points, real=real, library_dir=library_dir, part=part,
                          progress=progress)


def build_bop_cache(root: Path, target: Path, seed: int, hyps_per_image: int, points: int,
                    real: tuple[int, int] | None = None, pool=None, progress: bool = True) -> list[Path]:
    """`cache_from_bop`, with a `pool` (see `register_training_library`) as one cache part per
    worker (scenes split between them); with real hypotheses the training objects are
    registered first into ROOT/library. The parts' random streams depend on the number of
    parts, so a conversion is reproducible for a given number of workers."""
    target = Path(target)
    library_dir = Path(root) / "library" if real else None
    if real:
        register_training_library(root, library_dir, pool, progress)
    if pool is None:
        return [cache_from_bop(root, target, seed, hyps_per_image, points, real=real, library_dir=library_dir,
                               progress=progress)]
    n = pool.workers
    jobs = [(root, target / f"part_{i}", seed, hyps_per_image, points, real, library_dir, (i, n), False)
            for i in range(n)]
    parts = pool.map(_cache_part, jobs, desc=f"samples from {Path(root).name}" if progress else None)

    atomic_write_json(target / "parts.json", {"parts": [p.name for p in parts]})
    return parts


def open_data(
    path: Path, cache_root: Path, seed: int, hyps_per_image: int, points: int, progress: bool = True,
    real: tuple[int, int] | None = None, pool=None,
) -> tuple[list[Sample], dict[str, ObjectModel], dict]:
    """A cache folder as is, or a BOP dataset converted once into `cache_root/NAME` (with the
    estimator's own hypotheses when `real = (n_ppf, n_sift)`, over the `pool`'s workers)."""
    path = Path(path)
    if not path.is_dir():
        raise AppError(f"--data {path} is not a folder; give a sample cache or a BOP dataset")
    if not (path / "cache.json").is_file() and not (path / "parts.json").is_file():
        if not (path / "models").is_dir():
            raise AppError(f"{path} is neither a sample cache (cache.json) nor a BOP dataset (models/)")
        tag = f"_ppf{real[0]}_sift{real[1]}" if real else ""
        target = Path(cache_root) / f"{path.name}_h{hyps_per_image}{tag}_p{points}_s{seed}"
        if not (target / "cache.json").is_file() and not (target / "parts.json").is_file():
            build_bop_cache(path, target, seed, hyps_per_image, points, real=real, pool=pool, progress=progress)
        path = target
    folders = cache_folders(path)
    samples, models = [], {}
    for f in folders:
        samples += load_samples(f)
        models.update(load_objects(f))
    meta = json.loads((folders[0] / "cache.json").read_text())
    meta["n_samples"] = len(samples)
    return samples, models, meta


def add_ppf_hypotheses(src: Path, out: Path, n_ppf: int, progress: bool = True) -> Path:
    """A copy of cache `src` whose samples keep their first H - n_ppf hypotheses (the
    ground-truth-like one and perturbed ones) and get the top n_ppf PPF hypotheses
    (app.hypotheses.ppf, the estimator's generator) instead of the rest: plausible wrong poses
    (flipped, slid along a face) that random perturbations rarely make."""
    from tqdm import tqdm

    src, out = Path(src), Path(out)
    models = load_objects(src)
    samples = load_samples(src)
    meta = json.loads((src / "cache.json").read_text())
    ppf_models = {}
    n_added = []
    with atomic_dir(out, overwrite=True) as tmp:
        for name, m in models.items():
            save_object(name, m, tmp)
        for i, s in enumerate(tqdm(samples, desc="PPF hypotheses", disable=not progress)):
            m = models[s.obj]
            if s.obj not in ppf_models:
                ppf_models[s.obj] = build_ppf_model(m)
            h, w = s.depth.shape
            frame = RGBDFrame(s.rgb, s.depth, CameraIntrinsics.from_K(s.K, w, h))
            hyps = ppf_hypotheses(frame, ppf_models[s.obj], m, top_k=n_ppf)
            keep = len(s.T_hyps) - len(hyps)
            T = np.concatenate([s.T_hyps[:keep], hyps.T_cam_obj]) if len(hyps) else s.T_hyps
            err = adds_or_add_torch(m, T, s.T_gt).astype(np.float32)
            n_added.append(len(hyps))
            save_sample(Sample(s.rgb, s.depth, s.K, T, err, s.T_gt, s.obj, s.point_idx, s.image_key, s.is_val), tmp, i)
        atomic_write_json(tmp / "cache.json", {**meta, "ppf_hypotheses_per_image": n_ppf, "derived_from": str(src),
                                               "mean_ppf_added": float(np.mean(n_added)) if n_added else 0.0})
    return out
