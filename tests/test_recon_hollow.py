"""A hollow object's scan: its surface faces outward and its turned-over pass stays in place.

A mug seen from above shows more of its inside than of its outside; the centroid test turned its
first pass's surface inside out, and point-to-plane ICP, which pairs points by distance alone,
slid the second pass 7 mm along the mug's axis until its outer bottom lay on the inner floor.
"""

import numpy as np
import trimesh

from reconstruction.align import PartialScanAligner
from reconstruction.mesh import outward_normals

R_OUT, R_IN, H, FLOOR = 0.040, 0.036, 0.100, 0.007


def _fine(m: trimesh.Trimesh) -> trimesh.Trimesh:
    """`m` with its faces split to 5 mm, so that vertices cover them as a fused surface's do."""
    v, f = trimesh.remesh.subdivide_to_size(m.vertices, m.faces, 0.005)
    return trimesh.Trimesh(v, f, process=False)


def _cup_from_above(r_out=R_OUT, r_in=R_IN, h=H, floor=FLOOR, outside_from=0.6) -> trimesh.Trimesh:
    """What an upright cup's first pass sees: its outer wall above `outside_from` x its height
    (the rest hidden behind clutter), inner wall and inner floor, with faces wound outward (away
    from the material)."""
    outer = _fine(trimesh.creation.cylinder(r_out, h, sections=48))
    outer.apply_translation([0, 0, h / 2])
    inner = _fine(trimesh.creation.cylinder(r_in, h - floor, sections=48))
    inner.apply_translation([0, 0, floor + (h - floor) / 2])
    inner.invert()  # the cavity's walls face into it
    o_keep = (np.abs(outer.face_normals[:, 2]) < 0.5) & (outer.triangles_center[:, 2] > outside_from * h)
    i_keep = inner.face_normals[:, 2] > -0.5  # no lid over the cavity
    return trimesh.util.concatenate([outer.submesh([np.where(o_keep)[0]], append=True),
                                     inner.submesh([np.where(i_keep)[0]], append=True)])


def _views(mesh: trimesh.Trimesh, n: int = 8, w: int = 160, h: int = 120):
    """(depth, K, T_cam_frame) of `n` cameras on a ring above the cup, looking at it."""
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.t.geometry.TriangleMesh.from_legacy(o3d.geometry.TriangleMesh(
        o3d.utility.Vector3dVector(mesh.vertices), o3d.utility.Vector3iVector(mesh.faces))))
    K = np.array([[150.0, 0, w / 2], [0, 150.0, h / 2], [0, 0, 1]])
    out = []
    for a in np.linspace(0, 2 * np.pi, n, endpoint=False):
        c = np.array([0.3 * np.cos(a), 0.3 * np.sin(a), 0.3])
        zc = (np.array([0, 0, H / 2]) - c) / np.linalg.norm(np.array([0, 0, H / 2]) - c)
        xc = np.cross(zc, [0, 0, 1.0])
        xc /= np.linalg.norm(xc)
        R = np.stack([xc, np.cross(zc, xc), zc])  # rows: camera axes in the frame
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = R, -R @ c
        rays = scene.create_rays_pinhole(o3d.core.Tensor(K), o3d.core.Tensor(T), w, h).numpy()
        t = scene.cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
        hit = rays[..., :3] + np.where(np.isfinite(t), t, 0.0)[..., None] * rays[..., 3:]
        depth = np.where(np.isfinite(t), (hit - c) @ zc, 0.0)
        out.append((depth, K, T))
    return out


def test_a_cups_first_pass_faces_the_cameras_that_saw_it():
    cup = _cup_from_above()
    v, f = np.asarray(cup.vertices), np.asarray(cup.faces)
    views = _views(cup)
    # the inside outweighs the outside: the centroid test alone turns the surface inside out
    assert np.array_equal(outward_normals(v, f)[0], f[:, ::-1])
    f2, n = outward_normals(v, f, views)
    assert np.array_equal(f2, f)
    floor = (np.abs(v[:, 2] - FLOOR) < 1e-9) & (np.linalg.norm(v[:, :2], axis=1) < 0.03)
    assert floor.any() and (n[floor, 2] > 0.9).all()  # the inner floor faces up, towards the cameras
    # an inside-out copy is turned back, and a closed convex box stays as it is
    f3, n3 = outward_normals(v, f[:, ::-1], views)
    assert np.array_equal(f3, f) and np.allclose(n3, n)
    box = _fine(trimesh.creation.box([0.06, 0.08, 0.1]))
    box.apply_translation([0, 0, 0.05])
    bv, bf = np.asarray(box.vertices), np.asarray(box.faces)
    assert np.array_equal(outward_normals(bv, bf, _views(box))[0], bf)
    assert np.array_equal(outward_normals(bv, bf[:, ::-1], _views(box))[0], bf)


def _disc(r, z, nz, rng, n):
    a, rr = rng.uniform(0, 2 * np.pi, n), r * np.sqrt(rng.uniform(0, 1, n))
    return np.c_[rr * np.cos(a), rr * np.sin(a), np.full(n, z)], np.tile([0.0, 0.0, nz], (n, 1))


def _wall(r, z0, z1, sign, rng, n):
    a, z = rng.uniform(0, 2 * np.pi, n), rng.uniform(z0, z1, n)
    return np.c_[r * np.cos(a), r * np.sin(a), z], sign * np.c_[np.cos(a), np.sin(a), np.zeros(n)]


def _ring(r0, r1, z, nz, rng, n):
    a, rr = rng.uniform(0, 2 * np.pi, n), np.sqrt(rng.uniform(r0 * r0, r1 * r1, n))
    return np.c_[rr * np.cos(a), rr * np.sin(a), np.full(n, z)], np.tile([0.0, 0.0, nz], (n, 1))


def test_the_turned_over_pass_of_a_cup_does_not_slide_onto_its_inner_floor():
    rng = np.random.default_rng(0)

    def band():  # a raised band round the middle, which both passes see: what fixes the height
        return [_wall(R_OUT + 0.004, 0.045, 0.055, 1, rng, 800), _ring(R_OUT, R_OUT + 0.004, 0.055, 1.0, rng, 600),
                _ring(R_OUT, R_OUT + 0.004, 0.045, -1.0, rng, 600)]

    first = [_wall(R_OUT, 0.006, H, 1, rng, 6000), _wall(R_IN, FLOOR, H, -1, rng, 5000),
             _disc(R_IN, FLOOR, 1.0, rng, 2500), *band()]  # outside, inside, inner floor (facing up)
    second = [_wall(R_OUT, 0.0, H - 0.006, 1, rng, 6000), _disc(R_OUT, 0.0, -1.0, rng, 3000), *band()]  # and bottom
    p0, n0 = (np.concatenate(x) for x in zip(*first, strict=True))
    p1, n1 = (np.concatenate(x) for x in zip(*second, strict=True))
    aligner = PartialScanAligner(p1, n1, p0, n0)
    lifted = np.eye(4)
    lifted[2, 3] = 0.002
    for start in (np.eye(4), lifted):
        T = aligner.refine(start).T
        assert abs(T[2, 3]) < 0.003, T[:3, 3]  # the plain ICP ends 7 mm up, bottom on floor
        assert np.degrees(np.arccos(np.clip(T[2, 2], -1, 1))) < 1.0
