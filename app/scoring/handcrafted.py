"""A hand-written hypothesis score: the `both+handcrafted` baseline the network must beat.

Score of a hypothesis = (sum over model points of inlier x colour agreement) / N - free-space
penalty, where a point is an inlier when it projects into the image onto observed depth that
agrees within `depth_tol` and the observed normal agrees (cos > `cos_min`). Colour agreement is
a Gaussian of the HSV difference with the hue term weighted by the model colour's saturation
(hue means nothing for greys). Dividing by all N points (not the visible ones) rewards poses
that explain more of the object, like the fitness of ICP. The penalty is the share of points
more than `margin` in front of the observed surface (physically impossible). Uses the same
features as the network, so the comparison isolates the learned rating.
"""

from __future__ import annotations

import numpy as np
import torch

from app.core.types import ObjectModel, PoseHypotheses
from app.scoring.features import (
    DEFAULT_CHUNK,
    DEFAULT_THREADS,
    Observation,
    limit_threads,
    model_tensors,
    point_differences_full,
)


def handcrafted_scores(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray,
    threads: int | None = DEFAULT_THREADS,
    **weights,
) -> np.ndarray:
    """(M,) float64 scores, higher is better (about [-1, 1]); `weights` as `scores_from_features`."""
    pd = point_differences_full(obs, model, hyps, need_mask=True, threads=threads)
    return scores_from_features(pd.features, pd.valid, model, threads=threads, **weights)


def scores_from_features(
    f: torch.Tensor,
    valid: torch.Tensor,
    model: ObjectModel,
    depth_tol: float = 0.01,
    cos_min: float = 0.8,
    color_sigma: float = 0.2,
    margin: float = 0.02,
    free_space_weight: float = 1.0,
    threads: int | None = DEFAULT_THREADS,
) -> np.ndarray:
    """The score of already computed point differences (M, N, 7) and their validity (M, N), so
    that a caller who also needs them for other checks projects the hypotheses once."""
    if f.shape[0] == 0:
        return np.zeros(0)
    sat = model_tensors(model).hsv[:, 1] if model.has_color else None  # (N,)
    score = torch.empty(f.shape[0])
    with torch.no_grad(), limit_threads(threads):
        for s in range(0, f.shape[0], DEFAULT_CHUNK):  # blocks of hypotheses stay in cache
            fb, vb = f[s : s + DEFAULT_CHUNK], valid[s : s + DEFAULT_CHUNK]
            d = fb[..., 5]
            inlier = vb & (d.abs() < depth_tol) & (fb[..., 6] > cos_min)
            if sat is not None:
                h = 2.0 * fb[..., 2] * sat  # hue difference in [0, 1], weighted by saturation
                dist2 = h.square_() + fb[..., 3].square() + fb[..., 4].square()
                agree = (torch.exp_(dist2.mul_(-0.5 / color_sigma**2)) * inlier).mean(dim=1)
            else:
                agree = inlier.float().mean(dim=1)
            free = ((d < -margin) & vb).float().mean(dim=1)
            score[s : s + DEFAULT_CHUNK] = agree - free_space_weight * free
    return score.double().numpy()
