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
from app.scoring.features import Observation, model_tensors, point_differences_full


def handcrafted_scores(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray,
    depth_tol: float = 0.01,
    cos_min: float = 0.8,
    color_sigma: float = 0.2,
    margin: float = 0.02,
    free_space_weight: float = 1.0,
) -> np.ndarray:
    """(M,) float64 scores, higher is better (about [-1, 1])."""
    pd = point_differences_full(obs, model, hyps, need_mask=True)
    f, valid = pd.features, pd.valid
    if f.shape[0] == 0:
        return np.zeros(0)
    with torch.no_grad():
        d = f[..., 5]
        inlier = valid & (d.abs() < depth_tol) & (f[..., 6] > cos_min)
        if model.has_color:
            sat = model_tensors(model).hsv[:, 1]  # (N,)
            h = 2.0 * f[..., 2] * sat  # hue difference in [0, 1], weighted by saturation
            dist2 = h.square() + f[..., 3].square() + f[..., 4].square()
            w = torch.exp(-0.5 * dist2 / (color_sigma**2))
            agree = (inlier.float() * w).mean(dim=1)
        else:
            agree = inlier.float().mean(dim=1)
        free = ((d < -margin) & valid).float().mean(dim=1)
        score = agree - free_space_weight * free
    return score.double().numpy()
