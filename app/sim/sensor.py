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

Real sensors break things our renders do not, so further effects exist, all off in
`SensorModel()` (which therefore renders exactly as it always has):
- projector / second-imager shadows: a structured-light projector (or the second imager of an
  active-stereo pair) sits `occlusion_baseline_m` to the side; surface points it cannot see
  get no depth, a band beside each depth edge on the side away from it;
- missing depth on dark (low rendered brightness) and saturated (specular) pixels;
- flying pixels: depth-edge pixels that take a depth between the two surfaces;
- depth-colour misregistration by a fixed pixel shift;
- colour blur (defocus, motion) and JPEG compression.
`SENSOR_PRESETS` names camera-like settings (`default` = `SensorModel()`, `ideal` =
`noise_free()`, `kinect1`, `xtion`, `d435`) for `synth --sensor`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from app.core.errors import AppError
from app.sim.world import Lighting


@dataclass(frozen=True)
class SensorModel:
    depth_sigma_at_half_m: float = 0.0015
    """Std of the depth noise at 0.5 m (metres); grows with z^2."""
    depth_sigma_floor_m: float = 0.0
    """Distance-independent part of the noise std, added to the z^2 part (metres): structured-
    light cameras are ~1 mm noisy even close up (sigma = 1.2 mm + 1.9 mm (z - 0.4)^2 for Kinect v1)."""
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
    occlusion_baseline_m: float = 0.0
    """Offset along camera +x of the projector (structured light) or second imager (stereo);
    points it cannot see get no depth (0 = off; negative = to the left)."""
    occlusion_view_clip: bool = False
    """Also drop what falls outside the second imager's field of view (a stereo pair's band at
    the image side away from it)."""
    dark_level: float = 0.0
    """Rendered brightness (0-1) below which depth goes missing: the pattern is not seen on
    dark surfaces. Loss probability rises from 0 at this level to 1 at half of it (0 = off)."""
    specular_level: float = 0.0
    """Pixels whose darkest channel is above this (0-1) lose depth: a saturated highlight
    washes out the pattern (0 = off)."""
    flying_pixel_prob: float = 0.0
    """Probability that a kept depth-edge pixel takes a depth between the two surfaces."""
    depth_shift_px: tuple[int, int] = (0, 0)
    """(dx, dy): depth content moves this many pixels right / down against the colour image,
    as with an imperfect factory depth-to-colour registration."""
    rgb_blur_sigma_px: float = 0.0
    """Gaussian defocus blur of the colour image (pixels, 0 = off)."""
    motion_blur_px: float = 0.0
    """Largest motion-blur streak (pixels); each image draws a length and a direction."""
    jpeg_quality: int = 0
    """Colour frames pass through JPEG at this quality (0 = off), as USB cameras stream them."""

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
        The rendered (clean) colour decides where dark or saturated surfaces lose depth.
        Motion blur draws its streak after the depth, so blur and JPEG settings never change
        the depth of a frame.
        """
        toned, noise = self._tone(rgb, rng)
        d = self.apply_depth(depth, rng, fx, rgb=rgb)
        return self._finish_rgb(toned, noise, rng), d

    def apply_rgb(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Per-channel gain, gamma, contrast and brightness as one 256-entry LUT, blur, noise, JPEG."""
        return self._finish_rgb(*self._tone(rgb, rng), rng)

    def _tone(self, rgb: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
        """The colour LUT applied, and the pixel noise drawn (added after any blur)."""
        import cv2

        out = np.ascontiguousarray(rgb)
        if self.color_gain == self.brightness == self.contrast == self.gamma == self.rgb_noise_sigma == 0:
            return out.copy(), None
        x = np.arange(256, dtype=np.float64)[:, None] / 255.0
        gain = 1.0 + rng.uniform(-self.color_gain, self.color_gain, 3)
        c = 1.0 + rng.uniform(-self.contrast, self.contrast)
        g = 1.0 + rng.uniform(-self.gamma, self.gamma)
        b = rng.uniform(-self.brightness, self.brightness) / 255.0
        y = (np.clip(x * gain[None], 0, 1) ** g - 0.5) * c + 0.5 + b
        lut = (np.clip(y, 0, 1) * 255.0 + 0.5).astype(np.uint8)  # (256, 3)
        out = cv2.LUT(out, lut.reshape(256, 1, 3))
        noise = None
        if self.rgb_noise_sigma > 0:
            noise = rng.standard_normal(rgb.shape, dtype=np.float32) * np.float32(self.rgb_noise_sigma)
        return out, noise

    def _finish_rgb(self, out: np.ndarray, noise: np.ndarray | None, rng: np.random.Generator) -> np.ndarray:
        import cv2

        if self.rgb_blur_sigma_px > 0 or self.motion_blur_px > 0:
            out = self._blur(out, rng)
        if noise is not None:
            out = np.clip(out + noise, 0, 255).astype(np.uint8)
        if self.jpeg_quality > 0:
            _, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality)])
            out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        return out

    def _blur(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Optics before the sensor noise: a Gaussian defocus, then a straight motion streak."""
        import cv2

        out = rgb
        if self.rgb_blur_sigma_px > 0:
            out = cv2.GaussianBlur(out, (0, 0), float(self.rgb_blur_sigma_px))
        if self.motion_blur_px > 0:
            length = rng.uniform(0.0, self.motion_blur_px)
            angle = rng.uniform(0.0, np.pi)
            if length >= 1.0:
                k = int(np.ceil(length)) | 1
                kernel = np.zeros((k, k), np.float32)
                c, dx, dy = k // 2, 0.5 * length * np.cos(angle), 0.5 * length * np.sin(angle)
                cv2.line(kernel, (int(round(c - dx)), int(round(c - dy))), (int(round(c + dx)), int(round(c + dy))), 1.0)
                out = cv2.filter2D(out, -1, kernel / kernel.sum(), borderType=cv2.BORDER_REFLECT)
        return out

    def apply_depth(self, depth: np.ndarray, rng: np.random.Generator, fx: float | None = None,
                    rgb: np.ndarray | None = None) -> np.ndarray:
        """Sensor depth from clean depth; `rgb` (the clean render) only matters with dark/specular losses."""
        import cv2

        d = np.ascontiguousarray(depth, dtype=np.float32).copy()
        h, w = d.shape
        fx = float(fx) if fx is not None else 525.0 * w / 640.0
        valid = d > 0
        drop = np.zeros_like(valid)
        if self.occlusion_baseline_m != 0:
            drop |= occlusion_shadow(d, fx, self.occlusion_baseline_m, self.occlusion_view_clip)
        if self.edge_drop_prob > 0 or self.grazing_deg < 90 or self.flying_pixel_prob > 0:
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
            if self.flying_pixel_prob > 0:
                d = self._flying_pixels(d, edge & ~drop, rng)
        if rgb is not None and (self.dark_level > 0 or self.specular_level > 0):
            drop |= valid & self._unseen_by_brightness(rgb, rng)
        if self.dropout_prob > 0:
            drop |= rng.random(d.shape, dtype=np.float32) < self.dropout_prob
        if self.depth_sigma_at_half_m > 0 or self.depth_sigma_floor_m > 0:
            sigma = np.float32(self.depth_sigma_at_half_m / 0.25) * d * d
            if self.depth_sigma_floor_m > 0:
                sigma += np.float32(self.depth_sigma_floor_m)
            d += rng.standard_normal(d.shape, dtype=np.float32) * sigma
        if self.disparity_step_px > 0:
            fb = np.float32(fx * self.baseline_m)
            step = np.float32(self.disparity_step_px)
            disp = np.round(fb / np.maximum(d, np.float32(1e-6)) / step) * step
            d = np.where(disp > 0, fb / np.maximum(disp, np.float32(1e-9)), np.float32(0.0)).astype(np.float32)
        d[~valid | drop | (d < self.min_depth_m) | (d > self.max_depth_m)] = 0.0
        if self.depth_shift_px != (0, 0):
            d = shift_image(d, *self.depth_shift_px)
        return d

    def _flying_pixels(self, d: np.ndarray, edge: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Edge pixels mixing the nearest and farthest valid neighbour depth, as window matching does."""
        import cv2

        k = np.ones((3, 3), np.uint8)
        hi = cv2.dilate(d, k)
        lo = cv2.erode(np.where(d > 0, d, np.float32(np.inf)), k)
        pick = edge & (rng.random(d.shape, dtype=np.float32) < self.flying_pixel_prob) & np.isfinite(lo)
        t = rng.random(d.shape, dtype=np.float32)
        return np.where(pick, lo + t * (hi - lo), d).astype(np.float32)

    def _unseen_by_brightness(self, rgb: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Pixels too dark (absorbing) or too bright (saturated highlight) for the pattern to be found."""
        x = np.asarray(rgb, dtype=np.float32) / np.float32(255.0)
        out = np.zeros(x.shape[:2], bool)
        if self.dark_level > 0:
            lum = x @ np.array([0.299, 0.587, 0.114], np.float32)
            p = np.clip((self.dark_level - lum) / np.float32(0.5 * self.dark_level), 0.0, 1.0)
            out |= rng.random(lum.shape, dtype=np.float32) < p
        if self.specular_level > 0:
            out |= x.min(axis=2) > self.specular_level
        return out


def occlusion_shadow(depth: np.ndarray, fx: float, baseline_m: float, view_clip: bool = False) -> np.ndarray:
    """(H, W) bool: valid pixels that a viewpoint `baseline_m` along camera +x cannot see.

    Both views are rectified, so a point at column u and depth z appears in the other view at
    u' = u - fx b / z on the same row, and whatever hides it from there lies to its right in
    this image (for b > 0). Along a row the visible surface has u' increasing with u; a pixel
    whose u' is beyond the smallest u' of any pixel to its right is behind that surface as
    seen from the other viewpoint. One suffix minimum per row does it; b < 0 mirrors the image.
    """
    d = np.asarray(depth, dtype=np.float32)
    if baseline_m < 0:
        return occlusion_shadow(d[:, ::-1], fx, -baseline_m, view_clip)[:, ::-1]
    h, w = d.shape
    valid = d > 0
    u = np.arange(w, dtype=np.float32)[None]
    up = np.where(valid, u - np.float32(fx * baseline_m) / np.maximum(d, np.float32(1e-6)), np.float32(np.inf))
    right_min = np.full_like(up, np.inf)
    right_min[:, :-1] = np.minimum.accumulate(up[:, :0:-1], axis=1)[:, ::-1]
    hidden = valid & (up > right_min + np.float32(1e-3))
    if view_clip:
        hidden |= valid & (up < -0.5)
    return hidden


def shift_image(img: np.ndarray, dx: int, dy: int) -> np.ndarray:
    """`img` moved dx pixels right and dy down, zero where nothing moved in."""
    h, w = img.shape[:2]
    out = np.zeros_like(img)
    dx, dy = int(dx), int(dy)
    if abs(dx) >= w or abs(dy) >= h:
        return out
    out[max(dy, 0):h + min(dy, 0), max(dx, 0):w + min(dx, 0)] = img[max(-dy, 0):h - max(dy, 0), max(-dx, 0):w - max(dx, 0)]
    return out


# ----------------------------------------------------------------------------- presets
# Kinect v1 (PrimeSense structured light): projector 7.5 cm to the side, 1/8-pixel disparity,
# noisy depth, shadows left of every object, no depth on dark surfaces, a factory
# depth-to-colour registration a couple of pixels off, a soft Bayer RGB streamed as JPEG.
_KINECT1 = SensorModel(depth_sigma_at_half_m=0.0005, depth_sigma_floor_m=0.0015, baseline_m=0.075,
                       disparity_step_px=1.0 / 8.0, min_depth_m=0.4, max_depth_m=4.0, edge_drop_prob=0.6,
                       grazing_deg=75.0, dropout_prob=0.004, color_gain=0.1, brightness=15.0, contrast=0.15,
                       gamma=0.15, rgb_noise_sigma=3.0, occlusion_baseline_m=0.075, dark_level=0.12,
                       specular_level=0.97, depth_shift_px=(2, 1), rgb_blur_sigma_px=0.8, motion_blur_px=2.0,
                       jpeg_quality=80)
SENSOR_PRESETS: dict[str, SensorModel] = {
    # Today's model: every dataset and benchmark so far was rendered with it.
    "default": SensorModel(),
    "ideal": SensorModel.noise_free(),
    "kinect1": _KINECT1,
    # Asus Xtion Pro Live: the same PrimeSense design with a slightly shorter baseline and a
    # sharper, better-registered colour camera.
    "xtion": _KINECT1.replace(depth_sigma_floor_m=0.001, baseline_m=0.07, max_depth_m=3.5, grazing_deg=76.0,
                              dropout_prob=0.003, color_gain=0.08, brightness=12.0, contrast=0.12, gamma=0.12,
                              rgb_noise_sigma=2.5, occlusion_baseline_m=0.07, dark_level=0.1, depth_shift_px=(1, 1),
                              rgb_blur_sigma_px=0.6, motion_blur_px=1.5, jpeg_quality=85),
    # RealSense D435 (active IR stereo, 5 cm baseline): sub-pixel matching (1/32 px), the
    # depth is in the left imager so the right one's blind zones (left of objects, and a band
    # at the image's left side) are holes, window matching leaves flying pixels at edges; works
    # better on dark surfaces thanks to ambient IR texture.
    "d435": SensorModel(depth_sigma_at_half_m=0.001, depth_sigma_floor_m=0.0005, baseline_m=0.05,
                        disparity_step_px=1.0 / 32.0, min_depth_m=0.2, max_depth_m=4.0, edge_drop_prob=0.35,
                        grazing_deg=80.0, dropout_prob=0.003, rgb_noise_sigma=2.0, occlusion_baseline_m=0.05,
                        occlusion_view_clip=True, dark_level=0.06, specular_level=0.98, flying_pixel_prob=0.5,
                        depth_shift_px=(1, 0), rgb_blur_sigma_px=0.5, motion_blur_px=1.5, jpeg_quality=90),
}
RANDOM_SENSORS = ("kinect1", "xtion", "d435", "default")
"""What `--sensor random` draws from, one per scene."""


def sensor_preset(name: str) -> SensorModel:
    """The named preset; AppError naming the choices for anything else."""
    if name not in SENSOR_PRESETS:
        raise AppError(f"unknown sensor {name!r}; choose one of {', '.join(SENSOR_PRESETS)} or random")
    return SENSOR_PRESETS[name]
