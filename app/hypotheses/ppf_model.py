"""The PPF table of one object (registration): every ordered pair of downsampled model points,
hashed by its quantised feature, so that matching looks a scene pair's model pairs up in one
`offsets` range instead of searching.
"""

from __future__ import annotations

import io
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_bytes
from app.core.types import ObjectModel
from app.hypotheses.ppf_features import FeatureQuantiser, normal_aware_downsample, pair_alpha, rotations_to_x

FORMAT_VERSION = 1


@dataclass
class PPFModel:
    """The PPF table of one object (saved as `ppf.npz` in the library folder)."""

    points: np.ndarray
    """(Nm, 3) float32 downsampled model points (object frame)."""
    normals: np.ndarray
    """(Nm, 3) float32 their unit normals."""
    keys: np.ndarray
    """(E,) int32 feature key of every ordered model pair, sorted."""
    ref_index: np.ndarray
    """(E,) int32 index of the pair's first point m_r."""
    alpha_bin: np.ndarray
    """(E,) uint8 quantised alpha_m of the pair."""
    diameter: float
    dist_step: float
    n_angle: int = 30
    n_alpha: int = 30
    sampling: float = 0.05
    """Relative sampling step (x diameter) used for the model and the scene."""
    build_s: float = 0.0
    _offsets: np.ndarray | None = field(default=None, repr=False)

    @property
    def quantiser(self) -> FeatureQuantiser:
        n_dist = int(np.ceil(self.diameter / self.dist_step)) + 1
        return FeatureQuantiser(self.dist_step, n_dist, self.n_angle, self.n_alpha)

    @property
    def offsets(self) -> np.ndarray:
        """(n_keys + 1,) int64: entries of key k are [offsets[k], offsets[k+1])."""
        if self._offsets is None:
            self._offsets = np.searchsorted(self.keys, np.arange(self.quantiser.n_keys + 1)).astype(np.int64)
        return self._offsets

    @property
    def center(self) -> np.ndarray:
        return 0.5 * (self.points.min(axis=0) + self.points.max(axis=0)).astype(np.float64)

    def save(self, path: Path) -> None:
        buf = io.BytesIO()
        np.savez_compressed(
            buf,
            version=FORMAT_VERSION,
            points=self.points,
            normals=self.normals,
            keys=self.keys,
            ref_index=self.ref_index,
            alpha_bin=self.alpha_bin,
            params=np.array([self.diameter, self.dist_step, self.n_angle, self.n_alpha, self.sampling, self.build_s]),
        )
        atomic_write_bytes(Path(path), buf.getvalue())

    @classmethod
    def load(cls, path: Path) -> "PPFModel":
        path = Path(path)
        if not path.is_file():
            raise AppError(f"PPF model {path} not found; register the object again (python -m app register)")
        try:
            z = np.load(path)
            if int(z["version"]) != FORMAT_VERSION:
                raise AppError(
                    f"{path} has PPF format {int(z['version'])}, expected {FORMAT_VERSION}; re-register the object"
                )
            p = z["params"]
            return cls(
                z["points"],
                z["normals"],
                z["keys"],
                z["ref_index"],
                z["alpha_bin"],
                float(p[0]),
                float(p[1]),
                int(p[2]),
                int(p[3]),
                float(p[4]),
                float(p[5]),
            )
        except (KeyError, ValueError, OSError) as e:
            raise AppError(f"{path} is not a valid PPF model ({e}); re-register the object") from None


def build_ppf_model(
    model: ObjectModel,
    sampling: float = 0.05,
    dist_step: float | None = None,
    n_angle: int = 30,
    n_alpha: int = 30,
    normal_bins: int = 40,
    max_points: int = 1500,
    max_per_key: int = 48,
    seed: int = 0,
) -> PPFModel:
    """PPF table of `model`: downsample at `sampling` x diameter, hash all ordered pairs.

    `dist_step` defaults to `sampling` x diameter. More than `max_points` downsampled points
    (huge flat objects) are subsampled randomly to bound the N^2 table.

    `max_per_key` caps the entries of one feature key (a seeded random subset is kept). Why:
    on flat faces a handful of keys (coplanar pairs) hold thousands of entries, so a scene pair
    would cast ~1000 votes that say little more than "on a plane"; measured on a box, the cap
    cuts the votes ~20x without losing the true pose (docs/notes/hypotheses.md).
    """
    t0 = time.perf_counter()
    diam = float(model.diameter)
    pts, nrm = normal_aware_downsample(
        model.points.astype(np.float64), model.normals.astype(np.float64), sampling * diam, normal_bins
    )
    if len(pts) < 3:
        raise AppError(f"object {model.name!r}: too few model points ({len(pts)}) for a PPF model")
    if len(pts) > max_points:
        keep = np.sort(np.random.default_rng(seed).choice(len(pts), max_points, replace=False))
        pts, nrm = pts[keep], nrm[keep]
    q = FeatureQuantiser(dist_step or sampling * diam, 0, n_angle, n_alpha)
    q = FeatureQuantiser(q.dist_step, int(np.ceil(diam / q.dist_step)) + 1, n_angle, n_alpha)
    n = len(pts)
    R = rotations_to_x(nrm)
    keys_l, ref_l, alpha_l = [], [], []
    p64, n64 = pts.astype(np.float64), nrm.astype(np.float64)
    rows = max(1, 200_000 // n)
    for s in range(0, n, rows):
        i = np.repeat(np.arange(s, min(n, s + rows)), n)
        j = np.tile(np.arange(n), len(i) // n)
        ok = i != j
        i, j = i[ok], j[ok]
        f = q.raw(p64[i], n64[i], p64[j], n64[j])
        keys_l.append(q.key(q.bins(f)).astype(np.int32))
        ref_l.append(i.astype(np.int32))
        alpha_l.append(q.alpha_bin(pair_alpha(R[i, 1], R[i, 2], p64[j] - p64[i])).astype(np.uint8))
    keys = np.concatenate(keys_l)
    ref = np.concatenate(ref_l)
    alpha = np.concatenate(alpha_l)
    # one entry per (key, m_r, alpha_m): duplicates would only repeat the same vote
    code = np.unique((keys.astype(np.int64) * n + ref) * n_alpha + alpha)
    alpha = (code % n_alpha).astype(np.uint8)
    ref = ((code // n_alpha) % n).astype(np.int32)
    keys = (code // (n_alpha * n)).astype(np.int32)
    if max_per_key and max_per_key > 0:
        prio = np.random.default_rng(seed).random(len(keys))
        order = np.lexsort((prio, keys))
        keys, ref, alpha = keys[order], ref[order], alpha[order]
        first = np.searchsorted(keys, keys, side="left")
        keep = (np.arange(len(keys)) - first) < max_per_key
        keys, ref, alpha = keys[keep], ref[keep], alpha[keep]
    order = np.argsort(keys, kind="stable")
    return PPFModel(
        pts,
        nrm,
        keys[order],
        ref[order],
        alpha[order],
        diam,
        q.dist_step,
        n_angle,
        n_alpha,
        sampling,
        time.perf_counter() - t0,
    )
