"""From the fused TSDF mesh to a clean, textured object mesh in its own frame.

Steps (all in the board-up frame, z up, board plane z = 0): crop to the board area above
`z_cut` (removes the board), keep the largest connected component, smooth (Taubin), drop the
bottom boundary onto the board plane (the part of the object below the cut stands on the
board), fill small holes, close the bottom on the board plane where walls meet it (left open
where the underside was never seen), simplify by quadric decimation, compute outward normals,
move the origin to the bottom centre.
Texture: a per-triangle atlas (two triangles per square cell, one-texel inset so bilinear
lookups never bleed into a neighbour), each texel coloured at its own position: from the frames
where the scan gives them (`bake_texture`'s `texel_colours`), else from the dense mesh's
interpolated vertex colours.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_bytes, atomic_write_text
from app.geometry.depth import project


@dataclass
class ObjectMesh:
    """A cleaned mesh in the object frame (origin bottom centre, z up, metres)."""

    vertices: np.ndarray
    """(V, 3) float64."""
    faces: np.ndarray
    """(F, 3) int64."""
    vertex_colors: np.ndarray
    """(V, 3) float64 in [0, 1]."""
    vertex_normals: np.ndarray
    """(V, 3) unit, outward."""
    T_up_obj: np.ndarray
    """(4, 4) pose of the object frame in the board-up frame."""
    face_uv: np.ndarray | None = None
    """(F, 3, 2) texture coordinates per face corner (OBJ convention, v = 0 at the bottom)."""
    texture: np.ndarray | None = None
    """(H, W, 3) uint8 RGB texture map."""


def mesh_in_frame(mesh: ObjectMesh, T_new_obj: np.ndarray) -> ObjectMesh:
    """The same mesh with its coordinates in another frame: `T_new_obj` maps the mesh's object
    frame into the new one (e.g. a scan's `T_true_scan`); colours, faces and texture unchanged."""
    from dataclasses import replace

    T = np.asarray(T_new_obj, dtype=np.float64)
    return replace(mesh, vertices=mesh.vertices @ T[:3, :3].T + T[:3, 3], vertex_normals=mesh.vertex_normals @ T[:3, :3].T,
                   T_up_obj=mesh.T_up_obj @ np.linalg.inv(T))


def _legacy(v, f, c=None):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(v, np.float64)),
                                  o3d.utility.Vector3iVector(np.asarray(f, np.int32)))
    if c is not None and len(c):
        m.vertex_colors = o3d.utility.Vector3dVector(np.asarray(c, np.float64))
    return m


def _arrays(m):
    return (np.asarray(m.vertices).copy(), np.asarray(m.triangles).astype(np.int64).copy(),
            np.asarray(m.vertex_colors).copy() if m.has_vertex_colors() else None)


def crop_above_board(v, f, c, board_half: np.ndarray, z_cut: float):
    """Keep faces whose three vertices lie above z_cut and inside the board area."""
    inside = (v[:, 2] > z_cut) & (np.abs(v[:, 0]) < board_half[0]) & (np.abs(v[:, 1]) < board_half[1])
    keep = inside[f].all(axis=1)
    f = f[keep]
    used = np.unique(f)
    remap = np.full(len(v), -1, np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f], (c[used] if c is not None and len(c) else c)


def largest_component(v, f, c):
    m = _legacy(v, f, c)
    labels, counts, _ = m.cluster_connected_triangles()
    labels = np.asarray(labels)
    if not len(labels):
        return v, f, c
    big = int(np.argmax(np.asarray(counts)))
    m.remove_triangles_by_mask(labels != big)
    m.remove_unreferenced_vertices()
    return _arrays(m)


def boundary_vertices(f: np.ndarray) -> np.ndarray:
    """Indices of vertices on edges used by exactly one face."""
    e = np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1)
    uniq, cnt = np.unique(e, axis=0, return_counts=True)
    return np.unique(uniq[cnt == 1])


def clean_mesh(v: np.ndarray, f: np.ndarray, c: np.ndarray, board_half: np.ndarray,
               z_cut: float = 0.003, voxel: float = 0.002, target_faces: int = 20000,
               hole_size: float = 0.01, smooth_iterations: int = 0, views=None, crop_z: float | None = None):
    """The steps of the module docstring except the texture; returns (v, f, c, normals).
    `views`: the frames the mesh was fused from, for `outward_normals`. `crop_z` (default
    `z_cut`): the height of the crop, apart from where the open rim is closed (`z_cut`): a scan
    whose later pass saw the bottom keeps what lies between.

    Raises AppError when nothing is left after the crop (an empty crop).
    """

    if not len(f):
        raise AppError("empty crop: the fused volume holds no surface; check that the object is on "
                       "the board, the depth_scale and the --max-height")
    v, f, c = crop_above_board(v, f, c, board_half, z_cut if crop_z is None else crop_z)
    if len(f) < 20:
        raise AppError(f"empty crop: nothing stands more than {z_cut * 1000:.0f} mm above the board "
                       "inside the board area; put the object on the board and check the board sizes")
    v, f, c = largest_component(v, f, c)
    # The bottom rim (boundary vertices just above the cut) continues down to the board.
    b = boundary_vertices(f)
    rim = b[v[b, 2] < z_cut + 2.5 * voxel]
    if smooth_iterations:
        v = smooth_surface(v, f, smooth_iterations)
    v[rim, 2] = 0.0
    v, f, c = fill_small_holes(v, f, c, hole_size)
    if stands_on_walls(v, f, rim, z_cut + 2.5 * voxel):
        v, f, c = add_board_cap(v, f, c, rim)
    m = _legacy(v, f, c)
    m.remove_duplicated_vertices()
    m.remove_degenerate_triangles()
    if len(m.triangles) > target_faces:
        m = m.simplify_quadric_decimation(target_number_of_triangles=int(target_faces))
        m.remove_unreferenced_vertices()
        m.remove_degenerate_triangles()
    v, f, c = _arrays(m)
    f, n = outward_normals(v, f, views)
    return v, f, c, n


def outward_normals(v: np.ndarray, f: np.ndarray, views=None, depth_tol: float = 0.002) -> tuple[np.ndarray, np.ndarray]:
    """(faces, vertex normals) with the winding turned outward where it pointed inward.

    Marching cubes on a TSDF (positive outside) winds outward already; the check guards the
    rest (a mesh from elsewhere, an inverted winding). With `views` ((depth in metres, K,
    T_cam_frame) of the frames the surface was fused from): a surface faces the cameras that saw
    it, so the winding is turned when fewer than half of the (vertex, camera) pairs where the
    camera's depth shows the vertex (within `depth_tol`, under a thin wall's thickness, so that
    the wall's far side does not count as shown) have the camera in front. Without: most
    normals must point away from the centroid, which an open, hollow surface fails: a mug seen
    from above shows more of its inside, whose outward normals face the centroid, than of its
    outside (its first pass came out inside-out, and its alignment slid 7 mm:
    docs/notes/reconstruction.md, twenty-fifth session).
    """
    m = _legacy(v, f)
    m.compute_vertex_normals()
    n = np.asarray(m.vertex_normals).copy()
    seen = facing = 0
    for depth, K, T in views or ():
        X = v @ T[:3, :3].T + T[:3, 3]
        z = X[:, 2]
        idx = np.flatnonzero(z > 1e-6)
        u, w = np.round(project(X[idx], K)).astype(np.int64).T
        inside = (u >= 0) & (u < depth.shape[1]) & (w >= 0) & (w < depth.shape[0])
        idx, u, w = idx[inside], u[inside], w[inside]
        shown = np.abs(depth[w, u] - z[idx]) < depth_tol
        idx = idx[shown]
        seen += len(idx)
        facing += int((np.einsum("ij,ij->i", n[idx] @ T[:3, :3].T, -X[idx]) > 0).sum())  # n . (camera - v)
    inward = facing < 0.5 * seen if seen else bool(np.mean(np.sum((v - v.mean(0)) * n, axis=1)) < 0)
    if inward:
        return f[:, ::-1].copy(), -n
    return f, n


def stands_on_walls(v: np.ndarray, f: np.ndarray, rim: np.ndarray, band: float, max_nz: float = 0.3) -> bool:
    """True when the surface meets the board in walls: the bottom is then the board-plane
    footprint inside the rim, a real surface (box, can, bottle), and is closed there.

    Otherwise (the lowest surface seen faces down and ends above the board, like a duck's belly
    curving away under it) the bottom was never seen and is left open rather than faked: a
    flat cap there would lie centimetres off the true underside. `rim`: boundary vertices
    within `band` of the board; the walls are the vertices below `band`, whose mean |n_z|
    must stay under `max_nz`.
    """
    if len(rim) < 3:
        return False
    _, n = outward_normals(v, f)
    low = v[:, 2] < band
    return bool(low.any() and np.abs(n[low, 2]).mean() < max_nz)


def add_board_cap(v, f, c, rim: np.ndarray):
    """The mesh plus a flat bottom on the board plane: the convex hull of the rim's footprint,
    a fan facing down (-z), its colours those of the nearest rim vertices.

    Its own vertices, not welded to the rim: the rim of a scan is ragged (holes in the lowest
    wall reach into it), so closing the rim loop itself would fan across the walls; the model
    points sampled from the surface do not need the cap welded.
    """
    from scipy.spatial import ConvexHull, QhullError

    xy = v[rim, :2]
    try:
        hull = xy[ConvexHull(xy).vertices]  # counter-clockwise seen from +z
    except QhullError:
        return v, f, c
    centre = hull.mean(0)
    ring = np.concatenate([np.c_[hull, np.zeros(len(hull))], [[centre[0], centre[1], 0.0]]])
    k, n0 = len(hull), len(v)
    i = np.arange(k)
    fan = np.stack([np.full(k, n0 + k), n0 + (i + 1) % k, n0 + i], 1)
    if c is not None and len(c):
        near = rim[np.argmin(np.linalg.norm(ring[:, None, :2] - xy[None], axis=2), axis=1)]
        c = np.concatenate([c, c[near]])
    return np.concatenate([v, ring]), np.concatenate([f, fan]), c


def smooth_surface(v: np.ndarray, f: np.ndarray, iterations: int) -> np.ndarray:
    """Vertices after Open3D's Taubin filter (positions only; colours and faces untouched).

    The fused surface carries the depth noise as millimetre bumps, which turn the normals that
    PPF pairs and the scorer's normal channel read; Taubin's alternating shrink / inflate steps
    remove them without the shrinkage of plain Laplacian smoothing, so the shape stays.
    """
    import open3d as o3d

    m = _legacy(v, f).filter_smooth_taubin(number_of_iterations=int(iterations),
                                           filter_scope=o3d.geometry.FilterScope.Vertex)
    return np.asarray(m.vertices).copy()


def fill_small_holes(v, f, c, hole_size: float = 0.01):
    """Close boundary loops smaller than `hole_size` (bounding-box diagonal) with a fan.

    Each hole gets one new vertex at its centroid (mean colour); the new triangles take the
    reverse of the boundary edge's direction in its face, so orientation stays consistent.
    (Open3D 0.20's tensor `fill_holes` returned garbage coordinates here, hence our own.)
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = np.sort(directed, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    bnd = directed[cnt[inv.reshape(-1)] == 1]
    if not len(bnd):
        return v, f, c
    n = len(v)
    g = coo_matrix((np.ones(len(bnd)), (bnd[:, 0], bnd[:, 1])), shape=(n, n))
    _, label = connected_components(g, directed=False)
    comp = label[bnd[:, 0]]
    ids, comp = np.unique(comp, return_inverse=True)
    k = len(ids)
    lo = np.full((k, 3), np.inf)
    hi = np.full((k, 3), -np.inf)
    np.minimum.at(lo, comp, v[bnd[:, 0]])
    np.maximum.at(hi, comp, v[bnd[:, 0]])
    small = np.linalg.norm(hi - lo, axis=1) < hole_size
    if not small.any():
        return v, f, c
    sums = np.zeros((k, 3))
    np.add.at(sums, comp, v[bnd[:, 0]])
    counts = np.bincount(comp, minlength=k)
    new_index = np.full(k, -1)
    new_index[small] = n + np.arange(small.sum())
    v = np.concatenate([v, (sums / counts[:, None])[small]])
    if c is not None and len(c):
        csum = np.zeros((k, c.shape[1]))
        np.add.at(csum, comp, c[bnd[:, 0]])
        c = np.concatenate([c, (csum / counts[:, None])[small]])
    sel = small[comp]
    fan = np.stack([bnd[sel, 1], bnd[sel, 0], new_index[comp[sel]]], axis=1)
    return v, np.concatenate([f, fan]), c


def to_object_frame(v: np.ndarray) -> np.ndarray:
    """T_up_obj: origin at the centre of the x/y bounding box, on the board plane (z = 0)."""
    lo, hi = v.min(0), v.max(0)
    T = np.eye(4)
    T[:2, 3] = (lo[:2] + hi[:2]) / 2
    return T


def bake_texture(v, f, dense_v, dense_f, dense_c, cell: int = 8, texel_colours=None):
    """(face_uv (F, 3, 2), texture (H, W, 3) uint8) baked from the dense coloured mesh.

    `texel_colours(points, normals, fallback) -> colours` (0-1), when given, colours each texel
    from its own position and its face's normal (the scan passes the frames' colours): the dense
    mesh's vertices lie a voxel (2 mm) apart, and interpolating their colours smears a print
    stroke of 2-3 mm into its background. The dense mesh's colour is the fallback where no
    frame shows a texel.
    Vectorised: every cell shares one texel layout, so texel -> barycentric is computed once
    and the 3D texel positions of all faces come from one einsum.
    """
    import open3d as o3d

    F = len(f)
    cells = (F + 1) // 2
    ncol = int(np.ceil(np.sqrt(cells)))
    nrow = int(np.ceil(cells / ncol))
    H, W = nrow * cell, ncol * cell
    e = 1.0 / cell  # one-texel inset
    a, b = np.meshgrid((np.arange(cell) + 0.5) / cell, (np.arange(cell) + 0.5) / cell)
    a, b = (a.ravel() - e) / (1 - 2 * e), (b.ravel() - e) / (1 - 2 * e)
    lower = a + b <= 1.0
    bary_lo = np.stack([1 - a - b, a, b], 1)
    bary_up = np.stack([a + b - 1, 1 - a, 1 - b], 1)
    bary = np.where(lower[:, None], bary_lo, bary_up)
    bary = np.clip(bary, 0, None)
    bary /= bary.sum(1, keepdims=True)
    # Face k sits in cell k // 2; even faces take the lower-left half, odd ones the upper-right.
    k = np.arange(F)
    cidx = k // 2
    cx, cy = (cidx % ncol) * cell, (cidx // ncol) * cell
    corner_lo = np.array([[0, 0], [1, 0], [0, 1]], np.float64)
    corner_up = np.array([[1, 1], [0, 1], [1, 0]], np.float64)
    corners = np.where((k % 2 == 0)[:, None, None], corner_lo, corner_up)  # (F, 3, 2)
    px = np.stack([cx, cy], 1)[:, None, :] + (e + (1 - 2 * e) * corners) * cell
    face_uv = np.stack([px[..., 0] / W, 1.0 - px[..., 1] / H], axis=-1)
    # Texel positions: for the faces owning each texel of each cell.
    texel_face = np.where(lower[None, :], (2 * np.arange(cells))[:, None],
                          np.minimum(2 * np.arange(cells) + 1, F - 1)[:, None])  # (cells, cell*cell)
    pts = np.einsum("tk,ctki->cti", bary, v[f[texel_face]])
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(dense_v.astype(np.float32), dense_f.astype(np.uint32))
    ans = scene.compute_closest_points(pts.reshape(-1, 3).astype(np.float32), nthreads=1)
    pid = ans["primitive_ids"].numpy().astype(np.int64)
    uv = ans["primitive_uvs"].numpy()
    wb = np.stack([1 - uv.sum(1), uv[:, 0], uv[:, 1]], 1)
    col = np.einsum("nk,nkj->nj", wb, dense_c[dense_f[pid]])
    if texel_colours is not None:
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
        fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
        col = texel_colours(pts.reshape(-1, 3), fn[texel_face.ravel()], col)
    tex = np.zeros((H, W, 3), np.uint8)
    tex_cells = np.clip(np.round(col * 255), 0, 255).astype(np.uint8).reshape(cells, cell, cell, 3)
    ccx, ccy = (np.arange(cells) % ncol), (np.arange(cells) // ncol)
    tex.reshape(nrow, cell, ncol, cell, 3)[ccy, :, ccx, :, :] = tex_cells
    return face_uv, tex


def write_obj(path: Path, mesh: ObjectMesh, texture_name: str = "mesh_texture.png") -> None:
    """Write OBJ + MTL + PNG (the texture) next to each other, atomically each."""
    import cv2

    path = Path(path)
    mtl_name = path.with_suffix(".mtl").name
    lines = [f"# ZePHyR scan: metres, object frame (origin bottom centre, z up)\nmtllib {mtl_name}\n"]
    lines.append("".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in mesh.vertices))
    lines.append("".join(f"vn {x:.5f} {y:.5f} {z:.5f}\n" for x, y, z in mesh.vertex_normals))
    has_tex = mesh.face_uv is not None and mesh.texture is not None
    if has_tex:
        lines.append("".join(f"vt {u:.6f} {w:.6f}\n" for u, w in mesh.face_uv.reshape(-1, 2)))
    lines.append("usemtl material0\n")
    fv = mesh.faces + 1
    if has_tex:
        ft = np.arange(1, 3 * len(mesh.faces) + 1).reshape(-1, 3)
        lines.append("".join(f"f {a}/{ta}/{a} {b}/{tb}/{b} {c}/{tc}/{c}\n"
                             for (a, b, c), (ta, tb, tc) in zip(fv.tolist(), ft.tolist(), strict=False)))
    else:
        lines.append("".join(f"f {a}//{a} {b}//{b} {c}//{c}\n" for a, b, c in fv.tolist()))
    mtl = "newmtl material0\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nd 1\nillum 1\n"
    if has_tex:
        mtl += f"map_Kd {texture_name}\n"
        ok, png = cv2.imencode(".png", cv2.cvtColor(mesh.texture, cv2.COLOR_RGB2BGR))
        atomic_write_bytes(path.parent / texture_name, png.tobytes())
    atomic_write_text(path.with_suffix(".mtl"), mtl)
    atomic_write_text(path, "".join(lines))


def write_ply(path: Path, mesh: ObjectMesh) -> None:
    """Binary PLY with vertex colours and normals (what `register` reads best)."""
    import trimesh

    colours = np.concatenate([np.clip(np.round(mesh.vertex_colors * 255), 0, 255),
                              np.full((len(mesh.vertices), 1), 255)], 1).astype(np.uint8)
    tm = trimesh.Trimesh(mesh.vertices, mesh.faces, vertex_normals=mesh.vertex_normals,
                         vertex_colors=colours, process=False)
    atomic_write_bytes(path, tm.export(file_type="ply"))
