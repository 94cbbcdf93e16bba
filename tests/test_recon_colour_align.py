"""A two-sided scan of a shape with turned twins (a box): the colours choose the turn.

Turned back the way it came, the flipped pass of a box lies wholly on the upright pass's surface
(fitness 1.00) where the right pose leaves the underside where the upright pass could not look;
the geometric choice is the wrong twin, and the fused print mixes two turned copies. With an
asymmetric print `scan._turn_by_colour` picks the right turn; with an even colour the geometric
choice stays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import trimesh

from app.geometry.board import DEFAULT_BOARD, load_board
from reconstruction.evaluate import reconstruction_errors
from reconstruction.scan import ScanOptions, reconstruct
from reconstruction.synthetic import write_synthetic_scan

SPEC = load_board(DEFAULT_BOARD)
SIZE = (0.10, 0.06, 0.08)


def _box(printed: bool) -> trimesh.Trimesh:
    """A 10 x 6 x 8 cm box standing on its base; `printed`: colours that no half turn maps onto
    themselves (a hue ramp along x, another along z, a dark band on one long side), else an even
    orange."""
    m = trimesh.creation.box(extents=SIZE)
    m.apply_translation((0, 0, SIZE[2] / 2))
    m = m.subdivide_to_size(0.003)
    v = m.vertices
    if printed:
        x = (v[:, 0] + SIZE[0] / 2) / SIZE[0]
        z = v[:, 2] / SIZE[2]
        col = np.stack([0.15 + 0.8 * x, 0.15 + 0.7 * z, 0.9 - 0.6 * x], 1)
        band = (v[:, 1] > SIZE[1] / 2 - 1e-6) & (np.abs(z - 0.3) < 0.12)
        col[band] = (0.1, 0.1, 0.5)
    else:
        col = np.tile([0.85, 0.5, 0.2], (len(v), 1))
    m.visual.vertex_colors = np.clip(np.round(np.c_[col, np.ones(len(v))] * 255), 0, 255).astype(np.uint8)
    return m


def _turned_over(height: float = SIZE[2]) -> np.ndarray:
    """Upside down (half a turn about x), turned a little about the vertical."""
    flip = trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0])
    flip[2, 3] = height
    return trimesh.transformations.rotation_matrix(0.5, [0, 0, 1]) @ flip


def _bottle() -> trimesh.Trimesh:
    """A 7 cm wide, 12 cm tall cylinder, pink but for a label over 60 degrees of its side
    (stripes of blue and brown): most of its surface reads the same at any turn."""
    m = trimesh.creation.cylinder(radius=BOTTLE[0], height=BOTTLE[1], sections=96)
    m.apply_translation((0, 0, BOTTLE[1] / 2))
    m = m.subdivide_to_size(0.003)
    v = m.vertices
    ang = np.degrees(np.arctan2(v[:, 1], v[:, 0]))
    col = np.tile([0.85, 0.35, 0.55], (len(v), 1))
    label = (np.hypot(v[:, 0], v[:, 1]) > BOTTLE[0] - 1e-4) & (np.abs(ang) < 30) & (np.abs(v[:, 2] - 0.07) < 0.02)
    stripe = np.floor((ang + 90) / 6) % 2 == 0
    col[label & stripe] = (0.2, 0.3, 0.8)
    col[label & ~stripe] = (0.6, 0.4, 0.1)
    m.visual.vertex_colors = np.clip(np.round(np.c_[col, np.ones(len(v))] * 255), 0, 255).astype(np.uint8)
    return m


BOTTLE = (0.035, 0.12)


def _passes(root: Path, mesh, height: float = SIZE[2]) -> list[Path]:
    return [write_synthetic_scan(root / "standing", mesh, SPEC, n_frames=10, seed=5, supersample=1),
            write_synthetic_scan(root / "over", mesh, SPEC, n_frames=10, seed=6, supersample=1,
                                 T_world_obj=_turned_over(height))]


def _error(T, height: float = SIZE[2]) -> tuple[float, float]:
    """(deg, mm) of the flipped pass's alignment `T` from the truth: pass 0's board-up frame is
    the object's frame, pass 1 holds the object at `_turned_over()`."""
    T_gt = np.linalg.inv(_turned_over(height))
    T = np.asarray(T)
    c = (np.trace(T[:3, :3].T @ T_gt[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1)))), float(np.linalg.norm(T[:3, 3] - T_gt[:3, 3]) * 1000)


def _colour_mae(result, mesh) -> float:
    m = result.mesh
    return reconstruction_errors(m.vertices + m.T_up_obj[:3, 3], m.faces, m.vertex_colors, mesh)["colour_mae_rgb"]


def test_colours_choose_the_right_turn_of_a_printed_box(tmp_path):
    mesh = _box(printed=True)
    res = reconstruct(_passes(tmp_path, mesh), SPEC, ScanOptions(), progress=False)
    p = res.report["passes"][1]
    # the geometry alone: the wrong twin, fitting wholly (27.9 colour MAE fused so, 4.6 on the even box)
    assert p["fitness_geometric"] > 0.95 and _error(p["T_pass0_pass_geometric"])[0] > 90, p
    deg, mm = _error(p["T_pass0_pass"])
    assert p["turned_by_colour"] and deg < 3 and mm < 3, (deg, mm, p)
    assert p["colour_residual"] < 0.6 * p["colour_residual_geometric"]
    assert p["fitness"] >= 0.4 and p["seen_through"] <= 0.05  # the refusal rules still hold
    assert _colour_mae(res, mesh) < 12  # 6.2 measured


def test_an_even_colour_keeps_the_geometric_choice(tmp_path):
    res = reconstruct(_passes(tmp_path, _box(printed=False)), SPEC, ScanOptions(), progress=False)
    p = res.report["passes"][1]
    assert not p["turned_by_colour"] and "T_pass0_pass_geometric" not in p, p
    assert p["fitness"] > 0.95  # the geometric choice (the twin turned back; nothing tells it apart)


def test_a_narrow_label_turns_a_cylinder(tmp_path):
    """A can or bottle whose label covers a sixth of its side: the colours of the right pose
    beat the turned-back twin's by less than a wide print does, and the twin was kept (180 deg
    off) under the old 0.6 x rule. Its sides alone leave a slide along the axis free (7.6 mm
    after ICP from the rotation starts, taken out by `scan._rest_on_boards`; the turned-over
    starts now reach the pose unslid)."""
    res = reconstruct(_passes(tmp_path, _bottle(), BOTTLE[1]), SPEC, ScanOptions(), progress=False)
    p = res.report["passes"][1]
    assert p["turned_by_colour"], p
    assert _error(p["T_pass0_pass_geometric"], BOTTLE[1])[0] > 90, p
    deg, mm = _error(p["T_pass0_pass"], BOTTLE[1])
    assert deg < 5 and mm < 2, (deg, mm)


def _box_surface(rng, n=6000):
    """Points and outward normals on the 10 x 6 x 8 cm box standing at the origin (z up)."""
    m = trimesh.creation.box(extents=SIZE)
    m.apply_translation((0, 0, SIZE[2] / 2))
    p, f = trimesh.sample.sample_surface(m, n, seed=int(rng.integers(1 << 30)))
    return np.asarray(p), np.asarray(m.face_normals[f])


def test_a_slid_pass_rests_on_both_boards_and_nothing_moves_what_it_cannot_check():
    from reconstruction.align import PartialScanAligner
    from reconstruction.scan import _rest_on_boards

    rng = np.random.default_rng(0)
    opts = ScanOptions()
    above = 0.003 + 2 * opts.voxel_size  # what a pass keeps above its own board (`_partial_surface`)
    p0, n0 = _box_surface(rng)
    keep0 = p0[:, 2] > above
    T_true = _turned_over()  # pass 1 holds the box turned over: its frame sees it at T_true
    p1, n1 = _box_surface(rng)
    q1 = p1 @ T_true[:3, :3].T + T_true[:3, 3]
    m1 = n1 @ T_true[:3, :3].T
    keep1 = q1[:, 2] > above
    aligner = PartialScanAligner(q1[keep1], m1[keep1], p0[keep0], n0[keep0])

    def slid(s):
        T = np.linalg.inv(T_true)
        T[2, 3] += s
        return (aligner.evaluate(T), 0.0)

    (a, _), mm = _rest_on_boards(aligner, slid(0.008), q1[keep1], p0[keep0], lambda T: 0.0, opts)
    assert abs(mm + 8) < 0.7 and _error(a.T)[1] < 0.7, (mm, _error(a.T))
    (a, _), mm = _rest_on_boards(aligner, slid(0.001), q1[keep1], p0[keep0], lambda T: 0.0, opts)
    assert mm == 0.0  # within the noise of a contact: left to ICP
    # the later pass did not see the first one's contact (its underside cut away): they disagree
    unseen = keep1 & (q1[:, 2] < SIZE[2] - 0.01)
    (a, _), mm = _rest_on_boards(aligner, slid(0.008), q1[unseen], p0[keep0], lambda T: 0.0, opts)
    assert mm == 0.0
    # a move that the free space contradicts more is refused
    (a, _), mm = _rest_on_boards(aligner, slid(0.008), q1[keep1], p0[keep0], lambda T: 0.0 if T[2, 3] > 0.081 else 0.2,
                                 opts)
    assert mm == 0.0


def test_a_turned_over_smooth_shape_has_a_start_near_its_pose():
    """The flip starts (`PartialScanAligner.flip_starts`): a smooth, uneven blob standing, and
    turned over with its up axis 9 degrees off the first pass's down and turned 37 degrees about
    the vertical; each pass keeps what lies over 7 mm above its own board. One start lands on
    the true pose (on the simulated low-texture blob, none of the wide-step rotation starts did)."""
    from scipy.spatial.transform import Rotation

    from reconstruction.align import PartialScanAligner

    m = trimesh.creation.icosphere(subdivisions=4)
    v = m.vertices * [0.05, 0.035, 0.03]
    v = v + 0.006 * np.sin(40 * v[:, [1, 2, 0]]) * m.vertex_normals  # uneven, nothing symmetric
    m = trimesh.Trimesh(v, m.faces)
    m.apply_translation((0, 0, -m.vertices[:, 2].min()))
    M = np.eye(4)  # pass 0 -> pass 1: turned over, tilted, turned, moved, resting on its board
    M[:3, :3] = (Rotation.from_euler("z", 37, degrees=True) * Rotation.from_euler("x", 180 - 9, degrees=True)).as_matrix()
    M[:3, 3] = (0.01, -0.02, 0.0)
    M[2, 3] -= (m.vertices @ M[2, :3]).min()
    turned = m.copy()
    turned.apply_transform(M)
    p0, f0 = trimesh.sample.sample_surface(m, 8000, seed=1)
    p1, f1 = trimesh.sample.sample_surface(turned, 8000, seed=2)
    n0, n1 = m.face_normals[f0], turned.face_normals[f1]
    k0, k1 = p0[:, 2] > 0.007, p1[:, 2] > 0.007
    aligner = PartialScanAligner(p1[k1], n1[k1], p0[k0], n0[k0])
    T_true = np.linalg.inv(M)  # pass 1 -> pass 0
    errs = [_error_between(a.T, T_true) for a in aligner.flip_starts()]
    best = min(errs, key=lambda e: e[0] + e[1])
    assert best[0] < 2 and best[1] < 2, best


def _error_between(T, T_ref) -> tuple[float, float]:
    c = (np.trace(T[:3, :3].T @ T_ref[:3, :3]) - 1) / 2
    return float(np.degrees(np.arccos(np.clip(c, -1, 1)))), float(np.linalg.norm(T[:3, 3] - T_ref[:3, 3]) * 1000)
