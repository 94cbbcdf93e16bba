"""World frames and rendering: what ground truth depends on."""

from __future__ import annotations

import numpy as np

from app.core.types import CameraIntrinsics
from app.geometry.raycast import MeshRaycaster
from app.geometry.transforms import invert_T, look_at, random_rotation
from app.sim import catalog
from app.sim.scenes import build_clutter_scene, sample_camera_poses
from app.sim.sensor import SensorModel
from app.sim.world import SimWorld, load_asset


def test_object_pose_is_the_mesh_frame_even_with_offset_com(tmp_path):
    # The duck's origin is far from its centre of mass: a wrong inertial offset shows here.
    mesh = catalog.materialize(catalog.get_object("duck"), tmp_path)
    asset = load_asset(str(mesh.resolve()))
    assert np.linalg.norm(asset.com) > 0.005
    rng = np.random.default_rng(0)
    T = np.eye(4)
    T[:3, :3] = random_rotation(rng)
    T[:3, 3] = [0.1, -0.05, 0.3]
    with SimWorld() as w:
        b = w.add_object(mesh, T, static=True)
        assert np.allclose(w.object_pose(b), T, atol=1e-6)
        T2 = T.copy()
        T2[:3, 3] += 0.1
        w.set_object_pose(b, T2)
        assert np.allclose(w.object_pose(b), T2, atol=1e-6)


def test_render_depth_matches_raycast_of_settled_objects():
    rng = np.random.default_rng(3)
    specs = catalog.list_objects("test", textured=True)[:3] + [catalog.get_object("duck")]
    cam = CameraIntrinsics(200.0, 200.0, 79.5, 59.5, 160, 120)
    with SimWorld() as w:
        sc = build_clutter_scene(w, specs, [], rng, region=0.15)
        assert len(sc.objects) >= 3
        z = [w.object_pose(o.body)[2, 3] for o in sc.objects]
        assert max(z) < 0.3  # settled on the table, not floating
        T_wc = sample_camera_poses(rng, 1, radius=(0.6, 0.6), elevation_deg=(60, 60))[0]
        for backend in ("tiny", "raycast"):
            r = w.render(cam, T_wc, backend=backend)
            assert r.rgb.shape == (120, 160, 3) and r.depth.dtype == np.float32
            checked = 0
            for o in sc.objects:
                a = load_asset(str(o.mesh_path.resolve()))
                d = MeshRaycaster(a.vertices, a.faces).render_depth(cam.K, 160, 120, invert_T(T_wc) @ w.object_pose(o.body))
                vis = (r.seg == o.body) & (d > 0) & (r.depth > 0)
                if vis.sum() > 30:
                    assert np.median(np.abs(d[vis] - r.depth[vis])) < 0.002, (backend, o.spec.name)
                    checked += 1
            assert checked >= 2


def test_camera_poses_look_at_target():
    rng = np.random.default_rng(0)
    T = sample_camera_poses(rng, 20, target=(0, 0, 0), radius=(0.5, 1.2), elevation_deg=(30, 80), target_jitter=0.0)
    eye = T[:, :3, 3]
    r = np.linalg.norm(eye, axis=1)
    assert np.all((r > 0.5 - 1e-9) & (r < 1.2 + 1e-9)) and np.all(eye[:, 2] > 0)
    fwd = T[:, :3, 2]
    assert np.allclose(np.einsum("ni,ni->n", fwd, -eye / r[:, None]), 1.0, atol=1e-6)
    assert np.allclose(look_at([0, 0, 1], [0, 0, 0])[:3, 2], [0, 0, -1])


def test_sensor_model_noise_grows_with_distance_and_noise_free_is_identity():
    rng = np.random.default_rng(0)
    s = SensorModel()
    sig = []
    for z in (0.5, 1.0):
        d = s.apply_depth(np.full((120, 160), z, np.float32), rng, fx=200.0)
        v = d[d > 0]
        assert 0.95 < v.size / d.size <= 1.0
        sig.append(np.std(v - z))
    assert 0.0008 < sig[0] < 0.003 and sig[1] > 3 * sig[0]
    # Depth edges lose pixels; grazing surfaces return nothing.
    d = np.full((120, 160), 0.6, np.float32)
    d[:, 80:] = 0.9
    out = s.apply_depth(d, rng, fx=200.0)
    assert (out[:, 78:82] == 0).mean() > 0.3
    # z = z0 exp(k u) is a surface at a constant incidence, tan(angle) = k fx: 80 deg vs 45 deg.
    u = np.arange(18, dtype=np.float32)
    steep = np.repeat((0.6 * np.exp(np.tan(np.deg2rad(80)) / 200.0 * u))[None], 120, 0).astype(np.float32)
    mild = np.repeat((0.6 * np.exp(1.0 / 200.0 * u))[None], 120, 0).astype(np.float32)
    assert (s.apply_depth(steep, rng, fx=200.0)[:, 1:-1] == 0).mean() > 0.9
    assert (s.apply_depth(mild, rng, fx=200.0)[:, 1:-1] > 0).mean() > 0.95
    rgb = rng.integers(0, 255, (120, 160, 3), dtype=np.uint8)
    nf = SensorModel.noise_free()
    r2, d2 = nf.apply(rgb, d, rng)
    assert np.array_equal(r2, rgb) and np.array_equal(d2, d)
    r3, _ = s.apply(rgb, d, rng)
    assert r3.dtype == np.uint8 and not np.array_equal(r3, rgb)
