"""Quality of a reconstruction against the true mesh: Chamfer distances and colour error.

Both meshes are compared in the board-up frame (the reconstruction's frame comes from the
estimated board poses, so camera pose errors are included). The true mesh's bottom (within
`bottom_mm` of the board) is left out of the completeness direction: it stands on the board and
no camera sees it.
"""

from __future__ import annotations

import numpy as np

from reconstruction.synthetic import surface_colours


def _scene(vertices, faces):
    import open3d as o3d

    s = o3d.t.geometry.RaycastingScene()
    s.add_triangles(np.asarray(vertices, np.float32), np.asarray(faces, np.uint32))
    return s


def sample_surface(vertices, faces, n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(points (n, 3), face ids (n,), barycentrics (n, 3)) uniformly by area."""
    rng = np.random.default_rng(seed)
    tri = vertices[faces]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    fid = rng.choice(len(faces), n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    bary = np.stack([1 - s, s * (1 - r2), s * r2], 1)
    return np.einsum("nk,nkj->nj", bary, tri[fid]), fid, bary


def reconstruction_errors(rec_v, rec_f, rec_c, true_mesh, n: int = 20000, bottom_mm: float = 3.0,
                          seed: int = 0) -> dict:
    """Chamfer (mm, both directions) and colour error (0-255 RGB) of a reconstruction.

    rec_v/rec_f/rec_c: the reconstruction in the board-up frame (colours 0-1 per vertex);
    true_mesh: a trimesh in the same frame (texture or vertex colours).
    """
    tv = np.asarray(true_mesh.vertices, np.float64)
    tf = np.asarray(true_mesh.faces, np.int64)
    p_rec, fid, bary = sample_surface(rec_v, rec_f, n, seed)
    p_true, _, _ = sample_surface(tv, tf, n, seed + 1)
    p_true = p_true[p_true[:, 2] > bottom_mm / 1000.0]
    true_scene, rec_scene = _scene(tv, tf), _scene(rec_v, rec_f)
    acc = true_scene.compute_distance(p_rec.astype(np.float32), nthreads=1).numpy() * 1000
    comp = rec_scene.compute_distance(p_true.astype(np.float32), nthreads=1).numpy() * 1000
    ans = true_scene.compute_closest_points(p_rec.astype(np.float32), nthreads=1)
    pid = ans["primitive_ids"].numpy().astype(np.int64)
    uv = ans["primitive_uvs"].numpy()
    tb = np.stack([1 - uv.sum(1), uv[:, 0], uv[:, 1]], 1)
    true_col = surface_colours(true_mesh, pid, tb)
    rec_col = np.einsum("nk,nkj->nj", bary, rec_c[rec_f[fid]]) * 255
    near = acc < 2.0  # colour is compared where the geometry agrees
    cerr = np.abs(rec_col - true_col)[near]
    # Shading in the images darkens the fused colours by a global factor; the gain-corrected
    # error (one least-squares gain) separates that from texture errors.
    rc, tc = rec_col[near], true_col[near]
    gain = float((rc * tc).sum() / max((rc * rc).sum(), 1e-9))
    cerr_gain = np.abs(np.clip(rc * gain, 0, 255) - tc)
    return {
        "chamfer_rec_to_true_mm": {"mean": float(acc.mean()), "median": float(np.median(acc)),
                                   "p95": float(np.percentile(acc, 95))},
        "chamfer_true_to_rec_mm": {"mean": float(comp.mean()), "median": float(np.median(comp)),
                                   "p95": float(np.percentile(comp, 95))},
        "chamfer_mm": float((acc.mean() + comp.mean()) / 2),
        "colour_mae_rgb": float(cerr.mean()) if len(cerr) else None,
        "colour_mae_rgb_gain_corrected": float(cerr_gain.mean()) if len(cerr_gain) else None,
        "colour_gain": gain,
        "colour_bias_rgb": (rec_col[near] - true_col[near]).mean(0).tolist() if near.any() else None,
    }
