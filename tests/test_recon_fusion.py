"""TSDF fusion (fails on an empty or colourless mesh), depth masking, mesh cleaning and texture."""

from __future__ import annotations

import numpy as np
import pytest

from app.geometry.board import load_board
from reconstruction.fusion import FusionBox, TsdfFusion, backproject, mask_depth
from reconstruction.mesh import ObjectMesh, bake_texture, boundary_vertices, fill_small_holes, write_obj
from reconstruction.synthetic import ScanCamera, ScanRenderer, orbit_poses, procedural_object

SPEC = load_board({"type": "charuco", "squares_x": 5, "squares_y": 7, "square_length": 0.055,
                   "marker_length": 0.04, "dictionary": "DICT_6X6_250"})


@pytest.fixture(scope="module")
def frames():
    """Six noiseless 320x240 frames of the procedural box, with their true poses."""
    mesh = procedural_object("box", seed=1)
    cam = ScanCamera(320, 240, 50.0)
    r = ScanRenderer(mesh, SPEC, cam, supersample=1)
    poses = orbit_poses(6, target_z=0.06, seed=1)
    rng = np.random.default_rng(0)
    return mesh, cam.K, poses, [r.render(T, rng, noise=False) for T in poses]


def test_voxel_block_grid_gives_a_coloured_non_empty_mesh(frames):
    """The check the issue asks for: ScalableTSDFVolume returned empty meshes in open3d 0.20."""
    mesh, K, poses, imgs = frames
    fusion = TsdfFusion(voxel_size=0.003)
    for (rgb, depth), T in zip(imgs, poses, strict=False):
        fusion.integrate(rgb, depth, K, np.linalg.inv(T))
    v, f, c = fusion.extract_mesh(weight_threshold=1.0)
    assert len(f) > 1000, "empty mesh"
    assert c.shape == v.shape and c.std() > 0.05, "colourless mesh"
    top = v[(v[:, 2] > 0.15) & (np.abs(v[:, 0]) < 0.05) & (np.abs(v[:, 1]) < 0.03)]
    assert len(top) and abs(np.median(top[:, 2]) - 0.16) < 0.002, "box top at the wrong height"
    # colours: the fused top agrees with the true vertex colours nearby
    true_c = np.asarray(mesh.visual.vertex_colors)[:, :3] / 255.0
    assert 0.0 < c.mean() < 1.0 and abs(c.mean() - true_c.mean()) < 0.15


def test_extracted_mesh_does_not_depend_on_the_extraction_order(frames):
    """Open3D extracts on several threads: the same surface came back in another vertex order
    on every run, and the seeded sampling at registration (so the demo's poses) changed with
    it. The extracted mesh is put in a canonical order: any permutation of its vertices and
    faces, and any rotation of a face's corners, give the same arrays; each triangle and its
    winding stay."""
    from reconstruction.fusion import canonical_order

    mesh, K, poses, imgs = frames
    fusion = TsdfFusion(voxel_size=0.004)
    for (rgb, depth), T in zip(imgs[:3], poses[:3], strict=False):
        fusion.integrate(rgb, depth, K, np.linalg.inv(T))
    v, f, c = fusion.extract_mesh(weight_threshold=1.0)
    rng = np.random.default_rng(0)
    pv, pf = rng.permutation(len(v)), rng.permutation(len(f))
    inv = np.empty_like(pv)
    inv[pv] = np.arange(len(v))
    shuffled_f = np.roll(inv[f][pf], 1, axis=1)  # faces reordered, corners rotated (winding kept)
    v2, f2, c2 = canonical_order(v[pv], shuffled_f, c[pv])
    assert np.array_equal(v2, v) and np.array_equal(f2, f) and np.array_equal(c2, c)
    raw = fusion.vbg.extract_triangle_mesh(weight_threshold=1.0).to_legacy()
    rv, rf = np.asarray(raw.vertices), np.asarray(raw.triangles)

    def face_normals(v, f):  # per triangle, blind to vertex numbering and corner rotation, not to winding
        n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        return n[np.lexsort(np.round(n * 1e12).T[::-1])]

    assert np.allclose(face_normals(v, f), face_normals(rv, rf), rtol=0, atol=1e-15)  # same triangles, same winding
    empty = canonical_order(np.zeros((0, 3)), np.zeros((0, 3), int), np.zeros((0, 0)))  # nothing extracted
    assert [a.shape[0] for a in empty] == [0, 0, 0]


def test_mask_depth_matches_full_backprojection(frames):
    _, K, poses, imgs = frames
    depth = imgs[0][1]
    box = FusionBox(np.array([-0.07, -0.05, -0.01]), np.array([0.07, 0.05, 0.2]))
    got = mask_depth(depth, K, poses[0], box)
    p, flat = backproject(depth, K)
    q = p @ poses[0][:3, :3].T + poses[0][:3, 3]
    inside = np.all((q >= box.lo) & (q <= box.hi), axis=1)
    ref = np.zeros(depth.size, np.float32)
    ref[flat[inside]] = depth.reshape(-1)[flat[inside]]
    assert np.array_equal(got, ref.reshape(depth.shape)) and (got > 0).sum() > 500


def test_fill_small_holes_closes_only_small_holes():
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.05)
    f = np.asarray(m.faces)[3:]  # a small hole where three faces were removed
    v = np.asarray(m.vertices)
    assert len(boundary_vertices(f)) > 0
    v2, f2, _ = fill_small_holes(v, f, None, hole_size=0.03)
    assert len(boundary_vertices(f2)) == 0 and len(v2) == len(v) + 1
    open_bottom = f[~(v[f][:, :, 2] < -0.03).any(1)]  # a large opening: left alone
    v3, f3, _ = fill_small_holes(v, open_bottom, None, hole_size=0.01)
    assert len(f3) == len(open_bottom)


def test_baked_texture_opens_in_trimesh(tmp_path):
    import trimesh

    src = trimesh.creation.cylinder(radius=0.03, height=0.1, sections=48)
    v, f = np.asarray(src.vertices), np.asarray(src.faces)
    c = np.stack([0.5 + 0.5 * np.cos(3 * np.arctan2(v[:, 1], v[:, 0])), (v[:, 2] + 0.05) * 10,
                  np.full(len(v), 0.3)], 1).clip(0, 1)
    face_uv, tex = bake_texture(v, f, v, f, c, cell=6)
    assert face_uv.shape == (len(f), 3, 2) and tex.dtype == np.uint8
    assert (face_uv >= 0).all() and (face_uv <= 1).all()
    om = ObjectMesh(v, f, c, np.asarray(src.vertex_normals), np.eye(4), face_uv, tex)
    write_obj(tmp_path / "mesh.obj", om)
    loaded = trimesh.load(tmp_path / "mesh.obj", force="mesh")
    assert loaded.visual.kind == "texture"
    # texture colours at the face centres reproduce the vertex colours
    centre_uv = face_uv.mean(1)
    H, W = tex.shape[:2]
    px = tex[np.clip(((1 - centre_uv[:, 1]) * H).astype(int), 0, H - 1),
             np.clip((centre_uv[:, 0] * W).astype(int), 0, W - 1)] / 255.0
    assert np.abs(px - c[f].mean(1)).mean() < 0.05


def test_texels_take_their_own_colour_where_the_frames_give_one():
    """A print finer than the dense mesh's vertex spacing survives the bake: each texel is
    coloured at its own position (the scan passes the frames' colours), not interpolated from
    vertices 2 mm apart; the dense colour stays where no frame shows the texel."""
    v = np.array([[0, 0, 0], [0.02, 0, 0], [0.02, 0.02, 0], [0, 0.02, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    grey = np.full((4, 3), 0.5)
    seen_normals = []

    def stripes(points, normals, fallback):  # 2 mm stripes across x; nothing seen where y > 15 mm
        seen_normals.append(normals)
        col = np.where((np.floor(points[:, 0] / 0.002) % 2 == 0)[:, None], [1.0, 0, 0], [0, 0, 1.0])
        return np.where((points[:, 1] > 0.015)[:, None], fallback, col)

    face_uv, tex = bake_texture(v, f, v, f, grey, cell=48, texel_colours=stripes)
    plain_uv, plain = bake_texture(v, f, v, f, grey, cell=48)
    assert np.array_equal(face_uv, plain_uv)
    assert np.allclose(np.concatenate(seen_normals), [0, 0, 1])  # each texel gets its face's normal
    # sample the texture at points on the surface: the stripes where seen, grey elsewhere
    rng = np.random.default_rng(0)
    pts = rng.uniform(0.001, 0.019, (400, 2))
    H, W = tex.shape[:2]
    for (x, y) in pts:
        k = 0 if y <= x else 1  # the face holding the point
        a, b, c = v[f[k]][:, :2]
        m = np.c_[b - a, c - a]
        l1, l2 = np.linalg.solve(m, np.array([x, y]) - a)
        uv = (1 - l1 - l2) * face_uv[k, 0] + l1 * face_uv[k, 1] + l2 * face_uv[k, 2]
        px = tex[min(int((1 - uv[1]) * H), H - 1), min(int(uv[0] * W), W - 1)] / 255.0
        near_edge = min(x % 0.002, 0.002 - x % 0.002) < 0.0005
        if y > 0.016:
            assert np.allclose(px, 0.5, atol=0.01)
        elif y < 0.014 and not near_edge:
            want = [1.0, 0, 0] if np.floor(x / 0.002) % 2 == 0 else [0, 0, 1.0]
            assert np.allclose(px, want, atol=0.01), (x, y, px)
    assert ((np.abs(plain / 255.0 - 0.5) < 0.01) | (plain == 0)).all()  # without: the vertices' grey (or unused texels)


def test_a_saturated_frame_colours_what_only_it_sees_once_its_exposure_is_fitted():
    """Frames whose board white is clipped have an unknown exposure. Three frames of known
    exposure see the left half of a plane, two brighter ones with a clipped white see all of it:
    the right half takes its colour from those two, their gain fitted on the left half (left out,
    the right half kept the fallback; taken as they are, it came out 1.4 x too bright)."""
    from reconstruction.fusion import BoardReference, fit_saturated_exposures, vertex_colours_from_frames

    rng = np.random.default_rng(0)
    W, H = 64, 48
    K = np.array([[60.0, 0, W / 2], [0, 60.0, H / 2], [0, 0, 1]])
    u, v = np.meshgrid(np.arange(4, W - 4), np.arange(4, H - 4))
    z = 0.5
    pts = np.stack([(u.ravel() - K[0, 2]) * z / K[0, 0], (v.ravel() - K[1, 2]) * z / K[1, 1],
                    np.full(u.size, z)], 1)
    normals = np.tile([0.0, 0.0, -1.0], (len(pts), 1))
    albedo_img = rng.uniform(0.15, 0.6, (H, W, 3))
    albedo = albedo_img[v.ravel(), u.ravel()]
    right = u.ravel() >= W // 2

    def frame(gain, white, saturated, left_only):
        depth = np.full((H, W), z, np.float32)
        if left_only:
            depth[:, W // 2 - 3:] = 0.0  # no depth there: the frame does not see the right half
        rgb = np.clip(albedo_img * 255 * gain, 0, 255).astype(np.uint8)
        ref = BoardReference(white=np.full(3, white), black=np.zeros(3), saturated=saturated)
        return rgb, depth, K, np.eye(4), ref

    frames = [frame(1.0, 255.0, False, True) for _ in range(3)] + [frame(1.4, 255.0, True, False) for _ in range(2)]
    fallback = np.full((len(pts), 3), 0.9)
    before, _ = vertex_colours_from_frames(pts, normals, frames, fallback)
    assert np.allclose(before[right], 0.9)  # left out, as before the fit
    fitted, n_fitted = fit_saturated_exposures(pts, normals, frames)
    assert n_fitted == 2 and not any(f[4].saturated for f in fitted)
    colours, _ = vertex_colours_from_frames(pts, normals, fitted, fallback)
    assert np.abs(colours[right] - albedo[right]).max() < 0.02
    assert np.abs(colours[~right] - albedo[~right]).max() < 0.02
