"""The simulated RGB-D sensor: what turns a perfect render into a consumer-camera frame.

All parameters live in `SensorModel`, with defaults like a structured-light / active-stereo
camera (Kinect v1, RealSense D4xx class) at 640x480:
- depth noise sigma(z) = sigma_at_half_m * (z / 0.5 m)^2 (1.5 mm at 0.5 m, 6 mm at 1 m);
- disparity quantisation: z = f b / d with d on a 1/16-pixel grid (baseline 5 cm);
- missing depth at depth discontinuities (edge pixels dropped with a probability, as stereo
  matching fails there), on grazing surfaces (incidence beyond ~78 deg), outside the working
  range, plus a sprinkle of random dropouts;
- colour: per-image white balance, brightness, contrast and gamma shifts and pixel noise.
The lighting itself (light direction, colour, ambient) is drawn by `sample_lighting`.
`SensorModel.noise_free()` switches all of it off (ground-truth checks, tests).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from app.sim.world import Lighting


@dataclass(frozen=True)
class SensorModel:
    depth_sigma_at_half_m: float = 0.0015
    """Std of the depth noise at 0.5 m (metres); grows with z^2."""
    baseline_m: float = 0.05
    disparity_step_px: float = 1.0 / 16.0
    """Disparity quantisation step (0 = no quantisation)."""
    min_depth_m: float = 0.15
    max_depth_m: float = 3.0
    edge_jump_m: float = 0.01
    """A depth step larger than this (plus 2 % of z) between neighbours is a depth edge."""
    edge_drop_prob: float = 0.6
    """Probability of losing a pixel on a depth edge (edges are dilated by one pixel first)."""
    grazing_deg: float = 78.0
    """Surfaces seen at more than this incidence angle return no depth."""
    dropout_prob: float = 0.002
    """Random isolated missing pixels."""
    color_gain: float = 0.06
    """Per-channel white-balance gain range (+-)."""
    brightness: float = 12.0
    """Brightness offset range (+- levels)."""
    contrast: float = 0.12
    gamma: float = 0.12
    rgb_noise_sigma: float = 2.0
    """Pixel noise std (levels)."""
    light_ambient: tuple[float, float] = (0.35, 0.65)
    light_diffuse: tuple[float, float] = (0.35, 0.65)
    light_specular: tuple[float, float] = (0.0, 0.15)
    light_color_jitter: float = 0.08
    light_elevation_deg: tuple[float, float] = (30.0, 85.0)
    shadows: bool = True

    @classmethod
    def noise_free(cls) -> "SensorModel":
        return cls(depth_sigma_at_half_m=0.0, disparity_step_px=0.0, min_depth_m=0.0, max_depth_m=1e9,
                   edge_drop_prob=0.0, grazing_deg=90.0, dropout_prob=0.0, color_gain=0.0, brightness=0.0,
                   contrast=0.0, gamma=0.0, rgb_noise_sigma=0.0, light_ambient=(0.55, 0.55),
                   light_diffuse=(0.5, 0.5), light_specular=(0.05, 0.05), light_color_jitter=0.0,
                   light_elevation_deg=(60.0, 60.0))

    def replace(self, **changes) -> "SensorModel":
        return replace(self, **changes)

    @property
    def is_noise_free(self) -> bool:
        return self == SensorModel.noise_free()

    # ------------------------------------------------------------------ lighting
    def sample_lighting(self, rng: np.random.Generator) -> Lighting:
        el = np.deg2rad(rng.uniform(*self.light_elevation_deg))
        az = rng.uniform(0, 2 * np.pi)
        d = (np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el))
        col = np.clip(1.0 + rng.uniform(-self.light_color_jitter, self.light_color_jitter, 3), 0, 1.2)
        return Lighting(direction=tuple(float(x) for x in d), color=tuple(float(x) for x in col),
                        ambient=float(rng.uniform(*self.light_ambient)), diffuse=float(rng.uniform(*self.light_diffuse)),
                        specular=float(rng.uniform(*self.light_specular)), shadows=self.shadows)

    # ------------------------------------------------------------------ frame
    def apply(self, rgb: np.ndarray, depth: np.ndarray, rng: np.random.Generator, fx: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(rgb uint8, depth float32 metres) -> the same with sensor effects; inputs untouched.

        `fx` (pixels) sets the disparity scale and grazing-angle test; default 525 x W / 640.
        """
        return self.apply_rgb(rgb, rng), self.apply_depth(depth, rng, fx)

    def apply_rgb(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Per-channel gain, gamma, contrast and brightness as one 256-entry LUT, then noise."""
        import cv2

        if self.color_gain == self.brightness == self.contrast == self.gamma == self.rgb_noise_sigma == 0:
            return rgb.copy()
        x = np.arange(256, dtype=np.float64)[:, None] / 255.0
        gain = 1.0 + rng.uniform(-self.color_gain, self.color_gain, 3)
        c = 1.0 + rng.uniform(-self.contrast, self.contrast)
        g = 1.0 + rng.uniform(-self.gamma, self.gamma)
        b = rng.uniform(-self.brightness, self.brightness) / 255.0
        y = (np.clip(x * gain[None], 0, 1) ** g - 0.5) * c + 0.5 + b
        lut = (np.clip(y, 0, 1) * 255.0 + 0.5).astype(np.uint8)  # (256, 3)
        out = cv2.LUT(np.ascontiguousarray(rgb), lut.reshape(256, 1, 3))
        if self.rgb_noise_sigma > 0:
            noise = rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(self.rgb_noise_sigma)
            out = np.clip(out + noise, 0, 255).astype(np.uint8)
        return out

    def apply_depth(self, depth: np.ndarray, rng: np.random.Generator, fx: float | None = None) -> np.ndarray:
        import cv2

        d = np.ascontiguousarray(depth, dtype=np.float32).copy()
        h, w = d.shape
        fx = float(fx) if fx is not None else 525.0 * w / 640.0
        valid = d > 0
        drop = np.zeros_like(valid)
        if self.edge_drop_prob > 0 or self.grazing_deg < 90:
            # Largest step to a 4-neighbour, via a dilation and an erosion with a cross kernel.
            cross = cv2.getStructuringElement(cv2.MORPH_CROSS, (3, 3))
            jump = np.maximum(cv2.dilate(d, cross) - d, d - cv2.erode(d, cross))
            edge = valid & (jump > self.edge_jump_m + 0.02 * d)
            if self.edge_drop_prob > 0 and edge.any():
                edge = cv2.dilate(edge.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool) & valid
                drop |= edge & (rng.random(d.shape, dtype=np.float32) < self.edge_drop_prob)
            if self.grazing_deg < 90:
                # Incidence from the depth gradient: tan(angle) ~ |grad z| * f / z per pixel.
                gx = cv2.Sobel(d, cv2.CV_32F, 1, 0, ksize=1, scale=0.5)
                gy = cv2.Sobel(d, cv2.CV_32F, 0, 1, ksize=1, scale=0.5)
                slope = cv2.magnitude(gx, gy) * np.float32(fx) / np.maximum(d, np.float32(1e-6))
                drop |= valid & ~edge & (slope > np.float32(np.tan(np.deg2rad(self.grazing_deg))))
        if self.dropout_prob > 0:
            drop |= rng.random(d.shape, dtype=np.float32) < self.dropout_prob
        if self.depth_sigma_at_half_m > 0:
            sigma = np.float32(self.depth_sigma_at_half_m / 0.25) * d * d
            d += rng.standard_normal(d.shape, dtype=np.float32) * sigma
        if self.disparity_step_px > 0:
            fb = np.float32(fx * self.baseline_m)
            step = np.float32(self.disparity_step_px)
            disp = np.round(fb / np.maximum(d, np.float32(1e-6)) / step) * step
            d = np.where(disp > 0, fb / np.maximum(disp, np.float32(1e-9)), np.float32(0.0)).astype(np.float32)
        d[~valid | drop | (d < self.min_depth_m) | (d > self.max_depth_m)] = 0.0
        return d
