"""Point Pair Features (Drost et al. 2010) with the improvements of Vidal et al. 2018, vectorised.

Why our own: OpenCV's `cv2.ppf_match_3d` stores all N^2 model pairs without a diameter limit,
votes scene pairs of any length, clusters by rotation angle only and ranks by raw votes, so its
top poses are often distractors. Here every stage is whole-array numpy:

* model (registration, `app.hypotheses.ppf_model`): all ordered pairs of the downsampled model
  -> quantised 4D feature key + alpha_m bin, sorted by key, with a dense `offsets` table over the
  key space (`app.hypotheses.ppf_features` defines the feature).
* scene (here): points + camera-oriented normals from depth, optional dominant-plane removal
  (`app.hypotheses.plane`), the same downsampling, every k-th point as reference, partners
  within the model diameter (cKDTree), feature keys with neighbouring-bin lookups where a value
  lies near a bin edge, one vote per (reference, key, alpha_s) (Vidal), votes expanded through
  the offsets table and counted with a single `bincount` over (reference, model point, alpha)
  per chunk of references.
* poses: peaks -> T = T_s^-1 R_x(alpha) T_m, clustered by true translation (of the model centre)
  and rotation distance (`app.hypotheses.pose_clusters`), then re-scored by how well the visible
  model surface meets the observed depth (`app.hypotheses.surface_fit`).
"""

from __future__ import annotations

import time

import numpy as np
from scipy.spatial import cKDTree

from app.core.types import SOURCE_PPF, ObjectModel, PoseHypotheses, RGBDFrame
from app.geometry.scene import Scene
from app.hypotheses._scene import SceneCloud, scene_cloud
from app.hypotheses.bin_tables import TWO_PI
from app.hypotheses.plane import find_plane, plane_pixel_mask, without_plane
from app.hypotheses.pose_clusters import cluster_poses, place_quota_order
from app.hypotheses.ppf_features import FeatureQuantiser, normal_aware_downsample, rotations_to_x
from app.hypotheses.ppf_model import PPFModel
from app.hypotheses.ppf_settings import PPFSettings
from app.hypotheses.surface_fit import rescore_poses


def _expand_neighbour_bins(f: np.ndarray, q: FeatureQuantiser, margin: float):
    """Bins of each feature plus the neighbouring bin per dimension where the value is near an edge
    (`margin` > 0: the voting takes the table bins of `FeatureQuantiser.keys_columns` otherwise).

    Returns (pair index (Q,), keys (Q,)) over all valid combinations.
    """
    b = q.bins(f)
    idx = np.arange(len(f))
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


def _sorted_unique(x: np.ndarray) -> np.ndarray:
    """`np.unique(x)` by sorting: numpy 2's hashing `unique` was 17x slower on these codes."""
    x = np.sort(x)
    keep = np.empty(len(x), dtype=bool)
    keep[:1] = True
    np.not_equal(x[1:], x[:-1], out=keep[1:])
    return x[keep]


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
    t_pairs = time.perf_counter() - t0
    R_ref = rotations_to_x(nrm[refs])
    # coordinates as columns: each pair's values gathered column by column (`raw_columns`)
    cols = tuple(tuple(np.ascontiguousarray(x[:, k]) for k in range(3)) for x in (pts, nrm))
    R_y, R_z = (tuple(np.ascontiguousarray(R_ref[:, r, k]) for k in range(3)) for r in (1, 2))
    out_r, out_m, out_a, out_v = [], [], [], []
    t_feat = t_vote = 0.0
    n_votes = n_pairs = 0
    for r0 in range(0, len(refs), st.chunk_refs):
        t1 = time.perf_counter()
        # each chunk's partners by their own query: the same pairs as one query of all references
        # (a distance is a function of its two points), already grouped, so nothing is sorted
        chunk = refs[r0 : r0 + st.chunk_refs]
        pairs = cKDTree(pts[chunk]).sparse_distance_matrix(tree, ppf.diameter, output_type="ndarray")
        li, cj = pairs["i"], pairs["j"]
        keep = chunk[li] != cj
        ci, cj = li[keep] + r0, cj[keep]
        n_pairs += len(ci)
        t_pairs += time.perf_counter() - t1
        if len(ci) == 0:
            continue
        t1 = time.perf_counter()
        ri = refs[ci]
        p1, n1 = (tuple(np.take(col, ri) for col in x) for x in cols)
        p2, n2 = (tuple(np.take(col, cj) for col in x) for x in cols)
        d = tuple(v - u for u, v in zip(p1, p2, strict=True))
        a_s = q.alpha_bins_columns(*(tuple(np.take(col, ci) for col in r) for r in (R_y, R_z)), d)
        if st.neighbour_margin > 0:
            pidx, keys = _expand_neighbour_bins(q.raw_columns(p1, n1, p2, n2, d), q, st.neighbour_margin)
            local, a_s = (ci[pidx] - r0).astype(np.int64), a_s[pidx]
        else:
            keys, local = q.keys_columns(n1, n2, d), (ci - r0).astype(np.int64)
        # one vote per (reference, feature, alpha_s) (Vidal 2018)
        code = _sorted_unique((local * q.n_keys + keys) * na + a_s)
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
        # every (unique code, table entry of its key): per-code terms repeated once each, and
        # alpha_m - alpha_s wrapped by one add where negative (both lie in [0, na)) rather than %
        entry = np.repeat(start - (np.cumsum(cnt) - cnt), cnt) + np.arange(total)
        alpha = ppf.alpha_bin[entry].astype(np.int64) - np.repeat(as_u, cnt)
        alpha += na * (alpha < 0)
        flat = (np.repeat(local_u * nm, cnt) + ppf.ref_index[entry]) * na + alpha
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
    prof["pairs_s"] = t_pairs
    prof["n_pairs"] = n_pairs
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


def ppf_hypotheses(
    frame: RGBDFrame,
    ppf: PPFModel,
    model: ObjectModel,
    top_k: int = 100,
    profile: dict | None = None,
    scene: SceneCloud | None = None,
    seed: int = 0,
    **settings,
) -> PoseHypotheses:
    """The `top_k` PPF poses of `model` in `frame`, best first, scored by the surface-fit re-score.

    `settings` are the fields of `PPFSettings`; `seed` drives the plane fit and the reference order. `profile`, when given, receives the time of each
    stage and the pair / vote counts. A prepared `scene` (from `app.hypotheses._scene.scene_cloud`)
    may be passed to share the depth processing between objects.
    """
    st = PPFSettings(**settings)
    prof = profile if profile is not None else {}
    t0 = time.perf_counter()
    frame.check_depth()
    scene_given = scene
    if scene is None:
        scene = scene_cloud(frame, stride=st.depth_stride, one_sided=st.one_sided_normals)
    t1 = time.perf_counter()
    pts, nrm = scene.points, scene.normals
    plane, band = None, None
    if st.remove_plane and len(pts) > 100:
        voxel = ppf.diameter * (st.scene_sampling or ppf.sampling)

        def fit():
            return find_plane(pts, voxel, seed)

        # objects of one size share the scene's plane; a caller's own cloud gets its own
        plane = fit() if scene_given is not None else Scene.of(frame).memo(("ppf_plane", st.depth_stride, voxel, seed), fit)
        pts, nrm, band = without_plane(pts, nrm, 0.0, seed, plane)
    vox = (st.scene_sampling or ppf.sampling) * ppf.diameter
    sp, sn = normal_aware_downsample(pts.astype(np.float64), nrm.astype(np.float64), vox, normal_bins=0)
    # deterministic shuffle so that every k-th reference point covers the image evenly
    perm = np.random.default_rng(seed).permutation(len(sp))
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
        exclude=plane_pixel_mask(frame, plane, scene.normal_image, band),
        holes_neutral=st.holes_neutral,
    )
    score = fit + 1e-3 * support / max(1.0, float(support.max(initial=1.0)))
    order = np.argsort(-score, kind="stable")
    if st.place_quota > 0:
        centres = np.einsum("kij,j->ki", Tc[:, :3, :3], ppf.center) + Tc[:, :3, 3]
        order = place_quota_order(centres, order, st.place_radius * ppf.diameter, st.place_quota,
                                  free=int(round(st.place_free * top_k)))
    order = order[:top_k]
    t5 = time.perf_counter()
    prof.update(cluster_s=t4 - t3, rescore_s=t5 - t4, n_peaks=len(v), n_clusters=len(Tc), total_s=t5 - t0)
    return PoseHypotheses(Tc[order], score[order], np.full(len(order), SOURCE_PPF, dtype=np.int8))
