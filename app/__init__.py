"""Scan-to-grasp pose estimation with zero-shot pose hypothesis rating (ZePHyR)."""

__version__ = "0.1.0"
