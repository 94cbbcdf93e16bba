"""`bench estimate`: every object of a benchmark image in one call, against the per-object path.

For each benchmark (`lmo-like`, `ycbv-like`: the datasets of `python -m app benchmark`)
`--images` target images, spread evenly over its scenes, are estimated twice, alternating image
by image so that the machine's load falls on both alike:

* `estimate_scene`: all target objects of the image on one shared `Scene`, on
  `--object-threads` threads (the product's path);
* the per-object path: each object on its own fresh frame, one after the other, one thread of
  objects (each object redoes the scene's work), `baseline_s_per_image`.

Times are wall seconds from the loaded frame to the last pose, medians over the images; both
paths must give the same poses (`identical_poses`). `hypotheses_scene_s`: one object end to end
(generate, rate, refine) on the `bench hypotheses` scene, median over `--repeats`.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

from app.bop import BopDataset
from app.core.environment import environment
from app.core.errors import AppError
from app.estimation.config import METHODS
from app.estimation.estimator import estimate_pose
from app.estimation.scene_estimate import estimate_scene
from app.geometry.scene import Scene
from app.studies.benchmark import BENCHMARKS, ensure_dataset, make_synth_dataset
from app.studies.bop_runner import library_name, prepare_library

TARGETS_S_PER_IMAGE = {"lmo-like": 6.0, "ycbv-like": 3.0}
"""Issue 22's targets (seconds per image on this 2-core CPU)."""
TARGET_ONE_OBJECT_S = 1.0
ESTIMATOR_FLAGS = True
"""Takes the estimator's flags (their `--seed` too), as `estimate` and `bop` do: the command
adds them and passes `args.config`, `args.method`, `args.scorer`."""


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--datasets", type=Path, default=Path("runs/benchmark/datasets"),
                        help="folder holding the benchmark datasets (lmo-like/, ycbv-like/); rendered when missing, "
                             "as `python -m app benchmark` renders them")
    parser.add_argument("--benchmarks", nargs="+", choices=[b.name for b in BENCHMARKS],
                        default=[b.name for b in BENCHMARKS])
    parser.add_argument("--images", type=int, default=12,
                        help="N target images of each benchmark, spread evenly over its scenes (default 12)")
    parser.add_argument("--no-baseline", action="store_true", help="skip the per-object path")
    parser.add_argument("--no-hypotheses-scene", action="store_true",
                        help="skip the one-object run on the `bench hypotheses` scene")


def run(args: argparse.Namespace) -> dict:
    from app.scoring.weights import load_scorer

    if args.images < 1:
        raise AppError("--images must be at least 1")
    config, method = args.config, args.method  # the estimator's flags, read by the command
    if method not in METHODS:
        raise AppError(f"unknown method {method!r}")
    scorer = load_scorer(args.scorer) if method.endswith("+zephyr") else None
    out: dict = {"method": method, "object_threads": config.threads, "images": args.images,
                 "targets_s_per_image": {b: TARGETS_S_PER_IMAGE[b] for b in args.benchmarks},
                 "s_per_image": {}, "s_per_object": {}, "baseline_s_per_image": {}, "baseline_s_per_object": {},
                 "speedup": {}, "identical_poses": {}, "per_image": {}, "load_before": os.getloadavg()}
    for spec in (b for b in BENCHMARKS if b.name in args.benchmarks):
        ds_dir = ensure_dataset(spec, Path(args.datasets), False, False, make_synth_dataset)
        _one_benchmark(spec.name, BopDataset(ds_dir), args, method, scorer, config, out)
    out["met"] = {b: out["s_per_image"][b] <= TARGETS_S_PER_IMAGE[b] for b in out["s_per_image"]}
    if not args.no_hypotheses_scene:
        out["hypotheses_scene_s"], out["hypotheses_scene_stages_s"] = _hypotheses_scene(method, scorer, config,
                                                                                        args.repeats, config.seed)
        out["met"]["hypotheses_scene"] = out["hypotheses_scene_s"] <= TARGET_ONE_OBJECT_S
    out["load_after"] = os.getloadavg()
    out["environment"] = environment()
    return out


def spread_images(images: list, n: int) -> list:
    """`n` of `images` spread evenly over the list (the first and the last included): a
    benchmark's scenes differ in how many objects they hold, and the first n images would be
    one or two scenes only."""
    if n >= len(images):
        return list(images)
    return [images[int(round(i))] for i in np.linspace(0, len(images) - 1, n)]


def _one_benchmark(name: str, ds: BopDataset, args, method: str, scorer, config, out: dict) -> None:
    by_image: dict[tuple[int, int], list[int]] = defaultdict(list)
    for t in ds.targets("test"):
        by_image[(t.scene_id, t.im_id)].append(t.obj_id)
    images = spread_images(sorted(by_image), args.images)
    ids = sorted({o for k in images for o in by_image[k]})
    lib = prepare_library(ds, ids, ds.root / "library", progress=False)
    objs = {o: lib.load(library_name(o)) for o in ids}
    first = ds.load_frame("test", *images[0])
    estimate_pose(first, objs[by_image[images[0]][0]], method, scorer=scorer, config=config)  # warm-up, untimed
    new_s, base_s, n_objs, same, total = [], [], [], 0, 0
    for key in images:
        obs = [objs[o] for o in sorted(by_image[key])]
        frame = ds.load_frame("test", *key)
        t = time.perf_counter()
        got = estimate_scene(Scene(frame), obs, method, scorer=scorer, config=config)
        new_s.append(time.perf_counter() - t)
        n_objs.append(len(obs))
        if args.no_baseline:
            continue
        t = time.perf_counter()
        alone = {o.name: estimate_pose(ds.load_frame("test", *key), o, method, scorer=scorer, config=config)
                 for o in obs}
        base_s.append(time.perf_counter() - t)
        for o in obs:
            a, b = got[o.name], alone[o.name]
            total += 1
            same += (a is None and b is None) or (a is not None and b is not None and
                                                  np.array_equal(a.T_cam_obj, b.T_cam_obj))
    per_obj = [s / n for s, n in zip(new_s, n_objs, strict=True)]
    out["s_per_image"][name] = statistics.median(new_s)
    out["s_per_object"][name] = statistics.median(per_obj)
    out["per_image"][name] = {"images": [f"{s}_{i}" for s, i in images], "objects": n_objs, "s": new_s,
                              "baseline_s": base_s}
    if base_s:
        out["baseline_s_per_image"][name] = statistics.median(base_s)
        out["baseline_s_per_object"][name] = statistics.median([s / n for s, n in zip(base_s, n_objs, strict=True)])
        out["speedup"][name] = out["baseline_s_per_image"][name] / out["s_per_image"][name]
        out["identical_poses"][name] = f"{same} of {total}"


def _hypotheses_scene(method: str, scorer, config, repeats: int, seed: int) -> tuple[float, dict]:
    """Median seconds of one object end to end on the `bench hypotheses` scene, and the stages
    of the median run."""
    from app.library import ObjectLibrary
    from app.registration import register_object
    from app.studies.hypothesis_scenes import render_scene, textured_box

    mesh = textured_box((0.14, 0.10, 0.07), seed=seed)
    scene = render_scene(mesh, seed=seed, depth_noise=0.001)
    with tempfile.TemporaryDirectory() as tmp:
        mesh.export(Path(tmp) / "box.obj")
        register_object(Path(tmp) / "box.obj", "box", Path(tmp) / "lib", seed=seed, progress=False, skip=("grasps",))
        obj = ObjectLibrary(Path(tmp) / "lib").load("box")
        estimate_pose(scene.frame, obj, method, scorer=scorer, config=config)  # warm-up
        runs = []
        for _ in range(max(1, int(repeats))):
            t = time.perf_counter()
            est = estimate_pose(Scene(scene.frame), obj, method, scorer=scorer, config=config)
            runs.append((time.perf_counter() - t, est.timings_s if est is not None else {}))
    runs.sort(key=lambda r: r[0])
    mid = runs[len(runs) // 2]
    return mid[0], {k: v for k, v in mid[1].items() if k != "replayed"}
