"""Run the estimator on every target of a BOP dataset and write the BOP results CSV.

Resumable and safe to interrupt: after each image the whole CSV is rewritten to a temporary
file and renamed over the output (`save_results_csv` is atomic), so the file on disk is always
a complete, valid CSV of the images done so far; a rerun skips those images. The CSV holds
whole-image wall times (from the loaded frame to the last estimate, as BOP asks). A sidecar
`OUT.stages.json` keeps per-image stage timings (SIFT, PPF, projection, scoring, ICP) and
hypothesis counts for the benchmark report; it is rewritten the same way.
"""

from __future__ import annotations

import json
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from app.bop import BopDataset, ResultRow, load_results_csv, save_results_csv
from app.core.errors import AppError
from app.core.io import atomic_write_json
from app.estimation.config import EstimatorConfig
from app.estimation.estimator import estimate_pose
from app.estimation.scene_estimate import for_each_object, object_cost
from app.geometry.scene import Scene
from app.library import ObjectLibrary
from app.registration import register_object
from app.studies.parallel import WorkerLost


def library_name(obj_id: int) -> str:
    """Name of a BOP object in the object library."""
    return f"obj_{obj_id:06d}"


def result_score(est) -> float:
    """The CSV's score: the calibrated confidence, or the rater's score where there is none."""
    return float(est.score if est.confidence is None else est.confidence)


def stages_path(out: Path) -> Path:
    return Path(out).with_suffix(".stages.json")


@dataclass
class RunSummary:
    out: Path
    method: str
    n_images: int
    n_images_skipped: int
    n_rows: int
    n_failed: int
    """Targets where the estimator returned nothing."""
    seconds: float
    stage_seconds: dict = field(default_factory=dict)
    """Mean seconds per image of each stage, over the images run now and before."""


def prepare_library(ds: BopDataset, obj_ids: list[int], library_dir: Path, seed: int = 0, progress: bool = True,
                    skip: tuple[str, ...] = ()):
    """An `ObjectLibrary` holding every object in `obj_ids`, registering the missing ones from
    the dataset's models (PLY in mm, symmetries from models_info)."""
    lib = ObjectLibrary(library_dir)
    missing = [o for o in obj_ids if library_name(o) not in lib]
    targets_file = ds.root / "test_targets_bop19.json"
    for obj_id in missing:  # all checked before the first (slow) registration
        if obj_id not in ds.models_info:
            raise AppError(f"object {obj_id} is a target of {ds.root} but has no entry in "
                           f"{ds.root / ds.models_dir / 'models_info.json'}; add its model, or drop the object "
                           f"from the targets ({targets_file})")
        if not ds.model_path(obj_id).is_file():
            raise AppError(f"object {obj_id} is a target of {ds.root} but has no model {ds.model_path(obj_id)}; "
                           f"add the model, or drop the object from the targets ({targets_file})")
    for obj_id in obj_ids:
        name = library_name(obj_id)
        if name not in lib:
            register_object(ds.model_path(obj_id), name, library_dir, symmetries=ds.symmetries(obj_id), seed=seed,
                            progress=progress, units="mm", skip=skip)
    return lib


def _default_estimator():
    return estimate_pose


@dataclass
class ImageResult:
    rows: list[ResultRow]
    record: dict
    """The image's entry in OUT.stages.json."""
    n_failed: int


def estimate_image(ds: BopDataset, split: str, scene_id: int, im_id: int, obj_counts: dict[int, int],
                   get_object: Callable, estimator, method: str, scorer, config, on_estimate: Callable | None = None,
                   index: int = 0, multi: Callable | None = None) -> ImageResult:
    """Every target object of one image (`obj_counts`: object id -> inst_count): its rows and
    timings. The in-process loop and the Ray workers both run this, so the two paths cannot
    drift apart. `multi` (`estimate_poses`): used for objects with several instances."""
    frame = Scene(ds.load_frame(split, scene_id, im_id))  # shared by every object of the image
    gts = ds.gt(split, scene_id, im_id) if ("oracle" in method or on_estimate is not None) else []
    objs = {o: get_object(o) for o in obj_counts}
    t0 = time.perf_counter()
    frame.check_depth()

    def gt_of(obj_id: int):
        cand = [g for g in gts if g.obj_id == obj_id]
        return max(cand, key=lambda g: -1.0 if g.visib_fract is None else g.visib_fract).T_cam_obj if cand else None

    def one(obj_id: int) -> list:
        gt_T = gt_of(obj_id) if "oracle" in method else None
        n_inst = obj_counts[obj_id]
        if multi is not None and n_inst > 1:
            return multi(frame, objs[obj_id], method, n_inst, scorer=scorer, config=config, gt_T_cam_obj=gt_T,
                         require_found=False)
        est = estimator(frame, objs[obj_id], method, scorer=scorer, config=config, gt_T_cam_obj=gt_T)
        return [] if est is None else [est]

    order = sorted(objs)
    per_object = for_each_object(order, one, getattr(config, "threads", 1), lambda o: object_cost(objs[o]))
    ests = []
    stage_sum: dict[str, float] = defaultdict(float)
    n_hyps = 0
    n_failed = 0
    for obj_id, found in zip(order, per_object, strict=True):
        if not found:
            n_failed += 1
            continue
        for est in found:
            if on_estimate is not None:  # in this thread and in order: the recorder is not thread-safe
                on_estimate(frame, objs[obj_id], est, gt_of(obj_id), index)
            ests.append((obj_id, est))
            for k, v in est.timings_s.items():
                if k != "replayed":
                    stage_sum[k] += float(v)
        n_hyps += len(found[0].hypotheses)
    # Stages an estimator served from a cache (the benchmark shares hypotheses between
    # methods) report their original cost as "replayed"; the CSV shows a cold run's time.
    elapsed = time.perf_counter() - t0 + sum(float(e.timings_s.get("replayed", 0.0)) for _, e in ests)
    rows = [ResultRow(scene_id, im_id, o, result_score(e), np.asarray(e.T_cam_obj, dtype=np.float64), elapsed)
            for o, e in ests]
    record = {"time": elapsed, "stages": dict(stage_sum), "n_hypotheses": n_hyps, "n_rows": len(ests)}
    return ImageResult(rows, record, n_failed)


_WORKER_OBJECTS: dict[tuple[str, int], object] = {}
"""Library objects a worker process has loaded, kept across the jobs it runs (the benchmark
sends one job per method and chunk of images, all on the same library)."""


@dataclass
class _ImageJob:
    """One run's images as a job for `app.studies.parallel.WorkerPool`: sent once to each
    worker, which opens the dataset and loads library objects on first use and keeps them."""

    dataset: str
    split: str
    method: str
    estimator: Callable
    scorer: object
    config: object
    library_dir: str
    get_object: Callable | None = None
    multi: Callable | None = None
    _ds: BopDataset | None = field(default=None, repr=False)

    def _object(self, obj_id: int):
        key = (self.library_dir, obj_id)
        if key not in _WORKER_OBJECTS:
            from app.library import ObjectLibrary

            _WORKER_OBJECTS[key] = ObjectLibrary(Path(self.library_dir)).load(library_name(obj_id))
        return _WORKER_OBJECTS[key]

    def __call__(self, item: tuple) -> ImageResult:
        scene_id, im_id, obj_ids = item
        if self._ds is None:
            self._ds = BopDataset(self.dataset)
        return estimate_image(self._ds, self.split, scene_id, im_id, obj_ids, self.get_object or self._object,
                              self.estimator, self.method, self.scorer, self.config, multi=self.multi)


def _run_on_pool(pool, job: _ImageJob, todo: list, by_image: dict, rows: list, stages: dict, out: Path,
                 progress: bool) -> tuple[list[ResultRow], int]:
    """The images of `todo` on the pool's workers. After each finished image the CSV and the
    stages file are rewritten with every image finished so far, in `todo` order (so a complete
    run writes what the in-process loop writes); a rerun skips them as it skips its own."""
    base_rows, base_images = list(rows), dict(stages["images"])
    done: dict[int, ImageResult] = {}
    items = [(s, i, dict(by_image[(s, i)])) for s, i in todo]
    try:
        for j, res in pool.imap(job, items, desc=f"bop {job.method}" if progress else None):
            done[j] = res
            order = sorted(done)
            rows = base_rows + [r for k in order for r in done[k].rows]
            stages["images"] = {**base_images, **{f"{todo[k][0]}_{todo[k][1]}": done[k].record for k in order}}
            save_results_csv(out, rows)
            atomic_write_json(stages_path(out), stages)
    except WorkerLost as e:
        raise WorkerLost(f"{e}; {out} keeps the {len(base_images) + len(done)} images finished, rerun the same "
                         "command to resume") from None
    return rows, sum(r.n_failed for r in done.values())


def run_bop(
    dataset: Path | str,
    method: str,
    out: Path | str,
    split: str = "test",
    library_dir: Path | str | None = None,
    limit: int | None = None,
    overwrite: bool = False,
    config=None,
    scorer=None,
    estimator: Callable | None = None,
    get_object: Callable[[int], object] | None = None,
    seed: int = 0,
    progress: bool = True,
    on_estimate: Callable | None = None,
    pool=None,
    instances: bool = True,
) -> RunSummary:
    """Estimate every target of `dataset`/`split` with `method` into the CSV `out`.

    `estimator(frame, obj, method, scorer=, config=, gt_T_cam_obj=) -> PoseEstimate | None`
    (default: `app.estimation.estimator.estimate_pose`); `get_object(obj_id)` gives the object
    (default: the library at `library_dir`, default DATASET/library, filled from the dataset's
    models on first use). `limit`: only the first N target images. `on_estimate(frame, obj, est,
    gt_T_cam_obj, image_index)`, when given, sees every estimate (the `--record` recorder).
    `pool` (an `app.studies.parallel.WorkerPool`): estimate the images on its workers, which
    load the objects from the library themselves (or call an injected `get_object`); the
    estimator, scorer and config are sent to them, so they must pickle.
    The objects of an image run on `config.threads` threads (`for_each_object`); on a pool,
    one per worker. `instances`: for a target with inst_count n > 1, n poses, one per instance, found or not, as
    the count is given (`estimate_poses(require_found=False)`; the default estimator only). The CSV's score is the calibrated
    confidence where the rater has one (else the rater's score), so BOP's ranking of a
    target's estimates and any threshold on it mean the same thing in every image.
    """
    from tqdm import tqdm

    if pool is not None and on_estimate is not None:
        raise AppError("--record sees the estimates in this process; run it with --workers 1")
    t_start = time.perf_counter()
    out = Path(out)
    ds = BopDataset(dataset)
    targets = ds.targets(split)
    if not targets:
        raise AppError(f"{ds.root} has no targets in split '{split}' (no test_targets_bop19.json and no ground truth)")
    by_image: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in targets:
        by_image[(t.scene_id, t.im_id)][t.obj_id] = t.inst_count
    images = sorted(by_image)
    if limit is not None:
        images = images[: max(int(limit), 0)]

    rows: list[ResultRow] = []
    stages: dict = {"method": method, "dataset": str(ds.root), "split": split, "images": {}}
    sp = stages_path(out)
    if out.exists() and not overwrite:
        rows = load_results_csv(out)
        if sp.is_file():
            prev = json.loads(sp.read_text())
            if prev.get("method") != method:
                raise AppError(
                    f"{out} holds results of method '{prev.get('method')}', not '{method}'; "
                    "choose another --out or pass --overwrite"
                )
            stages["images"] = prev.get("images", {})
    done = {(r.scene_id, r.im_id) for r in rows} | {tuple(int(x) for x in k.split("_")) for k in stages["images"]}
    todo = [k for k in images if k not in done]
    for scene_id, im_id in todo:  # a target without its image fails now, not after hours of work
        if im_id not in ds.scene_camera(split, scene_id):
            raise AppError(f"target image {im_id} of scene {scene_id} is not in "
                           f"{ds.scene_dir(split, scene_id) / 'scene_camera.json'}; fix the targets or the scene")

    # Only our own estimators rate with the learned scorer; an injected one brings its own.
    wants_scorer = estimator is None or getattr(estimator, "needs_scorer", False)
    multi = None
    if estimator is None:
        if instances:
            from app.estimation.estimator import estimate_poses as multi

        estimator = _default_estimator()
    injected_get = get_object
    if get_object is None:
        needed = sorted({o for k in todo for o in by_image[k]})
        lib = prepare_library(ds, needed, Path(library_dir) if library_dir else ds.root / "library", seed, progress)
        cache: dict[int, object] = {}

        def get_object(obj_id: int):
            if obj_id not in cache:
                cache[obj_id] = lib.load(library_name(obj_id))
            return cache[obj_id]
    if scorer is None and wants_scorer and method.endswith("+zephyr") and todo:
        from app.scoring.weights import load_scorer

        scorer = load_scorer()
    if config is None:
        config = EstimatorConfig(seed=seed)

    n_failed = 0
    if pool is None:
        bar = tqdm(todo, desc=f"bop {method}", unit="img", disable=not progress)
        for scene_id, im_id in bar:
            res = estimate_image(ds, split, scene_id, im_id, by_image[(scene_id, im_id)], get_object, estimator, method,
                                 scorer, config, on_estimate, len(stages["images"]), multi)
            n_failed += res.n_failed
            rows += res.rows
            stages["images"][f"{scene_id}_{im_id}"] = res.record
            save_results_csv(out, rows)
            atomic_write_json(sp, stages)
            bar.set_postfix_str(f"{res.record['time']:.2f}s/img")
    elif todo:
        # the pool spreads images over the cores; each worker estimates one object at a time
        one_thread = config.replace(threads=1) if isinstance(config, EstimatorConfig) else config
        job = _ImageJob(str(ds.root), split, method, estimator, scorer, one_thread,
                        str(Path(library_dir) if library_dir else ds.root / "library"), injected_get, multi)
        rows, n_failed = _run_on_pool(pool, job, todo, by_image, rows, stages, out, progress)
    if not todo:  # nothing new: make sure the output exists even for an empty run
        if not out.exists():
            save_results_csv(out, rows)
            atomic_write_json(sp, stages)

    per_stage: dict[str, list[float]] = defaultdict(list)
    for rec in stages["images"].values():
        for k, v in rec["stages"].items():
            per_stage[k].append(v)
    n_img = max(len(stages["images"]), 1)
    return RunSummary(
        out=out,
        method=method,
        n_images=len(todo),
        n_images_skipped=len(images) - len(todo),
        n_rows=len(rows),
        n_failed=n_failed,
        seconds=time.perf_counter() - t_start,
        stage_seconds={k: float(np.sum(v)) / n_img for k, v in per_stage.items()},
    )
