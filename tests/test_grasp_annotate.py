"""Grasp annotation and grasp files: antipodal geometry, collisions, manual grasps, bad input."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import trimesh

from app.core.errors import AppError
from app.core.types import Grasp
from grasping.annotate import annotate_grasps, grasps_to_arrays
from grasping.execute import grasps_in_frame
from grasping.io import load_grasps, save_grasps


@pytest.fixture(scope="module")
def slab_grasps():
    # 3 cm thick along x, 9 cm along y and z (wider than the hand): it can only close along x
    return annotate_grasps(trimesh.creation.box((0.03, 0.09, 0.09)), seed=0)


def test_slab_grasps_close_across_the_thin_side(slab_grasps):
    T, widths, quality = grasps_to_arrays(slab_grasps)
    assert len(slab_grasps) > 20
    assert np.all(widths <= 0.08) and np.allclose(widths, 0.03, atol=2e-3)
    # finger axis (grasp x) is along the box's x axis; approach (z) is perpendicular to it
    assert np.all(np.abs(T[:, 0, 0]) > np.cos(np.radians(15)))
    assert np.all(np.abs(T[:, 0, 2]) < np.sin(np.radians(15)))
    # proper rotations, sorted by quality in [0, 1]
    R = T[:, :3, :3]
    assert np.allclose(R.transpose(0, 2, 1) @ R, np.eye(3), atol=1e-6)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.all(np.diff(quality) <= 1e-12) and quality.min() >= 0 and quality.max() <= 1


def test_no_grasp_on_object_wider_than_the_hand():
    assert annotate_grasps(trimesh.creation.box((0.12, 0.12, 0.12)), seed=0) == []


def test_an_object_nearly_as_wide_as_the_opening_is_grasped_across_it():
    """A 77 mm slab in the 80 mm opening: the fingers keep 1 mm each side, as the simulated
    Panda holds it (the duck's 78 mm body); with the palm's 3 mm for the fingers too it had no
    grasp at all, and 79 mm leaves less than the fingers' margin."""
    T, widths, _ = grasps_to_arrays(annotate_grasps(trimesh.creation.box((0.077, 0.12, 0.09)), seed=0))
    assert len(T) > 10 and np.allclose(widths, 0.077, atol=1.5e-3)
    assert np.all(np.abs(T[:, 0, 0]) > np.cos(np.radians(15)))
    assert annotate_grasps(trimesh.creation.box((0.077, 0.12, 0.09)), seed=0, finger_margin=0.003,
                           max_width=0.075) == []
    assert annotate_grasps(trimesh.creation.box((0.079, 0.12, 0.09)), seed=0) == []


def test_hand_collision_rejects_grasps_through_the_palm():
    # a 30 cm pole, 3 cm thick: an approach along the pole puts the palm inside it, except at
    # its ends, approached from outside (the fingers are 5.4 cm long); the 6.3 cm thick palm
    # clears the pole from about 50 degrees off its axis
    T, _, _ = grasps_to_arrays(annotate_grasps(trimesh.creation.box((0.03, 0.03, 0.3)), seed=0))
    assert len(T) > 0
    along = np.abs(T[:, 2, 2]) > np.cos(np.radians(45))
    assert along.mean() < 0.2
    assert np.all(np.abs(T[along, 2, 3]) > 0.15 - 0.055)
    assert np.all(np.sign(T[along, 2, 3]) * T[along, 2, 2] < 0)  # from outside the end


def test_annotation_is_seeded_and_fast():
    mesh = trimesh.creation.capsule(0.08, 0.03, count=[70, 70])  # ~10k faces
    annotate_grasps(mesh, seed=1)
    t = time.perf_counter()
    a = annotate_grasps(mesh, seed=1)
    dt = time.perf_counter() - t
    b = annotate_grasps(mesh, seed=1)
    assert len(mesh.faces) > 9000 and len(a) > 0
    assert np.allclose(grasps_to_arrays(a)[0], grasps_to_arrays(b)[0])
    assert dt < 3.0


def test_save_load_roundtrip_and_manual_modes(tmp_path, slab_grasps):
    path = tmp_path / "grasps.json"
    save_grasps(path, slab_grasps[:5])
    back = load_grasps(path)
    assert len(back) == 5
    assert np.allclose(grasps_to_arrays(back)[0], grasps_to_arrays(slab_grasps[:5])[0])
    data = json.loads(path.read_text())
    assert set(data[0]) == {"T_obj_grasp", "width", "quality"} and len(data[0]["T_obj_grasp"]) == 4

    manual = tmp_path / "manual.json"
    save_grasps(manual, [Grasp(np.eye(4), 0.03, 1.0)])
    box = trimesh.creation.box((0.03, 0.09, 0.09))
    over = annotate_grasps(box, seed=0, manual=manual, manual_mode="override")
    added = annotate_grasps(box, seed=0, manual=manual, manual_mode="add")
    assert len(over) == 1 and np.allclose(over[0].T_obj_grasp, np.eye(4))
    assert len(added) == len(slab_grasps) + 1 and added[0].quality == 1.0


def test_bad_grasp_files_give_clear_messages(tmp_path):
    with pytest.raises(AppError, match="not found"):
        load_grasps(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(AppError, match="not valid JSON"):
        load_grasps(bad)
    bad.write_text(json.dumps([{"T_obj_grasp": np.eye(4).tolist(), "width": 0.2, "quality": 0.5}]))
    with pytest.raises(AppError, match="entry 0.*width"):
        load_grasps(bad)
    bad.write_text(json.dumps([{"T_obj_grasp": (2 * np.eye(4)).tolist(), "width": 0.05, "quality": 0.5}]))
    with pytest.raises(AppError, match="rotation"):
        load_grasps(bad)
    with pytest.raises(AppError, match="no triangles"):
        annotate_grasps(trimesh.Trimesh(vertices=np.zeros((0, 3)), faces=np.zeros((0, 3), int)))


def test_grasp_moved_by_a_pose_lands_where_expected(slab_grasps):
    rng = np.random.default_rng(0)
    from scipy.spatial.transform import Rotation

    T_world_obj = np.eye(4)
    T_world_obj[:3, :3] = Rotation.random(random_state=rng).as_matrix()
    T_world_obj[:3, 3] = [0.4, -0.1, 0.8]
    moved = grasps_in_frame(T_world_obj, slab_grasps[:10])
    G = grasps_to_arrays(slab_grasps[:10])[0]
    # the contact points (origin +- width/2 along x) move exactly like object points
    for k in range(10):
        c_obj = G[k, :3, 3] + G[k, :3, 0] * slab_grasps[k].width / 2
        c_world = moved[k, :3, 3] + moved[k, :3, 0] * slab_grasps[k].width / 2
        assert np.allclose(T_world_obj[:3, :3] @ c_obj + T_world_obj[:3, 3], c_world, atol=1e-9)
    assert np.allclose(moved[:, :3, 0] @ T_world_obj[:3, :3], G[:, :3, 0], atol=1e-9)


def test_hand_model_is_as_thick_as_the_palm_not_the_wrist():
    """Bug fixed: the 12 cm wrist box also covered the palm's height, so points 4-6 cm beside a
    6.3 cm thick palm counted as collisions and ducks beside a neighbour had no grasp left."""
    from grasping import hand

    R, origin, opening = np.eye(3)[None], np.zeros((1, 3)), np.array([0.06])
    beside_palm = np.array([[0.05, 0.045, -0.08]])  # 1.3 cm off the palm's side face
    beside_wrist = np.array([[0.0, 0.045, -0.20]])
    in_palm = np.array([[0.05, 0.02, -0.08]])
    assert not hand.hand_collides(beside_palm, R, origin, opening)[0]
    assert hand.hand_collides(beside_wrist, R, origin, opening)[0]
    assert hand.hand_collides(in_palm, R, origin, opening)[0]


def test_capped_grasps_cover_every_closing_direction():
    """An ellipsoid 7.2 x 6.8 x 5 cm: by quality alone 60 grasps close along x or y only, so a
    pose with those horizontal would leave no top-down grasp; the round-robin over cells of
    (centre, closing axis) keeps every direction, the best grasp first."""
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    mesh.apply_scale((0.036, 0.034, 0.025))
    all_grasps = annotate_grasps(mesh, seed=0, max_grasps=10_000)
    T, _, quality = grasps_to_arrays(annotate_grasps(mesh, seed=0, max_grasps=60))
    counts = np.bincount(np.argmax(np.abs(T[:, :3, 0]), axis=1), minlength=3)
    assert len(T) == 60 and counts.min() >= 10, counts
    assert np.all(np.diff(quality) <= 1e-12)
    assert quality[0] == pytest.approx(all_grasps[0].quality)
