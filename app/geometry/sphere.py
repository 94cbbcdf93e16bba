"""Nearly uniform directions on the unit sphere: the Fibonacci spiral.

Point i + 1/2 of n sits at height z = 1 - 2 (i + 1/2) / n and turns by a fixed angle per point.
Two windings are in use and both stay: the golden angle pi (3 - sqrt 5) for PPF's normal bins and
SIFT's rendered views, and pi (1 + sqrt 5) (the same spiral read the other way round, y mirrored
up to rounding) for the scorer's view groupings, which the shipped weights were trained with.
"""

from __future__ import annotations

import numpy as np

GOLDEN_TURN = np.pi * (3.0 - np.sqrt(5.0))
"""Turn per point of PPF's normal bins and SIFT's views."""
SCORER_TURN = np.pi * (1.0 + 5**0.5)
"""Turn per point of the scorer's view groupings (`app.scoring.grouping.view_groupings`)."""


def fibonacci_sphere(n: int, turn: float = GOLDEN_TURN) -> np.ndarray:
    """(n, 3) unit directions, deterministic."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = turn * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)
