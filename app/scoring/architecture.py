"""The scorer's architecture (method.md, 26,657 parameters), shared by the grouping, the network
and the fast path so that all three agree on it:

    SA(128 centroids, r=0.2, 32 samples, MLP [16, 32])
    SA(16 centroids,  r=0.5, 16 samples, MLP [32, 64])
    SA(group all, MLP [64, 128])
    FC 64 (dropout 0.4) -> FC 16 (dropout 0.4) -> FC 1
    BatchNorm + ReLU after every layer but the last.

The input per hypothesis is the (N, C) point differences of `app.scoring.features`; the first
two channels (normalised image u, v, as in the paper) are the positions that sampling and
grouping work on, the rest are per-point features.
"""

N_COORDS = 2
"""Leading feature channels used as positions (normalised u, v)."""

# Set-abstraction configuration: (centroids, radius, samples, mlp).
SA1 = (128, 0.2, 32, (16, 32))
SA2 = (16, 0.5, 16, (32, 64))
SA3_MLP = (64, 128)
FC = (64, 16)
DROPOUT = 0.4
