"""One call a reader can remember: `estimate_pose(frame, obj, method)` -> `PoseEstimate`.

The method name says which generators feed the set (`ppf`, `sift`, `both`) and who rates it
(`zephyr`: the learned scorer; `handcrafted`: a hand-written agreement score; `oracle`: the
hypothesis closest to ground truth, an upper bound). A bare `ppf` / `sift` keeps the
generator's own ranking. `Estimator` strings the stages of `app.estimation.stages` together.
"""

from __future__ import annotations

import time

import numpy as np

from app.core.errors import AppError
from app.core.types import PoseEstimate, PoseHypotheses, RGBDFrame
from app.estimation.confidence import centres
from app.estimation.config import DEFAULT_METHOD, METHODS, EstimatorConfig
from app.estimation.stages import (
    RERATABLE,
    Align,
    Candidates,
    Cascade,
    Confidence,
    Generator,
    Prune,
    Rate,
    Refine,
    Turns,
    active_sources,
    generate_source,
)
from app.geometry.scene import Scene
from app.scoring.weights import load_scorer


def parse_method(method: str) -> tuple[tuple[str, ...], str]:
    if method not in METHODS:
        raise AppError(f"unknown method '{method}'; choose one of: {', '.join(METHODS)}")
    gen, _, rater = method.partition("+")
    sources = ("ppf", "sift") if gen == "both" else (gen,)
    return sources, rater or "generator"


class Estimator:
    """One method's stages, configured once: `Estimator(method, config)(frame, obj)` is
    `estimate_pose`. Read `rated` and `pose` top to bottom: that is the whole estimator."""

    def __init__(self, method: str = DEFAULT_METHOD, config: EstimatorConfig | None = None, scorer=None,
                 generator: Generator | None = None):
        self.config = config = config or EstimatorConfig()
        self.sources, self.rater = parse_method(method)
        if self.rater == "zephyr" and scorer is None:  # the confidence scores with it too
            scorer = load_scorer()
        self.generator = generator or generate_source
        rated = self.rater in RERATABLE
        self.align = Align(config.rating.align_iterations if self.rater != "generator" else 0)
        self.rate = Rate(self.rater, scorer)
        self.prune = Prune(config.rating, config.seed, on=rated)
        self.cascade = Cascade(scorer, config.rating, config.seed, on=self.rater == "zephyr")
        self.confidence = Confidence(config.confidence, self.rater, scorer)
        self.turns = Turns(config.refine, self.rater)
        self.refine = Refine(config.refine, rerate=self.rerate if rated else None, judge=self.judge)

    def generate(self, scene: Scene, obj, gt_T_cam_obj=None) -> Candidates:
        """The method's generators' hypotheses, concatenated (PPF first), each generator timed."""
        c = Candidates(scene, obj, PoseHypotheses.empty(), {}, gt_T_cam_obj)
        c.hyps, c.replayed = _generated(scene, obj, active_sources(obj, self.sources), self.config, self.generator,
                                        c.timings)
        return c

    def rated(self, c: Candidates) -> Candidates:
        """Generated hypotheses moved onto the surface, rated, pruned, the best re-rated exactly."""
        c.generation_s, c.rated_at = sum(c.timings.values()), time.perf_counter()
        return self.cascade(self.prune(self.rate(self.align(c))))

    def judge(self, c: Candidates, refined: np.ndarray, chosen: np.ndarray,
              ratings: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
        """The refined candidates (best re-rated first) turned as the estimate's pose would be,
        with their confidences as if each were kept, so that the rater's pick gives way to the
        candidate most likely right. None without a calibration for the rater. The first is
        weighed alone (its evidence is the estimate's if it is kept); candidates that ICP
        brought to the same pose are turned and weighed once."""
        if self.confidence.calibration() is None:
            return None
        final = self.turns.many(c, refined[:1])
        conf = self.confidence.of_candidates(c, final, chosen[:1], ratings)
        if conf is None or len(refined) == 1:
            return None if conf is None else (conf, final)
        _, first, back = np.unique(refined.reshape(len(refined), 16), axis=0, return_index=True, return_inverse=True)
        todo = np.sort(first[first > 0])  # one of each distinct pose; the best re-rated is weighed already
        if len(todo):
            final = np.concatenate([final, self.turns.many(c, refined[todo])])
            more = self.confidence.of_candidates(c, final[1:], chosen[todo], ratings)
            if more is None:
                return None
            conf = np.concatenate([conf, more])
        row = np.empty(len(refined), dtype=np.intp)  # candidate -> its row in `final`
        row[np.concatenate([[0], todo]).astype(np.intp)] = np.arange(len(todo) + 1)
        row = row[first[back.reshape(-1)]]  # each candidate takes its first twin's row
        return conf[row], final[row]

    def rerate(self, c: Candidates) -> np.ndarray:
        """Ratings of refined poses, by the same rate -> prune -> cascade."""
        return self.cascade(self.prune(self.rate(c))).ratings

    def pose(self, c: Candidates, ratings: np.ndarray | None = None, first: bool = True) -> PoseEstimate:
        """The best of `ratings` (the set's, or a copy with some set to -inf) refined, turned
        and given its confidence."""
        started = time.perf_counter()
        ratings = c.ratings if ratings is None else ratings
        timings = c.timings if first else {}
        c_t = Candidates(c.scene, c.obj, c.hyps, timings, c.gt_T_cam_obj)  # this pose's own timings
        chosen, T, final = self.refine(c_t, ratings)
        if not final:
            T = self.turns(c_t, T)
        evidence, confidence = self.confidence(c_t, T, ratings, chosen)
        timings["total"] = c.generation_s + time.perf_counter() - c.rated_at if first else time.perf_counter() - started
        if first and c.replayed:
            timings["replayed"] = c.replayed
        score = float(ratings[chosen]) if np.isfinite(ratings[chosen]) else float(c.hyps.scores[chosen])
        found = confidence is None or confidence >= self.config.confidence.min_confidence
        return PoseEstimate(c.obj.name, T, score, c.hyps, c.ratings, chosen, timings, confidence, found, evidence)

    def __call__(self, frame: RGBDFrame | Scene, obj, gt_T_cam_obj: np.ndarray | None = None) -> PoseEstimate | None:
        scene = Scene.of(frame)  # what the stages derive from the frame, made once
        scene.check_depth()
        c = self.generate(scene, obj, gt_T_cam_obj)
        return self.pose(self.rated(c)) if len(c.hyps) else None


def estimate_pose(frame: RGBDFrame | Scene, obj, method: str = DEFAULT_METHOD, scorer=None,
                  config: EstimatorConfig | None = None, gt_T_cam_obj: np.ndarray | None = None,
                  generator: Generator | None = None) -> PoseEstimate | None:
    """Estimate the pose of library object `obj` (`app.library.LibraryObject`) in `frame` (or a
    `Scene` shared with other objects of the frame).

    Returns None when no generator produced a hypothesis (e.g. the object is not in view);
    the caller decides whether that is an error. `generator`: where hypotheses come from
    (default: the generators; the benchmark passes a caching one).
    """
    return Estimator(method, config, scorer, generator)(frame, obj, gt_T_cam_obj)


def _rating_only(rater: str, config: EstimatorConfig | None, scorer) -> Estimator:
    """An estimator for hypotheses given by the caller: only its rater matters."""
    return Estimator("ppf" if rater == "generator" else f"both+{rater}", config, scorer)


def rate_hypotheses(frame: RGBDFrame | Scene, obj, hyps: PoseHypotheses, rater: str, config: EstimatorConfig,
                    timings: dict, scorer=None, gt_T_cam_obj: np.ndarray | None = None) -> np.ndarray:
    """(M,) ratings of given hypotheses, higher is better, -inf where pruned: the rate -> prune
    -> cascade stages alone (no alignment), for studies of the rating."""
    est = _rating_only(rater, config, scorer)
    return est.cascade(est.prune(est.rate(Candidates(Scene.of(frame), obj, hyps, timings, gt_T_cam_obj)))).ratings


def rate_and_refine(frame: RGBDFrame | Scene, obj, hyps: PoseHypotheses, rater: str, config: EstimatorConfig,
                    timings: dict, scorer=None, gt_T_cam_obj: np.ndarray | None = None) -> PoseEstimate | None:
    """The stages after generation on given hypotheses (`timings` may hold the generators' seconds)."""
    if len(hyps) == 0:
        return None
    est = _rating_only(rater, config, scorer)
    return est.pose(est.rated(Candidates(Scene.of(frame), obj, hyps, timings, gt_T_cam_obj)))


def generate_hypotheses(frame: RGBDFrame | Scene, obj, sources: tuple[str, ...], config: EstimatorConfig,
                        timings: dict) -> PoseHypotheses:
    """The hypotheses of `sources` (each timed into `timings`), for studies that rate them apart."""
    return _generated(Scene.of(frame), obj, sources, config, generate_source, timings)[0]


def _generated(scene: Scene, obj, sources: tuple[str, ...], config: EstimatorConfig, generator: Generator,
               timings: dict) -> tuple[PoseHypotheses, float]:
    """(the sources' hypotheses concatenated in order, seconds of them replayed from a cache);
    each source's seconds go into `timings`."""
    parts, replayed = [], 0.0
    for source in sources:
        hyps, timings[source], was_replayed = generator(scene, obj, source, config)
        parts.append(hyps)
        replayed += timings[source] if was_replayed else 0.0
    return PoseHypotheses.concatenate(parts), replayed


MAX_AUTO_INSTANCES = 10


def parse_instances(value: str | int) -> int | None:
    """`--instances N|auto` -> N, or None for auto (as many as are found)."""
    if isinstance(value, int) or str(value).isdigit():
        n = int(value)
        if n < 1:
            raise AppError("--instances must be at least 1, or 'auto'")
        return n
    if str(value).lower() == "auto":
        return None
    raise AppError(f"--instances takes a number or 'auto', not {value!r}")


def estimate_poses(frame: RGBDFrame | Scene, obj, method: str = DEFAULT_METHOD, instances: int | None = 1,
                   scorer=None, config: EstimatorConfig | None = None, gt_T_cam_obj: np.ndarray | None = None,
                   require_found: bool = True, generator: Generator | None = None) -> list[PoseEstimate]:
    """Up to `instances` poses of `obj` (None: as many as are found, at most MAX_AUTO_INSTANCES),
    best first, one per instance.

    The hypotheses are generated and rated once; each instance is the best remaining one
    refined as `estimate_pose` refines its single pose (so the first equals it), after which the
    hypotheses within `confidence.instance_radius` x diameter of it are suppressed. Beyond the first, only
    found poses are kept; the first is always returned (found or not) so a caller can say "not
    found". A refined pose that lands on a kept instance is dropped, not counted.
    `require_found=False` keeps `instances` poses whatever their confidence: for a caller that
    is told how many instances there are (BOP's inst_count), where a low-confidence pose of a
    known instance still beats none (AR on the instance set: docs/notes/calibration.md).
    """
    est = Estimator(method, config, scorer, generator)
    scene = Scene.of(frame)
    scene.check_depth()
    rated = est.generate(scene, obj, gt_T_cam_obj)
    if len(rated.hyps) == 0:
        return []
    rated = est.rated(rated)
    config = est.config
    limit = MAX_AUTO_INSTANCES if instances is None else int(instances)
    radius = config.confidence.instance_radius * obj.model.diameter
    c = centres(obj.model.points, rated.hyps.T_cam_obj)
    r = rated.ratings.copy()
    out: list[PoseEstimate] = []
    kept_centres: list[np.ndarray] = []
    for _ in range(3 * limit + 2):
        if len(out) >= limit or not np.isfinite(r).any():
            break
        pose = est.pose(rated, r, first=not out)
        kc = centres(obj.model.points, pose.T_cam_obj[None])[0]
        near = (np.linalg.norm(c - kc, axis=1) < radius) | (np.linalg.norm(c - c[pose.chosen_index], axis=1) < radius)
        near[pose.chosen_index] = True
        r = np.where(near, -np.inf, r)
        if any(np.linalg.norm(kc - k) < radius for k in kept_centres):
            continue
        if require_found and out and not pose.found:
            break
        out.append(pose)
        kept_centres.append(kc)
        if require_found and not pose.found:
            break
    return out
