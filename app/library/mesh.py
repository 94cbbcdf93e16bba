"""Mesh loading and model-point sampling for registration (method.md, "Object model").

Why a module of its own: the same loader serves registration, the library's lazy `.mesh` and
tests, and every user mistake a mesh can carry (missing file, unreadable format, no triangles,
millimetres instead of metres) is caught here with a message that says what to do.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError

log = logging.getLogger(__name__)

MESH_SUFFIXES = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")
VOXEL_LEAF_M = 0.007
"""Voxel leaf of the model points (method.md: 7 mm, about 1000 points for a household object)."""
MAX_POINTS = 2000
"""Cap on model points (method.md), applied by seeded random subsampling."""
MM_EXTENT_M = 2.0
"""A mesh whose bounding box is larger than this is taken to be in millimetres."""


@dataclass(frozen=True)
class SampledPoints:
    """Model points with outward normals and colours, plus what registration reports."""

    points: np.ndarray
    """(N, 3) float32 metres, object frame."""
    normals: np.ndarray
    """(N, 3) float32 unit outward normals."""
    colors: np.ndarray
    """(N, 3) float32 RGB in [0, 1]; zeros when the mesh has no colour."""
    has_color: bool
    color_source: str
    """'texture', 'material', 'vertex', 'face' or 'none'."""
    n_dense: int
    """Number of dense surface samples before the voxel filter."""
    flipped_normals: bool
    """True when the face winding pointed inwards and the normals were flipped."""


def load_mesh(path: str | Path, units: str = "m"):
    """Load an OBJ/PLY/GLB/... as one `trimesh.Trimesh` in metres, or raise an `AppError`.

    `units`: 'm' (default) or 'mm' (the vertices are scaled by 0.001). A mesh that looks like
    millimetres (extent > 2 m) while `units='m'` is refused with a message naming the flag,
    rather than silently converted: a wrong guess would break every later stage.
    """
    import trimesh

    path = Path(path)
    if units not in ("m", "mm"):
        raise AppError(f"units must be 'm' or 'mm', got {units!r}")
    if path.is_dir():
        raise AppError(f"{path} is a folder, not a mesh file; give the path of an OBJ, PLY or GLB file")
    if not path.is_file():
        raise AppError(f"mesh file {path} does not exist; give the path of an OBJ, PLY or GLB file")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise AppError(
            f"mesh file {path} has an unsupported extension {path.suffix!r}; use one of {', '.join(MESH_SUFFIXES)}"
        )
    try:
        with np.errstate(invalid="ignore"):  # trimesh casts NaN UVs of some files while merging
            loaded = trimesh.load(str(path), force="mesh", process=True)
    except Exception as e:  # trimesh raises many types for corrupt files
        raise AppError(f"cannot read mesh {path}: {type(e).__name__}: {e}; check the file is a valid mesh") from None
    if not isinstance(loaded, trimesh.Trimesh) or len(getattr(loaded, "faces", ())) == 0:
        _refuse_non_finite(path)
        raise AppError(f"mesh {path} has no triangles (a point cloud or an empty scene?); give a triangle mesh")
    mesh = loaded
    if not np.all(np.isfinite(mesh.vertices)):
        raise AppError(f"mesh {path} has non-finite vertex coordinates; repair or re-export it")
    if units == "mm":
        mesh.apply_scale(0.001)
    if not mesh.area > 1e-10:
        raise AppError(f"mesh {path} is degenerate (zero surface area); give a mesh with real triangles")
    extent = float(np.max(mesh.extents))
    if units == "m" and extent > MM_EXTENT_M:
        raise AppError(
            f"mesh {path} is {extent:.1f} units across, which looks like millimetres; "
            "pass --units mm (units='mm') to convert it, or scale it to metres"
        )
    return mesh


def _refuse_non_finite(path: Path) -> None:
    """trimesh's processing drops faces on NaN vertices, so a file whose only fault is a NaN
    reads as "no triangles"; the unprocessed vertices tell the real fault."""
    import trimesh

    try:
        with np.errstate(invalid="ignore"):
            raw = trimesh.load(str(path), force="mesh", process=False)
        bad = not np.all(np.isfinite(np.asarray(raw.vertices, dtype=np.float64)))
    except Exception:  # noqa: BLE001 - unreadable either way; the caller's message stands
        return
    if bad:
        raise AppError(f"mesh {path} has non-finite (NaN or infinite) vertex coordinates; repair or re-export it")


def _face_colors_and_kind(mesh, face_index: np.ndarray, bary: np.ndarray, uv_bary_ok: bool):
    """Colour (K, 3) float in [0, 1] for samples on `face_index` with barycentric `bary`."""
    import trimesh

    visual = mesh.visual
    kind = getattr(visual, "kind", None)
    if kind == "texture":
        material = getattr(visual, "material", None)
        image = None
        if material is not None:
            image = getattr(material, "image", None)
            if image is None:
                image = getattr(material, "baseColorTexture", None)
        uv = getattr(visual, "uv", None)
        if image is not None and uv is not None and len(uv) == len(mesh.vertices) and uv_bary_ok:
            tri_uv = uv[mesh.faces[face_index]]  # (K, 3, 2)
            uv_s = np.einsum("kj,kjc->kc", bary, tri_uv)
            rgba = trimesh.visual.uv_to_interpolated_color(uv_s, image)
            return rgba[:, :3].astype(np.float32) / 255.0, "texture"
        if material is not None:
            main = np.asarray(getattr(material, "main_color", [0, 0, 0, 255]), dtype=np.float32)
            return np.tile(main[:3] / 255.0, (len(face_index), 1)), "material"
        return None, "none"
    if kind == "vertex":
        vc = np.asarray(visual.vertex_colors, dtype=np.float32)[:, :3] / 255.0
        return np.einsum("kj,kjc->kc", bary, vc[mesh.faces[face_index]]), "vertex"
    if kind == "face":
        fc = np.asarray(visual.face_colors, dtype=np.float32)[:, :3] / 255.0
        return fc[face_index], "face"
    return None, "none"


def sample_model_points(
    mesh,
    seed: int = 0,
    leaf: float = VOXEL_LEAF_M,
    max_points: int = MAX_POINTS,
    samples_per_voxel: float = 20.0,
) -> SampledPoints:
    """Dense surface samples -> voxel filter (`leaf`) -> seeded cap at `max_points`.

    Normals are face normals (exact for flat faces; curved scans get smoothed by the voxel
    average), made outward: by the sign of the volume for a closed mesh, else by whether most
    normals point away from the centroid. Colours are sampled from the texture at the exact UV
    of each sample (or vertex / face colours); the voxel filter averages all three.
    """
    import open3d as o3d
    import trimesh

    area = float(mesh.area)
    n_dense = int(np.clip(samples_per_voxel * area / (leaf * leaf), 10_000, 300_000))
    pts, face_index = trimesh.sample.sample_surface(mesh, n_dense, seed=seed)
    tri = mesh.vertices[mesh.faces[face_index]]  # (K, 3, 3)
    bary = trimesh.triangles.points_to_barycentric(tri, pts)
    bary = np.clip(np.nan_to_num(bary), 0.0, 1.0)
    normals = np.asarray(mesh.face_normals, dtype=np.float64)[face_index]

    flipped = False
    if mesh.is_watertight:
        if mesh.volume < 0:
            normals = -normals
            flipped = True
    else:
        outward = np.mean(np.einsum("kc,kc->k", normals, pts - pts.mean(axis=0)) > 0)
        if outward < 0.3:
            normals = -normals
            flipped = True
    if flipped:
        log.info("face winding pointed inwards; flipped the model normals")

    colors, color_source = _face_colors_and_kind(mesh, face_index, bary, True)
    has_color = colors is not None
    if not has_color:
        colors = np.zeros_like(pts)

    pcd = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.ascontiguousarray(pts, dtype=np.float64)))
    pcd.normals = o3d.utility.Vector3dVector(np.ascontiguousarray(normals, dtype=np.float64))
    pcd.colors = o3d.utility.Vector3dVector(np.ascontiguousarray(np.clip(colors, 0, 1), dtype=np.float64))
    down = pcd.voxel_down_sample(leaf)
    p = np.asarray(down.points)
    n = np.asarray(down.normals)
    c = np.asarray(down.colors)
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    keep = norm[:, 0] > 1e-6  # a voxel straddling two sides of a thin wall can cancel out
    p, n, c = p[keep], n[keep] / norm[keep], c[keep]
    if len(p) > max_points:
        idx = np.sort(np.random.default_rng(seed).choice(len(p), max_points, replace=False))
        p, n, c = p[idx], n[idx], c[idx]
    if len(p) < 3:
        raise AppError(
            f"the mesh yields only {len(p)} model points at a {leaf * 1000:.0f} mm voxel; "
            "is it in metres? (pass --units mm for millimetres)"
        )
    return SampledPoints(
        points=p.astype(np.float32),
        normals=n.astype(np.float32),
        colors=c.astype(np.float32),
        has_color=has_color,
        color_source=color_source,
        n_dense=n_dense,
        flipped_normals=flipped,
    )


def mesh_diameter(mesh) -> float:
    """Largest distance between two vertices, over the convex hull's vertices (same maximum)."""
    from scipy.spatial.distance import cdist

    verts = np.asarray(mesh.vertices, dtype=np.float64)
    try:
        hull = mesh.convex_hull
        cand = np.asarray(hull.vertices, dtype=np.float64)
        if len(cand) < 2:
            cand = verts
    except Exception:  # flat or degenerate input: qhull fails; fall back to all vertices
        cand = verts
    best = 0.0
    for i in range(0, len(cand), 2048):  # chunks keep memory flat for big hulls
        best = max(best, float(cdist(cand[i : i + 2048], cand).max()))
    return best
