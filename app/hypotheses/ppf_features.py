"""The point pair feature of Drost et al. 2010 and its quantisation, the same on the model side
(registration) and the scene side (matching), so that a scene pair looks up the model pairs of
its own key.

F = (|d|, <(n1, d), <(n2, d), <(n1, n2)) is quantised into a 4D key; alpha, the rotation about
the local x axis that brings the partner into a fixed half-plane, is measured relative to a
basis that is a fixed function of the reference normal (`rotations_to_x`), so alpha_m - alpha_s
is the pose's rotation about the aligned normals whichever basis that function picks. Both clouds are thinned by normal-aware voxel downsampling:
a voxel keeps one point per normal direction, so edges survive (Vidal et al. 2018).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.geometry.sphere import fibonacci_sphere
from app.hypotheses.bin_tables import alpha_bin_of_angle, alpha_bins, angle_bins


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.maximum(n, 1e-12)


def rotations_to_x(n: np.ndarray) -> np.ndarray:
    """(N, 3) unit normals -> (N, 3, 3) rotations R with R @ n = +x.

    Any completion of the basis works as long as it is a fixed function of n: alpha is measured
    relative to it on both the model and the scene side.
    """
    n = _unit(n.astype(np.float64))
    helper = np.where(np.abs(n[:, :1]) < 0.9, np.array([[1.0, 0.0, 0.0]]), np.array([[0.0, 1.0, 0.0]]))
    a = _unit(np.cross(n, helper))
    b = np.cross(n, a)
    return np.stack([n, a, b], axis=1)  # rows n, a, b: right-handed, R n = e_x


def normal_aware_downsample(
    points: np.ndarray, normals: np.ndarray, voxel: float, normal_bins: int = 40
) -> tuple[np.ndarray, np.ndarray]:
    """Voxel-average points and normals, keeping one point per (voxel, normal direction bin).

    With `normal_bins` directions (~32 deg apart for 40) a voxel on an edge keeps a point for each
    face (Vidal et al. 2018); `normal_bins=0` gives plain voxel averaging.
    """
    if len(points) == 0:
        return points.astype(np.float32), normals.astype(np.float32)
    vox = np.floor(points / voxel).astype(np.int64)
    vox -= vox.min(axis=0)
    dims = vox.max(axis=0) + 1
    key = (vox[:, 0] * dims[1] + vox[:, 1]) * dims[2] + vox[:, 2]
    if normal_bins > 0:
        dirs = fibonacci_sphere(normal_bins)
        nb = np.argmax(normals @ dirs.T, axis=1)
        key = key * normal_bins + nb
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    m = len(counts)
    p = np.zeros((m, 3))
    nn = np.zeros((m, 3))
    for d in range(3):
        p[:, d] = np.bincount(inv, weights=points[:, d], minlength=m)
        nn[:, d] = np.bincount(inv, weights=normals[:, d], minlength=m)
    p /= counts[:, None]
    return p.astype(np.float32), _unit(nn).astype(np.float32)


@dataclass(frozen=True)
class FeatureQuantiser:
    """Quantisation of the 4D pair feature F = (|d|, <(n1,d), <(n2,d), <(n1,n2)) and of alpha."""

    dist_step: float
    """Metres per distance bin (default 0.05 x diameter)."""
    n_dist: int
    """Number of distance bins (the longest pair is one diameter)."""
    n_angle: int = 30
    """Bins for each of the three angles in [0, pi] (30 -> 6 deg... 180/30)."""
    n_alpha: int = 30
    """Bins of the rotation angle alpha about the local x axis in [0, 2 pi)."""

    @property
    def n_keys(self) -> int:
        return self.n_dist * self.n_angle**3

    def raw(self, p1, n1, p2, n2):
        """Continuous features in bin units: (P, 4) float32 (dist/step, angles/step)."""
        return self.raw_columns(*(tuple(x[:, k] for k in range(3)) for x in (p1, n1, p2, n2)))

    def raw_columns(self, p1, n1, p2, n2, d=None):
        """`raw` of pairs given as coordinate columns (each a tuple of three (P,) arrays; `d`
        the columns of p2 - p1 when the caller has them): contiguous 1-D arithmetic instead of
        rows of 3, for the scene side, which gathers each column by itself. The sums run in
        the order `np.einsum("ij,ij->i")` and `np.linalg.norm` use ((x + z) + y and
        (x + y) + z), so the features are theirs, bit for bit (tests/test_hypotheses_ppf.py)."""
        if d is None:
            d = tuple(b - a for a, b in zip(p1, p2, strict=True))
        dist, dn = _length_and_direction(d)
        a_step = np.pi / self.n_angle
        f = np.empty((len(dist), 4), dtype=np.float32)
        f[:, 0] = dist / self.dist_step
        for k, (a, b) in enumerate(((n1, dn), (n2, dn), (n1, n2)), start=1):
            f[:, k] = np.arccos(np.clip(_dot(a, b), -1, 1)) / a_step
        return f

    def keys_columns(self, n1, n2, d) -> np.ndarray:
        """`key(bins(raw_columns(p1, n1, p2, n2, d)))`, bit for bit, without the float features:
        the scene side needs only the keys, and its angles' bins come from tables
        (`app.hypotheses.bin_tables`) at a fifth of `arccos`'s cost."""
        dist, dn = _length_and_direction(d)
        key = np.floor((dist / self.dist_step).astype(np.float32)).astype(np.int64)
        np.clip(key, 0, self.n_dist - 1, out=key)
        for a, b in ((n1, dn), (n2, dn), (n1, n2)):
            key *= self.n_angle
            key += angle_bins(_dot(a, b), self.n_angle)
        return key

    def alpha_bins_columns(self, r_y, r_z, d) -> np.ndarray:
        """`alpha_bin(pair_alpha_columns(r_y, r_z, d))`, bit for bit, by table."""
        return alpha_bins(_dot(r_y, d), _dot(r_z, d), self.n_alpha)

    def bins(self, f: np.ndarray) -> np.ndarray:
        """(P, 4) raw -> (P, 4) int64 bins, clipped to the valid range."""
        b = np.floor(f).astype(np.int64)
        b[:, 0] = np.clip(b[:, 0], 0, self.n_dist - 1)
        b[:, 1:] = np.clip(b[:, 1:], 0, self.n_angle - 1)
        return b

    def key(self, b: np.ndarray) -> np.ndarray:
        na = self.n_angle
        return ((b[:, 0] * na + b[:, 1]) * na + b[:, 2]) * na + b[:, 3]

    def alpha_bin(self, alpha: np.ndarray) -> np.ndarray:
        return alpha_bin_of_angle(alpha, self.n_alpha)


def _length_and_direction(d):
    """|d| and d / |d| of column triples, the sums in `np.linalg.norm`'s order (see `raw_columns`)."""
    dist = np.sqrt((d[0] * d[0] + d[1] * d[1]) + d[2] * d[2])
    inv = np.maximum(dist, 1e-12)
    return dist, tuple(c / inv for c in d)


def _dot(a, b):
    """Row dot products of column triples, in `np.einsum("ij,ij->i")`'s order of terms."""
    return (a[0] * b[0] + a[2] * b[2]) + a[1] * b[1]


def pair_alpha(r_y: np.ndarray, r_z: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Angle about local x that brings the partner into the half-plane y = 0, z > 0: `r_y`,
    `r_z` (P, 3) the reference's rotation rows 1 and 2 (`rotations_to_x`), `d` (P, 3) the
    partner minus the reference. Rows, not whole rotations: the scene side gathers them per pair."""
    return np.arctan2(np.einsum("ij,ij->i", r_y, d), np.einsum("ij,ij->i", r_z, d))


def pair_alpha_columns(r_y, r_z, d) -> np.ndarray:
    """`pair_alpha` of column triples (see `FeatureQuantiser.raw_columns`), bit for bit."""
    return np.arctan2(_dot(r_y, d), _dot(r_z, d))
