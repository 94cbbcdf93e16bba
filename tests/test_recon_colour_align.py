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


def _turned_over() -> np.ndarray:
    """Upside down (half a turn about x), turned a little about the vertical."""
    flip = trimesh.transformations.rotation_matrix(np.pi, [1, 0, 0])
    flip[2, 3] = SIZE[2]
    return trimesh.transformations.rotation_matrix(0.5, [0, 0, 1]) @ flip


def _passes(root: Path, mesh) -> list[Path]:
    return [write_synthetic_scan(root / "standing", mesh, SPEC, n_frames=10, seed=5, supersample=1),
            write_synthetic_scan(root / "over", mesh, SPEC, n_frames=10, seed=6, supersample=1,
                                 T_world_obj=_turned_over())]


def _error(T) -> tuple[float, float]:
    """(deg, mm) of the flipped pass's alignment `T` from the truth: pass 0's board-up frame is
    the object's frame, pass 1 holds the object at `_turned_over()`."""
    T_gt = np.linalg.inv(_turned_over())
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
