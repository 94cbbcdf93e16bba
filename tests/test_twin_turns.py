"""Twin turns (`app.estimation.turns`): a model whose half turns put its surface nearly, not
exactly, back onto itself (a scanned box) gets them; the colour chooses among them only where
depth does not speak against the turn, so a slightly tapered box painted the other way round is
not turned end for end by its colours alone."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from _objects import box_on_plane, on_plane, textured_box
from scipy.spatial.transform import Rotation

from app.core.types import ObjectModel
from app.estimation.turns import (
    balanced_colour_residual,
    choose_turn,
    choose_twin_turn,
    shape_turns,
    turn_candidates,
    twin_turns,
)
from app.geometry.depth_render import DepthRenderer
from app.geometry.transforms import make_T
from app.hypotheses.icp import refine_pose
from app.library.mesh import mesh_diameter, sample_model_points
from app.scoring.features import prepare_observation
from app.sim.procedural import generate
from app.studies.hypothesis_scenes import object_model_from_mesh

EXTENTS = (0.10, 0.06, 0.05)
TAPER = 0.05


def tapered_box(taper: float = TAPER, red_at_narrow_end: bool = True) -> trimesh.Trimesh:
    """A box narrowing along x by `taper` (the +x end), one end red, the other blue."""
    mesh = trimesh.creation.box(extents=EXTENTS)
    for _ in range(4):
        mesh = mesh.subdivide()
    v = mesh.vertices.copy()
    s = 1 - taper * (v[:, 0] / EXTENTS[0] + 0.5)
    v[:, 1] *= s
    v[:, 2] *= s
    mesh = trimesh.Trimesh(v, mesh.faces, process=False)
    colours = np.tile([160.0, 160.0, 160.0], (len(v), 1))
    narrow, wide = v[:, 0] > 0.02, v[:, 0] < -0.02
    if not red_at_narrow_end:
        narrow, wide = wide, narrow
    colours[narrow], colours[wide] = (210, 40, 40), (40, 60, 220)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.c_[colours, np.full(len(v), 255)].astype(np.uint8))
    return mesh


def model_of(mesh: trimesh.Trimesh, name: str) -> ObjectModel:
    sp = sample_model_points(mesh, seed=0)
    return ObjectModel(name, sp.points, sp.normals, sp.colors, mesh_diameter(mesh))


def _angle(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)))


def test_a_nearly_symmetric_box_has_twin_turns_and_exact_or_no_symmetry_none():
    tapered = model_of(tapered_box(), "tapered")
    assert len(shape_turns(tapered.points, tapered.normals)) == 0  # its halves differ
    twins = twin_turns(tapered.points, tapered.normals)
    assert twins.shape == (3, 4, 4)  # its three half turns
    assert all(abs(_angle(t, np.eye(4)) - 180.0) < 1.0 for t in twins)
    box = model_of(trimesh.creation.box(extents=EXTENTS), "box")
    assert len(shape_turns(box.points, box.normals)) == 3 and len(twin_turns(box.points, box.normals)) == 0
    blob = object_model_from_mesh(generate("blob", seed=1).mesh, "blob")
    mug = object_model_from_mesh(generate("mug", seed=3, style="plain").mesh, "mug")
    for m in (blob, mug):  # a blob: nothing; a mug: its near turns instead
        assert len(twin_turns(m.points, m.normals)) == 0


def test_the_colour_takes_a_twin_that_depth_cannot_tell_apart():
    frame, model, T = box_on_plane()
    turns = shape_turns(model.points, model.normals)  # the box's exact half turns, as twins
    renderer = DepthRenderer.from_trimesh(textured_box())
    obs = prepare_observation(frame)
    for k in range(len(turns)):
        start = T @ turns[k]
        j, kept = choose_twin_turn(obs, frame.depth, model, renderer, start, turns)
        assert j > 0 and _angle(kept, T) < 1.0
    j, kept = choose_twin_turn(obs, frame.depth, model, renderer, T, turns)
    assert j == 0  # a right pose stays


@pytest.mark.parametrize("yaw", [25.0, 70.0])
def test_depth_keeps_a_right_pose_whose_twin_only_the_colours_prefer(yaw):
    """The observed box is painted the other way round (red at its wide end): by colour alone its
    half turn end for end looks right, by depth it puts the narrow end where the wide end is."""
    model = model_of(tapered_box(), "tapered")
    T_world_obj = make_T(Rotation.from_euler("z", yaw, degrees=True).as_matrix(), [0.0, 0.0, 0.0])
    frame, _, T = on_plane(tapered_box(red_at_narrow_end=False), "tapered", T_world_obj, -EXTENTS[2] / 2,
                           (0.25, -0.15, 0.2), (150, 150, 150), 200, 150)
    twins = twin_turns(model.points, model.normals)
    obs = prepare_observation(frame)
    j_colour, by_colour = choose_turn(obs, model, T, twins)
    assert j_colour > 0 and _angle(by_colour, T) > 170  # the colours alone turn it end for end
    j, kept = choose_twin_turn(obs, frame.depth, model, DepthRenderer.from_trimesh(tapered_box()), T, twins)
    assert j == 0 and np.allclose(kept, T)
    assert len(turn_candidates(T, twins)) == 4




def test_a_twin_off_by_millimetres_is_refined_before_depth_judges_it():
    """A scanned twin is not an exact turn: from a wrong pose that fits the surface, the twin
    lands a few millimetres off the truth. Judged as it lands, it explains less depth than the
    wrong pose and the colour is not asked; refined first (ICP), it is, and wins."""
    frame, model, T = box_on_plane()
    half = shape_turns(model.points, model.normals)[:1]
    twin = half @ make_T(np.eye(3), [0.006, -0.004, 0.0])[None]  # the half turn, 7 mm off
    renderer = DepthRenderer.from_trimesh(textured_box())
    obs = prepare_observation(frame)
    start = T @ half[0]  # the box turned half way: the same surface, the wrong print

    def icp(t):
        res = refine_pose(frame, model, t)
        return res.T_cam_obj if res.converged else t

    j, _ = choose_twin_turn(obs, frame.depth, model, renderer, start, twin)
    assert j == 0  # 7 mm off, the twin explains less than the wrong pose
    j, kept = choose_twin_turn(obs, frame.depth, model, renderer, start, twin, refine=icp)
    assert j == 1 and _angle(kept, T) < 1.0 and np.linalg.norm(kept[:3, 3] - T[:3, 3]) < 2e-3


def striped_box() -> trimesh.Trimesh:
    """A box painted in 8 mm stripes across its length in an order that its half turns about
    the short axes reverse (the half turn about the long axis keeps every stripe)."""
    mesh = trimesh.creation.box(extents=EXTENTS)
    for _ in range(6):
        mesh = mesh.subdivide()
    v = mesh.vertices
    order = np.array([0, 1, 2, 0, 2, 1, 1, 0, 2, 2, 0, 1, 0])
    paint = np.array([[220, 40, 40], [40, 200, 60], [40, 60, 220]], float)
    colours = paint[order[np.clip(np.floor((v[:, 0] + EXTENTS[0] / 2) / 0.008).astype(int), 0, 12)]]
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.c_[colours, np.full(len(v), 255)].astype(np.uint8))
    return mesh


def test_the_colour_test_survives_a_colour_image_two_pixels_off_its_depth():
    """A structured-light camera registers colour to depth to 1-3 px; two pixels off, the
    nearest pixel's stripes favour the box end for end, the 3 x 3 pixels about each point keep
    a right turn, and wherever the nearest pixel chose right the window does too."""
    from app.core.types import RGBDFrame

    pose = make_T(Rotation.from_euler("z", 30, degrees=True).as_matrix(), [0, 0, EXTENTS[2] / 2])
    frame, model, T = on_plane(striped_box(), "striped", pose, 0.0, (0.25, -0.25, 0.3), (128, 128, 128), 160, 120)
    turns = shape_turns(model.points, model.normals)
    cand = turn_candidates(T, turns)
    right = {0} | {j + 1 for j, S in enumerate(turns) if S[0, 0] > 0.99}  # and the turn about x
    assert len(turns) == 3 and len(right) == 2
    chosen = {}
    for shift in [(0, 0), (1, 1), (2, 0), (2, 2), (0, 2), (-2, 2)]:
        rgb = np.roll(frame.rgb, shift, axis=(1, 0))
        obs = prepare_observation(RGBDFrame(rgb, frame.depth, frame.camera))
        chosen[shift] = [int(np.argmin(balanced_colour_residual(obs, model, cand, window=w))) for w in (0, None)]  # None: the default window
    assert all(w1 in right for w0, w1 in chosen.values() if w0 in right)
    assert chosen[(2, 0)][0] not in right and chosen[(2, 0)][1] in right
    assert chosen[(2, 2)][0] not in right and chosen[(2, 2)][1] in right
