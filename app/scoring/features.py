"""Point-difference features: the scorer's input (method.md, "Point-difference features").

For every hypothesis h = (R, t) and model point x (normal n, colour c): project x' = R x + t
into the image, look up the observation at the integer pixel, and form 7 channels

    [u_norm, v_norm, H_diff, S_diff, V_diff, D_diff, norm_cos]

u_norm, v_norm: the float projection normalised to zero mean, unit variance over the
hypothesis's points; H_diff: circular hue difference in [0, 0.5] (hue period 1); S_diff, V_diff:
model minus observation; D_diff: x'_z - d_obs in metres (signed: negative = the model point is
in front of the observed surface); norm_cos: n' . n_obs (0 where the observed normal is
undefined, since those normals are stored as zeros).

Speed (target: 1100 hypotheses x 1000 points <= 0.03 s): everything hypothesis-independent is
precomputed once, the observation in `prepare_observation` (two (H, W, 4) float lookup tables,
[depth, normal] and [HSV, 0], read with 4-channel `cv2.remap` at the nearest pixel) and the model
in `model_tensors` (points, normals, HSV). Per block of hypotheses, z, u z, v z and R n are
(b,3)@(3,N) GEMMs with K folded into R; every channel is computed batched over the block into
reused buffers and interleaved into the output with `cv2.merge`. The only Python loop is over
blocks of `chunk` hypotheses (for cache locality), never over hypotheses or points.

Off-image and behind-camera points: by default (`off_image="clamp"`) their pixel is clamped to
the image border and they are fed like every other point, as the reference feeds all points.
`off_image="zero"` sets their difference channels (2..6) to 0 instead. Both return a validity
mask (in the image, in front of the camera, observed depth present) for callers that prefer to
drop points.
"""

from __future__ import annotations

import contextlib
import functools
from dataclasses import dataclass

import numpy as np
import torch

from app.core.types import ObjectModel, PoseHypotheses, RGBDFrame
from app.geometry.depth import normals_from_depth
from app.geometry.scene import Scene
from app.scoring.threads import BufferStock, on_threads

CHANNELS = ("u_norm", "v_norm", "H_diff", "S_diff", "V_diff", "D_diff", "norm_cos")
N_CHANNELS = len(CHANNELS)
DEFAULT_THREADS = 1
"""Threads inside each feature kernel (see `limit_threads`); pass `threads=None` to keep the
caller's. With 1 (the default) the work is spread over `workers` Python threads instead."""
DEFAULT_CHUNK = 128
"""Hypotheses per inner block: keeps the reused scratch memory at ~10 MB for N = 1000 (one block
of 1100 needs ~85 MB) with (128, N) temporaries that fit the L3 cache. Under the shared
machine's load, block sizes 64..1100 measured the same CPU time (docs/notes/features.md)."""


@dataclass(frozen=True)
class Observation:
    """One RGB-D frame preprocessed for feature lookups (all hypothesis-independent work)."""

    depth: torch.Tensor
    """(H, W) float32 metres, 0 where missing."""
    normals: torch.Tensor
    """(H, W, 3) float32 unit normals oriented to the camera (n_z < 0), zeros where undefined."""
    hsv: torch.Tensor
    """(H, W, 3) float32 HSV in [0, 1] (hue period 1) of the (blurred) image."""
    K: np.ndarray
    """(3, 3) float64 intrinsics."""
    rgb: np.ndarray
    """(H, W, 3) float32 RGB in [0, 1], unblurred (augmentations start from it and redo the HSV,
    so they compose)."""
    lut_geom: np.ndarray
    """(H, W, 4) float32 [depth, nx, ny, nz]: looked up with `cv2.remap` (nearest pixel,
    border replicated), 4-channel float remaps being the fastest gather on a CPU here."""
    lut_color: np.ndarray
    """(H, W, 4) float32 [h, s, v, 0]."""
    blur: bool = True

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])

    @functools.cached_property
    def log_chromaticity(self) -> np.ndarray:
        """(H, W, 3) float32: log RGB of the 5x5-blurred image (floored at `COLOUR_FLOOR`) less
        its mean over the channels, free of shading; the shape turns' colour test reads it for
        every object of the frame (`app.estimation.turns.balanced_colour_residual`)."""
        import cv2

        rgb = cv2.GaussianBlur(np.ascontiguousarray(self.rgb, dtype=np.float32), (5, 5), 0)
        chroma = np.log(np.maximum(rgb, COLOUR_FLOOR))
        chroma -= chroma.mean(axis=2, keepdims=True)
        return chroma


COLOUR_FLOOR = 5.0 / 255.0
"""Smallest channel value a colour's logarithm takes: below it a channel is sensor noise, not colour."""


@dataclass(frozen=True)
class PointDifferences:
    """Features of a batch of hypotheses with the projection they came from."""

    features: torch.Tensor
    """(M, N, 7) float32, channels `CHANNELS`."""
    valid: torch.Tensor | None
    """(M, N) bool: projects inside the image, in front of the camera, with observed depth
    (None when computed with `need_mask=False`)."""
    in_image: torch.Tensor | None
    """(M, N) bool: projects inside the image and in front of the camera (or None)."""


# ----------------------------------------------------------------------------- colour helpers
def rgb_to_hsv(rgb01: np.ndarray) -> np.ndarray:
    """(..., 3) float RGB in [0, 1] -> HSV in [0, 1] with hue period 1 (OpenCV, float path)."""
    import cv2

    a = np.ascontiguousarray(np.clip(rgb01, 0.0, 1.0), dtype=np.float32)
    shape = a.shape
    hsv = cv2.cvtColor(a.reshape(-1, 1, 3), cv2.COLOR_RGB2HSV).reshape(shape)
    hsv[..., 0] /= 360.0
    hsv[..., 0] %= 1.0
    return hsv


def hsv_to_rgb(hsv: np.ndarray) -> np.ndarray:
    """Inverse of `rgb_to_hsv`."""
    import cv2

    a = np.ascontiguousarray(hsv, dtype=np.float32).copy()
    shape = a.shape
    a[..., 0] = (a[..., 0] % 1.0) * 360.0
    return cv2.cvtColor(a.reshape(-1, 1, 3), cv2.COLOR_HSV2RGB).reshape(shape)


def image_hsv(rgb: np.ndarray, blur: bool = True) -> np.ndarray:
    """(H, W, 3) uint8 or float [0, 1] RGB -> (H, W, 3) float32 HSV; 5x5 Gaussian blur first
    when `blur` (the reference blurs at test time)."""
    import cv2

    img = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else np.asarray(rgb, dtype=np.float32)
    if blur:
        img = cv2.GaussianBlur(img, (5, 5), 0)
    return rgb_to_hsv(img)


# ----------------------------------------------------------------------------- observation
def observation_from_arrays(
    rgb: np.ndarray, depth: np.ndarray, K: np.ndarray, blur: bool = True, normals: np.ndarray | None = None
) -> Observation:
    """Build an `Observation` from raw arrays (used by `prepare_observation` and augmentation).

    `rgb`: uint8 or float [0, 1]; `normals`: reuse normals already computed for this depth.
    """
    depth = np.ascontiguousarray(depth, dtype=np.float32)
    K = np.asarray(K, dtype=np.float64)
    rgb01 = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else np.clip(np.asarray(rgb, np.float32), 0, 1)
    if normals is None:
        normals = normals_from_depth(depth, K)
    normals = np.ascontiguousarray(normals, dtype=np.float32)
    with limit_threads(DEFAULT_THREADS):
        hsv = image_hsv(rgb01, blur=blur)
    h, w = depth.shape
    lut_geom = np.empty((h, w, 4), dtype=np.float32)
    lut_geom[..., 0] = depth
    lut_geom[..., 1:] = normals
    lut_color = np.zeros((h, w, 4), dtype=np.float32)
    lut_color[..., :3] = hsv
    return Observation(
        depth=torch.from_numpy(depth),
        normals=torch.from_numpy(normals),
        hsv=torch.from_numpy(np.ascontiguousarray(hsv)),
        K=K,
        rgb=rgb01,
        lut_geom=lut_geom,
        lut_color=lut_color,
        blur=blur,
    )


def prepare_observation(frame: RGBDFrame | Scene, blur: bool = True) -> Observation:
    """Depth, camera-facing normals, HSV of the 5x5-blurred image and K of one frame; made once
    per scene (every object and every re-rating of a frame reads the same tables)."""
    scene = Scene.of(frame)
    return scene.memo(("observation", blur),
                      lambda: observation_from_arrays(scene.rgb, scene.depth, scene.K, blur=blur))


# ----------------------------------------------------------------------------- model
@dataclass(frozen=True)
class ModelTensors:
    """Hypothesis-independent model arrays as torch tensors (transposed for the GEMMs)."""

    points_T: torch.Tensor
    """(3, N) float32."""
    normals_T: torch.Tensor
    """(3, N) float32."""
    hsv: torch.Tensor
    """(N, 3) float32 HSV in [0, 1]."""


_MODEL_CACHE: dict[int, tuple[np.ndarray, ModelTensors]] = {}


def model_tensors(model: ObjectModel, colors: np.ndarray | None = None) -> ModelTensors:
    """Torch copies of the model's points, normals and HSV colours (cached per model object).

    `colors`: override the model colours (RGB [0, 1]), e.g. for joint colour jitter; not cached.
    """
    if colors is None:
        hit = _MODEL_CACHE.get(id(model))
        if hit is not None and hit[0] is model.points:
            return hit[1]
    c = model.colors if colors is None else colors
    mt = ModelTensors(
        points_T=torch.from_numpy(np.ascontiguousarray(model.points.T, dtype=np.float32)),
        normals_T=torch.from_numpy(np.ascontiguousarray(model.normals.T, dtype=np.float32)),
        hsv=torch.from_numpy(rgb_to_hsv(c)),
    )
    if colors is None:
        if len(_MODEL_CACHE) > 64:
            _MODEL_CACHE.clear()
        _MODEL_CACHE[id(model)] = (model.points, mt)  # holding points keeps the id unambiguous
    return mt


def _poses_tensor(hyps: PoseHypotheses | np.ndarray | torch.Tensor) -> torch.Tensor:
    T = hyps.T_cam_obj if isinstance(hyps, PoseHypotheses) else hyps
    T = torch.as_tensor(np.asarray(T) if not isinstance(T, torch.Tensor) else T.detach().cpu(), dtype=torch.float32)
    if T.ndim == 2:
        T = T[None]
    return T


# ----------------------------------------------------------------------------- projection
class _Workspace:
    """Scratch buffers for one block of hypotheses, reused across blocks and calls.

    Reuse avoids a fresh multi-megabyte allocation (and its first-touch page faults) per block;
    lent to one thread at a time (`app.scoring.threads.BufferStock`).
    """

    def __init__(self, b: int, n: int):
        self.shape = (b, n)
        self.z = torch.empty(b, n)
        self.uv = torch.empty(2, b, n)
        self.t1 = torch.empty(b, n)
        self.geom = np.empty((b, n, 4), dtype=np.float32)
        self.color = np.empty((b, n, 4), dtype=np.float32)
        self.cf = torch.empty(N_CHANNELS, b, n)


@contextlib.contextmanager
def limit_threads(n: int | None):
    """Run torch and OpenCV with `n` threads inside the block (None: leave them alone).

    The feature kernels are short passes over cache-sized blocks: on the 2-core machine two
    torch threads spent more time in their barriers than in the work as soon as anything else
    ran (docs/notes/features.md, "Threads"), so the default is one thread.
    """
    if n is None:
        yield
        return
    import cv2

    t_old, c_old = torch.get_num_threads(), cv2.getNumThreads()
    if t_old != n:
        torch.set_num_threads(n)
    if c_old != n:
        cv2.setNumThreads(n)
    try:
        yield
    finally:
        if t_old != n:
            torch.set_num_threads(t_old)
        if c_old != n:
            cv2.setNumThreads(c_old)


_STOCK = BufferStock(_Workspace)


def _fits(b: int, n: int):
    return lambda ws: ws.shape[0] >= b and ws.shape[1] == n


def _workers(threads: int | None, workers: int | None, m: int, chunk: int) -> int:
    if workers is None:
        workers = min(torch.get_num_threads(), 8) if threads == 1 else 1
    return max(1, min(int(workers), -(-m // max(1, chunk))))  # at least one block each


def _run_parts(fill, m: int, workers: int, b: int, n: int) -> None:
    """fill(part, workspace) over `workers` contiguous parts of range(m), on as many threads,
    each with a workspace borrowed from the stock."""

    def run(i):
        with _STOCK.borrowed(_fits(b, n), b, n) as ws:
            fill(slice(i * m // workers, (i + 1) * m // workers), ws)

    on_threads(run, max(1, workers))


def _prepare_poses(obs: Observation, T: torch.Tensor):
    """K folded into the poses: [u z, v z, z] = (K R) x + K t, three (b,3)@(3,N) GEMMs a block."""
    K = torch.as_tensor(obs.K, dtype=torch.float32)
    R = T[:, :3, :3].contiguous()
    KR = torch.matmul(K, R)
    Kt = T[:, :3, 3] @ K.T
    return R, KR, Kt


def _project_block(mt: ModelTensors, KR, Kt, ws: _Workspace, b: int):
    """z (b,N) and float (u, v) (2,b,N), into workspace buffers. Points at or behind the
    camera get z clamped to 1e-6 for the division (their u, v are then far off the image)."""
    P = mt.points_T
    z, uv = ws.z[:b], ws.uv[:, :b]
    torch.addmm(Kt[:, 2:3], KR[:, 2, :], P, out=z)
    torch.addmm(Kt[:, 0:1], KR[:, 0, :], P, out=uv[0])
    torch.addmm(Kt[:, 1:2], KR[:, 1, :], P, out=uv[1])
    torch.div(uv, torch.clamp_min(z, 1e-6, out=ws.t1[:b]), out=uv)
    return z, uv


def _in_image(obs: Observation, uv: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """(b, N) bool: the nearest pixel is inside the image and the point is in front."""
    w, h = obs.width, obs.height
    return (uv[0] > -0.5) & (uv[0] < w - 0.5) & (uv[1] > -0.5) & (uv[1] < h - 0.5) & (z > 1e-6)


def _lookup(lut: np.ndarray, uv: torch.Tensor, dst: np.ndarray) -> np.ndarray:
    """Nearest-pixel lookup of a (H, W, 4) table at float (u, v) (2, b, N) -> dst (b, N, 4).

    `cv2.remap` rounds to the nearest pixel (centres at integers, as OpenCV projects) and
    replicates the border, i.e. clamps off-image points to the image edge. Coordinates are
    clamped first so huge values (points near the camera plane) cannot overflow its casts.
    """
    import cv2

    h, w = lut.shape[:2]
    u = uv[0].clamp(-1.0, float(w)).numpy()
    v = uv[1].clamp(-1.0, float(h)).numpy()
    out = cv2.remap(lut, u, v, cv2.INTER_NEAREST, dst=dst, borderMode=cv2.BORDER_REPLICATE)
    if not np.shares_memory(out, dst):  # OpenCV reallocated (should not happen); keep our buffer
        dst[...] = out
    return dst


def _merge_into(cf: torch.Tensor, out_block: torch.Tensor) -> None:
    """(C, b, N) planes -> (b, N, C) interleaved. `cv2.merge` was 3-4x faster than torch's
    permuted copy for this shape (docs/notes/features.md)."""
    import cv2

    dst = out_block.numpy()
    res = cv2.merge([p.numpy() for p in cf], dst)
    if not np.shares_memory(res, dst):
        out_block.copy_(cf.permute(1, 2, 0))


def point_differences_full(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    off_image: str = "clamp",
    model_colors: np.ndarray | None = None,
    need_mask: bool = True,
    chunk: int = DEFAULT_CHUNK,
    out: torch.Tensor | None = None,
    threads: int | None = DEFAULT_THREADS,
    workers: int | None = None,
) -> PointDifferences:
    """The 7 feature channels with the validity masks (see the module docstring).

    Works through the hypotheses in blocks of `chunk` (a batched loop over blocks, not over
    hypotheses) so the temporaries stay in cache; the result is one contiguous (M, N, 7) tensor.
    `need_mask=False` skips the masks (the scorer does not use them) and returns them as None.
    `out`: an (M, N, 7) float32 contiguous tensor to write into (saves the allocation).
    `workers`: Python threads, each filling a contiguous part of the hypotheses with
    single-threaded kernels (None: torch's thread count when `threads` is 1, else 1). OpenCV and
    torch release the GIL inside their kernels, and job-level threads have no per-kernel barrier
    to stall on a busy machine (see `limit_threads`).
    """
    if off_image not in ("clamp", "zero"):
        raise ValueError(f"off_image must be 'clamp' or 'zero', got {off_image!r}")
    mt = model_tensors(model, colors=model_colors)
    T = _poses_tensor(hyps)
    m, n = T.shape[0], mt.points_T.shape[1]
    if out is None:
        out = torch.empty((m, n, N_CHANNELS), dtype=torch.float32)
    elif out.shape != (m, n, N_CHANNELS) or out.dtype != torch.float32 or not out.is_contiguous():
        raise ValueError(f"out must be a contiguous float32 tensor of shape {(m, n, N_CHANNELS)}")
    need_mask = need_mask or off_image == "zero"
    # Every block fills its rows, so `empty` (a parallel fill of `zeros` outside the thread
    # limit stalled for ~25 ms under load).
    valid_all = torch.empty((m, n), dtype=torch.bool) if need_mask else None
    in_all = torch.empty((m, n), dtype=torch.bool) if need_mask else None
    if m == 0:
        return PointDifferences(out, valid_all, in_all)
    workers = _workers(threads, workers, m, chunk)
    with torch.no_grad(), limit_threads(threads):
        R_all, KR_all, Kt_all = _prepare_poses(obs, T)
        NT, hm = mt.normals_T, mt.hsv

        def fill(part: slice, ws: _Workspace) -> None:
            for s in range(part.start, part.stop, chunk):
                e = min(part.stop, s + chunk)
                b = e - s
                R = R_all[s:e]
                z, uv = _project_block(mt, KR_all[s:e], Kt_all[s:e], ws, b)
                cf, t1 = ws.cf[:, :b], ws.t1[:b]
                in_image = _in_image(obs, uv, z) if need_mask else None
                # Lookups at the nearest pixel (before u, v are overwritten by their normalisation).
                geom = torch.from_numpy(_lookup(obs.lut_geom, uv, ws.geom[:b]))
                color = torch.from_numpy(_lookup(obs.lut_color, uv, ws.color[:b]))
                # u, v normalised per hypothesis: mean and variance from two plain reductions
                # (std_mean along the last dim was ~10x slower here).
                mean = uv.mean(dim=2, keepdim=True)
                var = torch.square(uv, out=cf[0:2]).mean(dim=2, keepdim=True).sub_(mean.square())
                inv = var.clamp_min_(1e-12).rsqrt_()
                torch.addcmul(-mean * inv, uv, inv, out=cf[0:2])
                # Hue: circular difference in [0, 0.5]; S, V: model minus observation.
                hd = torch.sub(hm[:, 0], color[..., 0], out=cf[2]).abs_()
                torch.minimum(hd, torch.neg(hd, out=t1).add_(1.0), out=cf[2])
                torch.sub(hm[:, 1], color[..., 1], out=cf[3])
                torch.sub(hm[:, 2], color[..., 2], out=cf[4])
                d_obs = geom[..., 0]
                torch.sub(z, d_obs, out=cf[5])  # D_diff = x'_z - d_obs (missing depth: d_obs = 0)
                # norm_cos = (R n) . n_obs, one component at a time; zero observed normals give 0.
                cos = torch.mm(R[:, 0, :], NT, out=cf[6]).mul_(geom[..., 1])
                cos.addcmul_(torch.mm(R[:, 1, :], NT, out=t1), geom[..., 2])
                cos.addcmul_(torch.mm(R[:, 2, :], NT, out=t1), geom[..., 3])
                if need_mask:
                    valid_all[s:e] = in_image & (d_obs > 0)
                    in_all[s:e] = in_image
                if off_image == "zero":
                    cf[2:].masked_fill_(~in_image, 0.0)
                _merge_into(cf, out[s:e])

        _run_parts(fill, m, workers, min(chunk, m), n)
    return PointDifferences(out, valid_all, in_all)


def point_differences(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    off_image: str = "clamp",
    return_valid: bool = False,
    model_colors: np.ndarray | None = None,
    chunk: int = DEFAULT_CHUNK,
    out: torch.Tensor | None = None,
    threads: int | None = DEFAULT_THREADS,
    workers: int | None = None,
):
    """(M, N, 7) float32 point differences; with `return_valid`, also the (M, N) validity mask."""
    pd = point_differences_full(
        obs,
        model,
        hyps,
        off_image=off_image,
        model_colors=model_colors,
        need_mask=return_valid,
        chunk=chunk,
        out=out,
        threads=threads,
        workers=workers,
    )
    return (pd.features, pd.valid) if return_valid else pd.features


# ----------------------------------------------------------------------------- free space
def free_space_violation(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    margin: float = 0.02,
    chunk: int = DEFAULT_CHUNK,
    threads: int | None = DEFAULT_THREADS,
) -> torch.Tensor:
    """(M,) share of model points more than `margin` metres in front of the observed surface.

    Such points would have blocked the camera's view of that surface, so a pose with many of
    them is physically impossible (method.md: prune above 10 % on textured scenes). Points off
    the image or with missing depth never count.
    """
    mt = model_tensors(model)
    T = _poses_tensor(hyps)
    m, n = T.shape[0], mt.points_T.shape[1]
    share = torch.zeros(m)
    if m == 0:
        return share
    with torch.no_grad(), limit_threads(threads):
        _, KR_all, Kt_all = _prepare_poses(obs, T)
        with _STOCK.borrowed(_fits(min(chunk, m), n), min(chunk, m), n) as ws:
            for s in range(0, m, chunk):
                e = min(m, s + chunk)
                b = e - s
                z, uv = _project_block(mt, KR_all[s:e], Kt_all[s:e], ws, b)
                in_image = _in_image(obs, uv, z)
                d_obs = torch.from_numpy(_lookup(obs.lut_geom, uv, ws.geom[:b]))[..., 0]
                bad = in_image & (d_obs > 0) & (z < d_obs - margin)
                share[s:e] = bad.sum(dim=1).float() / n
    return share


def free_space_from_features(features: torch.Tensor, valid: torch.Tensor, margin: float = 0.02) -> torch.Tensor:
    """The same share from already computed features (D_diff < -margin on valid points)."""
    return ((features[..., 5] < -margin) & valid).float().mean(dim=1)
