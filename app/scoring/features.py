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

from dataclasses import dataclass

import numpy as np
import torch

from app.core.types import ObjectModel, PoseHypotheses, RGBDFrame

CHANNELS = ("u_norm", "v_norm", "H_diff", "S_diff", "V_diff", "D_diff", "norm_cos")
N_CHANNELS = len(CHANNELS)
_TABLE_COLS = 8  # depth, nx, ny, nz, h, s, v, pad (32-byte rows gather fastest)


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
    """(H*W, 8) float32 rows [depth, nx, ny, nz, h, s, v, 0]: one gather per point."""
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
    valid: torch.Tensor
    """(M, N) bool: projects inside the image, in front of the camera, with observed depth."""
    in_image: torch.Tensor
    """(M, N) bool: projects inside the image and in front of the camera."""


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
    table = np.zeros((h * w, _TABLE_COLS), dtype=np.float32)
    table[:, 0] = depth.reshape(-1)
    table[:, 1:4] = normals.reshape(-1, 3)
    table[:, 4:7] = hsv.reshape(-1, 3)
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
def _project(obs: Observation, mt: ModelTensors, T: torch.Tensor):
    """Shared by features and the free-space rule: (u, v, z) float (M, N) and the flat pixel index.

    K is folded into R and t, so [u*z, v*z, z] = (K R) x + K t are three (M,3)@(3,N) GEMMs.
    """
    K = torch.as_tensor(obs.K, dtype=torch.float32)
    R = T[:, :3, :3]
    t = T[:, :3, 3]
    KR = torch.matmul(K, R)  # (M, 3, 3)
    Kt = t @ K.T  # (M, 3)
    P = mt.points_T
    z = torch.addmm(Kt[:, 2:3], KR[:, 2, :], P)
    zs = z.clamp_min(1e-6)
    u = torch.addmm(Kt[:, 0:1], KR[:, 0, :], P).div_(zs)
    v = torch.addmm(Kt[:, 1:2], KR[:, 1, :], P).div_(zs)
    w, h = obs.width, obs.height
    # Round to the integer pixel (pixel centres at integers, OpenCV); clamp in float first so
    # huge values from near-zero depths cannot overflow the integer cast.
    ui = torch.round(u.clamp(-1.0, float(w))).to(torch.int32)
    vi = torch.round(v.clamp(-1.0, float(h))).to(torch.int32)
    in_image = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h) & (z > 1e-6)
    idx = vi.clamp_(0, h - 1).mul_(w).add_(ui.clamp_(0, w - 1))
    return u, v, z, idx, in_image, R


def point_differences_full(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    off_image: str = "clamp",
    model_colors: np.ndarray | None = None,
) -> PointDifferences:
    """The 7 feature channels with the validity masks (see the module docstring)."""
    if off_image not in ("clamp", "zero"):
        raise ValueError(f"off_image must be 'clamp' or 'zero', got {off_image!r}")
    mt = model_tensors(model, colors=model_colors)
    T = _poses_tensor(hyps)
    m, n = T.shape[0], mt.points_T.shape[1]
    out = torch.empty((m, n, N_CHANNELS), dtype=torch.float32)
    if m == 0:
        empty = torch.zeros((0, n), dtype=torch.bool)
        return PointDifferences(out, empty, empty)
    u, v, z, idx, in_image, R = _project(obs, mt, T)

    # Normalised image coordinates per hypothesis.
    for c, a in ((0, u), (1, v)):
        std, mean = torch.std_mean(a, dim=1, keepdim=True, correction=0)
        torch.div(a.sub_(mean), std.clamp_min_(1e-6), out=out[..., c])

    look = obs.table.index_select(0, idx.view(-1)).view(m, n, _TABLE_COLS)
    d_obs = look[..., 0]
    # Colour: hue circular, saturation and value signed (model - observation).
    hsv_m = mt.hsv
    hd = torch.sub(hsv_m[:, 0], look[..., 4]).abs_()
    torch.minimum(hd, 1.0 - hd, out=out[..., 2])
    torch.sub(hsv_m[:, 1], look[..., 5], out=out[..., 3])
    torch.sub(hsv_m[:, 2], look[..., 6], out=out[..., 4])
    torch.sub(z, d_obs, out=out[..., 5])
    # Normal agreement: n' = R n, as three (M,3)@(3,N) products, dotted with the looked-up normal.
    NT = mt.normals_T
    cos = torch.matmul(R[:, 0, :], NT).mul_(look[..., 1])
    cos.addcmul_(torch.matmul(R[:, 1, :], NT), look[..., 2])
    cos.addcmul_(torch.matmul(R[:, 2, :], NT), look[..., 3])
    out[..., 6] = cos

    valid = in_image & (d_obs > 0)
    if off_image == "zero":
        out[..., 2:].masked_fill_(~in_image[..., None], 0.0)
    return PointDifferences(out, valid, in_image)


def point_differences(
    obs: Observation,
    model: ObjectModel,
    hyps: PoseHypotheses | np.ndarray | torch.Tensor,
    off_image: str = "clamp",
    return_valid: bool = False,
    model_colors: np.ndarray | None = None,
):
    """(M, N, 7) float32 point differences; with `return_valid`, also the (M, N) validity mask."""
    pd = point_differences_full(obs, model, hyps, off_image=off_image, model_colors=model_colors)
    return (pd.features, pd.valid) if return_valid else pd.features


# ----------------------------------------------------------------------------- free space
def free_space_violation(
    obs: Observation, model: ObjectModel, hyps: PoseHypotheses | np.ndarray | torch.Tensor, margin: float = 0.02
) -> torch.Tensor:
    """(M,) share of model points more than `margin` metres in front of the observed surface.

    Such points would have blocked the camera's view of that surface, so a pose with many of
    them is physically impossible (method.md: prune above 10 % on textured scenes). Points off
    the image or with missing depth never count.
    """
    mt = model_tensors(model)
    T = _poses_tensor(hyps)
    if T.shape[0] == 0:
        return torch.zeros(0)
    _, _, z, idx, in_image, _ = _project(obs, mt, T)
    d_obs = obs.depth.reshape(-1).index_select(0, idx.view(-1)).view_as(z)
    bad = in_image & (d_obs > 0) & (z < d_obs - margin)
    return bad.float().mean(dim=1)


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
