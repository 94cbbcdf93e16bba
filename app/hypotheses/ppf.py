"""Point Pair Features (Drost et al. 2010) with the improvements of Vidal et al. 2018, vectorised.

Why our own: OpenCV's `cv2.ppf_match_3d` stores all N^2 model pairs without a diameter limit,
votes scene pairs of any length, clusters by rotation angle only and ranks by raw votes, so its
top poses are often distractors. Here every stage is whole-array numpy:

* model (registration): normal-aware voxel downsampling (a voxel keeps one point per normal
  direction, so edges survive), all ordered pairs -> quantised 4D feature key + alpha_m bin,
  sorted by key; a dense `offsets` table over the key space gives each key's entry range.
* scene: points + camera-oriented normals from depth, optional dominant-plane removal, the same
  downsampling, every k-th point as reference, partners within the model diameter (cKDTree),
  feature keys with neighbouring-bin lookups where a value lies near a bin edge, one vote per
  (reference, key, alpha_s) (Vidal), votes expanded through the offsets table and counted with a
  single `bincount` over (reference, model point, alpha) per chunk of references.
* poses: peaks -> T = T_s^-1 R_x(alpha) T_m, clustered by true translation (of the model centre)
  and rotation distance with vote-weighted averaging (quaternion sign aligned), then re-scored
  by the share of camera-visible model points that meet the observed depth with a consistent
  normal, minus the share lying in front of it (free-space violation).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from app.core.errors import AppError
from app.core.io import atomic_write_bytes
from app.core.types import SOURCE_PPF, ObjectModel, PoseHypotheses, RGBDFrame
from app.geometry.threads import one_open3d_thread
from app.hypotheses._scene import SceneCloud, scene_cloud

TWO_PI = 2.0 * np.pi
FORMAT_VERSION = 1


# --------------------------------------------------------------------------------------------
# small vectorised geometry helpers
# --------------------------------------------------------------------------------------------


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


def fibonacci_sphere(n: int) -> np.ndarray:
    """(n, 3) nearly uniform unit directions (deterministic)."""
    i = np.arange(n) + 0.5
    z = 1.0 - 2.0 * i / n
    r = np.sqrt(np.maximum(0.0, 1.0 - z * z))
    phi = np.pi * (3.0 - np.sqrt(5.0)) * i
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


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


# --------------------------------------------------------------------------------------------
# features
# --------------------------------------------------------------------------------------------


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
        d = p2 - p1
        dist = np.linalg.norm(d, axis=1)
        dn = d / np.maximum(dist, 1e-12)[:, None]
        a_step = np.pi / self.n_angle
        f = np.empty((len(d), 4), dtype=np.float32)
        f[:, 0] = dist / self.dist_step
        f[:, 1] = np.arccos(np.clip(np.einsum("ij,ij->i", n1, dn), -1, 1)) / a_step
        f[:, 2] = np.arccos(np.clip(np.einsum("ij,ij->i", n2, dn), -1, 1)) / a_step
        f[:, 3] = np.arccos(np.clip(np.einsum("ij,ij->i", n1, n2), -1, 1)) / a_step
        return f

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
        a = np.mod(alpha, TWO_PI)
        return np.minimum((a / (TWO_PI / self.n_alpha)).astype(np.int64), self.n_alpha - 1)


def _alpha(R_ref: np.ndarray, p_ref: np.ndarray, p_other: np.ndarray) -> np.ndarray:
    """Angle about local x that brings T(p_other) into the half-plane y = 0, z > 0."""
    q = np.einsum("pij,pj->pi", R_ref, p_other - p_ref)
    return np.arctan2(q[:, 1], q[:, 2])


# --------------------------------------------------------------------------------------------
# model
# --------------------------------------------------------------------------------------------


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
        import io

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
        alpha_l.append(q.alpha_bin(_alpha(R[i], p64[i], p64[j])).astype(np.uint8))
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


# --------------------------------------------------------------------------------------------
# scene voting
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PPFSettings:
    """Matching options (all relative sizes are fractions of the object diameter)."""

    ref_step: int = 5
    """Every k-th downsampled scene point is a reference point (Drost: 1/5)."""
    scene_sampling: float | None = None
    """Scene voxel, x diameter (default: the model's sampling step)."""
    neighbour_margin: float = 0.0
    """Also look up the neighbouring bin of a feature value within this fraction of a bin edge
    (Vidal 2018). Off by default: on 30 lmo-like targets 0.1 gave oracle recall 0.97 vs 1.0 and
    1.6x the time (docs/notes/hypotheses.md)."""
    remove_plane: bool = True
    """Remove the dominant plane (table) before voting, when it holds >= 20 % of the points."""
    peaks_per_ref: int = 3
    """Accumulator peaks kept per reference point."""
    max_poses: int = 4000
    """Cap on peak poses entering clustering (highest votes kept)."""
    cluster_dist: float = 0.1
    """Translation threshold of pose clustering (model-centre distance, x diameter)."""
    cluster_angle_deg: float = 12.0
    max_clusters: int = 400
    """Clusters re-scored; the best `top_k` are returned."""
    fit_tol: float = 0.04
    """Depth agreement for a model point to count as explained (x diameter, at least 5 mm)."""
    front_tol: float = 0.02
    """A model point more than this (metres) in front of the observed depth violates free space."""
    normal_cos: float = 0.0
    """Minimum cosine between model and observed normal for a point to be explained. 0.0 by
    measurement on the synth presets (100 targets each; oracle recall 0.49 -> 0.55 ycbv-like,
    0.58 -> 0.62 lmo-like against 0.5): noisy depth normals fail a tighter check."""
    front_weight: float = 1.0
    chunk_refs: int = 48
    depth_stride: int = 2
    seed: int = 0


def _expand_neighbour_bins(f: np.ndarray, q: FeatureQuantiser, margin: float):
    """Bins of each feature plus the neighbouring bin per dimension where the value is near an edge.

    Returns (pair index (Q,), keys (Q,)) over all valid combinations.
    """
    b = q.bins(f)
    idx = np.arange(len(f))
    if margin <= 0:
        return idx, q.key(b)
    frac = f - np.floor(f)
    hi = np.array([q.n_dist, q.n_angle, q.n_angle, q.n_angle]) - 1
    for d in range(4):
        fd = frac[idx, d]
        bd = b[:, d]
        alt = np.where(fd < margin, bd - 1, np.where(fd > 1 - margin, bd + 1, -1))
        ok = (alt >= 0) & (alt <= hi[d]) & (alt != bd)
        if ok.any():
            nb = b[ok].copy()
            nb[:, d] = alt[ok]
            b = np.concatenate([b, nb])
            idx = np.concatenate([idx, idx[ok]])
    return idx, q.key(b)


def _vote(scene: SceneCloud, ppf: PPFModel, st: PPFSettings, prof: dict):
    """Accumulator peaks: (scene ref index (P,), model ref index (P,), alpha (P,), votes (P,))."""
    q = ppf.quantiser
    offsets = ppf.offsets
    pts = scene.points.astype(np.float64)
    nrm = scene.normals.astype(np.float64)
    n_s = len(pts)
    nm, na = len(ppf.points), ppf.n_alpha
    refs = np.arange(0, n_s, max(1, st.ref_step))
    t0 = time.perf_counter()
    tree = cKDTree(pts)
    pairs = cKDTree(pts[refs]).sparse_distance_matrix(tree, ppf.diameter, output_type="ndarray")
    pi, pj = pairs["i"], pairs["j"]
    keep = refs[pi] != pj
    pi, pj = pi[keep], pj[keep]
    order = np.argsort(pi, kind="stable")
    pi, pj = pi[order], pj[order]
    prof["pairs_s"] = time.perf_counter() - t0
    prof["n_pairs"] = int(len(pi))
    R_ref = rotations_to_x(nrm[refs])
    out_r, out_m, out_a, out_v = [], [], [], []
    t_feat = t_vote = 0.0
    n_votes = 0
    bounds = np.searchsorted(pi, np.arange(0, len(refs) + st.chunk_refs, st.chunk_refs))
    for c in range(len(bounds) - 1):
        a, b = bounds[c], bounds[c + 1]
        if a == b:
            continue
        t1 = time.perf_counter()
        ci, cj = pi[a:b], pj[a:b]
        r0 = c * st.chunk_refs
        ri = refs[ci]
        f = q.raw(pts[ri], nrm[ri], pts[cj], nrm[cj])
        a_s = q.alpha_bin(_alpha(R_ref[ci], pts[ri], pts[cj]))
        pidx, keys = _expand_neighbour_bins(f, q, st.neighbour_margin)
        local = (ci[pidx] - r0).astype(np.int64)
        # one vote per (reference, feature, alpha_s) (Vidal 2018)
        code = np.unique((local * q.n_keys + keys) * na + a_s[pidx])
        as_u = code % na
        rest = code // na
        keys_u = rest % q.n_keys
        local_u = rest // q.n_keys
        start = offsets[keys_u]
        cnt = offsets[keys_u + 1] - start
        t2 = time.perf_counter()
        total = int(cnt.sum())
        n_votes += total
        if total == 0:
            t_feat += t2 - t1
            continue
        rep = np.repeat(np.arange(len(cnt)), cnt)
        entry = start[rep] + (np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt))
        alpha = (ppf.alpha_bin[entry].astype(np.int64) - as_u[rep]) % na
        flat = (local_u[rep] * nm + ppf.ref_index[entry]) * na + alpha
        n_loc = int(min(st.chunk_refs, len(refs) - r0))
        acc = np.bincount(flat, minlength=n_loc * nm * na).reshape(n_loc, nm * na)
        k = min(st.peaks_per_ref, acc.shape[1])
        # k argmax passes (argpartition over the whole accumulator was 10x slower)
        top = np.empty((n_loc, k), dtype=np.int64)
        v = np.empty((n_loc, k), dtype=acc.dtype)
        rows = np.arange(n_loc)
        for j in range(k):
            top[:, j] = np.argmax(acc, axis=1)
            v[:, j] = acc[rows, top[:, j]]
            acc[rows, top[:, j]] = 0
        rr = np.repeat(refs[r0 : r0 + n_loc], k)
        out_r.append(rr)
        out_m.append((top // na).ravel())
        out_a.append((top % na).ravel())
        out_v.append(v.ravel())
        t_feat += t2 - t1
        t_vote += time.perf_counter() - t2
    prof["features_s"] = t_feat
    prof["votes_s"] = t_vote
    prof["n_votes"] = n_votes
    if not out_r:
        z = np.zeros(0, dtype=np.int64)
        return z, z, z, z
    r, m, al, v = (np.concatenate(x) for x in (out_r, out_m, out_a, out_v))
    good = v > 0
    return r[good], m[good], al[good], v[good]


def _peak_poses(scene: SceneCloud, ppf: PPFModel, r, m, al) -> np.ndarray:
    """T = T_s^-1 R_x(alpha) T_m for every peak: (P, 4, 4)."""
    Rs = rotations_to_x(scene.normals[r].astype(np.float64))
    Rm = rotations_to_x(ppf.normals[m].astype(np.float64))
    ang = al * (TWO_PI / ppf.n_alpha)
    c, s = np.cos(ang), np.sin(ang)
    Rx = np.zeros((len(ang), 3, 3))
    Rx[:, 0, 0] = 1
    Rx[:, 1, 1], Rx[:, 1, 2], Rx[:, 2, 1], Rx[:, 2, 2] = c, -s, s, c
    R = np.einsum("pji,pjk,pkl->pil", Rs, Rx, Rm)  # Rs^T Rx Rm
    t = scene.points[r].astype(np.float64) - np.einsum("pij,pj->pi", R, ppf.points[m].astype(np.float64))
    T = np.zeros((len(ang), 4, 4))
    T[:, :3, :3], T[:, :3, 3], T[:, 3, 3] = R, t, 1.0
    return T


def cluster_poses(
    T: np.ndarray, votes: np.ndarray, center: np.ndarray, max_dist: float, max_angle_deg: float, max_clusters: int
) -> tuple[np.ndarray, np.ndarray]:
    """Vote-weighted pose clustering by true rotation and translation distance.

    Each pose's support is the vote sum of the poses within (max_dist, max_angle) of it; clusters
    are taken greedily by support (non-maximum suppression) and averaged over their members,
    weighted by votes (quaternions sign-aligned to the centre). Returns (K, 4, 4), (K,) support.
    """
    if len(T) == 0:
        return np.zeros((0, 4, 4)), np.zeros(0)
    c = np.einsum("pij,j->pi", T[:, :3, :3], center) + T[:, :3, 3]
    Rf = T[:, :3, :3].reshape(len(T), 9)
    cos_thr = 1.0 + 2.0 * np.cos(np.deg2rad(max_angle_deg))  # trace threshold
    w = votes.astype(np.float64)
    support = np.zeros(len(T))
    for s in range(0, len(T), 1024):  # chunks of rows keep the (rows, P) masks small
        near = (((c[s : s + 1024, None, :] - c[None]) ** 2).sum(-1) < max_dist**2) & (Rf[s : s + 1024] @ Rf.T > cos_thr)
        support[s : s + 1024] = near @ w
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    alive = np.ones(len(T), dtype=bool)
    out_T, out_s = [], []
    for _ in range(max_clusters):  # one iteration per output cluster, vectorised over poses
        cand = np.where(alive, support, -1.0)
        i = int(np.argmax(cand))
        if cand[i] < 0:
            break
        near = alive & (((c - c[i]) ** 2).sum(-1) < max_dist**2) & (Rf @ Rf[i] > cos_thr)
        near[i] = True
        qs = quat[near]
        qs = qs * np.sign(qs @ quat[i] + 1e-12)[:, None]
        ww = w[near]
        qm = (qs * ww[:, None]).sum(0)
        Tm = np.eye(4)
        Tm[:3, :3] = Rotation.from_quat(qm / np.linalg.norm(qm)).as_matrix()
        cm = (c[near] * ww[:, None]).sum(0) / ww.sum()
        Tm[:3, 3] = cm - Tm[:3, :3] @ center
        out_T.append(Tm)
        out_s.append(ww.sum())
        alive &= ~near
    return np.stack(out_T), np.array(out_s)


def rescore_poses(
    frame: RGBDFrame,
    obs_normals: np.ndarray,
    model: ObjectModel,
    T: np.ndarray,
    fit_tol: float,
    front_tol: float,
    normal_cos: float,
    front_weight: float = 1.0,
    exclude: np.ndarray | None = None,
) -> np.ndarray:
    """Share of camera-visible model points explained by the depth image minus the share in front.

    A model point is visible when its normal faces the camera and it projects into the image; it
    is explained when the observed depth there is within `fit_tol` and the observed normal agrees
    (cos >= `normal_cos`); it violates free space when it lies more than `front_tol` in front of
    the observed surface. Poses showing fewer than 5 % of the model points score 0.
    `exclude` (H, W) marks pixels that cannot explain a model point (the removed table plane):
    without it a box sunk into the table with one face flush to it fits perfectly.
    """
    if len(T) == 0:
        return np.zeros(0)
    K = frame.K
    H, W = frame.depth.shape
    R = T[:, :3, :3].astype(np.float32)
    x = np.matmul(R, model.points.T.astype(np.float32)) + T[:, :3, 3:4].astype(np.float32)  # (M, 3, N)
    n = np.matmul(R, model.normals.T.astype(np.float32))
    z = x[:, 2]
    zs = np.where(z > 1e-3, z, 1.0)
    u = np.rint(K[0, 0] * x[:, 0] / zs + K[0, 2]).astype(np.int64)
    v = np.rint(K[1, 1] * x[:, 1] / zs + K[1, 2]).astype(np.int64)
    facing = (n * x).sum(1) < 0
    inside = (z > 1e-3) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    vis = facing & inside
    uc, vc = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)
    d_obs = frame.depth[vc, uc]
    n_obs = obs_normals[vc, uc]  # (M, N, 3)
    valid = vis & (d_obs > 0)
    diff = z - d_obs
    cos = np.einsum("mdn,mnd->mn", n, n_obs)
    fit = valid & (np.abs(diff) < fit_tol) & (cos >= normal_cos)
    if exclude is not None:
        fit &= ~exclude[vc, uc]
    front = valid & (diff < -front_tol)
    n_vis = vis.sum(1)
    denom = np.maximum(n_vis, 1)
    score = fit.sum(1) / denom - front_weight * front.sum(1) / denom
    score[n_vis < 0.05 * len(model.points)] = 0.0
    return score


def ppf_hypotheses(
    frame: RGBDFrame,
    ppf: PPFModel,
    model: ObjectModel,
    top_k: int = 100,
    profile: dict | None = None,
    scene: SceneCloud | None = None,
    **settings,
) -> PoseHypotheses:
    """The `top_k` PPF poses of `model` in `frame`, best first, scored by the surface-fit re-score.

    `settings` are the fields of `PPFSettings`. `profile`, when given, receives the time of each
    stage and the pair / vote counts. A prepared `scene` (from `app.hypotheses._scene.scene_cloud`)
    may be passed to share the depth processing between objects.
    """
    st = PPFSettings(**settings)
    prof = profile if profile is not None else {}
    t0 = time.perf_counter()
    frame.check_depth()
    if scene is None:
        scene = scene_cloud(frame, stride=st.depth_stride)
    t1 = time.perf_counter()
    pts, nrm = scene.points, scene.normals
    plane = None
    if st.remove_plane and len(pts) > 100:
        plane = find_plane(pts, ppf.diameter * (st.scene_sampling or ppf.sampling), st.seed)
        pts, nrm = _remove_plane(pts, nrm, 0.0, st.seed, plane)
    vox = (st.scene_sampling or ppf.sampling) * ppf.diameter
    sp, sn = normal_aware_downsample(pts.astype(np.float64), nrm.astype(np.float64), vox, normal_bins=0)
    # deterministic shuffle so that every k-th reference point covers the image evenly
    perm = np.random.default_rng(st.seed).permutation(len(sp))
    sub = SceneCloud(sp[perm], sn[perm], scene.normal_image)
    t2 = time.perf_counter()
    prof.update(scene_s=t1 - t0, downsample_s=t2 - t1, n_scene=len(sp))
    if len(sp) < 3:
        prof["total_s"] = time.perf_counter() - t0
        return PoseHypotheses.empty()
    r, m, al, v = _vote(sub, ppf, st, prof)
    t3 = time.perf_counter()
    if len(v) > st.max_poses:
        keep = np.argpartition(v, -st.max_poses)[-st.max_poses :]
        r, m, al, v = r[keep], m[keep], al[keep], v[keep]
    T = _peak_poses(sub, ppf, r, m, al)
    Tc, support = cluster_poses(T, v, ppf.center, st.cluster_dist * ppf.diameter, st.cluster_angle_deg, st.max_clusters)
    t4 = time.perf_counter()
    fit = rescore_poses(
        frame,
        scene.normal_image,
        model,
        Tc,
        max(0.005, st.fit_tol * ppf.diameter),
        st.front_tol,
        st.normal_cos,
        st.front_weight,
        exclude=plane_pixel_mask(frame, plane),
    )
    score = fit + 1e-3 * support / max(1.0, float(support.max(initial=1.0)))
    order = np.argsort(-score, kind="stable")[:top_k]
    t5 = time.perf_counter()
    prof.update(cluster_s=t4 - t3, rescore_s=t5 - t4, n_peaks=len(v), n_clusters=len(Tc), total_s=t5 - t0)
    return PoseHypotheses(Tc[order], score[order], np.full(len(order), SOURCE_PPF, dtype=np.int8))


def find_plane(pts: np.ndarray, voxel: float, seed: int, min_share: float = 0.2) -> np.ndarray | None:
    """Dominant plane (a, b, c, d), unit normal, by RANSAC on a voxel-downsampled copy, or None.

    None when the plane holds fewer than `min_share` of the points (no table in view).
    """
    import open3d as o3d

    o3d.utility.random.seed(seed)
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts.astype(np.float64)))
    small = pc.voxel_down_sample(max(voxel, 0.005))
    if len(small.points) < 50:
        return None
    with one_open3d_thread():  # threaded RANSAC draws depend on the thread count
        plane, inl = small.segment_plane(distance_threshold=0.008, ransac_n=3, num_iterations=200)
    if len(inl) < min_share * len(small.points):
        return None
    plane = np.asarray(plane, dtype=np.float64)
    return plane / np.linalg.norm(plane[:3])


def _remove_plane(pts: np.ndarray, nrm: np.ndarray, voxel: float, seed: int, plane: np.ndarray | None = None):
    """Drop the points within 8 mm of the dominant plane (if there is one)."""
    if plane is None:
        plane = find_plane(pts, voxel, seed)
    if plane is None:
        return pts, nrm
    keep = np.abs(pts @ plane[:3] + plane[3]) > 0.008
    return pts[keep], nrm[keep]


def plane_pixel_mask(frame: RGBDFrame, plane: np.ndarray | None) -> np.ndarray | None:
    """(H, W) bool: pixels whose back-projected point lies within 8 mm of `plane`."""
    if plane is None:
        return None
    from app.geometry.depth import backproject

    P = backproject(frame.depth, frame.K)
    return (frame.depth > 0) & (np.abs(P @ plane[:3].astype(np.float32) + np.float32(plane[3])) < 0.008)


def settings_dict(**overrides) -> dict:
    return asdict(PPFSettings(**overrides))
