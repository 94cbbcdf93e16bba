"""Scoring: point-difference features, the ZePHyR network, its training, the hand-written score."""
