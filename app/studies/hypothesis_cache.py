"""The benchmark's hypothesis cache: a `Generator` (`app.estimation.stages`) that generates the
hypotheses of each (image, object, source, settings) once, on disk and in memory.

Every method of the benchmark rates the same PPF and SIFT hypotheses, and generating them is
most of an image's time (docs/benchmark/report.md), so the methods share them. A replayed set
reports the seconds it took when it was made, and the estimate says how much was replayed, so
the runner can report a cold run's time.
"""

from __future__ import annotations

import hashlib
import io
import json
from pathlib import Path

import numpy as np

from app.core.io import atomic_write_bytes
from app.core.types import PoseHypotheses
from app.estimation.config import EstimatorConfig
from app.estimation.estimator import estimate_pose
from app.estimation.stages import generate_source
from app.hypotheses import GENERATORS_VERSION


class CachingGenerator:
    """`generate_source`, each result kept under `cache_dir` (None: in memory only)."""

    def __init__(self, cache_dir: Path | None = None):
        self.cache_dir = Path(cache_dir) if cache_dir else None
        self._mem: dict[tuple, tuple[PoseHypotheses, float]] = {}

    def __getstate__(self) -> dict:
        """Sent to Ray workers without the in-memory copies: they share hypotheses through the
        disk cache, and the driver's copies would only fatten every job."""
        return {**self.__dict__, "_mem": {}}

    def key(self, frame, obj, source: str, config: EstimatorConfig) -> tuple:
        """(scene, image, object, source, settings hash); the hash of the settings the source
        depends on (PPF: its overrides and top_k; SIFT: its count and overrides) and the seed."""
        settings = json.dumps({"s": config.ppf.overrides(), "k": config.ppf.top_k} if source == "ppf" else
                              {"m": config.sift.max_hypotheses, **config.sift.overrides()}, sort_keys=True)
        h = hashlib.sha1(f"{settings}|{config.seed}|{GENERATORS_VERSION}".encode()).hexdigest()[:10]
        return (frame.scene_id, frame.im_id, obj.name, source, h)

    def __call__(self, scene, obj, source: str, config: EstimatorConfig) -> tuple[PoseHypotheses, float, bool]:
        key = self.key(scene, obj, source, config)
        if key in self._mem:
            return (*self._mem[key], True)
        path = self.cache_dir / ("_".join(map(str, key)) + ".npz") if self.cache_dir else None
        if path is not None and path.is_file():
            with np.load(path) as z:
                hyps = PoseHypotheses(z["T"], z["scores"], z["source"].astype(np.int8))
                sec = float(z["seconds"])
            self._mem[key] = (hyps, sec)
            return hyps, sec, True
        hyps, sec, _ = generate_source(scene, obj, source, config)
        self._mem[key] = (hyps, sec)
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            buf = io.BytesIO()
            np.savez(buf, T=hyps.T_cam_obj, scores=hyps.scores, source=hyps.source, seconds=sec)
            atomic_write_bytes(path, buf.getvalue())
        return hyps, sec, False


class CachedEstimator:
    """`estimate_pose` with its hypotheses from a `CachingGenerator`: the runner's estimator
    for the benchmark (one per benchmark dataset, shared by its methods)."""

    needs_scorer = True
    """Tells the runner to load the learned scorer for +zephyr methods, as for its own."""

    def __init__(self, cache_dir: Path | None = None):
        self.generator = CachingGenerator(cache_dir)

    def __call__(self, frame, obj, method, scorer=None, config=None, gt_T_cam_obj=None):
        return estimate_pose(frame, obj, method, scorer=scorer, config=config, gt_T_cam_obj=gt_T_cam_obj,
                             generator=self.generator)
