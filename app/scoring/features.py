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
precomputed once, the observation in `prepare_observation` (one (H*W, 8) lookup table, so one
row gather fetches depth, normal and HSV of a pixel) and the model in `model_tensors` (points,
normals, HSV). Per batch, x', n' and the projection are small GEMMs with K folded into R,
written straight into the output channels; there is no Python loop over hypotheses or points.

Off-image and behind-camera points: by default (`off_image="clamp"`) their pixel is clamped to
the image border and they are fed like every other point, as the reference feeds all points.
`off_image="zero"` sets their difference channels (2..6) to 0 instead. Both return a validity
mask (in the image, in front of the camera, observed depth present) for callers that prefer to
drop points.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass

import numpy as np
import torch

from app.core.types import ObjectModel, PoseHypotheses, RGBDFrame

CHANNELS = ("u_norm", "v_norm", "H_diff", "S_diff", "V_diff", "D_diff", "norm_cos")
N_CHANNELS = len(CHANNELS)
_TABLE_ROWS = ("depth", "nx", "ny", "nz", "h", "s", "v")
DEFAULT_CHUNK = 128
"""Hypotheses per inner block: (128, N) float temporaries stay in cache (L2/L3), which made the
whole computation ~2x faster than one pass over all hypotheses (docs/notes/features.md)."""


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
    table: torch.Tensor
    """(7, H*W) float32 planes [depth, nx, ny, nz, h, s, v]: 1-D gathers from a plane are the
    fastest lookups torch has on a CPU (several times faster than gathering 2-D rows)."""
    blur: bool = True

    @property
    def height(self) -> int:
        return int(self.depth.shape[0])

    @property
    def width(self) -> int:
        return int(self.depth.shape[1])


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
    from app.geometry.depth import normals_from_depth

    depth = np.ascontiguousarray(depth, dtype=np.float32)
    K = np.asarray(K, dtype=np.float64)
    rgb01 = rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else np.clip(np.asarray(rgb, np.float32), 0, 1)
    if normals is None:
        normals = normals_from_depth(depth, K)
    normals = np.ascontiguousarray(normals, dtype=np.float32)
    hsv = image_hsv(rgb01, blur=blur)
    h, w = depth.shape
    table = np.empty((len(_TABLE_ROWS), h * w), dtype=np.float32)
    table[0] = depth.reshape(-1)
    table[1:4] = normals.reshape(-1, 3).T
    table[4:7] = hsv.reshape(-1, 3).T
    return Observation(
        depth=torch.from_numpy(depth),
        normals=torch.from_numpy(normals),
        hsv=torch.from_numpy(np.ascontiguousarray(hsv)),
        K=K,
        rgb=rgb01,
        table=torch.from_numpy(table),
        blur=blur,
    )


def prepare_observation(frame: RGBDFrame, blur: bool = True) -> Observation:
    """Depth, camera-facing normals, HSV of the 5x5-blurred image and K of one frame."""
    return observation_from_arrays(frame.rgb, frame.depth, frame.K, blur=blur)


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
    T = torch.as_tensor(np.asarray(T) if not isinstance(T, torch.Tensor) else T, dtype=torch.float32)
    if T.ndim == 2:
        T = T[None]
    return T


# ----------------------------------------------------------------------------- projection
class _Workspace:
    """Scratch buffers for one block of hypotheses, reused across blocks and calls.

    Reuse matters: a fresh multi-megabyte tensor page-faults on first touch, which cost as much
    as the arithmetic. Kept per thread so concurrent callers do not share buffers.
    """

    def __init__(self, b: int, n: int):
        self.shape = (b, n)
        self.z = torch.empty(b, n)
        self.uv = torch.empty(2, b, n)
        self.t1 = torch.empty(b, n)
        self.t2 = torch.empty(b, n)
        self.idx = torch.empty(b * n, dtype=torch.int32)
        self.cf = torch.empty(N_CHANNELS, b, n)


_local = threading.local()


def _workspace(b: int, n: int) -> _Workspace:
    ws = getattr(_local, "ws", None)
    if ws is None or ws.shape[0] < b or ws.shape[1] != n:
        ws = _Workspace(b, n)
        _local.ws = ws
    return ws


def _prepare_poses(obs: Observation, T: torch.Tensor):
    """K folded into the poses: [u z, v z, z] = (K R) x + K t, three (b,3)@(3,N) GEMMs a block."""
    K = torch.as_tensor(obs.K, dtype=torch.float32)
    R = T[:, :3, :3].contiguous()
    KR = torch.matmul(K, R)
    Kt = T[:, :3, 3] @ K.T
    return R, KR, Kt


def _project_block(obs, mt, KR, Kt, ws: _Workspace, b: int):
    """z (b,N), float (u, v) (2,b,N) and nothing else; all into workspace buffers."""
    P = mt.points_T
    z, uv = ws.z[:b], ws.uv[:, :b]
    torch.addmm(Kt[:, 2:3], KR[:, 2, :], P, out=z)
    torch.addmm(Kt[:, 0:1], KR[:, 0, :], P, out=uv[0])
    torch.addmm(Kt[:, 1:2], KR[:, 1, :], P, out=uv[1])
    torch.div(uv, torch.clamp_min(z, 1e-6, out=ws.t1[:b]), out=uv)
    return z, uv


def _pixel_index(obs, uv: torch.Tensor, z: torch.Tensor, ws: _Workspace, b: int, need_mask: bool):
    """Round (u, v) to the integer pixel (centres at integers), clamp to the image and return
    the flat index (b*N,) int32 and, when asked, the in-image mask (in front of the camera)."""
    w, h = obs.width, obs.height
    uv.round_()
    in_image = None
    if need_mask:
        in_image = (uv[0] >= 0) & (uv[0] <= w - 1) & (uv[1] >= 0) & (uv[1] <= h - 1) & (z > 1e-6)
    uv[0].clamp_(0, w - 1)
    uv[1].clamp_(0, h - 1)
    flat = torch.add(uv[0], uv[1], alpha=w, out=ws.t1[:b])  # exact in float32 below 2^24 pixels
    idx = ws.idx[: b * uv.shape[2]]
    idx.copy_(flat.view(-1))
    return idx, in_image


def point_differences_full(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    off_image: str = "clamp",
    model_colors: np.ndarray | None = None,
    need_mask: bool = True,
    chunk: int = DEFAULT_CHUNK,
) -> PointDifferences:
    """The 7 feature channels with the validity masks (see the module docstring).

    Works through the hypotheses in blocks of `chunk` (a batched loop over blocks, not over
    hypotheses) so the temporaries stay in cache; the result is one contiguous (M, N, 7) tensor.
    `need_mask=False` skips the masks (the scorer does not use them) and returns them as None.
    """
    if off_image not in ("clamp", "zero"):
        raise ValueError(f"off_image must be 'clamp' or 'zero', got {off_image!r}")
    mt = model_tensors(model, colors=model_colors)
    T = _poses_tensor(hyps)
    m, n = T.shape[0], mt.points_T.shape[1]
    out = torch.empty((m, n, N_CHANNELS), dtype=torch.float32)
    need_mask = need_mask or off_image == "zero"
    valid_all = torch.zeros((m, n), dtype=torch.bool) if need_mask else None
    in_all = torch.zeros((m, n), dtype=torch.bool) if need_mask else None
    if m == 0:
        return PointDifferences(out, valid_all, in_all)
    with torch.no_grad():
        R_all, KR_all, Kt_all = _prepare_poses(obs, T)
        tab = obs.table
        NT, hm = mt.normals_T, mt.hsv
        ws = _workspace(min(chunk, m), n)
        for s in range(0, m, chunk):
            e = min(m, s + chunk)
            b = e - s
            R = R_all[s:e]
            z, uv = _project_block(obs, mt, KR_all[s:e], Kt_all[s:e], ws, b)
            cf, t1, t2 = ws.cf[:, :b], ws.t1[:b], ws.t2[:b]
            # u, v normalised per hypothesis: mean and variance from sums (std_mean along the
            # last dim was ~10x slower than two reductions here).
            mean = uv.mean(dim=2, keepdim=True)
            var = torch.square(uv, out=cf[0:2]).mean(dim=2, keepdim=True).sub_(mean.square())
            inv = var.clamp_min_(1e-12).rsqrt_()
            torch.addcmul(-mean * inv, uv, inv, out=cf[0:2])
            idx, in_image = _pixel_index(obs, uv, z, ws, b, need_mask)
            # Lookups: one 1-D gather per observation plane, straight into the output channels.
            for c, k in ((2, 4), (3, 5), (4, 6), (5, 0), (6, 1)):
                torch.index_select(tab[k], 0, idx, out=cf[c].view(-1))
            if need_mask:
                valid_all[s:e] = in_image & (cf[5] > 0)
                in_all[s:e] = in_image
            # Hue: circular difference in [0, 0.5]; S, V: model minus observation.
            hd = torch.sub(hm[:, 0], cf[2], out=cf[2]).abs_()
            torch.minimum(hd, torch.neg(hd, out=t1).add_(1.0), out=cf[2])
            torch.sub(hm[:, 1], cf[3], out=cf[3])
            torch.sub(hm[:, 2], cf[4], out=cf[4])
            torch.sub(z, cf[5], out=cf[5])  # D_diff = x'_z - d_obs (missing depth: d_obs = 0)
            # norm_cos = (R n) . n_obs, one component at a time; zero observed normals give 0.
            cos = cf[6]
            cos.mul_(torch.mm(R[:, 0, :], NT, out=t1))
            torch.index_select(tab[2], 0, idx, out=t2.view(-1))
            cos.addcmul_(torch.mm(R[:, 1, :], NT, out=t1), t2)
            torch.index_select(tab[3], 0, idx, out=t2.view(-1))
            cos.addcmul_(torch.mm(R[:, 2, :], NT, out=t1), t2)
            if off_image == "zero":
                cf[2:].masked_fill_(~in_image, 0.0)
            out[s:e].copy_(cf.permute(1, 2, 0))
    return PointDifferences(out, valid_all, in_all)


def point_differences(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    off_image: str = "clamp",
    return_valid: bool = False,
    model_colors: np.ndarray | None = None,
    chunk: int = DEFAULT_CHUNK,
):
    """(M, N, 7) float32 point differences; with `return_valid`, also the (M, N) validity mask."""
    pd = point_differences_full(
        obs, model, hyps, off_image=off_image, model_colors=model_colors, need_mask=return_valid, chunk=chunk
    )
    return (pd.features, pd.valid) if return_valid else pd.features


# ----------------------------------------------------------------------------- free space
def free_space_violation(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    margin: float = 0.02,
    chunk: int = DEFAULT_CHUNK,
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
    with torch.no_grad():
        _, KR_all, Kt_all = _prepare_poses(obs, T)
        ws = _workspace(min(chunk, m), n)
        for s in range(0, m, chunk):
            e = min(m, s + chunk)
            b = e - s
            z, uv = _project_block(obs, mt, KR_all[s:e], Kt_all[s:e], ws, b)
            idx, in_image = _pixel_index(obs, uv, z, ws, b, True)
            d_obs = torch.index_select(obs.table[0], 0, idx, out=ws.t2[:b].view(-1)).view(b, n)
            bad = in_image & (d_obs > 0) & (z < d_obs - margin)
            share[s:e] = bad.sum(dim=1).float() / n
    return share


def free_space_from_features(features: torch.Tensor, valid: torch.Tensor, margin: float = 0.02) -> torch.Tensor:
    """The same share from already computed features (D_diff < -margin on valid points)."""
    return ((features[..., 5] < -margin) & valid).float().mean(dim=1)


# ----------------------------------------------------------------------------- augmentation
def _jitter_params(rng: np.random.Generator, brightness, contrast, saturation, hue) -> dict:
    return {
        "b": float(rng.uniform(max(0.0, 1 - brightness), 1 + brightness)) if brightness else 1.0,
        "c": float(rng.uniform(max(0.0, 1 - contrast), 1 + contrast)) if contrast else 1.0,
        "s": float(rng.uniform(max(0.0, 1 - saturation), 1 + saturation)) if saturation else 1.0,
        "h": float(rng.uniform(-hue, hue)) if hue else 0.0,
        "order": rng.permutation(4),
    }


def _apply_jitter(rgb01: np.ndarray, p: dict, gray_mean: float) -> np.ndarray:
    """torchvision-style ColorJitter on float RGB in [0, 1] (any leading shape)."""
    x = np.asarray(rgb01, dtype=np.float32)
    gray_w = np.array([0.299, 0.587, 0.114], dtype=np.float32)
    for op in p["order"]:
        if op == 0 and p["b"] != 1.0:
            x = np.clip(x * p["b"], 0, 1)
        elif op == 1 and p["c"] != 1.0:
            x = np.clip((x - gray_mean) * p["c"] + gray_mean, 0, 1)
        elif op == 2 and p["s"] != 1.0:
            g = (x @ gray_w)[..., None]
            x = np.clip(g + (x - g) * p["s"], 0, 1)
        elif op == 3 and p["h"] != 0.0:
            hsv = rgb_to_hsv(x)
            hsv[..., 0] = (hsv[..., 0] + p["h"]) % 1.0
            x = np.clip(hsv_to_rgb(hsv), 0, 1)
    return x


def color_jitter(
    rgb01: np.ndarray,
    rng: np.random.Generator,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.05,
) -> np.ndarray:
    """Random brightness / contrast / saturation / hue change of one float RGB image."""
    p = _jitter_params(rng, brightness, contrast, saturation, hue)
    gray = float((np.asarray(rgb01, dtype=np.float32) @ np.array([0.299, 0.587, 0.114], np.float32)).mean())
    return _apply_jitter(rgb01, p, gray)


def augment_observation(
    obs: Observation,
    rng: np.random.Generator,
    brightness: float = 0.2,
    contrast: float = 0.2,
    saturation: float = 0.2,
    hue: float = 0.05,
    depth_noise_m: float = 0.002,
    depth_dropout: float = 0.0,
) -> Observation:
    """Training augmentation of the observation alone (method.md): colour jitter of the image
    and Gaussian depth noise (std `depth_noise_m`, plus a `depth_dropout` share of missing
    pixels); normals and HSV are recomputed from the changed arrays."""
    img = color_jitter(obs.rgb, rng, brightness, contrast, saturation, hue)
    depth = obs.depth.numpy().copy()
    changed = False
    have = depth > 0
    if depth_noise_m > 0:
        depth[have] += rng.normal(0.0, depth_noise_m, size=int(have.sum())).astype(np.float32)
        depth[have & (depth <= 0)] = 0.0
        changed = True
    if depth_dropout > 0:
        depth[rng.random(depth.shape) < depth_dropout] = 0.0
        changed = True
    normals = None if changed else obs.normals.numpy()
    return observation_from_arrays(img, depth, obs.K, blur=obs.blur, normals=normals)


def joint_color_jitter(
    obs: Observation,
    model_colors: np.ndarray,
    rng: np.random.Generator,
    strength: float = 0.5,
    hue: float | None = None,
) -> tuple[Observation, np.ndarray]:
    """The same colour jitter applied to the observation and to the model colours (method.md:
    0.5 each), so their differences stay meaningful while the absolute colours vary. Returns
    (jittered observation, jittered model colours (N, 3) in [0, 1]); pass the latter to
    `point_differences(..., model_colors=...)`. Hue defaults to half of `strength` (a hue
    jitter of 0.5 would be any hue)."""
    hue = 0.5 * strength if hue is None else hue
    p = _jitter_params(rng, strength, strength, strength, min(hue, 0.5))
    gray = float((obs.rgb @ np.array([0.299, 0.587, 0.114], np.float32)).mean())
    img_j = _apply_jitter(obs.rgb, p, gray)
    col_j = _apply_jitter(np.asarray(model_colors, dtype=np.float32), p, gray)
    new_obs = observation_from_arrays(img_j, obs.depth.numpy(), obs.K, blur=obs.blur, normals=obs.normals.numpy())
    return new_obs, col_j.astype(np.float32)
