"""`bench scoring`: features and scorer time for 100 and 1100 hypotheses x 1000 points.

Reports medians over `--repeats` runs of: `features_s` (app.scoring.features.point_differences
on a rendered 640x480 scene), `scoring_s` (the shipped scorer's fast path: groupings precomputed
once per object for 42 viewing directions, as at registration: `grouping_once_s`; each
hypothesis uses its nearest direction's), `exact_scoring_s` for
100 hypotheses (per-hypothesis FPS + ball query, the paper's network), `rating_s`: what the
estimator spends per object, the fast scores plus the exact network on the best
`exact_top_n` of them, each averaged over `exact_subsets` point subsets as well
(`EstimatorConfig.rating.exact_top_n`, `exact_subsets`), and `gemm_s`: a dense
square float32 matrix multiply with the same number of multiply-adds as the network
(`network_gmac`), timed in the same run with the same threads, in turn with the 1100
hypotheses' scoring (`scoring_over_gemm`: ratio of the medians; `scoring_over_gemm_paired`: median
of the per-turn ratios), the yardstick of the target (scoring 1100 <= 0.15 s and <= 2 x gemm).
`peak_rss_mb` is the process's peak resident memory.
"""

from __future__ import annotations

import argparse
import resource
import time

import numpy as np

from app.core.environment import environment
from app.core.timing import median_time, paired_median_times
from app.core.types import replace
from app.estimation.cascade import exact_cascade
from app.estimation.config import EstimatorConfig
from app.scoring.architecture import FC, SA1, SA2, SA3_MLP
from app.scoring.features import point_differences, prepare_observation
from app.scoring.grouping import view_groupings
from app.scoring.network import ZephyrScorer
from app.scoring.samples import perturbed_poses
from app.scoring.weights import DEFAULT_WEIGHTS, load_scorer
from app.studies.hypothesis_scenes import object_model_from_mesh, render_scene, textured_box


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--threads", type=int, default=2, help="torch threads")
    parser.add_argument("--points", type=int, default=1000)
    parser.add_argument("--weights", default=None, help="scorer weights (default: the shipped ones)")
    parser.add_argument("--no-exact", action="store_true", help="skip the slow exact-network timing")


def network_macs_per_hypothesis(n_points: int = 1000) -> int:
    """Multiply-adds of the paper's network for one hypothesis (grouped rows x Cin x Cout)."""
    s1, _, k1, (a, b) = SA1
    s2, _, k2, (c, d) = SA2
    e, f = SA3_MLP
    macs = s1 * k1 * (7 * a + a * b)
    macs += s2 * k2 * ((2 + b) * c + c * d)
    macs += s2 * ((2 + d) * e + e * f)
    macs += f * FC[0] + FC[0] * FC[1] + FC[1]
    return int(macs)


def run(args: argparse.Namespace) -> dict:
    import torch

    torch.set_num_threads(max(1, args.threads))
    rng = np.random.default_rng(args.seed)
    mesh = textured_box((0.16, 0.11, 0.07), seed=args.seed)
    scene = render_scene(mesh, seed=args.seed)
    model = object_model_from_mesh(mesh, seed=args.seed)
    n = args.points
    idx = np.sort(rng.choice(len(model.points), n, replace=len(model.points) < n))
    model = replace(model, points=model.points[idx], normals=model.normals[idx], colors=model.colors[idx])
    obs = prepare_observation(scene.frame)
    if args.weights or DEFAULT_WEIGHTS.is_file():
        net = load_scorer(args.weights)
        weights = str(args.weights or DEFAULT_WEIGHTS)
    else:
        net = ZephyrScorer().eval()
        weights = "random init (no shipped weights yet)"
    t = time.perf_counter()
    views = view_groupings(model.points)
    grouping_s = time.perf_counter() - t
    cascade = EstimatorConfig().rating  # the estimator's exact re-rating settings
    out: dict = {"threads": args.threads, "points": n, "repeats": args.repeats, "weights": weights,
                 "grouping_once_s": grouping_s, "features_s": {}, "scoring_s": {}, "rating_s": {},
                 "exact_top_n": cascade.exact_top_n, "exact_subsets": cascade.exact_subsets}
    feats = {}

    def rate(m: int, T: np.ndarray) -> np.ndarray:
        fast = net.score(feats[m], views=views, poses=T).numpy().astype(np.float64)
        return exact_cascade(net, feats[m], fast, out["exact_top_n"], subsets=out["exact_subsets"])

    macs = network_macs_per_hypothesis(n) * 1100
    k = int(round(macs ** (1 / 3)))
    a = torch.randn(k, k)
    b = torch.randn(k, k)
    for m in (100, 1100):
        T = perturbed_poses(scene.T_cam_obj, m, model.diameter, rng)
        out["features_s"][str(m)] = median_time(lambda T=T: point_differences(obs, model, T), args.repeats, warmup=True)
        feats[m] = point_differences(obs, model, T)
        score = lambda m=m, T=T: net.score(feats[m], views=views, poses=T)  # noqa: E731
        if m == 1100:  # scoring and the gemm taken in turn, so that both see the same machine
            out["scoring_s"][str(m)], gemm, paired = paired_median_times(score, lambda: a @ b, args.repeats)
        else:
            out["scoring_s"][str(m)] = median_time(score, args.repeats, warmup=True)
        out["rating_s"][str(m)] = median_time(lambda m=m, T=T: rate(m, T), args.repeats, warmup=True)
    if not args.no_exact:
        out["exact_scoring_s"] = {"100": median_time(lambda: net.score(feats[100], exact=True), 1, warmup=True)}
    out["network_gmac"] = {"1100": macs / 1e9}
    out["gemm_s"] = gemm * macs / k**3
    out["gemm_shape"] = [k, k, k]
    out["scoring_over_gemm"] = out["scoring_s"]["1100"] / out["gemm_s"]
    out["scoring_over_gemm_paired"] = paired * k**3 / macs
    out["targets"] = {"scoring_1100_s": 0.15, "scoring_over_gemm": 2.0, "features_1100_s": 0.03}
    out["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    out["environment"] = environment()
    return out
