"""The one Fibonacci spiral: unit directions, evenly spread, its two windings mirror images."""

import numpy as np

from app.geometry.sphere import SCORER_TURN, fibonacci_sphere


def test_directions_are_unit_and_spread_evenly():
    d = fibonacci_sphere(200)
    np.testing.assert_allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-12)
    assert np.abs(d.mean(axis=0)).max() < 0.02  # no side is favoured
    nearest = np.sort(d @ d.T, axis=1)[:, -2]  # cosine to the nearest other direction
    assert nearest.min() > np.cos(np.radians(20)) and nearest.max() < np.cos(np.radians(10))


def test_the_scorer_winding_is_the_golden_one_mirrored_in_y():
    a, b = fibonacci_sphere(42), fibonacci_sphere(42, SCORER_TURN)
    np.testing.assert_allclose(b, a * [1.0, -1.0, 1.0], atol=1e-12)
