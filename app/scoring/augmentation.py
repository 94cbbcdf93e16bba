"""Training augmentation of the scorer's input: colour jitter and depth noise of the observation,
and the same jitter of the observation and the model colours together, so that the network
learns from colour differences rather than from absolute colours (method.md).
"""

from __future__ import annotations

import numpy as np

from app.scoring.features import Observation, hsv_to_rgb, observation_from_arrays, rgb_to_hsv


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
