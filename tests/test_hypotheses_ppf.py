"""PPF: the true pose of a known object on a table must be among the hypotheses."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.errors import AppError
from app.core.types import SOURCE_PPF, RGBDFrame
from app.geometry.transforms import rotation_error_deg
from app.hypotheses.ppf import ppf_hypotheses
from app.hypotheses.ppf_features import FeatureQuantiser, pair_alpha, pair_alpha_columns, rotations_to_x
from app.hypotheses.ppf_model import PPFModel, build_ppf_model
from app.studies.hypothesis_scenes import object_model_from_mesh, render_scene, textured_box


@pytest.fixture(scope="module")
def box():
    # an L-free asymmetric-ish box: distinct extents, so only the box symmetries remain
    mesh = textured_box((0.12, 0.08, 0.05), seed=1, textured=False)
    model = object_model_from_mesh(mesh)
    return mesh, model, build_ppf_model(model)


def _box_errors(T, T_gt):
    """Translation (m) and rotation (deg) errors up to the box's 4 proper symmetries."""
    syms = [np.diag([1, 1, 1]), np.diag([1, -1, -1]), np.diag([-1, 1, -1]), np.diag([-1, -1, 1])]
    te = np.linalg.norm(T[:, :3, 3] - T_gt[:3, 3], axis=1)
    re = np.min([rotation_error_deg(T[:, :3, :3], (T_gt[:3, :3] @ S)[None]) for S in syms], axis=0)
    return te, re


def test_rotations_to_x():
    n = np.random.default_rng(0).normal(size=(50, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    R = rotations_to_x(n)
    assert np.allclose(np.einsum("nij,nj->ni", R, n), [1, 0, 0], atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)


def _raw_reference(q, p1, n1, p2, n2):
    """The pair feature as first written, on rows of 3 (einsum and norm)."""
    d = p2 - p1
    dist = np.linalg.norm(d, axis=1)
    dn = d / np.maximum(dist, 1e-12)[:, None]
    a = np.pi / q.n_angle
    dots = [np.einsum("ij,ij->i", x, y) for x, y in ((n1, dn), (n2, dn), (n1, n2))]
    return np.stack([dist / q.dist_step] + [np.arccos(np.clip(c, -1, 1)) / a for c in dots], 1).astype(np.float32)


def test_column_features_are_the_row_features_bit_for_bit():
    rng = np.random.default_rng(7)
    p1, p2 = (0.1 * rng.normal(size=(20_000, 3)) for _ in range(2))
    n1, n2 = (x / np.linalg.norm(x, axis=1, keepdims=True) for x in (rng.normal(size=(20_000, 3)) for _ in range(2)))
    q = FeatureQuantiser(0.005, 20)
    assert np.array_equal(q.raw(p1, n1, p2, n2), _raw_reference(q, p1, n1, p2, n2))
    R = rotations_to_x(n1)
    cols = [tuple(x[:, k] for k in range(3)) for x in (R[:, 1], R[:, 2], p2 - p1)]
    assert np.array_equal(pair_alpha_columns(*cols), pair_alpha(R[:, 1], R[:, 2], p2 - p1))


def test_reference_batches_do_not_change_the_poses(box):
    mesh, model, ppf = box
    frame = render_scene(mesh, seed=0, depth_noise=0.0005).frame
    a, b = (ppf_hypotheses(frame, ppf, model, chunk_refs=n) for n in (3, 48))
    assert len(a) > 0 and np.array_equal(a.T_cam_obj, b.T_cam_obj) and np.array_equal(a.scores, b.scores)


@pytest.mark.parametrize("seed", [0, 3])
def test_known_object_on_plane(box, seed):
    mesh, model, ppf = box
    sc = render_scene(mesh, seed=seed, depth_noise=0.0005)
    h = ppf_hypotheses(sc.frame, ppf, model, top_k=100)
    assert 0 < len(h) <= 100 and np.all(h.source == SOURCE_PPF)
    assert np.all(np.diff(h.scores[:50]) <= 1e-12) and h.scores[0] == h.scores.max()  # the re-score's best half
    plain = ppf_hypotheses(sc.frame, ppf, model, top_k=100, place_quota=0)
    assert np.all(np.diff(plain.scores) <= 1e-12)  # without the quota: the re-score's order
    assert np.array_equal(plain.T_cam_obj[:50], h.T_cam_obj[:50])
    te, re = _box_errors(h.T_cam_obj, sc.T_cam_obj)
    assert np.any((te < 0.01) & (re < 5.0)), f"closest: {te.min():.3f} m, {re.min():.1f} deg"


def test_neighbouring_bins_find_the_box_too(box):
    """`neighbour_margin` takes the float-feature path (the default takes table bins)."""
    mesh, model, ppf = box
    sc = render_scene(mesh, seed=0, depth_noise=0.0005)
    h = ppf_hypotheses(sc.frame, ppf, model, top_k=100, neighbour_margin=0.2)
    te, re = _box_errors(h.T_cam_obj, sc.T_cam_obj)
    assert np.any((te < 0.01) & (re < 5.0))


def test_absent_object_low_scores(box):
    mesh, model, ppf = box
    present = ppf_hypotheses(render_scene(mesh, seed=0).frame, ppf, model)
    absent = ppf_hypotheses(render_scene(mesh, seed=0, with_object=False).frame, ppf, model)
    assert len(absent) <= 100
    assert absent.scores.max(initial=0) < present.scores.max()


def test_save_load_roundtrip(box, tmp_path):
    _, model, ppf = box
    ppf.save(tmp_path / "ppf.npz")
    again = PPFModel.load(tmp_path / "ppf.npz")
    assert np.array_equal(again.keys, ppf.keys) and again.diameter == ppf.diameter
    with pytest.raises(AppError):
        PPFModel.load(tmp_path / "missing.npz")


def test_empty_depth_is_an_error(box):
    mesh, model, ppf = box
    f = render_scene(mesh, seed=0, width=64, height=48).frame
    empty = RGBDFrame(f.rgb, np.zeros_like(f.depth), f.camera)
    with pytest.raises(AppError, match="no valid pixels"):
        ppf_hypotheses(empty, ppf, model)


def test_holes_neutral_surface_fit_forgives_dropped_rim_depth_but_never_rewards_holes():
    """The true pose of a box whose depth misses on a third of its pixels fits better when the
    holes count neither way; a pose over nothing but holes still scores nothing, and on full
    depth the score is the plain one."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from _objects import box_on_plane

    from app.geometry.depth import normals_from_depth
    from app.hypotheses.surface_fit import rescore_poses

    frame, model, T = box_on_plane()
    N = normals_from_depth(frame.depth, frame.K, step=5)
    holed = frame.depth.copy()
    holed[np.random.default_rng(1).random(holed.shape) < 0.33] = 0.0
    empty = np.zeros_like(holed)

    def fit(depth, neutral):
        f = RGBDFrame(frame.rgb, depth, frame.camera)
        return float(rescore_poses(f, N, model, T[None], 0.005, 0.02, 0.0, holes_neutral=neutral)[0])

    full, plain, neutral = fit(frame.depth, False), fit(holed, False), fit(holed, True)
    assert plain < 0.8 * full and neutral > 0.95 * full
    assert fit(empty, True) == 0.0 and fit(empty, False) == 0.0
    assert fit(frame.depth, True) == full  # nothing missing: the same score
