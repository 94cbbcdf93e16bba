"""The shape turns are a group: a pose off by a turn of a turn (a labelled can flipped end over
end and turned about its axis) is brought back, and the oracle tells the flip from the truth
under the declared symmetries, which ADD-S cannot."""

import numpy as np
import trimesh
from _objects import on_plane
from scipy.spatial.transform import Rotation

from app.core.types import Symmetries
from app.estimation.turns import choose_turn, shape_turns, turn_candidates
from app.geometry.pose_error import add_under_symmetries, adds_distance
from app.geometry.transforms import make_T, transform_points
from app.library.mesh import sample_model_points
from app.library.symmetries import symmetry_transforms
from app.scoring.features import prepare_observation

RADIUS, HEIGHT = 0.033, 0.1


def labelled_can() -> trimesh.Trimesh:
    """A can whose label covers a quarter of its side, its top end blue and its bottom end
    yellow: no turn about its axis and no flip leaves it looking the same."""
    mesh = trimesh.creation.cylinder(radius=RADIUS, height=HEIGHT, sections=96)
    mesh = mesh.subdivide().subdivide()  # vertices down the side, for the vertex colours
    v = mesh.vertices
    angle = np.degrees(np.arctan2(v[:, 1], v[:, 0])) % 360
    colours = np.tile([200.0, 200.0, 200.0], (len(v), 1))
    colours[(angle < 90) & (np.abs(v[:, 2]) < HEIGHT / 2 - 1e-6)] = (210, 40, 40)
    colours[v[:, 2] > HEIGHT / 2 - 1e-6] = (40, 60, 220)
    colours[v[:, 2] < -HEIGHT / 2 + 1e-6] = (230, 210, 40)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=np.c_[colours, np.full(len(v), 255)].astype(np.uint8))
    return mesh


def can_scene(w: int = 200, h: int = 150):
    """(frame, model, T_cam_obj): the can lying on its side, seen from above at ~0.35 m so that
    its label and its top end are both in view."""
    R = Rotation.from_euler("zx", [35, 80], degrees=True).as_matrix()
    return on_plane(labelled_can(), "can", make_T(R, [0.0, 0.0, RADIUS]), 0.0, (0.22, -0.2, 0.18), (120, 120, 120), w, h)


def _angle(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A[:3, :3].T @ B[:3, :3]) - 1) / 2, -1, 1)))


def test_a_cans_turns_hold_every_flip_of_every_turn():
    _, model, _ = can_scene()
    turns = shape_turns(model.points, model.normals)
    assert len(turns) == 47  # 24 about the axis, each flipped end over end or not, less the identity
    R = turns[:, :3, :3]
    for a in R[::5]:  # closed: every product of two turns is a turn (or the identity)
        for b in R[::7]:
            p = a @ b
            assert np.allclose(p, np.eye(3), atol=1e-6) or min(_angle(p, q) for q in R) < 1e-3
    box = trimesh.creation.box(extents=(0.05, 0.08, 0.12))
    sp = sample_model_points(box, seed=0)
    assert len(shape_turns(sp.points, sp.normals)) == 3  # the half turns are a group already


def test_the_colour_test_undoes_a_flip_and_a_turn_together(monkeypatch):
    """The can flipped end over end about an axis 22.5 degrees from the points' principal axes
    and turned 90 degrees about its own axis: no single turn found undoes that (the flips found
    are about the principal axes), their products do, and the colour test takes it."""
    import app.estimation.turns as turns_module

    frame, model, T = can_scene()
    obs = prepare_observation(frame)
    c = model.points.mean(axis=0)
    _, axes = np.linalg.eigh(np.cov((model.points - c).T))
    axis = axes[:, 2]  # the tall can's own axis: the largest spread
    w = Rotation.from_rotvec(axis * np.deg2rad(22.5)).apply(axes[:, 0])  # between two flips found
    F = make_T((Rotation.from_rotvec(w * np.pi) * Rotation.from_rotvec(axis * np.pi / 2)).as_matrix(), [0, 0, 0])
    F[:3, 3] = c - F[:3, :3] @ c
    start = T @ F
    assert _angle(start, T) > 150
    j, kept = choose_turn(obs, model, start, shape_turns(model.points, model.normals))
    assert j > 0 and _angle(kept, T) < 3.0 and np.linalg.norm(kept[:3, 3] - T[:3, 3]) < 2e-3
    monkeypatch.setattr(turns_module, "_CACHE", {})
    monkeypatch.setattr(turns_module, "_closed", lambda R, max_turns=0: R)  # the turns found alone
    found = shape_turns(model.points, model.normals)
    assert len(found) < 47 and min(_angle(x, T) for x in turn_candidates(start, found)) > 20


def test_the_oracle_tells_a_cans_ends_apart_under_its_declared_symmetries():
    """A can whose bands go all round (declared: continuous about its axis, no flip): ADD-S calls
    the can flipped end over end as good as the truth, the least ADD under the declared
    symmetries does not, and the oracle's turn keeps the truth."""
    _, model, T = can_scene()
    bands = Symmetries(continuous_axes=np.array([[0.0, 0.0, 1.0]]), continuous_offsets=np.zeros((1, 3)))
    turns = shape_turns(model.points, model.normals)
    cand = turn_candidates(T, turns)
    pts = model.points
    adds = adds_distance(transform_points(cand, pts), transform_points(T, pts))
    err = add_under_symmetries(pts, cand, T, symmetry_transforms(bands))
    ends_swapped = np.array([(np.linalg.inv(T) @ t)[2, 2] < -0.99 for t in cand])  # the can's z turned over
    assert ends_swapped.sum() == 24
    assert adds[ends_swapped].min() < 0.003  # a flipped can covers the same surface
    assert err[0] < 1e-3 and err[ends_swapped].min() > 0.03
    assert err[~ends_swapped].max() < 0.005  # every turn about the axis is the truth under the bands
