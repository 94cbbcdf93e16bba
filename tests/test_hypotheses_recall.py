"""The recall script's batched MSSD agrees with app.evaluation.metrics.mssd."""

from __future__ import annotations

import numpy as np

from app.core.types import Symmetries
from app.evaluation.metrics import mssd, symmetry_transforms
from app.geometry.transforms import random_rotation
from app.studies.recall import mssd_batch


def test_mssd_batch_matches_reference():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.05, 0.05, (200, 3))
    syms = symmetry_transforms(
        Symmetries(continuous_axes=np.array([[0.0, 0.0, 1.0]]), continuous_offsets=np.zeros((1, 3)))
    )
    T_gt = np.eye(4)
    T_gt[:3, :3] = random_rotation(rng)
    T_gt[:3, 3] = [0.0, 0.0, 0.6]
    T = np.tile(T_gt, (6, 1, 1))
    T[1:3, :3, 3] += rng.normal(0, 0.004, (2, 3))
    T[3, :3, :3] = T_gt[:3, :3] @ random_rotation(rng)
    T[4, :3, 3] += 0.5  # far: pruned by the centre test, reported as inf
    d = mssd_batch(T, T_gt, pts, syms, diameter=0.17, thr=0.1)
    assert np.isinf(d[4])
    for i in (0, 1, 2, 5):
        assert np.isclose(d[i], mssd(T[i], T_gt, pts, syms), atol=1e-9)
