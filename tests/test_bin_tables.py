"""PPF's table-looked-up bins must be the formula's bins, bit for bit, at and around every edge."""

from __future__ import annotations

import numpy as np

from app.hypotheses.bin_tables import TWO_PI, alpha_bins, alpha_bins_exact, angle_bins, angle_bins_exact
from app.hypotheses.ppf_features import FeatureQuantiser, pair_alpha_columns, rotations_to_x


def _around(x: np.ndarray, steps: int = 3) -> np.ndarray:
    """x and its `steps` nearest floats on either side."""
    out = [x]
    lo = hi = x
    for _ in range(steps):
        lo, hi = np.nextafter(lo, -np.inf), np.nextafter(hi, np.inf)
        out += [lo, hi]
    return np.concatenate(out)


def test_angle_bins_match_the_formula_at_every_edge():
    rng = np.random.default_rng(0)
    for n in (30, 17):
        edges = np.cos(np.arange(n + 1) * np.pi / n)
        c = np.concatenate([rng.uniform(-1.001, 1.001, 200_000), _around(edges),
                            [1.0 + 1e-9, -1.0 - 1e-9, 0.0, -0.0, 5.0, -5.0]])
        assert np.array_equal(angle_bins(c, n), angle_bins_exact(c, n))
        assert set(np.unique(angle_bins(c, n))) == set(range(n))


def test_alpha_bins_match_the_formula_at_every_edge():
    rng = np.random.default_rng(1)
    n = 30
    th = np.arange(n + 1) * TWO_PI / n
    x = np.concatenate([rng.normal(size=100_000), np.cos(th), np.sin(th), np.ones(4), -np.ones(4)])
    y = np.concatenate([rng.normal(size=100_000), np.sin(th), np.cos(th), [1, -1, 1, -1], [1, -1, 1, -1]])
    # zeros of either sign, subnormal and huge coordinates: the cases the table hands on
    special = np.array([0.0, -0.0, 1.0, -1.0, 1e-310, -1e-310, 1e-300, 1e300])
    sx, sy = np.meshgrid(special, special)
    x, y = np.concatenate([x, sx.ravel()]), np.concatenate([y, sy.ravel()])
    for dx in (x, np.nextafter(x, np.inf), np.nextafter(x, -np.inf)):
        for dy in (y, np.nextafter(y, np.inf), np.nextafter(y, -np.inf)):
            assert np.array_equal(alpha_bins(dy, dx, n), alpha_bins_exact(dy, dx, n))
    # the exact formula is the quantiser's
    assert np.array_equal(alpha_bins_exact(y, x, n), FeatureQuantiser(0.01, 10, 30, n).alpha_bin(np.arctan2(y, x)))


def test_scene_keys_are_the_feature_keys():
    rng = np.random.default_rng(2)
    m = 50_000
    p1, p2 = (0.05 * rng.normal(size=(m, 3)) for _ in range(2))
    p2[:100] = p1[:100]  # coincident points: a zero distance
    n1, n2 = (v / np.linalg.norm(v, axis=1, keepdims=True) for v in (rng.normal(size=(m, 3)) for _ in range(2)))
    n2[100:300] = n1[100:300]  # parallel normals: cosines of exactly 1
    q = FeatureQuantiser(0.01, 21)
    cols = [tuple(np.ascontiguousarray(v[:, k]) for k in range(3)) for v in (p1, n1, p2, n2)]
    d = tuple(b - a for a, b in zip(cols[0], cols[2], strict=True))
    want = q.key(q.bins(q.raw_columns(*cols, d)))
    assert np.array_equal(q.keys_columns(cols[1], cols[3], d), want)
    R = rotations_to_x(n1)
    r_y, r_z = (tuple(np.ascontiguousarray(R[:, r, k]) for k in range(3)) for r in (1, 2))
    assert np.array_equal(q.alpha_bins_columns(r_y, r_z, d), q.alpha_bin(pair_alpha_columns(r_y, r_z, d)))
