"""PPF: the true pose of a known object on a table must be among the hypotheses."""

from __future__ import annotations

import numpy as np
import pytest

from app.core.errors import AppError
from app.core.types import SOURCE_PPF, RGBDFrame
from app.geometry.transforms import rotation_error_deg
from app.hypotheses.ppf import ppf_hypotheses
from app.hypotheses.ppf_features import rotations_to_x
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


@pytest.mark.parametrize("seed", [0, 3])
def test_known_object_on_plane(box, seed):
    mesh, model, ppf = box
    sc = render_scene(mesh, seed=seed, depth_noise=0.0005)
    h = ppf_hypotheses(sc.frame, ppf, model, top_k=100)
    assert 0 < len(h) <= 100 and np.all(h.source == SOURCE_PPF)
    assert np.all(np.diff(h.scores) <= 1e-12)
    te, re = _box_errors(h.T_cam_obj, sc.T_cam_obj)
    assert np.any((te < 0.01) & (re < 5.0)), f"closest: {te.min():.3f} m, {re.min():.1f} deg"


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
