"""The table's points, removed before PPF voting, follow the sensor's noise: a table that
scatters beyond 8 mm (real structured light at 1-2 m) is removed whole, the foot of an object
standing on it is kept, and a clean table keeps the fixed 8 mm band to the bit."""

from __future__ import annotations

import numpy as np

from app.hypotheses.plane import PLANE_BAND_M, noise_band, on_plane, without_plane

PLANE = np.array([0.0, 0.0, 1.0, 0.0])


def _table_and_box(sigma: float, seed: int = 0):
    """Points of a z = 0 table with Gaussian noise `sigma` along its normal (normals tilted by
    the noise too), and the four sides of a 6 cm box standing on it (normals horizontal)."""
    rng = np.random.default_rng(seed)
    n = 20_000
    table = np.column_stack([rng.uniform(-0.5, 0.5, n), rng.uniform(-0.5, 0.5, n), rng.normal(0, sigma, n)])
    tn = np.column_stack([rng.normal(0, 0.15, n), rng.normal(0, 0.15, n), np.ones(n)])
    tn /= np.linalg.norm(tn, axis=1, keepdims=True)
    m = 2_000
    h = rng.uniform(0.0, 0.06, m)
    s = rng.uniform(-0.03, 0.03, m)
    side = rng.integers(0, 4, m)
    normals = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], dtype=np.float64)[side]
    box = normals * 0.03 + np.cross(normals, [0.0, 0.0, 1.0]) * s[:, None] + np.outer(h, [0.0, 0.0, 1.0])
    return table, tn, box, normals


def test_a_noisy_table_is_removed_whole_and_the_box_foot_kept():
    table, tn, box, bn = _table_and_box(sigma=0.005)
    pts, nrm = np.concatenate([table, box]), np.concatenate([tn, bn])
    dist, cos = pts @ PLANE[:3], np.abs(nrm @ PLANE[:3])
    band = noise_band(dist, cos)
    assert 0.012 < band < 0.018  # three deviations of 5 mm
    mask = on_plane(dist, cos, band)
    fixed = np.abs(dist) <= PLANE_BAND_M
    n_table = len(table)
    assert mask[:n_table].mean() > 0.99 and fixed[:n_table].mean() < 0.92  # the 8 mm band leaves > 8 %
    foot = box[:, 2] < band
    assert foot.sum() > 200 and mask[n_table:][foot].mean() < fixed[n_table:][foot].mean() + 1e-9
    assert mask[n_table:].mean() < 0.15  # only what lies within 8 mm of the table whatever its normal
    kept, _, b = without_plane(pts, nrm, 0.0, 0, PLANE)
    assert b == band and len(kept) == (~mask).sum()


def test_a_clean_table_keeps_the_fixed_band():
    table, tn, box, bn = _table_and_box(sigma=0.001)
    pts, nrm = np.concatenate([table, box]), np.concatenate([tn, bn])
    kept, _, band = without_plane(pts, nrm, 0.0, 0, PLANE)
    assert band == PLANE_BAND_M
    assert np.array_equal(kept, pts[np.abs(pts @ PLANE[:3] + PLANE[3]) > PLANE_BAND_M])
