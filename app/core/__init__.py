"""Data types, errors and small I/O helpers shared by every stage."""

from app.core.errors import AppError
from app.core.types import (
    SOURCE_NAMES,
    SOURCE_OTHER,
    SOURCE_PPF,
    SOURCE_SIFT,
    CameraIntrinsics,
    Grasp,
    ObjectModel,
    PoseEstimate,
    PoseHypotheses,
    RGBDFrame,
    Symmetries,
)

__all__ = [
    "AppError",
    "CameraIntrinsics",
    "Grasp",
    "ObjectModel",
    "PoseEstimate",
    "PoseHypotheses",
    "RGBDFrame",
    "SOURCE_NAMES",
    "SOURCE_OTHER",
    "SOURCE_PPF",
    "SOURCE_SIFT",
    "Symmetries",
]
