"""Rigid alignment of two partial scans of one object (a two-sided scan's passes).

The object was turned over between the passes, so the board is no common frame: only the
surface both passes saw (the sides) ties them together. Open3D's global registration (FPFH
features, RANSAC on feature matches) and ICP started from rotations spread over the sphere give
candidate poses without an initial guess; point-to-plane ICP refines each. Fitness is the share
of the second pass's points that end within `2 x voxel` of the first pass's surface; it does not
separate right from wrong (a wrong pose may fit the shared outline better), `seen_through` does:
an alignment onto the wrong object, or a twin pose, puts surface where the other pass's cameras
saw empty space, and is refused rather than fused into a wrong mesh.

Open3D's RANSAC runs on one thread (`one_open3d_thread`) with Open3D's global random stream held
from its seed on: on several threads it draws its samples in the order the threads ask, so with
correspondence checkers a seed gave another alignment, and another scanned model, on a loaded
machine (isl-org/Open3D#7475; docs/notes/reconstruction.md). The fine ICP steps are ours
(`oriented_icp`): Open3D's pairs points facing opposite ways."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.geometry.threads import one_open3d_thread, open3d_random_stream


@dataclass(frozen=True)
class Alignment:
    T: np.ndarray
    """T_target_source (4x4): source points into the target's frame."""
    fitness: float
    """Share of source points within `max_distance` of the target after ICP (0-1)."""
    rmse_m: float
    """RMS distance of those inlier pairs (metres)."""
    max_distance_m: float
    ransac_fitness: float


def _cloud(points: np.ndarray, normals: np.ndarray, voxel: float, colours: np.ndarray | None = None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    pc.normals = o3d.utility.Vector3dVector(np.asarray(normals, np.float64))
    if colours is not None:
        pc.colors = o3d.utility.Vector3dVector(np.clip(np.asarray(colours, np.float64), 0, 1))
    return pc.voxel_down_sample(voxel)


class _Oriented:
    """A cloud's points and unit normals as arrays, with a KD-tree over the points."""

    def __init__(self, pc):
        from scipy.spatial import cKDTree

        p, n = np.asarray(pc.points), np.asarray(pc.normals)
        self.points = p
        self.normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
        self.tree = cKDTree(p)


def oriented_icp(src: _Oriented, tgt: _Oriented, T: np.ndarray, max_distance: float, max_iteration: int = 60,
                 min_cos: float = -0.5, relative: float = 1e-6, step_tol: float = 1e-6) -> np.ndarray:
    """Point-to-plane ICP that drops a pair whose normals face opposite ways (cosine at most
    `min_cos`: the far side of a wall, not this surface); Open3D's pairs by distance alone.
    Perpendicular pairs stay: at an edge they pull a face into place. Stops, as Open3D's
    does, when neither the share of paired points nor the RMS of their distances changes by
    `relative`, or when a step moves less than `step_tol` (metres, radians)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T, np.float64).copy()
    last = None
    for _ in range(max_iteration):
        P = src.points @ T[:3, :3].T + T[:3, 3]
        d, j = tgt.tree.query(P, distance_upper_bound=max_distance, workers=-1)
        i = np.flatnonzero(np.isfinite(d))
        j = j[i]
        facing = np.einsum("ij,ij->i", src.normals[i] @ T[:3, :3].T, tgt.normals[j]) > min_cos
        i, j = i[facing], j[facing]
        if len(i) < 6:
            break
        p, q, nq = P[i], tgt.points[j], tgt.normals[j]
        r = np.einsum("ij,ij->i", p - q, nq)
        fit, rmse = len(i) / len(P), float(np.sqrt(np.mean(d[i] ** 2)))  # Open3D's: pair distances
        if last is not None and abs(last[0] - fit) < relative and abs(last[1] - rmse) < relative:
            break
        last = (fit, rmse)
        A = np.c_[np.cross(p, nq), nq]  # d r / d (rotation vector, translation), linearised
        x = np.linalg.lstsq(A.T @ A, -A.T @ r, rcond=None)[0]
        D = np.eye(4)
        D[:3, :3] = Rotation.from_rotvec(x[:3]).as_matrix()
        D[:3, 3] = x[3:]
        T = D @ T
        if np.abs(x).max() < step_tol:  # under a micrometre and a microradian: converged
            break
    return T


class PartialScanAligner:
    """Candidate poses of a source surface (points with outward normals) on a target surface.

    Two kinds of start: RANSAC on FPFH matches (`ransac`, one per seed), and ICP from rotations
    spread over the sphere about the centroids (`rotation_starts`). RANSAC alone kept returning
    the same wrong pose on sparse scans (a duck turned 180 deg fits its own outline well), so the
    caller judges both kinds with a test fitness cannot do (`seen_through`). The normals must
    face outwards (as the fused meshes' do): FPFH depends on their sign, and the fine ICP steps
    pair no points that face opposite ways (`oriented_icp`): paired by distance alone, a mug's
    second pass slid 7 mm along its axis until its outer bottom (facing down) lay on the first
    pass's inner floor (facing up), the walls sliding along themselves
    (docs/notes/reconstruction.md, twenty-fifth session).
    """

    def __init__(self, source_pts, source_nrm, target_pts, target_nrm, voxel: float = 0.002,
                 feature_voxel: float = 0.004, source_col=None, target_col=None):
        self.voxel, self.feature_voxel = voxel, feature_voxel
        self.has_colour = source_col is not None and target_col is not None
        self.src = _cloud(source_pts, source_nrm, voxel, source_col if self.has_colour else None)
        self.tgt = _cloud(target_pts, target_nrm, voxel, target_col if self.has_colour else None)
        self._colour_index = {}
        self.src_c = _cloud(source_pts, source_nrm, feature_voxel, source_col if self.has_colour else None)
        self.tgt_c = _cloud(target_pts, target_nrm, feature_voxel, target_col if self.has_colour else None)
        self._icp_clouds = (_Oriented(self.src), _Oriented(self.tgt))
        self._features = None

    def refine(self, T0: np.ndarray, start_distance: float | None = None, ransac_fitness: float = 0.0) -> Alignment:
        """ICP from `T0`: Open3D's point-to-plane for the wide first step (a start far off),
        then the fine steps, which pair no points that face opposite ways (`oriented_icp`)."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        T = np.asarray(T0, np.float64)
        with one_open3d_thread():
            if start_distance:
                T = reg.registration_icp(self.src_c, self.tgt_c, start_distance, T,
                                         reg.TransformationEstimationPointToPlane(),
                                         reg.ICPConvergenceCriteria(max_iteration=60)).transformation
        for dist in (4 * self.voxel, 2 * self.voxel):
            T = oriented_icp(*self._icp_clouds, T, dist)
        return self.evaluate(T, ransac_fitness)

    def evaluate(self, T: np.ndarray, ransac_fitness: float = 0.0) -> Alignment:
        """The fitness and RMSE of `T` as it is (no ICP), as `refine` reports them."""
        import open3d as o3d

        reg = o3d.pipelines.registration
        with one_open3d_thread():
            ev = reg.evaluate_registration(self.src, self.tgt, 2 * self.voxel, np.asarray(T, np.float64))
        return Alignment(np.asarray(T, np.float64).copy(), float(ev.fitness), float(ev.inlier_rmse), 2 * self.voxel,
                         ransac_fitness)

    def ransac(self, seed: int = 0) -> Alignment:
        import open3d as o3d

        reg = o3d.pipelines.registration
        if self._features is None:
            feat = o3d.geometry.KDTreeSearchParamHybrid(radius=5 * self.feature_voxel, max_nn=100)
            self._features = (reg.compute_fpfh_feature(self.src_c, feat), reg.compute_fpfh_feature(self.tgt_c, feat))
        d = 1.5 * self.feature_voxel
        with one_open3d_thread(), open3d_random_stream:
            o3d.utility.random.seed(seed)
            r = reg.registration_ransac_based_on_feature_matching(
                self.src_c, self.tgt_c, *self._features, True, d, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(0.9), reg.CorrespondenceCheckerBasedOnDistance(d)],
                reg.RANSACConvergenceCriteria(200000, 0.9995))
        return self.refine(r.transformation, ransac_fitness=float(r.fitness))

    def colour_residual(self, T: np.ndarray, coarse: bool = False) -> tuple[float | None, float]:
        """(residual, share): how far the source's colours are from the target's where `T` puts
        them on it, and the share of source points within 2 x voxel of a target point (the
        fitness, without ICP). The residual is the mean distance of the two chromaticities
        (r, g, b) / (r + g + b) over those pairs: shading changes the brightness of a surface
        between the passes (it faces the light another way once turned over) but hardly its
        hue, and a wrong twin that keeps every face towards the light it had matched the raw
        colours better than the right pose did (measured: a labelled can). None without colours
        or where fewer than 200 points pair (50 on the `coarse` clouds: `feature_voxel`, 4 x fewer
        points, for a first sort)."""
        from scipy.spatial import cKDTree

        if not self.has_colour:
            return None, 0.0
        if coarse not in self._colour_index:
            src, tgt = (self.src_c, self.tgt_c) if coarse else (self.src, self.tgt)
            self._colour_index[coarse] = (np.asarray(src.points), cKDTree(np.asarray(tgt.points)),
                                          _chroma(np.asarray(src.colors)), _chroma(np.asarray(tgt.colors)))
        pts, tree, ca, cb = self._colour_index[coarse]
        p = pts @ T[:3, :3].T + T[:3, 3]
        d, j = tree.query(p, distance_upper_bound=2 * (self.feature_voxel if coarse else self.voxel))
        ok = np.isfinite(d)
        share = float(ok.mean()) if len(ok) else 0.0
        if ok.sum() < (50 if coarse else 200):
            return None, share
        a, b = ca[ok], cb[j[ok]]
        return float(np.linalg.norm(a - b, axis=1).mean()), share

    def target_axes(self) -> tuple[np.ndarray, np.ndarray]:
        """(centroid, 3x3 rows = principal axes) of the target surface: where a shape's turns
        about itself (a box's half turns, a can's axis) are looked for."""
        P = np.asarray(self.tgt.points)
        c = P.mean(0)
        _, _, vt = np.linalg.svd(P - c, full_matrices=False)
        return c, vt

    def _centred(self, R: np.ndarray) -> np.ndarray:
        """The start turning the source by `R` with its centroid on the target's."""
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = np.asarray(self.tgt_c.get_center()) - R @ np.asarray(self.src_c.get_center())
        return T

    def rotation_starts(self) -> list[Alignment]:
        """ICP from the 60 rotations of the icosahedral group (neighbours ~ 40 deg apart)."""
        from scipy.spatial.transform import Rotation

        return [self.refine(self._centred(R), start_distance=10 * self.feature_voxel)
                for R in Rotation.create_group("I").as_matrix()]

    def flip_starts(self, step_deg: float = 10.0) -> list[Alignment]:
        """ICP from the source turned over, about the vertical every `step_deg`, its lowest point
        on the target's board: both clouds in their boards' up frames (z up, the board at z = 0),
        the source a later pass of a scan with the object turned over.

        The rotation starts (`rotation_starts`) are 40 degrees apart and open with a wide ICP
        step, which on a smooth, even object drags every start into the few poses that overlap
        most (on a low-texture blob, 68 starts ended in 4 poses, none within 90 degrees of the
        truth, while ICP started at the truth stays there). A turned-over object lies with its
        up axis near the first pass's down (8-10 degrees off on that blob), so these starts are
        near it and are refined by the fine steps alone."""
        from scipy.spatial.transform import Rotation

        P = np.asarray(self.src_c.points)
        out = []
        for th in np.arange(0.0, 360.0, step_deg):
            T = self._centred((Rotation.from_euler("z", th, degrees=True)
                               * Rotation.from_euler("x", 180, degrees=True)).as_matrix())
            T[2, 3] -= lowest(P, T)
            out.append(self.refine(T))
        return out


def lowest(points: np.ndarray, T: np.ndarray) -> float:
    """Height of the lowest of `points` once `T` has moved them (the 0.1 % lowest: a stray
    point of depth noise does not count): where a surface meets its board."""
    return float(np.percentile(points @ T[2, :3] + T[2, 3], 0.1))


def _chroma(colours: np.ndarray) -> np.ndarray:
    """(r, g, b) / (r + g + b), with the sum floored at 0.1 (near black the hue is noise)."""
    return colours / np.maximum(colours.sum(1, keepdims=True), 0.1)


def turn(T: np.ndarray, axis: np.ndarray, centre: np.ndarray, angle: float) -> np.ndarray:
    """`T` followed by a turn of `angle` (radians) about `axis` through `centre`."""
    from scipy.spatial.transform import Rotation

    R = Rotation.from_rotvec(np.asarray(axis, np.float64) / np.linalg.norm(axis) * angle).as_matrix()
    D = np.eye(4)
    D[:3, :3] = R
    D[:3, 3] = centre - R @ centre
    return D @ T


def align_partial_scans(source_pts: np.ndarray, source_nrm: np.ndarray, target_pts: np.ndarray,
                        target_nrm: np.ndarray, voxel: float = 0.002, feature_voxel: float = 0.004,
                        seed: int = 0) -> Alignment:
    """One RANSAC + ICP alignment of the source surface onto the target surface."""
    return PartialScanAligner(source_pts, source_nrm, target_pts, target_nrm, voxel, feature_voxel).ransac(seed)


def window_min_depth(depth: np.ndarray, window: int = 5) -> np.ndarray:
    """The smallest depth in a `window` neighbourhood (inf where none), for `seen_through`:
    a point just beside a silhouette is not seen through."""
    import cv2

    return cv2.erode(np.where(depth > 0, depth, np.inf).astype(np.float32), np.ones((window, window), np.uint8))


def seen_through(points: np.ndarray, normals: np.ndarray, frames, tol: float = 0.006, min_frames: int = 2,
                 min_cos: float = 0.5) -> float:
    """Share of `points` that lie in space the `frames` saw to be empty, in `min_frames` or more.

    A correct alignment puts the second pass's surface on the first pass's surface or where the
    first pass could not look (under the object); a wrong one puts some of it in front of what
    the first pass's camera saw, which no fitness on the shared surface reveals (a box slid
    along one of its faces fits as well). `frames`: (`window_min_depth` of the depth, K,
    T_cam_points) per frame. Only frames that face a point (cosine >= `min_cos` to its outward
    normal) judge it: along a grazing ray a wall a millimetre off looks centimetres deep.
    """
    bad = np.zeros(len(points), np.int32)
    for dmin, K, T_cam in frames:
        pc = points @ T_cam[:3, :3].T + T_cam[:3, 3]
        nc = normals @ T_cam[:3, :3].T
        facing = -np.sum(nc * pc, axis=1) >= min_cos * np.linalg.norm(pc, axis=1)
        idx = np.flatnonzero((pc[:, 2] > 0.05) & facing)
        uv = np.round(pc[idx, :2] / pc[idx, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]).astype(int)
        h, w = dmin.shape
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        idx, uv = idx[inside], uv[inside]
        bad[idx] += dmin[uv[:, 1], uv[:, 0]] > pc[idx, 2] + tol
    return float(np.mean(bad >= min_frames)) if len(points) else 0.0


def distinct(alignments: list[Alignment], max_mm: float = 5.0, max_deg: float = 5.0) -> list[Alignment]:
    """The alignments, best fitness first, without those within `max_mm` / `max_deg` of a kept one."""
    kept: list[Alignment] = []
    for a in sorted(alignments, key=lambda c: -c.fitness):
        if all(np.linalg.norm(a.T[:3, 3] - k.T[:3, 3]) * 1000 > max_mm
               or np.degrees(np.arccos(np.clip((np.trace(a.T[:3, :3].T @ k.T[:3, :3]) - 1) / 2, -1, 1))) > max_deg
               for k in kept):
            kept.append(a)
    return kept
