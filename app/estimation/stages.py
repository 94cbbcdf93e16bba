"""The estimator's stages, each a small object configured once and applied to `Candidates`.

`app.estimation.estimator.Estimator` lists them in order: generate -> align -> rate -> prune
-> cascade, then, per pose, refine -> turns -> confidence. A stage reads the scene's shared
parts (`app.geometry.scene.Scene`: observation, support plane, normals), so the re-rating
after ICP and every further object of a frame reuse them. Each stage times itself under the
key the benchmark's stage table reads.
"""

from __future__ import annotations

import dataclasses
import functools
import threading
import time
import weakref
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from app.core.cores import map_spare
from app.core.errors import AppError
from app.core.types import PoseHypotheses
from app.estimation.cascade import exact_cascade
from app.estimation.confidence import confidence_of, load_calibration, pose_evidence, pose_evidences
from app.estimation.config import ConfidenceConfig, EstimatorConfig, RatingConfig, RefineConfig
from app.estimation.support_plane import plane_penetration, support_plane
from app.estimation.turns import (
    choose_near_turn,
    choose_turns,
    choose_twin_turn,
    near_turns,
    shape_turns,
    turn_candidates,
    twin_turns,
)
from app.geometry.depth_render import DepthRenderer
from app.geometry.pose_error import add_under_symmetries, adds_or_add
from app.geometry.scene import Scene
from app.hypotheses.align import NORMALS_STEP, align_hypotheses
from app.hypotheses.icp import refine_pose
from app.hypotheses.ppf import ppf_hypotheses
from app.hypotheses.ppf_model import PPFModel
from app.hypotheses.sift import SiftModel, sift_hypotheses
from app.library.symmetries import symmetry_transforms
from app.scoring.features import free_space_from_features, point_differences_full, prepare_observation
from app.scoring.handcrafted import scores_from_features
from app.scoring.visibility import demote_unsupported, visible_support

RERATABLE = ("zephyr", "handcrafted")
"""Raters that see the observation, so refined poses can be rated again (`refine.top_k`)."""


@dataclass
class Candidates:
    """One object's hypothesis set in one scene, as it passes through the stages."""

    scene: Scene
    obj: object
    hyps: PoseHypotheses
    timings: dict
    gt_T_cam_obj: np.ndarray | None = None
    ratings: np.ndarray | None = None
    """(M,) higher is better, -inf where pruned."""
    features: object = None
    """The rated set's point differences (`PointDifferences`), for the cascade."""
    support: np.ndarray | None = None
    """(M,) visible support of each hypothesis (`app.scoring.visibility`)."""
    free_space: np.ndarray | None = None
    """(M,) share of points in front of the observed surface."""
    replayed: float = 0.0
    """Seconds of generation served from a cache (reported apart: a cold run's time)."""
    generation_s: float = 0.0
    rated_at: float = field(default_factory=time.perf_counter)
    weighed: dict = field(default_factory=dict)
    """(hypothesis index, final pose bytes) -> evidence the refinement's judge computed for one
    pose alone, which the confidence stage then reuses (the same numbers)."""


Generator = Callable[[Scene, object, str, EstimatorConfig], tuple[PoseHypotheses, float, bool]]
"""(scene, object, source, config) -> (hypotheses, seconds they took, whether they were replayed)."""


def generate_source(scene: Scene, obj, source: str, config: EstimatorConfig) -> tuple[PoseHypotheses, float, bool]:
    """One generator's hypotheses of `obj` in `scene` (the default `Generator`)."""
    t = time.perf_counter()
    if source == "ppf":
        table = obj.extra("ppf.npz", "PPF table", PPFModel.load)
        hyps = ppf_hypotheses(scene, table, obj.model, top_k=config.ppf.top_k, seed=config.seed,
                              **config.ppf.settings())
    elif source == "sift":
        features = obj.extra("sift.npz", "SIFT features", SiftModel.load)
        hyps = sift_hypotheses(scene, features, seed=config.seed, **dataclasses.asdict(config.sift))
    else:
        raise AppError(f"unknown hypothesis source {source!r}")
    return hyps, time.perf_counter() - t, False


def active_sources(obj, sources: tuple[str, ...]) -> tuple[str, ...]:
    """Drop SIFT for an untextured object: it has nothing to match."""
    if "sift" in sources and not getattr(obj.model, "has_color", True):
        return tuple(s for s in sources if s != "sift")
    return sources


class Align:
    """Every generated hypothesis moved onto the observed surface (`app.hypotheses.align`)."""

    def __init__(self, iterations: int):
        self.iterations = iterations

    def __call__(self, c: Candidates) -> Candidates:
        if self.iterations <= 0:
            return c
        t = time.perf_counter()
        s = c.scene
        T = align_hypotheses(s.depth, s.K, s.normals(NORMALS_STEP), c.obj.model.points, c.obj.model.normals,
                             c.hyps.T_cam_obj, self.iterations)
        c.hyps = PoseHypotheses(T, c.hyps.scores, c.hyps.source)
        c.timings["align"] = time.perf_counter() - t
        return c


class Rate:
    """Every hypothesis rated: by the generator's own score, the distance to ground truth
    (oracle), or from the point differences to the observation (handcrafted, zephyr)."""

    def __init__(self, rater: str, scorer=None):
        self.rater, self.scorer = rater, scorer

    def __call__(self, c: Candidates) -> Candidates:
        if self.rater == "generator":
            c.ratings = c.hyps.scores.astype(np.float64)
            return c
        if self.rater == "oracle":
            if c.gt_T_cam_obj is None:
                raise AppError("the oracle needs ground truth; it is only available on datasets with scene_gt.json")
            c.ratings = -adds_or_add(c.obj.model, c.hyps.T_cam_obj, c.gt_T_cam_obj)
            return c
        t = time.perf_counter()
        obs = prepare_observation(c.scene)
        c.timings["observation"] = time.perf_counter() - t
        t = time.perf_counter()
        pd = point_differences_full(obs, c.obj.model, c.hyps, need_mask=True)
        c.features = pd
        c.free_space = free_space_from_features(pd.features, pd.valid).numpy()  # one projection, every check
        c.support = visible_support(pd.features, pd.valid)
        c.timings["projection"] = time.perf_counter() - t
        t = time.perf_counter()
        if self.rater == "handcrafted":
            c.ratings = np.asarray(scores_from_features(pd.features, pd.valid, c.obj.model), dtype=np.float64)
        else:
            c.ratings = self.scorer.score(pd.features, model_points=c.obj.model.points,
                                          poses=c.hyps.T_cam_obj).cpu().numpy().astype(np.float64)
        c.timings["scoring"] = time.perf_counter() - t
        return c


class Prune:
    """Impossible poses rated -inf: points in front of the observed surface (free space),
    inside the supporting plane; poses with too little visible support ranked last. Never
    everything: the least bad stay rated."""

    def __init__(self, rating: RatingConfig, seed: int, on: bool):
        self.cfg, self.seed, self.on = rating, seed, on

    def __call__(self, c: Candidates) -> Candidates:
        if not self.on:
            return c
        scores = c.ratings
        if self.cfg.free_space_threshold is not None:
            pruned = c.free_space > self.cfg.free_space_threshold
            if pruned.all():
                pruned = c.free_space > c.free_space.min()
            scores = np.where(pruned, -np.inf, scores)
        if self.cfg.support_plane_threshold is not None:
            t = time.perf_counter()
            plane = support_plane(c.scene, self.seed)
            if plane is not None:
                sunk = plane_penetration(c.obj.model.points, c.hyps.T_cam_obj, plane) > self.cfg.support_plane_threshold
                if not (sunk | ~np.isfinite(scores)).all():
                    scores = np.where(sunk, -np.inf, scores)
            c.timings["support_plane"] = c.timings.get("support_plane", 0.0) + time.perf_counter() - t
        c.ratings = demote_unsupported(scores, c.support, self.cfg.min_support, self.cfg.min_support_ratio)
        return c


class Cascade:
    """The best n of the fast ratings rated again with each hypothesis's own grouping (the
    paper's network), ranked first; the unsupported stay last."""

    def __init__(self, scorer, rating: RatingConfig, seed: int, on: bool):
        self.scorer, self.cfg, self.seed = scorer, rating, seed
        self.on = on and rating.exact_top_n > 0

    def __call__(self, c: Candidates) -> Candidates:
        if not self.on:
            return c
        t = time.perf_counter()
        scores = exact_cascade(self.scorer, c.features.features, c.ratings, self.cfg.exact_top_n,
                               subsets=self.cfg.exact_subsets, seed=self.seed)
        c.ratings = demote_unsupported(scores, c.support, self.cfg.min_support, self.cfg.min_support_ratio)
        c.timings["scoring_exact"] = time.perf_counter() - t
        return c


def _icp(scene, model, T: np.ndarray, **options) -> np.ndarray:
    """`T` after ICP onto the scene (`refine_pose`), or `T` itself where ICP does not converge."""
    res = refine_pose(scene, model, T, **options)
    return res.T_cam_obj if res.converged else T


CHOOSER_VERSION = 2
"""In the benchmark's run names and the calibration's evidence key: the same calibration
chooses other refined poses than before (2: every candidate weighed, not only where the best
re-rated is untrusted; docs/notes/scorer.md, twenty-fourth session)."""

Judge = Callable[[Candidates, np.ndarray, np.ndarray, np.ndarray], "tuple[np.ndarray, np.ndarray] | None"]
"""(candidates, their refined poses (k, 4, 4) best re-rated first, their hypothesis indices, the
set's ratings) -> (confidences, final poses) of each, or None where there is no calibration
(`Estimator.judge`)."""


class Refine:
    """ICP of the best-rated hypothesis, or of the k best, rated again (`rerate`), keeping the
    best refined one; with `by_confidence`, the one whose final pose (`judge`: turned and weighed
    as the estimate would be) is most likely right, ties to the best re-rated.
    Its time, the judge's included, is the "icp" stage's. Returns (index of the kept hypothesis,
    its pose, whether that pose is final: already turned)."""

    def __init__(self, refine: RefineConfig, rerate: Callable[[Candidates], np.ndarray] | None,
                 judge: Judge | None = None):
        self.cfg, self.rerate, self.judge = refine, rerate, judge

    def __call__(self, c: Candidates, ratings: np.ndarray) -> tuple[int, np.ndarray, bool]:
        chosen = int(np.argmax(ratings))
        T = c.hyps.T_cam_obj[chosen]
        if not self.cfg.icp:
            return chosen, T, False
        t = time.perf_counter()
        options = {"method": self.cfg.icp_method, **({"occlusion": 1.0} if self.cfg.icp_seen_points else {})}
        k = min(int(self.cfg.top_k), int(np.isfinite(ratings).sum()))
        if k > 1 and self.rerate is not None:
            top = np.argsort(-ratings, kind="stable")[:k]
            refined = map_spare(lambda i: _icp(c.scene, c.obj.model, c.hyps.T_cam_obj[i], **options), top)  # k ICPs, on idle cores too
            again = Candidates(c.scene, c.obj, PoseHypotheses(np.stack(refined), c.hyps.scores[top], c.hyps.source[top]),
                               {}, c.gt_T_cam_obj)
            again_r = self.rerate(again)
            if self.cfg.by_confidence and self.judge is not None:
                by_rating = np.argsort(-again_r, kind="stable")  # its first is argmax's
                judged = self.judge(c, again.hyps.T_cam_obj[by_rating], top[by_rating], ratings)
                if judged is not None and np.isfinite(judged[0]).any():
                    conf, final = judged  # of by_rating's first len(conf): ties go to the best re-rated
                    best = int(np.argmax(np.nan_to_num(conf, nan=-1.0)))
                    c.timings["icp"] = time.perf_counter() - t
                    return int(top[by_rating[best]]), final[best], True
            j = int(np.argmax(again_r))
            chosen, T = int(top[j]), again.hyps.T_cam_obj[j]
        else:
            T = _icp(c.scene, c.obj.model, T, **options)
        c.timings["icp"] = time.perf_counter() - t
        return chosen, T, False


class Turns:
    """The refined pose or one of its shape turns (rotations that map the model's points onto
    themselves), by colour for a rater, by the ground truth for the oracle: depth and normals
    cannot tell them apart. A model with no shape turn that is a body of revolution with a part
    (a mug) has near turns about its axis instead, which depth can tell apart by what each
    explains (`app.estimation.turns.choose_near_turn`); any other may have twin turns (a scanned
    box's half turns), chosen by colour among those depth does not speak against
    (`app.estimation.turns.choose_twin_turn`)."""

    def __init__(self, refine: RefineConfig, rater: str):
        self.rater = rater
        self.on = refine.turn_by_colour and rater in (*RERATABLE, "oracle")

    def __call__(self, c: Candidates, T: np.ndarray) -> np.ndarray:
        return self.many(c, np.asarray(T)[None])[0]

    def many(self, c: Candidates, T: np.ndarray) -> np.ndarray:
        """(k, 4, 4): each of the poses `T` turned; the shape turns' colour test of all of them in
        one pass (the refinement's candidates, `Estimator.judge`)."""
        if not self.on:
            return T
        t = time.perf_counter()
        model = c.obj.model
        turns = shape_turns(model.points, model.normals)
        if not len(turns):
            near = len(near_turns(model.points, model.normals))
            T = np.stack([self._near(c, Tj) if near else self._twin(c, Tj) for Tj in T])
        elif self.rater == "oracle":
            T = np.stack([self._closest(c, turn_candidates(Tj, turns)) for Tj in T])
        elif getattr(model, "has_color", True):
            T = choose_turns(prepare_observation(c.scene), model, T, turns)[1]
        c.timings["turns"] = time.perf_counter() - t
        return T

    @staticmethod
    def _closest(c: Candidates, cand: np.ndarray) -> np.ndarray:
        """The oracle's turn: the candidate with the least ADD under the declared symmetries, the
        error the metrics see (ADD-S calls a can flipped end over end right)."""
        model = c.obj.model
        err = add_under_symmetries(model.points, cand, c.gt_T_cam_obj, symmetry_transforms(model.symmetries))
        return cand[int(np.argmin(err))]

    def _near(self, c: Candidates, T: np.ndarray) -> np.ndarray:
        model = c.obj.model
        near = near_turns(model.points, model.normals)
        if self.rater == "oracle":
            return self._closest(c, turn_candidates(T, near))
        mesh = getattr(c.obj, "mesh", None)
        if mesh is None:  # nothing to render (a model built in memory): the pose stays
            return T
        # not refined again: the turn keeps the body where ICP put it, and ICP from the turned
        # pose drifted right poses away on the tuning sets (docs/notes/scorer.md)
        return choose_near_turn(c.scene.depth, c.scene.K, _renderer(mesh), model.diameter, T, near)[1]

    def _twin(self, c: Candidates, T: np.ndarray) -> np.ndarray:
        model = c.obj.model
        twins = twin_turns(model.points, model.normals)
        mesh = getattr(c.obj, "mesh", None) if len(twins) else None
        if mesh is None or not getattr(model, "has_color", True):  # colour is the twins' test
            return T
        icp = functools.partial(_icp, c.scene, model)
        if self.rater == "oracle":
            cand = turn_candidates(T, twins)
            return self._closest(c, np.concatenate([cand[:1], np.stack([icp(t) for t in cand[1:]])]))
        return choose_twin_turn(prepare_observation(c.scene), c.scene.depth, model, _renderer(mesh), T, twins,
                                refine=icp)[1]


_RENDERERS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()
_RENDERERS_LOCK = threading.Lock()


def _renderer(mesh) -> DepthRenderer:
    """One depth renderer per mesh (a library object's), kept while the mesh lives."""
    with _RENDERERS_LOCK:
        if mesh not in _RENDERERS:
            _RENDERERS[mesh] = DepthRenderer.from_trimesh(mesh)
        return _RENDERERS[mesh]


class Confidence:
    """The chosen pose's evidence and its calibrated probability of being right (rated
    methods; `app.estimation.confidence`)."""

    def __init__(self, conf: ConfidenceConfig, rater: str, scorer=None):
        self.cfg, self.rater, self.scorer = conf, rater, scorer

    def __call__(self, c: Candidates, T: np.ndarray, ratings: np.ndarray, chosen: int) -> tuple[dict, float | None]:
        if self.rater not in RERATABLE:
            return {}, None
        t = time.perf_counter()
        evidence = c.weighed.get((int(chosen), np.asarray(T, dtype=np.float64).tobytes()))
        if evidence is None:
            evidence = pose_evidence(prepare_observation(c.scene), c.obj, T, c.hyps, ratings, chosen, self.rater,
                                     self.scorer)
        confidence = confidence_of(evidence, self.rater, self.cfg.calibration)
        c.timings["confidence"] = time.perf_counter() - t
        return evidence, confidence

    def calibration(self):
        """The fit the confidence is weighed by (None: this rater has none, or is not rated)."""
        if self.rater not in RERATABLE:
            return None
        return load_calibration(self.rater, self.cfg.calibration or None) if self.cfg.calibration != "" else None

    def of_candidates(self, c: Candidates, T: np.ndarray, chosen: np.ndarray, ratings: np.ndarray) -> np.ndarray | None:
        """(k,) the confidence of each pose `T[j]` as if hypothesis `chosen[j]` were the one kept
        (None where the rater has no calibration)."""
        if self.rater not in RERATABLE:
            return None
        evidence = pose_evidences(prepare_observation(c.scene), c.obj, T, c.hyps, ratings, chosen, self.rater,
                                  self.scorer)
        if len(T) == 1:  # one pose alone: `pose_evidence`'s numbers, kept for the confidence stage
            c.weighed[(int(chosen[0]), np.asarray(T[0], dtype=np.float64).tobytes())] = evidence[0]
        out = [confidence_of(e, self.rater, self.cfg.calibration) for e in evidence]
        return None if any(p is None for p in out) else np.array(out, dtype=np.float64)
