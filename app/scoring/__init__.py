"""Scoring: point-difference features, the ZePHyR network, its training, the hand-written score.

Public names of the features and the hand-written score are re-exported here; the network
(`app.scoring.network`, `weights`, `grouping`, `fast_path`) is imported on its own, it is the
heavier part.
"""

from app.scoring.augmentation import augment_observation, joint_color_jitter
from app.scoring.features import (
    CHANNELS,
    Observation,
    PointDifferences,
    free_space_violation,
    point_differences,
    point_differences_full,
    prepare_observation,
)
from app.scoring.handcrafted import handcrafted_scores

__all__ = [
    "CHANNELS",
    "Observation",
    "PointDifferences",
    "augment_observation",
    "free_space_violation",
    "handcrafted_scores",
    "joint_color_jitter",
    "point_differences",
    "point_differences_full",
    "prepare_observation",
]
