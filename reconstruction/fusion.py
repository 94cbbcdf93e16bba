"""TSDF fusion of the accepted frames with Open3D's tensor `VoxelBlockGrid`.

Why this volume: with open3d 0.20.0, `ScalableTSDFVolume` extracted empty meshes from frames
that `UniformTSDFVolume` and `VoxelBlockGrid` fused correctly (see tests/test_recon_fusion.py,
which fails on an empty or colourless mesh). `VoxelBlockGrid` is sparse (memory follows the
surface, not the box) and the fastest of the working ones.

Frames are fused in the board-up frame (`board.T_up_board`: origin at the board centre, z up).
Before integration each depth image is masked to the region of interest: points inside the
object's footprint box (estimated from the frames, see `object_footprint`) and between
`z_min` and `max_height` above the board. That is the "working range" truncation: background,
table and far board never enter the volume, which keeps fusion fast and the mesh clean.

The volume's colour is a plain running mean over every view, shadowed and grazing ones
included, under each frame's own exposure; the colours the model keeps are therefore taken
again from the frames after extraction, normalised to the board's print
(`vertex_colours_from_frames`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from app.core.errors import AppError
from app.geometry.board import board_image
from app.geometry.depth import backproject_pixels, valid_pixels


@dataclass(frozen=True)
class FusionBox:
    """Axis-aligned region of interest in the board-up frame (metres)."""

    lo: np.ndarray
    """(3,) min corner."""
    hi: np.ndarray
    """(3,) max corner."""


def backproject(depth: np.ndarray, K: np.ndarray, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) camera frame, flat pixel indices (N,)) of valid depth pixels, in the
    depth's precision (float64 points; `app.geometry.depth.depth_to_points` rounds to float32)."""
    v, u = valid_pixels(depth, stride)
    return backproject_pixels(u, v, depth[v, u], K), v * depth.shape[1] + u


def object_footprint(depths: list[np.ndarray], Ks: list[np.ndarray], T_up_cams: list[np.ndarray],
                     board_half: np.ndarray, min_height: float = 0.008, max_height: float = 0.4,
                     margin: float = 0.02, stride: int = 4) -> FusionBox:
    """The box around whatever stands on the board, from sparse back-projected depth.

    Points above `min_height` inside the board area are voted into a 5 mm grid over x/y; cells
    seen in at least a quarter of the frames form the footprint (noise and stray points are seen
    in few frames). Raises AppError when nothing stands on the board (an empty crop).
    """
    cell = 0.005
    nx, ny = (np.ceil(2 * board_half / cell)).astype(int)
    votes = np.zeros((nx, ny), np.int32)
    zmax = np.zeros((nx, ny), np.float32)
    for depth, K, T in zip(depths, Ks, T_up_cams, strict=False):
        p, _ = backproject(depth, K, stride)
        q = p @ T[:3, :3].T + T[:3, 3]
        keep = (np.abs(q[:, 0]) < board_half[0]) & (np.abs(q[:, 1]) < board_half[1]) \
            & (q[:, 2] > min_height) & (q[:, 2] < max_height)
        q = q[keep]
        ix = np.clip(((q[:, 0] + board_half[0]) / cell).astype(int), 0, nx - 1)
        iy = np.clip(((q[:, 1] + board_half[1]) / cell).astype(int), 0, ny - 1)
        seen = np.zeros((nx, ny), bool)
        seen[ix, iy] = True
        votes += seen
        np.maximum.at(zmax, (ix, iy), q[:, 2].astype(np.float32))
    occupied = votes >= max(2, len(depths) // 4)
    if not occupied.any():
        raise AppError(
            "empty crop: nothing was found standing on the board (no depth more than "
            f"{min_height * 1000:.0f} mm above it inside the board area); put the object on the "
            "board, check the board definition's sizes and the depth_scale")
    ix, iy = np.nonzero(occupied)
    lo = np.array([ix.min() * cell - board_half[0] - margin, iy.min() * cell - board_half[1] - margin, -0.01])
    hi = np.array([(ix.max() + 1) * cell - board_half[0] + margin, (iy.max() + 1) * cell - board_half[1] + margin,
                   min(max_height, float(np.percentile(zmax[occupied], 99)) + margin)])
    lo[:2] = np.maximum(lo[:2], -board_half)
    hi[:2] = np.minimum(hi[:2], board_half)
    return FusionBox(lo, hi)


def mask_depth(depth: np.ndarray, K: np.ndarray, T_up_cam: np.ndarray, box: FusionBox) -> np.ndarray:
    """Copy of `depth` with zeros outside the box.

    Only the image rectangle that the box projects into is examined (the object covers a
    small part of the frame), in float32: this runs per frame inside the fusion loop.
    """
    H, W = depth.shape
    out = np.zeros_like(depth, dtype=np.float32)
    corners = np.array(np.meshgrid(*zip(box.lo, box.hi, strict=False), indexing="ij")).reshape(3, -1).T
    T_cam_up = np.linalg.inv(T_up_cam)
    pc = corners @ T_cam_up[:3, :3].T + T_cam_up[:3, 3]
    if (pc[:, 2] <= 1e-3).any():  # the box reaches behind the camera: examine the whole image
        u0, v0, u1, v1 = 0, 0, W, H
    else:
        uv = pc[:, :2] / pc[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
        u0, v0 = np.maximum(np.floor(uv.min(0)).astype(int), 0)
        u1, v1 = np.minimum(np.ceil(uv.max(0)).astype(int) + 1, [W, H])
        if u1 <= u0 or v1 <= v0:
            return out
    z = depth[v0:v1, u0:u1].astype(np.float32)
    x = ((np.arange(u0, u1, dtype=np.float32) - np.float32(K[0, 2])) / np.float32(K[0, 0]))[None, :]
    y = ((np.arange(v0, v1, dtype=np.float32) - np.float32(K[1, 2])) / np.float32(K[1, 1]))[:, None]
    R = T_up_cam[:3, :3].astype(np.float32)
    t = T_up_cam[:3, 3].astype(np.float32)
    inside = z > 0
    for axis in range(3):  # q_axis = z * (R[axis] . (x, y, 1)) + t[axis], one axis at a time
        q = z * (R[axis, 0] * x + R[axis, 1] * y + R[axis, 2]) + t[axis]
        inside &= (q >= box.lo[axis]) & (q <= box.hi[axis])
    out[v0:v1, u0:u1] = np.where(inside, z, 0.0)
    return out


class TsdfFusion:
    """Colour TSDF in a sparse voxel block grid; `integrate` frames, then `extract_mesh`."""

    def __init__(self, voxel_size: float = 0.002, trunc_voxels: float = 3.0, block_count: int = 40000,
                 depth_max: float = 3.0) -> None:
        import open3d as o3d
        import open3d.core as o3c

        if not 0.0005 <= voxel_size <= 0.02:
            raise AppError(f"voxel size {voxel_size} m is out of range; use 0.001-0.003 (1-3 mm)")
        self.o3d, self.o3c = o3d, o3c
        self.voxel_size, self.trunc, self.depth_max = voxel_size, trunc_voxels, depth_max
        self.device = o3c.Device("CPU:0")
        self.vbg = o3d.t.geometry.VoxelBlockGrid(
            attr_names=("tsdf", "weight", "color"),
            attr_dtypes=(o3c.float32, o3c.float32, o3c.float32),
            attr_channels=((1), (1), (3)),
            voxel_size=voxel_size, block_resolution=8, block_count=block_count, device=self.device)
        self.n_frames = 0

    def integrate(self, rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_cam_world: np.ndarray) -> None:
        """Fuse one frame; `T_cam_world` maps fusion-frame points into the camera (extrinsic)."""
        o3d, o3c = self.o3d, self.o3c
        if not (depth > 0).any():
            return
        d = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(depth, np.float32)))
        c = o3d.t.geometry.Image(o3c.Tensor(np.ascontiguousarray(rgb, np.float32) / 255.0))
        Kt = o3c.Tensor(np.asarray(K, np.float64))
        Et = o3c.Tensor(np.asarray(T_cam_world, np.float64))
        blocks = self.vbg.compute_unique_block_coordinates(d, Kt, Et, 1.0, self.depth_max, self.trunc)
        self.vbg.integrate(blocks, d, c, Kt, Kt, Et, 1.0, self.depth_max, self.trunc)
        self.n_frames += 1

    def extract_mesh(self, weight_threshold: float = 2.0):
        """(vertices (V, 3), faces (F, 3), colours (V, 3) float 0-1) of the zero level set, in a
        canonical order (`canonical_order`)."""
        mesh = self.vbg.extract_triangle_mesh(weight_threshold=weight_threshold).to_legacy()
        v = np.asarray(mesh.vertices)
        f = np.asarray(mesh.triangles)
        c = np.asarray(mesh.vertex_colors) if mesh.has_vertex_colors() else np.zeros((len(v), 0))
        return canonical_order(v, f, c)


def canonical_order(v: np.ndarray, f: np.ndarray, c: np.ndarray):
    """The same mesh with vertices sorted by position (then colour) and faces by their vertex
    indices, each face's winding kept. Open3D extracts the surface on several threads, so the
    same frames gave the same surface in another vertex order on every run, and everything
    seeded downstream (points sampled at registration, hence the poses) changed with it
    (measured: two demo runs, identical scan metrics, different poses)."""
    v, f, c = np.asarray(v), np.asarray(f, dtype=np.int64).reshape(-1, 3), np.asarray(c)
    if len(v) == 0:  # nothing extracted: the caller reports the empty mesh
        return v, f, c
    c = c.reshape(len(v), -1)
    order = np.lexsort(tuple(c.T[::-1]) + (v[:, 2], v[:, 1], v[:, 0]))
    rank = np.empty(len(v), dtype=np.int64)
    rank[order] = np.arange(len(v))
    f = rank[f]
    f = np.take_along_axis(f, (np.argmin(f, 1)[:, None] + np.arange(3)) % 3, 1)  # smallest index first
    f = f[np.lexsort((f[:, 2], f[:, 1], f[:, 0]))]
    return v[order], f, c[order]


# ----------------------------------------------------------------------------- colour
@dataclass(frozen=True)
class BoardReference:
    """Per-channel levels of the board's white and black print in one frame (0-255).

    The printed board is the scan's colour reference (a grey card): mapping its black to 0 and
    its white to 255 removes the frame's exposure, white balance, light colour and offset, so
    colours from frames under different lighting agree and read as albedo, which is what the
    models of true meshes carry and what the scorer was trained with.
    """

    white: np.ndarray
    black: np.ndarray
    saturated: bool
    """The white reaches the sensor's top: the frame's true exposure is unknown (brighter)."""


def board_reference_points(spec, step: float = 0.002, inset: float = 0.002):
    """(white (N, 3), black (M, 3)) board-frame points well inside white and black print.

    `inset` keeps the samples off print edges, which blur in the image.
    """
    import cv2

    ppm = 1.0 / step
    img = board_image(spec, 4 * ppm)  # drawn finer than sampled, so thin white rims survive
    k = np.ones((2 * int(np.ceil(inset * 4 * ppm)) + 1,) * 2, np.uint8)
    white = cv2.erode((img > 127).astype(np.uint8), k) > 0
    black = cv2.erode((img <= 127).astype(np.uint8), k) > 0
    rows, cols = np.mgrid[2:img.shape[0]:4, 2:img.shape[1]:4]  # sample centres every `step`
    out = []
    for m in (white, black):
        ok = m[rows, cols]
        out.append(np.stack([(cols[ok] + 0.5) / (4 * ppm), (rows[ok] + 0.5) / (4 * ppm), np.zeros(ok.sum())], 1))
    return out[0], out[1]


def board_reference(rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, T_cam_board: np.ndarray,
                    white_pts: np.ndarray, black_pts: np.ndarray, saturation: float = 250.0) -> BoardReference | None:
    """The board's white and black levels in one frame; None when too little of it is seen.

    Print hidden by the object (observed depth well in front of the board) is left out; the
    median ignores the object's shadow and specular spots.
    """
    levels = []
    for pts in (white_pts, black_pts):
        pc = pts @ T_cam_board[:3, :3].T + T_cam_board[:3, 3]
        front = pc[:, 2] > 1e-3
        pc = pc[front]
        u = np.round(pc[:, 0] / pc[:, 2] * K[0, 0] + K[0, 2]).astype(int)
        v = np.round(pc[:, 1] / pc[:, 2] * K[1, 1] + K[1, 2]).astype(int)
        H, W = depth.shape
        ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
        u, v, z = u[ok], v[ok], pc[ok, 2]
        d = depth[v, u]
        seen = (d == 0) | (d > z - 0.01)  # not hidden behind the object
        if seen.sum() < 50:
            return None
        levels.append(np.median(rgb[v[seen], u[seen]].astype(np.float64), axis=0))
    white, black = levels
    if np.any(white - black < 30):
        return None
    return BoardReference(white, black, bool(np.any(white >= saturation)))


def vertex_colours_from_frames(vertices: np.ndarray, normals: np.ndarray, frames, fallback: np.ndarray,
                               min_cos: float = 0.25, depth_tol: float = 0.004,
                               quantiles: tuple[float, float] = (0.5, 0.9)) -> tuple[np.ndarray, dict]:
    """Per-vertex colour (0-1) from the frames that see each vertex, normalised to the board.

    `frames`: (rgb, depth, K, T_cam_up, BoardReference) per frame. A vertex takes the pixels of
    the frames where it is in view (observed depth at its own, no depth edge near) and faces the
    camera, each mapped through its frame's board levels, weighted by the viewing cosine. The
    colour is the weighted mean of the views between the `quantiles` of brightness: the TSDF's
    plain mean mixes in every shadow and grazing, darker view (measured on the demo duck: value
    0.66 against 1.0 for the true texture), while the brightest few are specular highlights.
    Frames whose board white is saturated are used only when too few others are left, since
    their exposure cannot be undone (`fit_saturated_exposures` fits it first). Vertices no frame
    sees keep `fallback`.
    """
    usable = [f for f in frames if f[4] is not None and not f[4].saturated]
    if len(usable) < 3:
        usable = [f for f in frames if f[4] is not None]
    n = len(vertices)
    colours = np.asarray(fallback, np.float64).copy()
    views = [_frame_views(vertices, normals, f, min_cos, depth_tol) for f in usable]
    if not views:
        return colours, {"frames_used": 0, "vertices_seen": 0}
    obs, wts, idx = (np.concatenate([v[k] for v in views]) for k in range(3))
    mean = _quantile_mean(obs, wts, idx, n, quantiles)
    seen = np.isfinite(mean).all(axis=1)
    colours[seen] = mean[seen]
    return np.clip(colours, 0.0, 1.0), {"frames_used": len(usable), "vertices_seen": int(seen.sum())}


def fit_saturated_exposures(vertices: np.ndarray, normals: np.ndarray, frames, min_cos: float = 0.25,
                            depth_tol: float = 0.004, quantiles: tuple[float, float] = (0.5, 0.9),
                            min_shared: int = 50) -> tuple[list, int]:
    """`frames` with each frame whose board white is saturated given levels fitted to the other
    frames' colours on the vertices both see, and how many were fitted; a saturated frame that
    shares fewer than `min_shared` such vertices (colours clipped in no channel) is left out.

    Why: a clipped white hides the frame's exposure, so `vertex_colours_from_frames` leaves the
    frame out; the frames of one exposure face one side of the object, and without them that side
    took its colour from a few grazing views (a label's letters lost). The others' colours of the
    shared vertices fix the frame's gain per channel (the median ratio). With fewer than 3
    unsaturated frames there is nothing to fit to: `frames` come back as they are.
    """
    plain = [f for f in frames if f[4] is not None and not f[4].saturated]
    saturated = [f for f in frames if f[4] is not None and f[4].saturated]
    if len(plain) < 3 or not saturated:
        return list(frames), 0
    base, _ = vertex_colours_from_frames(vertices, normals, plain, np.full((len(vertices), 3), np.nan), min_cos,
                                         depth_tol, quantiles)
    out, n_fitted = list(plain), 0
    for f in saturated:
        c, _, i = _frame_views(vertices, normals, f, min_cos, depth_tol)
        b = base[i]
        ok = np.isfinite(b).all(axis=1) & (b.min(axis=1) > 0.03) & (c.min(axis=1) > 0.03) & (c.max(axis=1) < 0.97)
        if ok.sum() < min_shared:
            continue
        gain = np.median(b[ok] / c[ok], axis=0)
        ref = f[4]
        out.append((*f[:4], dataclasses.replace(ref, white=ref.black + (ref.white - ref.black) / gain, saturated=False)))
        n_fitted += 1
    return out, n_fitted


def _frame_views(vertices: np.ndarray, normals: np.ndarray, frame, min_cos: float, depth_tol: float):
    """The views of one frame (`vertex_colours_from_frames`): colours (m, 3) through its board
    levels, viewing cosines (m,) and vertex indices (m,)."""
    import cv2

    rgb, depth, K, T_cam_up, ref = frame
    p = vertices @ T_cam_up[:3, :3].T + T_cam_up[:3, 3]
    nc = normals @ T_cam_up[:3, :3].T
    z = np.maximum(p[:, 2], 1e-6)
    cos = -np.sum(nc * p, axis=1) / np.linalg.norm(p, axis=1)
    u = np.round(p[:, 0] / z * K[0, 0] + K[0, 2]).astype(int)
    v = np.round(p[:, 1] / z * K[1, 1] + K[1, 2]).astype(int)
    H, W = depth.shape
    ok = (p[:, 2] > 1e-3) & (cos > min_cos) & (u >= 0) & (u < W) & (v >= 0) & (v < H)
    d32 = depth.astype(np.float32)
    k5 = np.ones((5, 5), np.uint8)
    edge = (cv2.dilate(d32, k5) - cv2.erode(np.where(d32 > 0, d32, 1e3).astype(np.float32), k5)) > 0.01
    i = np.nonzero(ok)[0]
    d = depth[v[i], u[i]]
    i = i[(d > 0) & (np.abs(d - p[i, 2]) < depth_tol) & ~edge[v[i], u[i]]]
    return (rgb[v[i], u[i]].astype(np.float64) - ref.black) / (ref.white - ref.black), cos[i], i


def _quantile_mean(obs: np.ndarray, wts: np.ndarray, idx: np.ndarray, n: int,
                   quantiles: tuple[float, float]) -> np.ndarray:
    """(n, 3) per vertex the weighted mean of its views `obs` (weights `wts`, vertex `idx`)
    between the `quantiles` of brightness; NaN where it has none."""
    # Weighted brightness quantiles per vertex: sort by (vertex, brightness), cumulate weights.
    lum = obs.mean(1)
    order = np.lexsort((lum, idx))
    obs, wts, idx = obs[order], wts[order], idx[order]
    total = np.bincount(idx, wts, minlength=n)
    start = np.concatenate([[0], np.cumsum(np.bincount(idx, minlength=n))])[idx]
    csum = np.cumsum(wts)
    before = csum - wts - (csum - wts)[start]  # weight of the same vertex's darker views
    mid = (before + wts / 2) / np.maximum(total[idx], 1e-12)
    keep = (mid >= quantiles[0]) & (mid <= quantiles[1])
    single = np.bincount(idx, minlength=n)[idx] < 3  # too few views for quantiles: take them all
    keep |= single
    w = wts * keep
    wsum = np.bincount(idx, w, minlength=n)
    out = np.full((n, 3), np.nan)
    seen = wsum > 0
    for ch in range(3):
        out[seen, ch] = np.bincount(idx, w * obs[:, ch], minlength=n)[seen] / wsum[seen]
    return out
