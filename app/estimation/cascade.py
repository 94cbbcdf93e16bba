"""The exact cascade: the best fast ratings rated again by the exact network, ranked first.

A rating policy of the estimator, not part of the network: the fast path's shared groupings
rank the whole set cheaply, and only its top n pay for the paper's per-hypothesis grouping.
"""

from __future__ import annotations

import numpy as np
import torch

from app.core.cores import map_spare
from app.scoring.threads import single_threaded_ops
from app.scoring.visibility import move_below


def exact_cascade(scorer, feats, scores: np.ndarray, n: int, subsets: int = 0, subset_fraction: float = 0.75,
                  seed: int = 0) -> np.ndarray:
    """`scores` with its n best finite entries replaced by the exact network's scores and every
    other finite entry moved below the lowest of those (order kept), so that the ranking (argmax,
    top-k) follows the exact rating first. -inf (pruned) stays -inf.

    `subsets` > 0: the exact score is the mean over the full point set and that many random
    subsets (`subset_fraction` of the points, fixed `seed`). The exact grouping depends on which
    points farthest point sampling picks; averaging over several samples takes out part of that
    noise (docs/notes/scorer.md, fifth session).
    """
    finite = np.isfinite(scores)
    top = np.argsort(-scores, kind="stable")[: min(int(n), int(finite.sum()))]
    if len(top) == 0:
        return scores
    f = feats[torch.as_tensor(top)]
    rng = np.random.default_rng(seed)
    n_pts = f.shape[1]
    k = max(1, int(round(subset_fraction * n_pts)))
    point_sets = [None] + [torch.as_tensor(np.sort(rng.choice(n_pts, k, replace=False))) for _ in range(int(subsets))]
    # the subsets two at a time (`score_point_sets` groups them in one batch)
    batches = [point_sets[:1]] + [point_sets[i : i + 2] for i in range(1, len(point_sets), 2)]

    def rated(batch):
        return [x.cpu().numpy().astype(np.float64) for x in scorer.score_point_sets(f, batch)]

    with single_threaded_ops():  # the batches on idle cores (`app.core.cores`), each on one torch thread
        parts = [p for batch in map_spare(rated, batches) for p in batch]
    exact = parts[0]
    for p in parts[1:]:  # summed in the sets' order: the same bits however they ran
        exact += p
    if subsets > 0:
        exact /= 1 + int(subsets)
    out = scores.copy()
    out[top] = exact
    rest = finite.copy()
    rest[top] = False
    return move_below(out, rest)
