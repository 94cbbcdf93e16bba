import numpy as np
import pytest
import trimesh

from app.core.types import CameraIntrinsics
from app.geometry.depth import depth_to_points, normals_from_depth, project
from app.geometry.raycast import MeshRaycaster, TexturedRenderer
from app.geometry.transforms import (
    invert_T,
    look_at,
    make_T,
    random_rotation,
    rotate_vectors,
    rotation_error_deg,
    transform_points,
)


def test_transforms_invert_and_batch():
    rng = np.random.default_rng(0)
    T = make_T(random_rotation(rng, 5), rng.normal(size=(5, 3)))
    assert np.allclose(T @ invert_T(T), np.eye(4), atol=1e-12)
    p = rng.normal(size=(7, 3))
    batched = transform_points(T, p)
    assert batched.shape == (5, 7, 3) and np.allclose(batched[2], transform_points(T[2], p))
    assert rotation_error_deg(T[:, :3, :3], T[:, :3, :3]).max() < 1e-5


@pytest.mark.parametrize("dtypes", [(np.float64, np.float64), (np.float64, np.float32), (np.float32, np.float64),
                                    (np.float32, np.float32)])
@pytest.mark.parametrize("m, n", [(37, 501), (1, 3), (0, 4), (3, 0)])
def test_batched_transforms_are_einsums_to_the_bit(dtypes, m, n):
    """The written-out product is a speed-up, not a new answer: poses and scores downstream were
    measured with einsum's sums."""
    rng = np.random.default_rng(m + n)
    T = make_T(random_rotation(rng, m), rng.normal(size=(m, 3))).astype(dtypes[0])
    p = rng.normal(size=(n, 3)).astype(dtypes[1])
    want = np.einsum("mij,nj->mni", T[:, :3, :3], p)
    got = rotate_vectors(T, p)
    assert got.dtype == want.dtype and np.array_equal(got, want)
    np.testing.assert_array_equal(transform_points(T, p), want + T[:, None, :3, 3])


def test_look_at_opencv_convention():
    T_world_cam = look_at([0, 0, 1.0], [0, 0, 0])
    p_cam = transform_points(invert_T(T_world_cam), np.array([[0.0, 0, 0]]))
    assert np.allclose(p_cam, [[0, 0, 1.0]])


def test_raycast_depth_matches_geometry_and_backprojection():
    cam = CameraIntrinsics.from_fov(160, 120, 45)
    K = cam.K
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    T = make_T(np.eye(3), [0.0, 0.0, 0.5])
    hits = MeshRaycaster.from_trimesh(box).render(K, 160, 120, T)
    assert hits.depth[60, 80] == pytest.approx(0.45, abs=1e-5)
    pts, pix = depth_to_points(hits.depth, K)
    # every back-projected point lies on the front face z = 0.45 within the box footprint
    assert np.allclose(pts[:, 2], 0.45, atol=1e-5) and np.abs(pts[:, :2]).max() <= 0.05 + 1e-4
    assert np.allclose(project(pts, K), pix, atol=1e-3)
    n = normals_from_depth(hits.depth, K)
    inner = n[hits.depth > 0]
    defined = np.linalg.norm(inner, axis=1) > 0
    assert defined.mean() > 0.7  # only a 2-pixel rim at the occlusion edge is undefined
    assert (inner[defined][:, 2] < -0.99).all()  # the face points back at the camera


def test_textured_renderer_samples_vertex_colours():
    box = trimesh.creation.box((0.1, 0.1, 0.1))
    box.visual.vertex_colors = np.tile([255, 0, 0, 255], (len(box.vertices), 1))
    r = TexturedRenderer(box)
    rgb, depth, _, _ = r.render(CameraIntrinsics.from_fov(32, 24, 45).K, 32, 24, make_T(np.eye(3), [0, 0, 0.4]))
    assert r.has_color and (rgb[depth > 0][:, 0] == 255).all() and (rgb[depth == 0] == 0).all()


def test_add_and_adds_equal_brute_force_and_pick_the_symmetric_form():
    from app.core.types import ObjectModel, Symmetries
    from app.evaluation import metrics
    from app.geometry.pose_error import add_distance, adds_distance, adds_or_add, adds_or_add_torch

    rng = np.random.default_rng(5)
    pts = rng.normal(size=(40, 3)) * 0.03
    T_gt = make_T(random_rotation(rng), [0.0, 0.0, 0.6])
    T = make_T(random_rotation(rng, 6), rng.normal(size=(6, 3)) * 0.01 + [0.0, 0.0, 0.6])
    a, b = transform_points(T, pts), transform_points(T_gt, pts)
    gap = np.linalg.norm(a[:, :, None] - b[None, None], axis=-1)  # (M, N, N) every pair
    assert np.allclose(add_distance(a, b), np.linalg.norm(a - b, axis=-1).mean(1), rtol=0, atol=1e-15)
    assert np.allclose(adds_distance(a, b), gap.min(2).mean(1), rtol=0, atol=1e-15)
    # the toolkit's adi walks the ground truth's points, the oracle the hypothesis's
    assert np.allclose([metrics.adds(t, T_gt, pts) for t in T], gap.min(1).mean(1), rtol=0, atol=1e-15)
    assert [metrics.add(t, T_gt, pts) for t in T] == add_distance(a, b).tolist()
    plain = ObjectModel("x", pts, pts, pts, 0.1)
    turned = ObjectModel("x", pts, pts, pts, 0.1, Symmetries(np.eye(4)[None]))
    assert np.array_equal(adds_or_add(plain, T, T_gt), add_distance(a, b))
    assert np.array_equal(adds_or_add(turned, T, T_gt), adds_distance(a, b))
    for m in (plain, turned):  # the training labels' torch form agrees to float64 rounding
        assert np.allclose(adds_or_add_torch(m, T, T_gt), adds_or_add(m, T, T_gt), rtol=0, atol=1e-12)


def test_projection_and_back_projection_round_trip():
    from app.geometry.depth import backproject_pixels, project_homogeneous, valid_pixels
    from reconstruction.fusion import backproject as fusion_backproject

    rng = np.random.default_rng(6)
    K = CameraIntrinsics.from_fov(64, 48, 50).K
    p = rng.normal(size=(2, 30, 3)) * [0.1, 0.1, 0.05] + [0.0, 0.0, 0.6]
    uv = project(p, K)
    assert np.allclose(backproject_pixels(uv[..., 0], uv[..., 1], p[..., 2], K), p, rtol=0, atol=1e-12)
    assert np.allclose(project_homogeneous(p, K), uv, rtol=0, atol=1e-9)  # the toolkit's form, last bits apart
    depth = (0.5 + rng.uniform(size=(48, 64))).astype(np.float32)
    depth[rng.uniform(size=depth.shape) < 0.3] = 0
    for stride in (1, 3):
        pts, pix = depth_to_points(depth, K, stride=stride)
        v, u = valid_pixels(depth, stride)
        assert np.array_equal(pix, np.stack([u, v], 1)) and (depth[v, u] > 0).all()
        assert ((u % stride == 0) & (v % stride == 0)).all() and len(u) == (depth[::stride, ::stride] > 0).sum()
        assert np.allclose(project(pts, K), pix, rtol=0, atol=1e-3)
        fp, flat = fusion_backproject(depth, K, stride)  # the scanner's: same pixels, float64 points
        assert fp.dtype == np.float64 and np.array_equal(fp.astype(np.float32), pts)
        assert np.array_equal(flat, v * depth.shape[1] + u)


def test_one_sided_normals_keep_a_rim_beside_missing_depth():
    """A tilted face whose depth misses in scattered pixels (as sensors drop it at a small
    object's rim): central differences 5 px apart lose every pixel with a hole 5 px away, the
    one-sided form keeps them with the face's normal, and equals the central form where both
    neighbours are there."""
    cam = CameraIntrinsics.from_fov(160, 120, 45)
    R = trimesh.transformations.rotation_matrix(np.radians(30), [1, 0, 0])[:3, :3]
    slab = trimesh.creation.box((0.5, 0.5, 0.01))
    hits = MeshRaycaster.from_trimesh(slab).render(cam.K, 160, 120, make_T(R, [0.0, 0.0, 0.6]))
    depth = hits.depth.copy()
    holes = np.random.default_rng(0).random(depth.shape) < 0.1
    depth[holes] = 0.0
    central = normals_from_depth(depth, cam.K, step=5)
    one = normals_from_depth(depth, cam.K, step=5, one_sided=True)
    face = (depth > 0) & (hits.depth > 0)
    face[:8], face[-8:], face[:, :8], face[:, -8:] = False, False, False, False
    has_c, has_o = (np.abs(central).sum(-1) > 0) & face, (np.abs(one).sum(-1) > 0) & face
    assert has_c.sum() < 0.75 * face.sum() and has_o.sum() > 0.95 * face.sum()
    expected = -(R @ np.array([0.0, 0.0, 1.0]))  # the face normal, turned to the camera
    expected *= np.sign(-expected[2])
    assert (one[has_o] @ expected > 0.999).all()
    assert np.array_equal(one[has_c], central[has_c])


def test_depth_at_points_reads_the_pixel_each_point_lands_on():
    from app.geometry.depth import depth_at_points

    K = np.array([[100.0, 0, 20], [0, 100.0, 15], [0, 0, 1]])
    depth = np.zeros((30, 40), np.float32)
    depth[15, 20] = 0.8
    depth[16, 25] = 1.2
    pts = np.array([[0.0, 0.0, 1.0],  # lands on (20, 15)
                    [0.05, 0.01, 1.0],  # (25, 16)
                    [0.0, 0.0, -1.0],  # behind the camera
                    [5.0, 0.0, 1.0],  # off the image
                    [0.01, 0.0, 1.0]])  # on missing depth
    assert np.allclose(depth_at_points(pts, depth, K), [0.8, 1.2, 0.0, 0.0, 0.0])
