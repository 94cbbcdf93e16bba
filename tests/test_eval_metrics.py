"""Known-answer tests of the BOP pose error functions (app.evaluation.metrics)."""

import numpy as np
import pytest
import trimesh

from app.core.types import Symmetries
from app.evaluation import metrics as M
from app.geometry.depth_render import DepthRenderer
from app.geometry.transforms import make_T, random_rotation

K = np.array([[500.0, 0.0, 79.5], [0.0, 500.0, 59.5], [0.0, 0.0, 1.0]])
W, H = 160, 120


def _rot_z(deg):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


@pytest.fixture(scope="module")
def box():
    return trimesh.creation.box((0.06, 0.04, 0.03))


@pytest.fixture(scope="module")
def pose():
    return make_T(random_rotation(np.random.default_rng(3)), [0.01, -0.005, 0.6])


def test_identity_pose_has_zero_error(box, pose):
    pts = np.asarray(box.vertices)
    syms = M.symmetry_transforms(Symmetries())
    assert syms.shape == (1, 4, 4) and np.allclose(syms[0], np.eye(4))
    assert M.mssd(pose, pose, pts, syms) == pytest.approx(0.0, abs=1e-12)
    assert M.mspd(pose, pose, K, pts, syms) == pytest.approx(0.0, abs=1e-9)
    assert M.add(pose, pose, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.adds(pose, pose, pts) == pytest.approx(0.0, abs=1e-12)
    assert M.re(pose[:3, :3], pose[:3, :3]) == pytest.approx(0.0, abs=1e-5)
    assert M.te(pose[:3, 3], pose[:3, 3]) == 0.0


def test_known_translation_gives_that_mssd_and_mspd(box, pose):
    pts = np.asarray(box.vertices)
    syms = M.symmetry_transforms(Symmetries())
    shifted = pose.copy()
    shifted[0, 3] += 0.01  # 1 cm along the camera x axis
    assert M.mssd(shifted, pose, pts, syms) == pytest.approx(0.01, abs=1e-12)
    assert M.add(shifted, pose, pts) == pytest.approx(0.01, abs=1e-12)
    assert M.te(shifted[:3, 3], pose[:3, 3]) == pytest.approx(0.01)
    # A shift dx at depth z moves a projection by fx dx / z pixels; MSPD takes the nearest point.
    z = (pts @ pose[:3, :3].T + pose[:3, 3])[:, 2]
    assert M.mspd(shifted, pose, K, pts, syms) == pytest.approx(K[0, 0] * 0.01 / z.min(), rel=1e-9)


def test_rotation_error_in_degrees():
    assert M.re(_rot_z(90), np.eye(3)) == pytest.approx(90.0)
    assert M.re(_rot_z(-30), _rot_z(15)) == pytest.approx(45.0)


def test_symmetry_transforms_follow_the_toolkit():
    cont = Symmetries(continuous_axes=np.array([[0.0, 0.0, 2.0]]), continuous_offsets=np.array([[0.0, 0.0, 0.01]]))
    S = M.symmetry_transforms(cont)
    n = int(np.ceil(np.pi / 0.01))
    assert S.shape == (n, 4, 4) and np.allclose(S[0], np.eye(4))  # step 0 is the identity
    assert np.allclose(S[1][:3, :3], _rot_z(np.degrees(2 * np.pi / n)))
    # offset on the axis: rotating about an axis through it leaves it in place
    assert np.allclose(S[:, :3, :3] @ [0, 0, 0.01] + S[:, :3, 3], [0, 0, 0.01])
    flip = np.diag([1.0, -1.0, -1.0, 1.0])[None]
    both = M.symmetry_transforms(Symmetries(discrete=flip, continuous_axes=cont.continuous_axes,
                                            continuous_offsets=np.zeros((1, 3))))
    S0 = M.symmetry_transforms(Symmetries(continuous_axes=cont.continuous_axes, continuous_offsets=np.zeros((1, 3))))
    # toolkit order: for each discrete (identity first), every continuous step, R = R_c R_d
    assert both.shape == (2 * n, 4, 4)
    assert np.allclose(both[:n], S0) and np.allclose(both[n + 1], S0[1] @ flip[0])


def test_symmetric_object_rotated_about_its_axis_has_zero_mssd(pose):
    cyl = trimesh.creation.cylinder(radius=0.025, height=0.08, sections=64)
    pts = np.asarray(cyl.vertices)
    rot = pose.copy()
    rot[:3, :3] = pose[:3, :3] @ _rot_z(37.0)
    sym = Symmetries(continuous_axes=np.array([[0.0, 0.0, 1.0]]), continuous_offsets=np.zeros((1, 3)))
    no_sym = M.symmetry_transforms(Symmetries())
    # continuous: zero up to the 2 pi / 315 discretisation (r * step / 2 = 0.25 mm)
    assert M.mssd(rot, pose, pts, M.symmetry_transforms(sym)) < 3e-4
    assert M.mssd(rot, pose, pts, no_sym) > 0.01
    # discrete: a box turned by 180 degrees about z with that symmetry listed is exactly zero
    box = np.asarray(trimesh.creation.box((0.06, 0.04, 0.03)).vertices)
    half = pose.copy()
    half[:3, :3] = pose[:3, :3] @ _rot_z(180.0)
    flip = make_T(_rot_z(180.0), np.zeros(3))[None]
    assert M.mssd(half, pose, box, M.symmetry_transforms(Symmetries(discrete=flip))) == pytest.approx(0.0, abs=1e-12)
    assert M.mspd(half, pose, K, box, M.symmetry_transforms(Symmetries(discrete=flip))) == pytest.approx(0.0, abs=1e-6)
    assert M.mssd(half, pose, box, no_sym) > 0.05
    # ADD-S is symmetric-aware by construction, ADD is not
    assert M.adds(half, pose, box) == pytest.approx(0.0, abs=1e-9)
    assert M.add(half, pose, box) > 0.02


def test_vsd_on_hand_made_distance_images():
    # 1 x 4 images: union of visible pixels = 4, intersection = 3 (pixel 3 only in the estimate).
    d_test = np.array([[1.0, 1.0, 0.0, 1.0]])
    d_gt = np.array([[1.0, 1.0, 1.0, 0.0]])
    d_est = np.array([[1.0, 1.03, 1.0, 1.0]])
    e = M.vsd_from_distances(d_est, d_gt, d_test, delta=0.015, taus=[0.02, 0.05], diameter=1.0)
    # tau 0.02: pixel 1 costs (0.03 >= 0.02) + 1 outside the intersection -> 2/4; tau 0.05: 1/4.
    assert np.allclose(e, [0.5, 0.25])
    assert np.allclose(M.vsd_from_distances(d_gt, d_gt, d_test, 0.015, [0.05], 1.0), [0.0])
    assert np.allclose(M.vsd_from_distances(np.zeros((1, 4)), np.zeros((1, 4)), d_test, 0.015, [0.05], 1.0), [1.0])


def test_vsd_of_rendered_pose_against_its_own_depth(box, pose):
    ren = DepthRenderer.from_trimesh(box)
    depth_gt = ren.render_depth(K, W, H, pose)
    assert (depth_gt > 0).sum() > 200
    diam = float(np.linalg.norm([0.06, 0.04, 0.03]))
    e = M.vsd(depth_gt, depth_gt, depth_gt, K, diam)
    assert e.shape == (10,) and np.allclose(e, 0.0)
    # the depth of a cluttered observation in front of nothing else: still zero
    far = pose.copy()
    far[0, 3] += 0.25  # out of the object's footprint entirely
    depth_far = ren.render_depth(K, W, H, far)
    assert np.allclose(M.vsd(depth_far, depth_gt, depth_gt, K, diam), 1.0)
    # 2 cm deeper along the optical axis: every tau below 2 cm / diameter fails on every pixel
    deeper = pose.copy()
    deeper[2, 3] += 0.02
    e = M.vsd(ren.render_depth(K, W, H, deeper), depth_gt, depth_gt, K, diam)
    assert np.all(e[np.asarray(M.VSD_TAUS) * diam < 0.015] > 0.95)
    assert e[-1] < 0.35  # tau = 0.5 d = 3.9 cm tolerates most of it


def test_renderer_roi_matches_full_image(box, pose):
    from app.geometry.raycast import MeshRaycaster

    full = MeshRaycaster.from_trimesh(box).render_depth(K, W, H, pose)
    assert np.array_equal(DepthRenderer.from_trimesh(box).render_depth(K, W, H, pose), full)


def test_sphere_projection_shortcut():
    assert M.overlapping_sphere_projections(0.05, [0, 0, 1.0], [0.02, 0, 1.0])
    assert not M.overlapping_sphere_projections(0.05, [0, 0, 1.0], [0.5, 0, 1.0])
