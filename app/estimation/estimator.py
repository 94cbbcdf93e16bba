"""One call a reader can remember: `estimate_pose(frame, obj, method)` -> `PoseEstimate`.

The generators, the rating and the refiner are separate stages; the method name says which
generators feed the set (`ppf`, `sift`, `both`) and who rates it (`zephyr`: the learned scorer;
`handcrafted`: a hand-written agreement score; `oracle`: the hypothesis closest to ground
truth, an upper bound). A bare `ppf` / `sift` keeps the generator's own ranking.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from app.core.errors import AppError
from app.core.types import PoseEstimate, PoseHypotheses, RGBDFrame
from app.estimation.confidence import centres
from app.estimation.config import EstimatorConfig
from app.geometry.scene import Scene

METHODS = ("ppf", "sift", "ppf+zephyr", "sift+zephyr", "both+zephyr", "both+handcrafted", "both+oracle", "ppf+oracle")
DEFAULT_METHOD = "both+zephyr"


RERATABLE = ("zephyr", "handcrafted")
"""Raters that see the observation, so refined poses can be rated again (`refine.top_k`)."""


def parse_method(method: str) -> tuple[tuple[str, ...], str]:
    if method not in METHODS:
        raise AppError(f"unknown method '{method}'; choose one of: {', '.join(METHODS)}")
    gen, _, rater = method.partition("+")
    sources = ("ppf", "sift") if gen == "both" else (gen,)
    return sources, rater or "generator"


def generate_hypotheses(frame: RGBDFrame, obj, sources, config: EstimatorConfig, timings: dict) -> PoseHypotheses:
    parts = []
    if "ppf" in sources:
        from app.hypotheses.ppf import ppf_hypotheses
        from app.hypotheses.ppf_model import PPFModel

        t = time.perf_counter()
        table = obj.extra("ppf.npz", "PPF table", PPFModel.load)
        parts.append(ppf_hypotheses(frame, table, obj.model, top_k=config.ppf.top_k, seed=config.seed,
                                    **config.ppf.settings()))
        timings["ppf"] = time.perf_counter() - t
    if "sift" in sources:
        from app.hypotheses.sift import SiftModel, sift_hypotheses

        t = time.perf_counter()
        features = obj.extra("sift.npz", "SIFT features", SiftModel.load)
        parts.append(sift_hypotheses(frame, features, seed=config.seed, **dataclasses.asdict(config.sift)))
        timings["sift"] = time.perf_counter() - t
    return PoseHypotheses.concatenate(parts)


def rate_hypotheses(frame, obj, hyps: PoseHypotheses, rater: str, config: EstimatorConfig, timings: dict,
                    scorer=None, gt_T_cam_obj: np.ndarray | None = None, obs=None, plane=False) -> np.ndarray:
    """(M,) ratings, higher is better; -inf for pruned hypotheses. `obs`: the frame's
    `prepare_observation`, `plane`: its `support_plane` (None: there is none), when the caller
    already has them (it rates the same frame twice)."""
    if rater == "generator":
        return hyps.scores.astype(np.float64)
    if rater == "oracle":
        if gt_T_cam_obj is None:
            raise AppError("the oracle needs ground truth; it is only available on datasets with scene_gt.json")
        from app.geometry.pose_error import adds_or_add

        return -adds_or_add(obj.model, hyps.T_cam_obj, gt_T_cam_obj)
    from app.scoring.features import free_space_from_features, point_differences_full, prepare_observation
    from app.scoring.handcrafted import scores_from_features
    from app.scoring.visibility import demote_unsupported, visible_support

    if obs is None:
        t = time.perf_counter()
        obs = prepare_observation(frame)
        timings["observation"] = time.perf_counter() - t
    t = time.perf_counter()
    pd = point_differences_full(obs, obj.model, hyps, need_mask=True)
    feats, valid = pd.features, pd.valid
    viol = free_space_from_features(feats, valid).numpy()  # one projection serves every check
    support = visible_support(feats, valid)
    timings["projection"] = time.perf_counter() - t
    t = time.perf_counter()
    if rater == "handcrafted":
        scores = np.asarray(scores_from_features(feats, valid, obj.model), dtype=np.float64)
    else:
        if scorer is None:
            from app.scoring.weights import load_scorer

            scorer = load_scorer()
        scores = scorer.score(feats, model_points=obj.model.points, poses=hyps.T_cam_obj).cpu().numpy().astype(np.float64)
    timings["scoring"] = time.perf_counter() - t
    if config.rating.free_space_threshold is not None:
        pruned = viol > config.rating.free_space_threshold
        if pruned.all():  # never prune everything: keep the least-violating ones rated
            pruned = viol > viol.min()
        scores = np.where(pruned, -np.inf, scores)
    if config.rating.support_plane_threshold is not None:
        t = time.perf_counter()
        from app.estimation.support_plane import plane_penetration, support_plane

        plane = support_plane(frame, config.seed) if plane is False else plane
        if plane is not None:
            pen = plane_penetration(obj.model.points, hyps.T_cam_obj, plane)
            sunk = pen > config.rating.support_plane_threshold
            if not (sunk | ~np.isfinite(scores)).all():  # never prune everything
                scores = np.where(sunk, -np.inf, scores)
        timings["support_plane"] = timings.get("support_plane", 0.0) + time.perf_counter() - t
    scores = demote_unsupported(scores, support, config.rating.min_support, config.rating.min_support_ratio)
    if rater == "zephyr" and config.rating.exact_top_n > 0:
        t = time.perf_counter()
        from app.estimation.cascade import exact_cascade

        scores = exact_cascade(scorer, feats, scores, config.rating.exact_top_n, subsets=config.rating.exact_subsets,
                               seed=config.seed)
        # The exact scores must not lift the unsupported back.
        scores = demote_unsupported(scores, support, config.rating.min_support, config.rating.min_support_ratio)
        timings["scoring_exact"] = time.perf_counter() - t
    return scores


def active_sources(obj, sources: tuple[str, ...]) -> tuple[str, ...]:
    """Drop SIFT for an untextured object: it has nothing to match."""
    if "sift" in sources and not getattr(obj.model, "has_color", True):
        return tuple(s for s in sources if s != "sift")
    return sources


def rate_and_refine(frame: RGBDFrame, obj, hyps: PoseHypotheses, rater: str, config: EstimatorConfig, timings: dict,
                    scorer=None, gt_T_cam_obj: np.ndarray | None = None) -> PoseEstimate | None:
    """The stages after generation: rate every hypothesis, take the best, refine it by ICP.

    `timings` already holds the generators' seconds; 'total' becomes their sum plus this part.
    """
    if len(hyps) == 0:
        return None
    rated = _rate_all(frame, obj, hyps, rater, config, timings, scorer, gt_T_cam_obj)
    return _refine_best(frame, obj, rated, rated.ratings, rater, config, timings, gt_T_cam_obj)


@dataclass
class _Rated:
    """A rated hypothesis set and what rating it needed, kept for refining one or more of it."""

    hyps: PoseHypotheses
    ratings: np.ndarray
    obs: object
    plane: object
    scorer: object
    generation_s: float
    t0: float


def _rate_all(frame, obj, hyps, rater, config, timings, scorer, gt_T_cam_obj) -> _Rated:
    t0 = time.perf_counter()
    generation_s = sum(timings.values())
    if rater == "zephyr" and scorer is None:  # loaded here: the confidence scores with it too
        from app.scoring.weights import load_scorer

        scorer = load_scorer()
    if config.rating.align_iterations > 0 and rater != "generator":
        hyps = align_generated(frame, obj, hyps, config.rating.align_iterations)
        timings["align"] = time.perf_counter() - t0
    obs = None
    if rater in RERATABLE:  # prepared once: the top-k re-rating looks at the same frame
        from app.scoring.features import prepare_observation

        t = time.perf_counter()
        obs = prepare_observation(frame)
        timings["observation"] = time.perf_counter() - t
    plane = False
    if rater in RERATABLE and config.rating.support_plane_threshold is not None:
        from app.estimation.support_plane import support_plane

        t = time.perf_counter()
        plane = support_plane(frame, config.seed)  # found once: the top-k re-rating uses it again
        timings["support_plane"] = time.perf_counter() - t
    ratings = rate_hypotheses(frame, obj, hyps, rater, config, timings, scorer, gt_T_cam_obj, obs=obs, plane=plane)
    return _Rated(hyps, ratings, obs, plane, scorer, generation_s, t0)


def _refine_best(frame, obj, rated: _Rated, ratings: np.ndarray, rater: str, config: EstimatorConfig, timings: dict,
                 gt_T_cam_obj, first: bool = True) -> PoseEstimate:
    """The best of `ratings` (the set's ratings, or a copy with some set to -inf) refined, with
    its confidence."""
    hyps, obs, plane, scorer = rated.hyps, rated.obs, rated.plane, rated.scorer
    t_start = time.perf_counter()
    chosen = int(np.argmax(ratings))
    T = hyps.T_cam_obj[chosen]
    if config.refine.icp:
        from app.hypotheses.icp import refine_pose

        t = time.perf_counter()
        k = min(int(config.refine.top_k), int(np.isfinite(ratings).sum()))
        if k > 1 and rater in RERATABLE:
            chosen, T = _refine_and_rerate(frame, obj, hyps, ratings, k, rater, config, scorer, obs, plane)
        else:
            res = refine_pose(frame, obj.model, T)
            if res.converged:
                T = res.T_cam_obj
        timings["icp"] = time.perf_counter() - t
    if config.refine.turn_by_colour and (rater == "oracle" or (rater in RERATABLE and getattr(obj.model, "has_color", True))):
        t = time.perf_counter()
        T = _best_turn(obj, T, rater, obs, gt_T_cam_obj)  # obs: prepared above for the rated methods
        timings["turns"] = time.perf_counter() - t
    evidence, confidence = {}, None
    if rater in RERATABLE:
        from app.estimation.confidence import confidence_of, pose_evidence

        t = time.perf_counter()
        evidence = pose_evidence(obs, obj, T, hyps, ratings, chosen, rater, scorer)
        confidence = confidence_of(evidence, rater, config.confidence.calibration)
        timings["confidence"] = time.perf_counter() - t
    if first:
        timings["total"] = rated.generation_s + time.perf_counter() - rated.t0
    else:  # a further instance of the same set: its own refinement's time
        timings["total"] = time.perf_counter() - t_start
    score = float(ratings[chosen]) if np.isfinite(ratings[chosen]) else float(hyps.scores[chosen])
    found = confidence is None or confidence >= config.confidence.min_confidence
    return PoseEstimate(obj.name, T, score, hyps, rated.ratings, chosen, timings, confidence, found, evidence)


def _best_turn(obj, T: np.ndarray, rater: str, obs, gt_T_cam_obj) -> np.ndarray:
    """T or one of its shape turns: by colour for a rater (`obs`: the frame's observation), by
    the ground truth for the oracle."""
    from app.estimation.turns import choose_turn, shape_turns, turn_candidates

    turns = shape_turns(obj.model.points, obj.model.normals)
    if len(turns) == 0:
        return T
    if rater == "oracle":
        from app.geometry.pose_error import adds_or_add

        cand = turn_candidates(T, turns)
        return cand[int(np.argmin(adds_or_add(obj.model, cand, gt_T_cam_obj)))]
    return choose_turn(obs, obj.model, T, turns)[1]


def align_generated(frame: RGBDFrame, obj, hyps: PoseHypotheses, iterations: int) -> PoseHypotheses:
    """The hypotheses moved onto the observed surface (`app.hypotheses.align`), same order."""
    from app.hypotheses.align import NORMALS_STEP, align_hypotheses

    scene = Scene.of(frame)
    T = align_hypotheses(scene.depth, scene.K, scene.normals(NORMALS_STEP), obj.model.points, obj.model.normals,
                         hyps.T_cam_obj, iterations)
    return PoseHypotheses(T, hyps.scores, hyps.source)


def _refine_and_rerate(frame, obj, hyps: PoseHypotheses, ratings: np.ndarray, k: int, rater: str,
                       config: EstimatorConfig, scorer, obs, plane=False) -> tuple[int, np.ndarray]:
    """(index of the kept hypothesis, its refined pose) among the k best-rated, re-rated after ICP."""
    from app.hypotheses.icp import refine_pose

    top = np.argsort(-ratings, kind="stable")[:k]
    refined = []
    for i in top:  # k Open3D ICP calls (k is small); the re-rating below is one batch
        res = refine_pose(frame, obj.model, hyps.T_cam_obj[i])
        refined.append(res.T_cam_obj if res.converged else hyps.T_cam_obj[i])
    again = PoseHypotheses(np.stack(refined), hyps.scores[top], hyps.source[top])
    r2 = rate_hypotheses(frame, obj, again, rater, config, {}, scorer, obs=obs, plane=plane)  # never all pruned
    j = int(np.argmax(r2))
    return int(top[j]), again.T_cam_obj[j]


def estimate_pose(frame: RGBDFrame, obj, method: str = "both+zephyr", scorer=None,
                  config: EstimatorConfig | None = None, gt_T_cam_obj: np.ndarray | None = None) -> PoseEstimate | None:
    """Estimate the pose of library object `obj` (`app.library.LibraryObject`) in `frame`.

    Returns None when no generator produced a hypothesis (e.g. the object is not in view);
    the caller decides whether that is an error.
    """
    config = config or EstimatorConfig()
    sources, rater = parse_method(method)
    frame = Scene.of(frame)  # what the stages derive from the frame, made once
    frame.check_depth()
    timings: dict[str, float] = {}
    hyps = generate_hypotheses(frame, obj, active_sources(obj, sources), config, timings)
    return rate_and_refine(frame, obj, hyps, rater, config, timings, scorer, gt_T_cam_obj)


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


def estimate_poses(frame: RGBDFrame, obj, method: str = "both+zephyr", instances: int | None = 1, scorer=None,
                   config: EstimatorConfig | None = None, gt_T_cam_obj: np.ndarray | None = None,
                   require_found: bool = True) -> list[PoseEstimate]:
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
    config = config or EstimatorConfig()
    sources, rater = parse_method(method)
    frame = Scene.of(frame)  # what the stages derive from the frame, made once
    frame.check_depth()
    timings: dict[str, float] = {}
    hyps = generate_hypotheses(frame, obj, active_sources(obj, sources), config, timings)
    if len(hyps) == 0:
        return []
    rated = _rate_all(frame, obj, hyps, rater, config, timings, scorer, gt_T_cam_obj)
    limit = MAX_AUTO_INSTANCES if instances is None else int(instances)
    radius = config.confidence.instance_radius * obj.model.diameter
    c = centres(obj.model.points, rated.hyps.T_cam_obj)
    r = rated.ratings.copy()
    out: list[PoseEstimate] = []
    kept_centres: list[np.ndarray] = []
    for _ in range(3 * limit + 2):
        if len(out) >= limit or not np.isfinite(r).any():
            break
        est = _refine_best(frame, obj, rated, r, rater, config, timings if not out else {}, gt_T_cam_obj,
                           first=not out)
        kc = centres(obj.model.points, est.T_cam_obj[None])[0]
        near = (np.linalg.norm(c - kc, axis=1) < radius) | (np.linalg.norm(c - c[est.chosen_index], axis=1) < radius)
        near[est.chosen_index] = True
        r = np.where(near, -np.inf, r)
        if any(np.linalg.norm(kc - k) < radius for k in kept_centres):
            continue
        if require_found and out and not est.found:
            break
        out.append(est)
        kept_centres.append(kc)
        if require_found and not est.found:
            break
    return out
