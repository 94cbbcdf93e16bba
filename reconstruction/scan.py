"""A scan folder -> a textured object mesh, a report and a picture.

A scan folder is one BOP scene folder (rgb/, depth/, scene_camera.json with cam_K and
depth_scale per image) plus the board definition. Steps: board pose per frame (reject weak
frames) -> depth scale check against the board -> object footprint -> TSDF fusion of the
accepted frames -> crop / clean / simplify -> texture -> object frame (bottom centre, z up).

User mistakes stop before anything is written, with a message saying what to fix: no board in
any frame, the board in too few frames, depth of another size than rgb, depth in the wrong unit
(the depth disagrees with the distance the markers give), an empty crop.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from app.bop import io as bop_io
from app.bop import layout
from app.bop.dataset import rgb_path_in
from app.core.errors import AppError
from app.core.io import atomic_dir, atomic_write_bytes, atomic_write_json, to_jsonable
from app.core.validate import check_intrinsics
from app.geometry.board import BoardSpec, T_up_board, board_size_m
from app.geometry.transforms import look_at
from reconstruction.align import PartialScanAligner, distinct, lowest, seen_through, turn, window_min_depth
from reconstruction.detect import BoardDetector, Camera
from reconstruction.fusion import (
    FusionBox,
    TsdfFusion,
    board_reference,
    board_reference_points,
    fit_saturated_exposures,
    mask_depth,
    object_footprint,
    vertex_colours_from_frames,
)
from reconstruction.mesh import (
    ObjectMesh,
    bake_texture,
    clean_mesh,
    outward_normals,
    to_object_frame,
    write_obj,
    write_ply,
)
from reconstruction.poses import FramePose, frame_pose, pose_errors, rejection_counts


@dataclass(frozen=True)
class ScanOptions:
    """Settings of one reconstruction (metres, pixels)."""

    voxel_size: float = 0.002
    """TSDF voxel (1-3 mm)."""
    trunc_voxels: float = 3.0
    """TSDF truncation in voxels (at least 5 mm is used, for depth noise). 3 voxels measured
    better than 5 (box: Chamfer 0.32 vs 0.38 mm, 4 mm less overshoot at sharp edges)."""
    min_corners: int = 8
    """A frame needs at least this many board corners."""
    max_reproj_px: float = 1.5
    """A frame is rejected above this RMS reprojection error."""
    min_frames: int = 5
    """The scan needs at least this many accepted frames."""
    z_cut: float = 0.003
    """Crop this far above the board plane (removes the board)."""
    bottom_from_later_passes: bool = True
    """With several passes, the first pass's board is masked out of its frames like a later
    pass's, and the fused surface is cropped only below the board plane. Why: the band of the
    object within `z_cut` of the first board is seen by the turned-over pass; cropping at
    `z_cut` cut it away and left a flat cap or an open rim (a rounded foot lost its curve).
    Where no later pass closes the bottom, the open rim is still closed on the board."""
    max_height: float = 0.4
    """Tallest object expected."""
    target_faces: int = 20000
    """Simplify to about this many triangles."""
    stride: int = 1
    """Use every stride-th frame."""
    depth_scale_tolerance: float = 0.1
    """Allowed relative disagreement between depth and the board's distance."""
    smooth_iterations: int = 10
    """Taubin smoothing steps on the fused surface (0 = none)."""
    texture_cell: int = 8
    """Texels per atlas cell side (two triangles per cell)."""
    weight_threshold: float = 0.0
    """Keep TSDF surface seen at least this often; 0 = auto (1 below 16 frames, else 2)."""
    min_alignment_fitness: float = 0.4
    """A later pass is fused only if this share of its surface fits the first pass's."""
    max_seen_through: float = 0.05
    """... and at most this share of either pass lies where the other pass saw empty space."""
    seen_through_tolerance: float = 0.01
    """Candidates whose seen-through share is within this of the least count as equally
    uncontradicted (a fifth of `max_seen_through`: sensor noise and thin rims); fitness decides
    among them."""
    alignment_tries: int = 8
    """RANSAC seeds tried per later pass (besides ICP from 60 rotations and the flip starts)."""
    flip_step_deg: float = 10.0
    """Step about the vertical of the turned-over starts (`align.PartialScanAligner.flip_starts`)."""
    rest_tolerance: float = 0.003
    """A later pass whose alignment leaves the object this far off either board (floating above
    it or sunk into it, by both passes' contacts alike) is moved onto them (`_rest_on_boards`);
    below it, depth noise and a rounded contact (about 1 mm) are left to ICP."""
    rest_agreement: float = 0.002
    """... only where the two contacts agree within this (where one pass did not see the other's
    contact, they disagree, and nothing is moved)."""
    colour_alignment: bool = True
    """Let the colours choose among the poses the shape allows (see `_turn_by_colour`)."""
    colour_tries: int = 6
    """Poses the colours judge beside the geometric choice, and poses refined (`_turn_by_colour`)."""
    colour_turn_deg: float = 10.0
    """Step of the turns about the first pass's principal axes that the colours judge."""
    colour_ratio: float = 0.75
    """A pose other than the geometric choice is taken only where its colour residual is below
    this share of the geometric choice's (an even colour never tells poses apart this clearly).
    Set on simulated scans of training objects (docs/notes/reconstruction.md, twenty-sixth
    session): where the geometric choice was a wrong twin, the best colour candidate was near
    the truth at 0.20-0.66 of its residual; where colour cannot tell (plain, low-texture,
    rotationally even prints) the best candidate stayed at 0.85-1.0."""


@dataclass
class ScanFolder:
    root: Path
    im_ids: list[int]
    rgb_paths: list[Path]
    depth_paths: list[Path]
    Ks: list[np.ndarray]
    depth_scales: list[float]
    T_cam_world_gt: list[np.ndarray] | None = None


def read_scan_folder(root: Path) -> ScanFolder:
    """Index a BOP scene folder; AppError names what is missing."""
    root = Path(root)
    if not root.is_dir():
        raise AppError(f"scan folder {root} does not exist")
    cam_path = root / layout.SCENE_CAMERA
    if not cam_path.is_file():
        raise AppError(f"{root} has no scene_camera.json; a scan folder is one BOP scene folder "
                       "(rgb/, depth/, scene_camera.json with cam_K and depth_scale)")
    cams = bop_io.load_scene_camera(cam_path)
    ids, rgbs, depths, Ks, scales, gts = [], [], [], [], [], []
    for i in sorted(cams):
        entry = cams[i]
        try:
            rgb = rgb_path_in(root, i)
        except AppError:
            raise AppError(f"{root}/rgb has no image {i:06d}.png/.jpg listed in scene_camera.json") from None
        dep = root / layout.DEPTH_FILE.format(im_id=i)
        if not dep.is_file():
            raise AppError(f"{root}/depth has no {i:06d}.png listed in scene_camera.json; a scan "
                           "needs depth for every frame")
        ids.append(i)
        rgbs.append(rgb)
        depths.append(dep)
        Ks.append(entry["K"])
        scales.append(entry["depth_scale"])
        if "T_cam_world" in entry:
            gts.append(entry["T_cam_world"])
    if not ids:
        raise AppError(f"{cam_path} lists no images")
    return ScanFolder(root, ids, rgbs, depths, Ks, scales, gts if len(gts) == len(ids) else None)


def load_frame(folder: ScanFolder, k: int) -> tuple[np.ndarray, np.ndarray]:
    """(rgb uint8 HxWx3, depth float32 metres) of the k-th frame, read as every BOP frame is
    (`app.bop.io.load_rgb`, `load_depth`); checks their sizes agree."""
    rgb = bop_io.load_rgb(folder.rgb_paths[k])
    depth = bop_io.load_depth(folder.depth_paths[k], folder.depth_scales[k])
    if depth.shape != rgb.shape[:2]:
        raise AppError(
            f"frame {folder.im_ids[k]}: depth is {depth.shape[1]}x{depth.shape[0]} but rgb is "
            f"{rgb.shape[1]}x{rgb.shape[0]}; depth must be registered to the colour image (same size)")
    check_intrinsics(folder.Ks[k], rgb.shape[1], rgb.shape[0],
                     f"{folder.root / layout.SCENE_CAMERA}, image {folder.im_ids[k]} (cam_K)")
    return rgb, depth


def depth_scale_ratio(poses: list[FramePose], depths: list[np.ndarray]) -> float | None:
    """Median of measured depth / board-predicted depth at the board corners (1 = consistent)."""
    ratios = []
    for p, d in zip(poses, depths, strict=False):
        if not p.accepted or not len(p.corners_px):
            continue
        z_pred = (p.corners_board @ p.T_cam_board[:3, :3].T + p.T_cam_board[:3, 3])[:, 2]
        u = np.clip(np.round(p.corners_px[:, 0]).astype(int), 0, d.shape[1] - 1)
        v = np.clip(np.round(p.corners_px[:, 1]).astype(int), 0, d.shape[0] - 1)
        z = d[v, u]
        ok = z > 0
        ratios.append(z[ok] / z_pred[ok])
    r = np.concatenate(ratios) if ratios else np.zeros(0)
    return float(np.median(r)) if len(r) >= 10 else None


def _scale_message(r: float, scales: list[float]) -> str:
    k = np.log10(r)
    hint = ""
    if abs(k - round(k)) < 0.15 and round(k) != 0:
        hint = (f" (off by a factor of 10^{int(round(k))}: set depth_scale to "
                f"{scales[0] / 10 ** round(k):g} in scene_camera.json)")
    return (f"depth is in the wrong unit: the depth images say the board is {r:.3g} times as far "
            f"as its markers do{hint}; BOP depth x depth_scale must be millimetres")


@dataclass
class ScanResult:
    mesh: ObjectMesh
    report: dict
    poses: list[FramePose] = field(default_factory=list)
    dense: tuple | None = None
    """(vertices, faces, colours) of the fused mesh in the board-up frame, before cleaning."""


@dataclass
class _Pass:
    """One scan folder's accepted frames, each in that pass's own board-up frame."""

    scan_dir: Path
    folder: ScanFolder
    sel: list[int]
    poses: list[FramePose]
    acc: list[int]
    counts: dict
    ratio: float | None
    rgbs: list[np.ndarray]
    depths: list[np.ndarray]
    Ks: list[np.ndarray]
    T_up_cams: list[np.ndarray]
    box: FusionBox

    def frames(self, T_fuse_up: np.ndarray | None = None, z_min: float | None = None):
        """(rgb, depth masked to the object's box, K, T_fuse_cam) per accepted frame; `z_min`
        also drops what lies lower in this pass's board-up frame (its board)."""
        box = self.box
        if z_min is not None:
            box = FusionBox(np.array([*box.lo[:2], z_min]), box.hi)
        for rgb, d, K, T in zip(self.rgbs, self.depths, self.Ks, self.T_up_cams, strict=True):
            yield rgb, mask_depth(d, K, T, box), K, T if T_fuse_up is None else T_fuse_up @ T


def _load_pass(scan_dir: Path, spec: BoardSpec, options: ScanOptions, progress: bool,
               timings: dict[str, float]) -> _Pass:
    """Board pose per frame and the input checks of the module docstring."""
    from tqdm import tqdm

    folder = read_scan_folder(scan_dir)
    sel = list(range(0, len(folder.im_ids), max(1, options.stride)))
    detector = BoardDetector(spec)
    T_up_b = T_up_board(spec)

    t0 = time.perf_counter()
    rgbs, depths, poses = [], [], []
    for k in tqdm(sel, desc="board poses", disable=not progress, leave=False):
        rgb, depth = load_frame(folder, k)
        cam = Camera(folder.Ks[k], np.zeros(0), rgb.shape[1], rgb.shape[0])
        p = frame_pose(detector, rgb, cam, folder.im_ids[k], options.min_corners, options.max_reproj_px)
        rgbs.append(rgb)
        depths.append(depth)
        poses.append(p)
    timings["load_and_board_poses_s"] = timings.get("load_and_board_poses_s", 0.0) + time.perf_counter() - t0
    n = len(poses)
    acc = [i for i, p in enumerate(poses) if p.accepted]
    counts = rejection_counts(poses)
    if counts["no_board"] == n:
        raise AppError(f"no board found in any of the {n} frames of {scan_dir}; check that --board "
                       f"matches the printed board (type {spec.type}, {spec.dictionary}, sizes in "
                       "metres) and that it is visible in the images")
    if len(acc) < options.min_frames:
        raise AppError(
            f"the board was usable in only {len(acc)} of {n} frames (need {options.min_frames}; "
            f"rejected: {counts['no_board']} without board, {counts['few_corners']} with fewer than "
            f"{options.min_corners} corners, {counts['reprojection_error']} with reprojection error "
            f"> {options.max_reproj_px} px); scan with more of the board in view, or check --board")

    if all(_is_grey(rgb) for rgb in rgbs):
        raise AppError(f"the colour images of {scan_dir} are greyscale (R = G = B in all {n} frames); the "
                       "estimator finds the object by its colours too, so a grey model would give wrong "
                       "poses: scan with a colour camera, or save rgb/ as colour images")

    ratio = depth_scale_ratio(poses, depths)
    if ratio is not None and abs(ratio - 1.0) > options.depth_scale_tolerance:
        raise AppError(_scale_message(ratio, folder.depth_scales))

    t0 = time.perf_counter()
    half = np.array(board_size_m(spec)) / 2
    T_up_cams = [T_up_b @ np.linalg.inv(poses[i].T_cam_board) for i in acc]
    Ks = [folder.Ks[sel[i]] for i in acc]
    box = object_footprint([depths[i] for i in acc], Ks, T_up_cams, half, max_height=options.max_height)
    timings["footprint_s"] = timings.get("footprint_s", 0.0) + time.perf_counter() - t0
    return _Pass(Path(scan_dir), folder, sel, poses, acc, counts, ratio, [rgbs[i] for i in acc],
                 [depths[i] for i in acc], Ks, T_up_cams, box)


def _fuse(frames, options: ScanOptions, progress: bool):
    """(dense vertices, faces, colours, frames fused, seconds) of a TSDF over `frames`."""
    from tqdm import tqdm

    t0 = time.perf_counter()
    fusion = TsdfFusion(options.voxel_size, max(options.trunc_voxels, 0.005 / options.voxel_size))
    n = 0
    for rgb, depth, K, T_up_cam in tqdm(frames, desc="fusion", disable=not progress, leave=False):
        fusion.integrate(rgb, depth, K, np.linalg.inv(T_up_cam))
        n += 1
    t_fuse = time.perf_counter() - t0
    wt = options.weight_threshold or (1.0 if n < 16 else 2.0)
    dv, df, dc = fusion.extract_mesh(wt)
    return dv, df, dc, n, t_fuse


def _partial_surface(p: _Pass, spec: BoardSpec, options: ScanOptions, progress: bool):
    """(points, outward normals, colours 0-1) of one pass's fused surface above its board, for
    alignment."""
    dv, df, dc, _, _ = _fuse(p.frames(), options, progress)
    if len(df) < 20:
        raise AppError(f"the scan {p.scan_dir} fused to no surface; check that the object is on the board")
    _, dn = outward_normals(dv, df, _views(p.depths, p.Ks, p.T_up_cams))
    half = np.array(board_size_m(spec)) / 2
    keep = (dv[:, 2] > options.z_cut + 2 * options.voxel_size) & (np.abs(dv[:, :2]) < half).all(1)
    dc = dc if dc.shape[1:] == (3,) else np.full((len(dv), 3), 0.5)
    return dv[keep], dn[keep], dc[keep]


def _align_passes(passes: list[_Pass], spec: BoardSpec, options: ScanOptions, progress: bool) -> list[dict]:
    """T_up0_upk (pass k's board-up frame into pass 0's) per pass, from their shared surface;
    AppError when a pass does not fit the first well enough.

    Candidates come from RANSAC (several seeds) and from ICP started at rotations spread over
    the sphere; each is judged by its fitness and by how much of either pass it puts where the
    other pass's cameras saw empty space (`align.seen_through`), the least contradicted wins."""
    def views(q: _Pass):
        return _views([window_min_depth(d) for d in q.depths], q.Ks, q.T_up_cams)

    surfaces = [_partial_surface(p, spec, options, progress) for p in passes]
    p0, (pts0, nrm0, col0) = passes[0], surfaces[0]
    views0 = views(p0)
    out = [{"scan_dir": str(p0.scan_dir), "T_pass0_pass": np.eye(4), "fitness": 1.0, "rmse_mm": 0.0}]
    for p, (pts, nrm, col) in zip(passes[1:], surfaces[1:], strict=True):
        aligner = PartialScanAligner(pts, nrm, pts0, nrm0, voxel=options.voxel_size,
                                     source_col=col if options.colour_alignment else None, target_col=col0)
        candidates = ([aligner.ransac(seed) for seed in range(options.alignment_tries)] + aligner.rotation_starts()
                      + aligner.flip_starts(options.flip_step_deg))
        views_p = views(p)

        def seen_of(T, pts=pts, nrm=nrm, views_p=views_p):
            T_inv = np.linalg.inv(T)
            return max(seen_through(pts @ T[:3, :3].T + T[:3, 3], nrm @ T[:3, :3].T, views0),
                       seen_through(pts0 @ T_inv[:3, :3].T + T_inv[:3, 3], nrm0 @ T_inv[:3, :3].T, views_p))

        scored = [(a, seen_of(a.T)) for a in distinct(candidates)]
        best = _least_contradicted(scored, options)

        def settle(c, aligner=aligner, pts=pts, seen_of=seen_of):
            return _rest_on_boards(aligner, c, pts, pts0, seen_of, options)

        best, rest_mm = settle(best)
        colour = {}
        if aligner.has_colour:
            best, colour = _turn_by_colour(aligner, scored, best, seen_of, options, settle)
        rest_mm = colour.pop("rested_mm", rest_mm)
        a, seen = best
        rec = {"scan_dir": str(p.scan_dir), "T_pass0_pass": a.T, "fitness": a.fitness,
               "rmse_mm": a.rmse_m * 1000, "ransac_fitness": a.ransac_fitness,
               "inlier_distance_mm": a.max_distance_m * 1000, "seen_through": seen, "rested_mm": rest_mm, **colour}
        if not _acceptable(a, seen, options):
            raise AppError(
                f"could not align the scan {p.scan_dir} to {p0.scan_dir}: after registration {a.fitness:.0%} of "
                f"its surface lies within {a.max_distance_m * 1000:.0f} mm of the first pass's (need "
                f"{options.min_alignment_fitness:.0%}) and {seen:.0%} lies where the other pass saw empty space "
                f"(at most {options.max_seen_through:.0%}); both passes must show the same object, turned over "
                "but with its sides in view in both (scan the sides, not only the top and the underside)")
        out.append(rec)
    return out


def _rest_on_boards(aligner: PartialScanAligner, best: tuple, pts: np.ndarray, pts0: np.ndarray, seen_of,
                    options: ScanOptions) -> tuple[tuple, float]:
    """((alignment, seen-through), millimetres moved): a later pass moved along the first pass's
    vertical until the object rests on both boards.

    Where two passes share only sides (a box or a can turned over: its walls), nothing in the
    shared surface holds a slide along them, and ICP leaves it where the start was (5-19 mm on
    printed boxes and a labelled cylinder). The boards do: in the first pass the object stood on
    its board, so the later pass's lowest point (the underside it saw) belongs at the first
    board's plane, and the first pass's highest point (its top, which the later pass stood on)
    at the later board's plane. A slide s puts both contacts s off the same way; the two are
    measured apart and must agree (`rest_agreement`), so a pass that did not see the other's
    contact moves nothing. Taken only if it keeps the refusal rules and the free space no more
    contradicted; not judged by fitness, which the slide raises (the walls overlap further:
    0.89 slid 7 mm on the cylinder of the tests, 0.83 in place)."""
    a, seen = best
    T = a.T
    T_inv = np.linalg.inv(T)
    low = lowest(pts, T)  # the later pass's underside, over board 0
    top = lowest(pts0, T_inv)  # the first pass's top, over board k
    s = (low + top) / 2
    if abs(s) <= options.rest_tolerance or abs(low - top) > options.rest_agreement:
        return best, 0.0
    moved = T.copy()
    moved[2, 3] -= s
    m = aligner.evaluate(moved, a.ransac_fitness)
    m_seen = seen_of(moved)
    if not _acceptable(m, m_seen, options) or m_seen > seen + options.seen_through_tolerance:
        return best, 0.0
    return (m, m_seen), float(-s * 1000)


def _acceptable(a, seen: float, options: ScanOptions) -> bool:
    """The refusal rules of a later pass's alignment: enough shared surface, little surface where
    the other pass saw empty space."""
    return a.fitness >= options.min_alignment_fitness and seen <= options.max_seen_through


def _least_contradicted(scored: list, options: ScanOptions) -> tuple:
    """The candidate (alignment, seen-through share) that the free space contradicts least, the
    best fitness among those within `seen_through_tolerance` of the least; fitness alone
    decides when nothing fits the floor.

    Why not fitness first: a turned-over pass aligned wrongly (upside down) covers more of the
    first pass than the right pose does, whose underside the first pass never saw (fitness 0.90
    against 0.49 on a blob), but it puts surface where the first pass's cameras saw empty space
    (3.5 % against 0.0 %). Surface in seen-empty space is a contradiction; uncovered surface is
    expected of two passes that see different sides."""
    fit = [c for c in scored if c[0].fitness >= options.min_alignment_fitness] or scored
    least = min(seen for _, seen in fit)
    near = [c for c in fit if c[1] <= least + options.seen_through_tolerance]
    return max(near, key=lambda c: c[0].fitness)


def _turn_by_colour(aligner: PartialScanAligner, scored: list, best: tuple, seen_of, options: ScanOptions,
                    settle):
    """((alignment, seen-through), report fields): the pose of a later pass whose colours agree
    best with the first pass's, among those the shape allows, or the geometric choice `best`.

    The geometry cannot tell a box or a can from its turned twin, and fitness even prefers the
    wrong twin: turned back the way it came, the flipped pass lies wholly on the upright pass's
    surface (fitness 1.00), where the right pose leaves its underside where the upright pass
    could not look (0.6); neither puts surface where a camera saw empty space. The fused texture
    then mixes the label with its turned copy, and the underside is never added. The colours
    tell them apart (`PartialScanAligner.colour_residual`, on hue: shading differs between
    the passes). Candidates: the geometric choice and the `colour_tries` candidates whose colours
    agree best among those that pass the refusal rules and the free space contradicts no more
    than the geometric choice (`seen_through_tolerance`), each also turned about the first pass's
    principal axes in `colour_turn_deg` steps (a can's label may sit at any angle about its
    axis) where the turn keeps 90 % of its fitness; the `colour_tries` best of those are refined
    by ICP and checked by the refusal rules again, the winner's angle is refined by smaller
    turns, and it is taken if its residual is below `colour_ratio` x the geometric choice's;
    otherwise (an untextured object: every pose gives about the same residual) the geometric
    choice stays as it was. `settle((alignment, seen)) -> ((alignment, seen), mm)` moves each
    refined candidate before its colours are judged (`_rest_on_boards`: a turn
    refined onto the walls can be left slid along them, and a slid label matches badly)."""
    def as_uncontradicted(a, seen):  # colour chooses among poses the free space cannot tell apart
        return _acceptable(a, seen, options) and seen <= best[1] + options.seen_through_tolerance

    r_geo, _ = aligner.colour_residual(best[0].T)
    info = {"colour_residual_geometric": r_geo, "colour_residual": r_geo, "turned_by_colour": False}
    if r_geo is None or not _acceptable(*best, options):
        return best, info
    # first sorts on the coarse clouds; the poses that go on are refined and rated on the fine ones
    rated = sorted(
        (r, i, a)
        for i, (a, seen) in enumerate(scored)
        if as_uncontradicted(a, seen) and a is not best[0]
        for r in [aligner.colour_residual(a.T, coarse=True)[0]]
        if r is not None
    )
    bases = [best[0]] + [a for _, _, a in rated[: options.colour_tries]]
    centre, axes = aligner.target_axes()
    steps = np.deg2rad(np.arange(options.colour_turn_deg, 360 - 1e-6, options.colour_turn_deg))
    turned = []
    for b in bases:
        for T in [b.T] + [turn(b.T, ax, centre, ang) for ax in axes for ang in steps]:
            r, share = aligner.colour_residual(T, coarse=True)
            if r is not None and share >= 0.9 * b.fitness:
                turned.append((r, len(turned), T))
    turned.sort(key=lambda t: t[:2])
    pool = []

    def consider(T):
        a = aligner.refine(T)
        (a, seen), rested = settle((a, seen_of(a.T)))
        r, _ = aligner.colour_residual(a.T)
        if r is not None and as_uncontradicted(a, seen):
            pool.append((r, len(pool), a, seen, rested))

    for _, _, T in turned[: options.colour_tries]:
        consider(T)
    if not pool:
        return best, info
    win = min(pool, key=lambda t: t[:2])[2].T
    r_win, _ = aligner.colour_residual(win, coarse=True)
    for ax in axes:
        for ang in np.deg2rad([-0.5, -0.25, 0.25, 0.5]) * options.colour_turn_deg:
            T = turn(win, ax, centre, ang)
            r, share = aligner.colour_residual(T, coarse=True)
            if r is not None and r < r_win:
                consider(T)
    r, _, a, seen, rested = min(pool, key=lambda t: t[:2])
    if r < options.colour_ratio * r_geo:
        info.update(colour_residual=r, turned_by_colour=True, T_pass0_pass_geometric=best[0].T,
                    fitness_geometric=best[0].fitness, rested_mm=rested)
        return (a, seen), info
    return best, info


def reconstruct(scan_dir: Path | list[Path], spec: BoardSpec, options: ScanOptions = ScanOptions(),
                progress: bool = True) -> ScanResult:
    """Run the whole scan pipeline; nothing is written here.

    Several scan folders are passes over one object resting in different poses on the board:
    each is posed on its own board, the later passes are aligned to the first by their shared
    surface and all frames are fused in the first pass's frame, so that the underside the first
    pass could not see is closed by the others.
    """
    t_all = time.perf_counter()
    dirs = [Path(d) for d in scan_dir] if isinstance(scan_dir, list | tuple) else [Path(scan_dir)]
    T_b_up = np.linalg.inv(T_up_board(spec))
    timings: dict[str, float] = {}
    passes = [_load_pass(d, spec, options, progress, timings) for d in dirs]
    alignment = None
    if len(passes) > 1:
        t0 = time.perf_counter()
        alignment = _align_passes(passes, spec, options, progress)
        timings["alignment_s"] = time.perf_counter() - t0

    multi = options.bottom_from_later_passes and len(passes) > 1

    def all_frames():
        yield from passes[0].frames(z_min=options.z_cut if multi else None)
        for p, a in zip(passes[1:], (alignment or [])[1:], strict=False):
            # A later pass's board is a plane through the object in the first pass's frame.
            yield from p.frames(a["T_pass0_pass"], z_min=options.z_cut)

    dv, df, dc, n_fused, t_fuse = _fuse(all_frames(), options, progress)
    timings["fusion_s"] = t_fuse
    if len(df) and dc.shape[1] != 3:
        raise AppError("the fused mesh has no colours; the rgb images could not be fused")
    T_fuse = [np.eye(4)] + [a["T_pass0_pass"] for a in (alignment or [])[1:]]
    rgbs = [r for p in passes for r in p.rgbs]
    depths = [d for p in passes for d in p.depths]
    Ks = [K for p in passes for K in p.Ks]
    T_cam_boards = [p.poses[i].T_cam_board for p in passes for i in p.acc]
    T_up_cams = [T0 @ T for p, T0 in zip(passes, T_fuse, strict=True) for T in p.T_up_cams]
    views = _views(depths, Ks, T_up_cams)
    t0 = time.perf_counter()
    colour_report, colour_frames = {}, None
    if len(df):
        dc, colour_report, colour_frames = _colours_from_frames(dv, df, dc, spec, rgbs, views, T_cam_boards)
    timings["colour_s"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    half = np.array(board_size_m(spec)) / 2
    v, f, c, nrm = clean_mesh(dv, df, dc, half, options.z_cut, options.voxel_size, options.target_faces,
                              smooth_iterations=options.smooth_iterations, views=views,
                              crop_z=-options.z_cut if multi else None)
    timings["clean_s"] = time.perf_counter() - t0
    T_up_obj = to_object_frame(v)
    v_obj = v - T_up_obj[:3, 3]
    t0 = time.perf_counter()
    face_uv, tex = bake_texture(v, f, dv, df, dc, options.texture_cell,
                                texel_colours=_texel_colours(colour_frames) if colour_frames else None)
    timings["texture_s"] = time.perf_counter() - t0
    mesh = ObjectMesh(v_obj, f, c, nrm, T_up_obj, face_uv, tex)
    timings["total_s"] = time.perf_counter() - t_all

    p0 = passes[0]
    poses = [q for p in passes for q in p.poses]
    acc_poses = [p.poses[i] for p in passes for i in p.acc]
    counts = {k: sum(p.counts[k] for p in passes) for k in p0.counts}
    n = len(poses)
    errs = np.array([q.reprojection_error_px for q in acc_poses])
    report = {
        "scan_dir": str(p0.scan_dir),
        "board": spec.to_json(),
        "options": asdict(options),
        "frames": {"total": n, "used": len(acc_poses), "rejected": n - len(acc_poses), "rejected_by_reason": counts,
                   "rejected_frames": [{"im_id": q.index, "reason": q.rejected, "corners": q.n_corners}
                                       for q in poses if not q.accepted]},
        "reprojection_error_px": {"median": float(np.median(errs)), "max": float(errs.max()),
                                  "per_frame": {str(q.index): float(q.reprojection_error_px) for q in acc_poses}},
        "depth_scale_ratio": p0.ratio,
        "fusion_box_m": {"lo": p0.box.lo.tolist(), "hi": p0.box.hi.tolist()},
        "fusion_frames_per_s": n_fused / max(t_fuse, 1e-9),
        "colour": colour_report,
        "mesh": {"vertices": int(len(v_obj)), "faces": int(len(f)),
                 "size_m": (v_obj.max(0) - v_obj.min(0)).tolist(), "dense_faces": int(len(df)),
                 "texture_px": list(tex.shape[:2])},
        "T_board_obj": (T_b_up @ T_up_obj).tolist(),
        "timings_s": timings,
    }
    if alignment is not None:
        report["passes"] = [{**a, "frames_total": len(p.poses), "frames_used": len(p.acc)}
                            for p, a in zip(passes, alignment, strict=True)]
    gt = _gt_camera_errors(p0)
    if gt is not None:
        report["gt_camera_pose_error"] = gt
    return ScanResult(mesh, report, poses, (dv, df, dc))


def _gt_camera_errors(p: _Pass) -> dict | None:
    if p.folder.T_cam_world_gt is None:
        return None
    gt_board = _gt_board_pose(p.folder.root)
    if gt_board is None:
        return None
    T_gt = np.stack([p.folder.T_cam_world_gt[p.sel[i]] @ gt_board for i in p.acc])
    T_est = np.stack([p.poses[i].T_cam_board for i in p.acc])
    dt, dr = pose_errors(T_est, T_gt)
    return {"median_mm": float(np.median(dt) * 1000), "median_deg": float(np.median(dr)),
            "max_mm": float(dt.max() * 1000), "max_deg": float(dr.max())}


def _is_grey(rgb: np.ndarray) -> bool:
    return bool((rgb[..., 0] == rgb[..., 1]).all() and (rgb[..., 1] == rgb[..., 2]).all())


def _colours_from_frames(dv, df, dc, spec, rgbs, views, T_cam_boards):
    """The dense mesh's vertex colours from the frames, normalised to the board (see
    `fusion.vertex_colours_from_frames`), what the report says about it, and the frames with
    their board levels (for the texture). `views`: (depth, K, T_cam_up) per frame (`_views`)."""
    wp, bp = board_reference_points(spec)
    refs = [board_reference(rgb, d, K, T, wp, bp) for rgb, (d, K, _), T in zip(rgbs, views, T_cam_boards, strict=True)]
    _, dn = outward_normals(dv, df, views)
    frames = [(rgb, d, K, T, ref) for rgb, (d, K, T), ref in zip(rgbs, views, refs, strict=True)]
    frames, n_fitted = fit_saturated_exposures(dv, dn, frames)
    colours, info = vertex_colours_from_frames(dv, dn, frames, dc)
    info["frames_exposure_fitted"] = n_fitted
    info["frames_with_board_reference"] = sum(r is not None for r in refs)
    info["frames_saturated"] = sum(r is not None and r.saturated for r in refs)
    return colours, info, frames


def _texel_colours(frames, chunk: int = 200_000):
    """`bake_texture`'s `texel_colours`: each texel's colour from the frames, as the vertices'
    (`fusion.vertex_colours_from_frames`), in chunks that bound the memory of the views."""
    def colours(points, normals, fallback):
        out = np.empty_like(np.asarray(fallback, np.float64))
        for i in range(0, len(points), chunk):
            s = slice(i, i + chunk)
            out[s] = vertex_colours_from_frames(points[s], normals[s], frames, fallback[s])[0]
        return out
    return colours


def _views(depths, Ks, T_up_cams) -> list:
    """(depth in metres, K, T_cam_up) per frame, for `outward_normals`."""
    return [(d, K, np.linalg.inv(T)) for d, K, T in zip(depths, Ks, T_up_cams, strict=True)]


def _gt_board_pose(root: Path) -> np.ndarray | None:
    """T_world_board from gt/board_pose.json (simulated scans), if present."""
    for p in (root / "gt" / "board_pose.json", root / "board_pose.json"):
        if p.is_file():
            return np.asarray(json.loads(p.read_text())["T_world_board"], np.float64)
    return None


def render_preview(mesh: ObjectMesh, size: int = 320) -> np.ndarray:
    """(size, 4*size, 3) uint8: the coloured mesh from four sides (ray cast, headlight shading)."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(mesh.vertices.astype(np.float32), mesh.faces.astype(np.uint32))
    ext = np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0))
    centre = (mesh.vertices.max(0) + mesh.vertices.min(0)) / 2
    f = size / (2 * np.tan(np.deg2rad(20)))
    K = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1.0]])
    panels = []
    for az in (30, 120, 210, 300):
        a, el = np.deg2rad(az), np.deg2rad(30)
        eye = centre + 1.6 * ext * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
        T = look_at(eye, centre)
        rays = o3d.t.geometry.RaycastingScene.create_rays_pinhole(K, np.linalg.inv(T), size, size)
        ans = scene.cast_rays(rays, nthreads=1)
        t = ans["t_hit"].numpy().reshape(-1)
        hit = np.isfinite(t)
        img = np.full((size * size, 3), 235.0)
        pid = ans["primitive_ids"].numpy().reshape(-1)[hit].astype(np.int64)
        uv = ans["primitive_uvs"].numpy().reshape(-1, 2)[hit]
        b = np.stack([1 - uv.sum(1), uv[:, 0], uv[:, 1]], 1)
        col = np.einsum("nk,nkj->nj", b, mesh.vertex_colors[mesh.faces[pid]]) * 255
        d = rays.numpy().reshape(-1, 6)[hit, 3:]
        nrm = ans["primitive_normals"].numpy().reshape(-1, 3)[hit]
        cos = np.abs(np.sum(nrm * d, 1)) / np.linalg.norm(d, axis=1)
        img[hit] = col * (0.55 + 0.45 * cos[:, None])
        panels.append(img.reshape(size, size, 3))
    return np.clip(np.concatenate(panels, axis=1), 0, 255).astype(np.uint8)


def write_outputs(result: ScanResult, out_dir: Path, overwrite: bool = False) -> Path:
    """OUT_DIR/{mesh.obj, mesh.mtl, mesh_texture.png, mesh.ply, report.json, preview.png}."""
    import cv2

    with atomic_dir(Path(out_dir), overwrite=overwrite) as tmp:
        write_obj(tmp / "mesh.obj", result.mesh)
        write_ply(tmp / "mesh.ply", result.mesh)
        ok, png = cv2.imencode(".png", cv2.cvtColor(render_preview(result.mesh), cv2.COLOR_RGB2BGR))
        atomic_write_bytes(tmp / "preview.png", png.tobytes())
        atomic_write_json(tmp / "report.json", to_jsonable(result.report))
    return Path(out_dir)
