"""`--room`: walls and clutter around the table, objects where the plain scene has them, both renderers."""

from __future__ import annotations

import json

import numpy as np

from app.sim.catalog import list_objects
from app.sim.scenes import build_clutter_scene, sample_camera_poses
from app.sim.synth import default_camera, synthesize
from app.sim.world import SimWorld


def test_room_keeps_the_objects_and_adds_far_walls_and_clutter(tmp_path):
    objs = list_objects("test")[:4]
    poses = {}
    for room in (False, True):
        with SimWorld() as world:
            sc = build_clutter_scene(world, objs, (), np.random.default_rng(3), cache_dir=tmp_path, region=0.14, room=room)
            poses[room] = {o.spec.name: world.object_pose(o.body) for o in sc.objects}
            names = [world.body_name(b) for b in world.bodies]
            if room:
                assert names.count("room_wall") == 4 and names.count("room_floor") == 1 and names.count("room_leg") == 4
                assert sum(n in ("room_box", "room_screen", "room_shelf") for n in names) >= 1
                cam = default_camera(160, 120)
                T = sample_camera_poses(np.random.default_rng(0), 1, radius=(0.8, 0.8), elevation_deg=(20, 20))[0]
                depths = [world.render(cam, T, backend=b).depth for b in ("tiny", "raycast")]
    assert set(poses[True]) <= set(poses[False]) and poses[True]
    for name, T in poses[True].items():
        assert np.allclose(T, poses[False][name], atol=1e-9)
    # A low camera sees a wall 1-3 m behind the table, and both renderers agree on it.
    for d in depths:
        assert (d > 1.5).mean() > 0.05 and (d == 0).mean() < 0.01
    both = (depths[0] > 0) & (depths[1] > 0)
    assert np.median(np.abs(depths[0] - depths[1])[both]) < 0.002


def test_room_cameras_aim_beside_the_clutter_and_synth_room_runs(tmp_path):
    target = np.array([0.0, 0.0, 0.03])
    T = sample_camera_poses(np.random.default_rng(1), 50, target=target, off_centre=(0.15, 0.35), target_jitter=0.0)
    p = np.einsum("nij,j->ni", np.linalg.inv(T)[:, :3, :3], target) + np.linalg.inv(T)[:, :3, 3]  # target in camera
    off = np.hypot(p[:, 0], p[:, 1]) / p[:, 2]  # tangent of the angle off the optical axis
    assert off.min() > 0.05 and off.mean() > 0.15 and off.max() < 0.45
    synthesize("ycbv-like", tmp_path / "r", scenes=1, images_per_scene=1, width=160, height=120, seed=1,
               sensor="random", backend="raycast", room=True, progress=False)
    info = json.loads((tmp_path / "r" / "synth.json").read_text())
    assert info["room"] is True and info["backend"] == "raycast" and info["sensor"] == "random"
