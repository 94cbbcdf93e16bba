"""Visible support: a hypothesis is rated on what it explains of the observation.

On real sensors a wrong pose often puts its model points where the frame says nothing: off the
image, onto missing depth (holes on dark or shiny surfaces, projector shadows beside edges), or
behind the observed surface (a pose floating behind a wall or under the table). The network
was trained on renders where such poses are rare and reads those points as occlusion; it gave
exactly them its highest scores on real frames. The support of a hypothesis is the share of
*all* its model points that project into the image, in front of the camera, onto observed depth
within `tol` of their own depth. A hypothesis that explains almost nothing cannot outrank one
that explains the frame (`demote_unsupported`).
"""

from __future__ import annotations

import numpy as np
import torch

SUPPORT_TOL_M = 0.02
"""Depth agreement (metres) for a point to count as explained: the free-space margin, so a point
is either explained, in front of the surface (free space), or behind it (occluded)."""


def visible_support(features: torch.Tensor, valid: torch.Tensor, tol: float = SUPPORT_TOL_M) -> np.ndarray:
    """(M,) float64 share of each hypothesis's N points that are valid with |D_diff| < tol.

    `features` (M, N, 7) and `valid` (M, N) as `app.scoring.features.point_differences_full`
    returns them (channel 5 is D_diff)."""
    if features.shape[0] == 0:
        return np.zeros(0)
    return ((features[..., 5].abs() < tol) & valid).double().mean(dim=1).numpy()


def move_below(scores: np.ndarray, low: np.ndarray) -> np.ndarray:
    """`scores` with the finite entries where `low` is set moved below every other finite entry,
    their order among themselves kept; -inf stays -inf. A copy."""
    out = np.array(scores, dtype=np.float64, copy=True)
    finite = np.isfinite(out)
    low = low & finite
    high = finite & ~low
    if low.any() and high.any():
        out[low] = out[low] - out[low].max() + out[high].min() - 1.0
    return out


def demote_unsupported(scores: np.ndarray, support: np.ndarray, least: float | None = None,
                       ratio: float | None = None) -> np.ndarray:
    """`scores` with every finite hypothesis whose support is below `least`, or below `ratio` x
    the best finite support, moved below the others (order kept), so that the ranking starts
    with those that explain the frame. None switches a rule off; a set where nothing passes
    keeps its order."""
    finite = np.isfinite(scores)
    low = np.zeros(len(scores), dtype=bool)
    if least is not None:
        low |= support < least
    if ratio is not None and finite.any():
        low |= support < ratio * float(support[finite].max())
    return move_below(scores, low)
