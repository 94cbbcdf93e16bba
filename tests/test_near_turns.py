"""Near turns (`app.estimation.turns`): a mug is found to be a body of revolution with a part, and
the depth verdict puts its handle back where the observation has it, wherever the wrong pose hid
it; a right pose is never turned away, and other shapes get no near turns."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.types import CameraIntrinsics
from app.estimation.turns import choose_near_turn, depth_verdict, near_turns, revolution_axis, shape_turns
from app.geometry.depth_render import DepthRenderer
from app.sim.procedural import generate
from app.studies.hypothesis_scenes import object_model_from_mesh


@pytest.fixture(scope="module")
def mug():
    mesh = generate("mug", seed=3, style="plain").mesh
    return mesh, object_model_from_mesh(mesh, "mug")


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """T_cam_world of a camera at `eye` looking at `target` (z forward, y down, world z up)."""
    z = (target - eye) / np.linalg.norm(target - eye)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z])
    T[:3, 3] = -T[:3, :3] @ eye
    return T


def _scene(mesh, yaw_deg: float):
    """Depth of the mug upright at the origin (yaw about its axis), a wall 0.3 m behind it."""
    cam = CameraIntrinsics.from_fov(320, 240, 45.0)
    T_cam_world = _look_at(np.array([0.0, -0.45, 0.25]), np.array([0.0, 0.0, 0.0]))
    c, s = np.cos(np.radians(yaw_deg)), np.sin(np.radians(yaw_deg))
    T_world_obj = np.eye(4)
    T_world_obj[:2, :2] = [[c, -s], [s, c]]
    T_world_obj[2, 3] = -float(mesh.bounds[0][2])
    T = T_cam_world @ T_world_obj
    depth = DepthRenderer.from_trimesh(mesh).render_depth(cam.K, cam.width, cam.height, T)
    far = float(depth[depth > 0].max()) + 0.3
    return np.where(depth > 0, depth, np.float32(far)).astype(np.float32), cam.K, T


def _angle_about_axis(T_a: np.ndarray, T_b: np.ndarray) -> float:
    R = T_a[:3, :3].T @ T_b[:3, :3]
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def test_a_mug_has_near_turns_about_its_axis_and_other_shapes_none(mug):
    mesh, model = mug
    turns = near_turns(model.points, model.normals)
    assert len(shape_turns(model.points, model.normals)) == 0  # the handle breaks every exact turn
    assert turns.shape == (23, 4, 4)
    direction, point = revolution_axis(model.points, model.normals)
    assert abs(direction[2]) > 0.99  # the procedural mug stands on its z axis
    # every turn keeps the axis in place
    assert np.allclose(np.einsum("kij,j->ki", turns[:, :3, :3], direction), direction, atol=1e-9)
    assert np.allclose(turns[:, :3, :3] @ point + turns[:, :3, 3], point, atol=1e-9)
    for kind, style in (("blob", "plain"), ("box", "pattern"), ("can", "label")):
        other = object_model_from_mesh(generate(kind, seed=3, style=style).mesh, kind)
        assert len(near_turns(other.points, other.normals)) == 0, kind


@pytest.mark.parametrize("wrong_deg", [60, 150, 210, 300])
def test_the_depth_verdict_puts_the_handle_back_and_keeps_a_right_pose(mug, wrong_deg):
    mesh, model = mug
    depth, K, T_true = _scene(mesh, yaw_deg=10.0)  # the handle (along x) seen from the side
    turns = near_turns(model.points, model.normals)
    renderer = DepthRenderer.from_trimesh(mesh)
    k = wrong_deg // 15 - 1
    T_wrong = T_true @ turns[k]  # the body in place, the handle elsewhere (hidden behind it for some)
    j, T = choose_near_turn(depth, K, renderer, model.diameter, T_wrong, turns)
    assert j > 0 and _angle_about_axis(T, T_true) < 1.0
    j, T = choose_near_turn(depth, K, renderer, model.diameter, T_true, turns)
    assert j == 0 and np.array_equal(T, T_true)
    # the verdict counts the handle's pixels: the right pose explains strictly more than any turn
    v = depth_verdict(depth, K, renderer, model.diameter, np.concatenate([T_true[None], T_true[None] @ turns]))
    assert v[0] > v[1:].max()


def test_the_turns_stage_takes_the_near_turn_and_only_with_a_mesh(mug):
    from types import SimpleNamespace

    from app.core.types import PoseHypotheses, RGBDFrame
    from app.estimation.config import RefineConfig
    from app.estimation.stages import Candidates, Turns
    from app.geometry.scene import Scene

    mesh, model = mug
    depth, K, T_true = _scene(mesh, yaw_deg=10.0)
    cam = CameraIntrinsics.from_fov(320, 240, 45.0)
    scene = Scene(RGBDFrame(np.zeros((cam.height, cam.width, 3), np.uint8), depth, cam))
    T_wrong = T_true @ near_turns(model.points, model.normals)[8]  # 135 deg off
    stage = Turns(RefineConfig(icp=False), "zephyr")

    def run(obj):
        return stage(Candidates(scene, obj, PoseHypotheses.empty(), {}), T_wrong)

    assert _angle_about_axis(run(SimpleNamespace(model=model, mesh=mesh)), T_true) < 1.0
    assert np.array_equal(run(SimpleNamespace(model=model)), T_wrong)  # nothing to render: kept
    assert np.array_equal(Turns(RefineConfig(icp=False, turn_by_colour=False), "zephyr")(
        Candidates(scene, SimpleNamespace(model=model, mesh=mesh), PoseHypotheses.empty(), {}), T_wrong), T_wrong)
