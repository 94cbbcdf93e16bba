"""One call a reader can remember: `estimate_pose(frame, obj, method)` -> `PoseEstimate`.

The generators, the rating and the refiner are separate stages; the method name says which
generators feed the set (`ppf`, `sift`, `both`) and who rates it (`zephyr`: the learned scorer;
`handcrafted`: a hand-written agreement score; `oracle`: the hypothesis closest to ground
truth, an upper bound). A bare `ppf` / `sift` keeps the generator's own ranking.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from app.core.errors import AppError
from app.core.types import PoseEstimate, PoseHypotheses, RGBDFrame
from app.estimation.confidence import DEFAULT_MIN_CONFIDENCE, NEIGHBOUR_RADIUS, centres
from app.geometry.scene import Scene

METHODS = ("ppf", "sift", "ppf+zephyr", "sift+zephyr", "both+zephyr", "both+handcrafted", "both+oracle", "ppf+oracle")


@dataclass
class EstimatorConfig:
    ppf_top_k: int = 100
    """PPF poses per object and image (method.md: the top 100)."""
    sift_max: int = 1000
    """SIFT single-match poses per object and image (method.md: up to 1000)."""
    free_space_threshold: float | None = 0.1
    """Drop a hypothesis when more than this share of its points lies > 2 cm in front of the
    observed surface (reference: 10 % on textured scenes); None disables pruning."""
    support_plane_threshold: float | None = 0.05
    """Drop a hypothesis when more than this share of its points lies > 1 cm inside the scene's
    dominant plane (the table it stands on; `app.estimation.support_plane`); None disables.
    Rated methods only (zephyr, handcrafted), as the free-space rule. A box sunk into the table
    with its top face on the table top fits depth and normals; no object can be there. Benchmark
    AR of both+zephyr with it: lmo-like 0.554 -> 0.562, ycbv-like 0.650 -> 0.664
    (docs/notes/scorer.md, ninth session)."""
    turn_by_colour: bool = True
    """After refinement, compare the chosen pose with its shape turns (rotations that map the
    model's points onto themselves: a can about its axis, a box half way about its axes;
    `app.estimation.turns`) by colour alone and keep the best; depth and normals cannot tell
    them apart. Rated methods on objects with colour; the oracle takes the turn closest to the
    ground truth, so it stays the upper bound. On the ycbv-like benchmark it raised both+zephyr
    from 0.664 to 0.735 AR (docs/notes/scorer.md, ninth session)."""
    icp: bool = True
    refine_top_k: int = 5
    """ICP-refine the k best-rated hypotheses, rate the refined poses again with the same rater
    and keep the best (1 = the paper: refine only the best one). Several near-correct
    hypotheses often sit just below a wrong top-1; after ICP the right one fits better. On the
    benchmarks' cached hypotheses k = 5 raised the share of final poses within 0.05 d by
    0.03-0.10 over k = 1 at 4 more ICP runs per object (docs/notes/scorer.md)."""
    align_iterations: int = 3
    """Projective point-to-plane iterations applied to every generated hypothesis before it is
    rated (`app.hypotheses.align`; 0 = rate the generators' poses as they are, the paper). Not
    for a bare generator's own ranking (`ppf`, `sift`). On the benchmarks' cached hypotheses
    (shipped weights, every 2nd target) it raised the final poses within 0.1 d from 0.602 to
    0.637 (lmo-like) and 0.458 to 0.464 (ycbv-like) at refine_top_k 5, and within 0.05 d on
    lmo-like from 0.558 to 0.611 (docs/notes/scorer.md, third session)."""
    exact_top_n: int = 16
    """Rate the n best of the fast (per-view grouping) ratings again with the network's exact
    per-hypothesis grouping (FPS + ball query on each hypothesis's own (u, v), the paper's
    network) and rank those n first, by that score (0 = fast ratings only). The shortcut's
    grouping only approximates each hypothesis's own projection, which among near-equal poses at
    the top costs the right one its place. ~0.1 s per object with 2,000 points. Benchmark AR of
    both+zephyr with it: lmo-like 0.612 (0.618 without), ycbv-like 0.618 (0.577); 16 to 64 gave
    the same (docs/notes/scorer.md, fifth session)."""
    exact_subsets: int = 4
    """The exact score of each of those n is the mean over all model points and this many random
    3/4 subsets (`exact_cascade(subsets=...)`; 0 = one grouping of all points). It averages out
    part of the grouping's dependence on which points farthest point sampling picks: pre-ICP
    top-1 within 0.1 d on validation 0.802 -> 0.816, lmo-like 0.664 -> 0.699, ycbv-like
    0.560 -> 0.577 (every 2nd target), at 4x the exact stage's time."""
    min_support: float | None = 0.025
    """Rank a rated hypothesis below all others when its visible support (the share of its
    model points on observed depth within 2 cm, `app.scoring.visibility`) is under this share;
    None disables. Points off the image, over depth holes or behind the observed surface then
    never make a pose look good. 0.025 from the targets' own definition, not from data: a BOP
    target is at least 10 % visible, about half of a model faces the camera, and half of that
    may fall on depth holes (docs/notes/scorer.md, eleventh session)."""
    min_support_ratio: float | None = None
    """The same, relative: under this ratio of the best support in the set (None: off). 0.25
    and more cost partly hidden objects their place on simulated rooms (scorer.md)."""
    min_confidence: float = DEFAULT_MIN_CONFIDENCE
    """A pose counts as found when its calibrated confidence reaches this (`--min-confidence`;
    `app.estimation.confidence`)."""
    calibration: str | None = None
    """Calibration JSON (None: the shipped assets/scorer/calibration.json)."""
    instance_radius: float = NEIGHBOUR_RADIUS
    """Several instances: hypotheses whose centre lies within this share of the diameter of a
    kept instance's are suppressed (pose-space non-maximum suppression)."""
    seed: int = 0
    ppf_settings: dict = field(default_factory=dict)


RERATABLE = ("zephyr", "handcrafted")
"""Raters that see the observation, so refined poses can be rated again (refine_top_k)."""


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
        parts.append(ppf_hypotheses(frame, table, obj.model, top_k=config.ppf_top_k, seed=config.seed, **config.ppf_settings))
        timings["ppf"] = time.perf_counter() - t
    if "sift" in sources:
        from app.hypotheses.sift import SiftModel, sift_hypotheses

        t = time.perf_counter()
        features = obj.extra("sift.npz", "SIFT features", SiftModel.load)
        parts.append(sift_hypotheses(frame, features, max_hypotheses=config.sift_max, seed=config.seed))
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
    if config.free_space_threshold is not None:
        pruned = viol > config.free_space_threshold
        if pruned.all():  # never prune everything: keep the least-violating ones rated
            pruned = viol > viol.min()
        scores = np.where(pruned, -np.inf, scores)
    if config.support_plane_threshold is not None:
        t = time.perf_counter()
        from app.estimation.support_plane import plane_penetration, support_plane

        plane = support_plane(frame, config.seed) if plane is False else plane
        if plane is not None:
            pen = plane_penetration(obj.model.points, hyps.T_cam_obj, plane)
            sunk = pen > config.support_plane_threshold
            if not (sunk | ~np.isfinite(scores)).all():  # never prune everything
                scores = np.where(sunk, -np.inf, scores)
        timings["support_plane"] = timings.get("support_plane", 0.0) + time.perf_counter() - t
    scores = demote_unsupported(scores, support, config.min_support, config.min_support_ratio)
    if rater == "zephyr" and config.exact_top_n > 0:
        t = time.perf_counter()
        from app.estimation.cascade import exact_cascade

        scores = exact_cascade(scorer, feats, scores, config.exact_top_n, subsets=config.exact_subsets,
                               seed=config.seed)
        # The exact scores must not lift the unsupported back.
        scores = demote_unsupported(scores, support, config.min_support, config.min_support_ratio)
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
    if config.align_iterations > 0 and rater != "generator":
        hyps = align_generated(frame, obj, hyps, config.align_iterations)
        timings["align"] = time.perf_counter() - t0
    obs = None
    if rater in RERATABLE:  # prepared once: the top-k re-rating looks at the same frame
        from app.scoring.features import prepare_observation

        t = time.perf_counter()
        obs = prepare_observation(frame)
        timings["observation"] = time.perf_counter() - t
    plane = False
    if rater in RERATABLE and config.support_plane_threshold is not None:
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
    if config.icp:
        from app.hypotheses.icp import refine_pose

        t = time.perf_counter()
        k = min(int(config.refine_top_k), int(np.isfinite(ratings).sum()))
        if k > 1 and rater in RERATABLE:
            chosen, T = _refine_and_rerate(frame, obj, hyps, ratings, k, rater, config, scorer, obs, plane)
        else:
            res = refine_pose(frame, obj.model, T)
            if res.converged:
                T = res.T_cam_obj
        timings["icp"] = time.perf_counter() - t
    if config.turn_by_colour and (rater == "oracle" or (rater in RERATABLE and getattr(obj.model, "has_color", True))):
        t = time.perf_counter()
        T = _best_turn(obj, T, rater, obs, gt_T_cam_obj)  # obs: prepared above for the rated methods
        timings["turns"] = time.perf_counter() - t
    evidence, confidence = {}, None
    if rater in RERATABLE:
        from app.estimation.confidence import confidence_of, pose_evidence

        t = time.perf_counter()
        evidence = pose_evidence(obs, obj, T, hyps, ratings, chosen, rater, scorer)
        confidence = confidence_of(evidence, rater, config.calibration)
        timings["confidence"] = time.perf_counter() - t
    if first:
        timings["total"] = rated.generation_s + time.perf_counter() - rated.t0
    else:  # a further instance of the same set: its own refinement's time
        timings["total"] = time.perf_counter() - t_start
    score = float(ratings[chosen]) if np.isfinite(ratings[chosen]) else float(hyps.scores[chosen])
    found = confidence is None or confidence >= config.min_confidence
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
    hypotheses within `instance_radius` x diameter of it are suppressed. Beyond the first, only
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
    radius = config.instance_radius * obj.model.diameter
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
