"""Sensor presets: today's model unchanged, projector shadows on the right side, misregistration,
colour-only effects, reproducibility, and `synth --sensor` end to end on tiny images."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.core.errors import AppError
from app.geometry.transforms import look_at
from app.sim.sensor import RANDOM_SENSORS, SENSOR_PRESETS, SensorModel, occlusion_shadow, sensor_preset
from app.sim.synth import default_camera, synthesize

FX = 143.1  # default_camera(160, 120).fx


def _box_on_wall(h: int = 120, w: int = 160) -> tuple[np.ndarray, np.ndarray]:
    d = np.full((h, w), 1.0, np.float32)
    d[40:80, 60:100] = 0.6
    rgb = np.full((h, w, 3), 128, np.uint8)
    return rgb, d


def test_default_preset_is_todays_model_and_ideal_is_noise_free():
    assert SENSOR_PRESETS["default"] == SensorModel() and SENSOR_PRESETS["ideal"] == SensorModel.noise_free()
    assert set(RANDOM_SENSORS) <= set(SENSOR_PRESETS)
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    _, d = _box_on_wall()
    a = SensorModel().apply(rgb, d, np.random.default_rng(7), fx=FX)
    b = SENSOR_PRESETS["default"].apply(rgb, d, np.random.default_rng(7), fx=FX)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    with pytest.raises(AppError, match="kinect1"):
        sensor_preset("kinect2")


def test_projector_shadow_is_beside_depth_edges_away_from_the_projector():
    """A box 0.4 m in front of a wall, projector 7.5 cm to the right: a band of the wall left of
    the box is hidden from the projector (width fx b (1/0.6 - 1/1.0) = 7.2 px), none on the right."""
    _, d = _box_on_wall()
    sh = occlusion_shadow(d, FX, 0.075)
    assert sh[40:80, 53:60].all() and not sh[40:80, :53].any() and not sh[:, 60:].any()
    assert not sh[:40].any() and not sh[80:].any()
    mirrored = occlusion_shadow(d, FX, -0.075)
    assert mirrored[40:80, 100:107].all() and mirrored.sum() == sh.sum() and not mirrored[:, :100].any()
    # A slanted wall that the projector sees is not shadowed; with the view clip the stereo
    # pair's left band (u - fx b / z < 0) is.
    u = np.arange(160, dtype=np.float32)
    slant = np.repeat((1.0 + 0.003 * u)[None], 120, 0)
    assert not occlusion_shadow(slant, FX, 0.075).any()
    band = occlusion_shadow(slant, FX, 0.075, view_clip=True)
    assert band[:, :10].all() and not band[:, 12:].any()


def test_kinect1_frame_has_shadow_holes_left_of_a_rendered_box(tmp_path):
    from app.sim.procedural import export_obj, generate
    from app.sim.scenes import add_table
    from app.sim.world import SimWorld, load_asset

    box = generate("box", 7, "plain", size_range=(0.12, 0.2))
    mesh = export_obj(box.mesh, box.texture, tmp_path, "box")
    cam = default_camera(160, 120)
    with SimWorld() as world:
        add_table(world, variant=0, cache_dir=tmp_path)
        z = load_asset(str(mesh.resolve())).vertices[:, 2]
        T = np.eye(4)
        T[2, 3] = -z.min()
        body = world.add_object(mesh, T, static=True)
        # 0.35 m above the box top: shadow width fx b (1/0.35 - 1/(0.35 + height)) px.
        r = world.render(cam, look_at([0.0, 0.0, np.ptp(z) + 0.35], [0.0, 0.0, 0.0]))
        width = cam.fx * 0.075 * (1 / 0.35 - 1 / (0.35 + np.ptp(z)))
    k1 = SENSOR_PRESETS["kinect1"].replace(depth_shift_px=(0, 0))
    with_sh = k1.apply_depth(r.depth, np.random.default_rng(1), cam.fx, rgb=r.rgb)
    without = k1.replace(occlusion_baseline_m=0.0).apply_depth(r.depth, np.random.default_rng(1), cam.fx, rgb=r.rgb)
    new_holes = (with_sh == 0) & (without > 0)
    rows = np.nonzero((r.seg == body).any(1))[0]
    left = np.array([np.nonzero(r.seg[v] == body)[0].min() for v in rows])
    right = np.array([np.nonzero(r.seg[v] == body)[0].max() for v in rows])
    cols = np.arange(160)[None]
    left_band = (cols < left[:, None]) & (cols >= left[:, None] - 12)
    assert width > 4 and new_holes.sum() > 0.5 * width * len(rows)
    assert new_holes[rows][left_band].sum() >= 0.95 * new_holes.sum()
    assert not new_holes[rows][cols > right[:, None]].any()


def test_misregistration_shifts_depth_by_the_set_pixels():
    _, d = _box_on_wall()
    rgb = np.full(d.shape + (3,), 128, np.uint8)
    out = SensorModel.noise_free().replace(depth_shift_px=(2, 1)).apply_depth(d, np.random.default_rng(0), FX)
    assert np.array_equal(out[1:, 2:], d[:-1, :-2]) and not out[0].any() and not out[:, :2].any()
    k1 = SENSOR_PRESETS["kinect1"]
    a = k1.apply_depth(d, np.random.default_rng(5), FX, rgb=rgb)
    b = k1.replace(depth_shift_px=(0, 0)).apply_depth(d, np.random.default_rng(5), FX, rgb=rgb)
    dx, dy = k1.depth_shift_px
    assert np.array_equal(a[dy:, dx:], b[:-dy, :-dx])


def test_jpeg_and_blur_change_rgb_but_not_depth():
    rng = np.random.default_rng(2)
    rgb = rng.integers(0, 256, (120, 160, 3), dtype=np.uint8)
    _, d = _box_on_wall()
    for name in ("kinect1", "d435"):
        s = SENSOR_PRESETS[name]
        plain = s.replace(jpeg_quality=0, rgb_blur_sigma_px=0.0, motion_blur_px=0.0)
        r1, d1 = s.apply(rgb, d, np.random.default_rng(4), fx=FX)
        r0, d0 = plain.apply(rgb, d, np.random.default_rng(4), fx=FX)
        assert np.array_equal(d1, d0) and not np.array_equal(r1, r0)
        assert np.abs(r1.astype(int) - r0.astype(int)).mean() > 1.0
    ideal = SensorModel.noise_free()
    for change in ({"jpeg_quality": 70}, {"rgb_blur_sigma_px": 1.0}, {"motion_blur_px": 6.0}):
        r, dd = ideal.replace(**change).apply(rgb, d, np.random.default_rng(0), fx=FX)
        assert np.array_equal(dd, d) and not np.array_equal(r, rgb) and r.dtype == np.uint8


def test_dark_and_saturated_pixels_lose_depth():
    _, d = _box_on_wall()
    rgb = np.full(d.shape + (3,), 128, np.uint8)
    rgb[:, :40] = 5
    rgb[:, 120:] = 255
    s = SensorModel.noise_free().replace(dark_level=0.12, specular_level=0.97)
    out = s.apply_depth(d, np.random.default_rng(0), FX, rgb=rgb)
    assert not out[:, :40].any() and not out[:, 120:].any() and out[:, 40:120].all()


def test_presets_are_seeded_and_quantise_like_the_cameras():
    rgb, d = _box_on_wall()
    for name in ("kinect1", "xtion", "d435"):
        s = SENSOR_PRESETS[name]
        a = s.apply(rgb, d, np.random.default_rng(9), fx=FX)
        b = s.apply(rgb, d, np.random.default_rng(9), fx=FX)
        c = s.apply(rgb, d, np.random.default_rng(10), fx=FX)
        assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
        assert not np.array_equal(a[1], c[1])
    # Kinect v1 disparity steps at the dataset camera (fx 572.4 at 640 px): z^2 step / (fx b).
    k1 = SENSOR_PRESETS["kinect1"]
    step = lambda z: z * z * k1.disparity_step_px / (572.4 * k1.baseline_m)  # noqa: E731
    assert 0.0006 < step(0.5) < 0.0009 and 0.024 < step(3.0) < 0.029
    assert SENSOR_PRESETS["d435"].disparity_step_px < k1.disparity_step_px


def test_synth_sensor_presets_end_to_end(tmp_path):
    from PIL import Image

    small = dict(scenes=1, images_per_scene=1, width=160, height=120, seed=2, progress=False)
    synthesize("ycbv-like", tmp_path / "model", sensor=SensorModel(), **small)
    synthesize("ycbv-like", tmp_path / "named", sensor="default", **small)
    for sub in ("rgb", "depth"):
        a = (tmp_path / "model" / "test" / "000000" / sub / "000000.png").read_bytes()
        b = (tmp_path / "named" / "test" / "000000" / sub / "000000.png").read_bytes()
        assert a == b
    info = json.loads((tmp_path / "named" / "synth.json").read_text())
    assert info["sensor_name"] == "default"
    synthesize("ycbv-like", tmp_path / "rand", sensor="random", backend="raycast", **{**small, "scenes": 2})
    info = json.loads((tmp_path / "rand" / "synth.json").read_text())
    assert info["sensor"] == "random" and set(info["scene_sensors"]) == {"0", "1"}
    assert set(info["scene_sensors"].values()) <= set(RANDOM_SENSORS)
    assert set(info["sensor_presets"]) == set(info["scene_sensors"].values())
    # Scene 0's objects do not depend on the sensor: same GT poses as the fixed-sensor set.
    gt_a = json.loads((tmp_path / "model" / "test" / "000000" / "scene_gt.json").read_text())
    gt_r = json.loads((tmp_path / "rand" / "test" / "000000" / "scene_gt.json").read_text())
    assert gt_a == gt_r
    depth = np.asarray(Image.open(tmp_path / "rand" / "test" / "000000" / "depth" / "000000.png"))
    assert depth.shape == (120, 120 * 4 // 3) and (depth > 0).mean() > 0.5
