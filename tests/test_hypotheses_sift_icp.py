"""SIFT single-match poses and ICP refinement."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.core.errors import AppError
from app.core.types import SOURCE_SIFT, RGBDFrame
from app.geometry.transforms import rotation_error_deg
from app.hypotheses.icp import refine_pose, refine_poses
from app.hypotheses.sift import SiftModel, build_sift_model, poses_from_matches, sift_hypotheses
from app.studies.hypothesis_scenes import object_model_from_mesh, render_scene, textured_box


@pytest.fixture(scope="module")
def textured():
    mesh = textured_box(seed=0)
    model = object_model_from_mesh(mesh)
    return mesh, model


def test_single_match_pose_is_exact():
    rng = np.random.default_rng(0)
    R = Rotation.random(random_state=1).as_matrix()
    t = np.array([0.1, -0.2, 0.7])
    n_m = rng.normal(size=(20, 3))
    n_m /= np.linalg.norm(n_m, axis=1, keepdims=True)
    t_m = np.cross(n_m, rng.normal(size=(20, 3)))
    t_m /= np.linalg.norm(t_m, axis=1, keepdims=True)
    p_m = rng.normal(size=(20, 3)) * 0.05
    T = poses_from_matches(p_m, n_m, t_m, p_m @ R.T + t, n_m @ R.T, t_m @ R.T)
    assert np.allclose(T[:, :3, :3], R, atol=1e-9) and np.allclose(T[:, :3, 3], t, atol=1e-9)


def test_sift_finds_textured_object(textured):
    mesh, model = textured
    sm = build_sift_model(mesh, model, n_views=30)
    assert len(sm) > 500
    sc = render_scene(mesh, seed=0, depth_noise=0.0005)
    h = sift_hypotheses(sc.frame, sm, max_hypotheses=1000)
    assert 0 < len(h) <= 1000 and np.all(h.source == SOURCE_SIFT)
    te = np.linalg.norm(h.T_cam_obj[:, :3, 3] - sc.T_cam_obj[:3, 3], axis=1)
    re = rotation_error_deg(h.T_cam_obj[:, :3, :3], sc.T_cam_obj[None, :3, :3])
    assert np.any((te < 0.02) & (re < 10)), f"closest {te.min():.3f} m"


def test_untextured_mesh_gives_empty_model_with_note(tmp_path):
    mesh = textured_box(seed=0, textured=False)
    model = object_model_from_mesh(mesh)
    sm = build_sift_model(mesh, model, n_views=4)
    assert len(sm) == 0 and "texture" in sm.note
    sm.save(tmp_path / "sift.npz")
    again = SiftModel.load(tmp_path / "sift.npz")
    assert len(again) == 0 and again.note == sm.note
    sc = render_scene(mesh, seed=0, width=160, height=120)
    assert len(sift_hypotheses(sc.frame, again)) == 0


def test_icp_converges_from_perturbation(textured):
    mesh, model = textured
    sc = render_scene(mesh, seed=2, depth_noise=0.0005)
    rng = np.random.default_rng(0)
    for method in ("point_to_plane", "generalized", "point_to_point"):
        d = rng.normal(size=3)
        d /= np.linalg.norm(d)
        P = np.eye(4)
        P[:3, :3] = Rotation.from_rotvec(np.deg2rad(5.0) * d).as_matrix()
        P[:3, 3] = 0.01 * np.roll(d, 1)
        r = refine_pose(sc.frame, model, sc.T_cam_obj @ P, method=method)
        te = np.linalg.norm(r.T_cam_obj[:3, 3] - sc.T_cam_obj[:3, 3])
        re = rotation_error_deg(r.T_cam_obj[:3, :3], sc.T_cam_obj[:3, :3])
        assert te < 0.003 and re < 1.5, (method, te, re)
        assert r.fitness > 0.8
    many = refine_poses(sc.frame, model, np.stack([sc.T_cam_obj] * 3), top_k=2)
    assert len(many) == 2


def test_icp_far_from_any_depth_is_not_a_crash(textured):
    mesh, model = textured
    sc = render_scene(mesh, seed=2, width=160, height=120)
    T = np.eye(4)
    T[:3, 3] = [5.0, 0.0, 1.0]  # projects outside the image
    r = refine_pose(sc.frame, model, T)
    assert r.fitness == 0.0 and not r.converged


def test_bad_depth_raises(textured):
    mesh, model = textured
    f = render_scene(mesh, seed=0, width=64, height=48).frame
    empty = RGBDFrame(f.rgb, np.zeros_like(f.depth), f.camera)
    sm = SiftModel.empty(model.diameter, "")
    with pytest.raises(AppError):
        sift_hypotheses(empty, sm)
    with pytest.raises(AppError):
        refine_pose(empty, model, np.eye(4))


def _half_hidden(mesh, model, seed: int, gap: float = 0.03):
    """The scene of `seed` with a board `gap` in front of the object hiding its left half."""
    sc = render_scene(mesh, seed=seed, depth_noise=0.0005)
    f, T = sc.frame, sc.T_cam_obj
    x = model.points @ T[:3, :3].T + T[:3, 3]
    u = x[:, 0] / x[:, 2] * f.K[0, 0] + f.K[0, 2]
    v = x[:, 1] / x[:, 2] * f.K[1, 1] + f.K[1, 2]
    vv, uu = np.mgrid[: f.depth.shape[0], : f.depth.shape[1]]
    depth = f.depth.copy()
    depth[(uu < np.median(u)) & (vv > v.min() - 20) & (vv < v.max() + 20)] = x[:, 2].min() - gap
    return RGBDFrame(f.rgb, depth.astype(np.float32), f.camera), T


def test_icp_on_a_half_hidden_object_stays_at_the_truth(textured):
    """The seen points (not behind the board) keep ICP started at the truth there; the facing
    points alone pair the hidden half with the board and walk 2-9 cm away."""
    mesh, model = textured
    for seed in (3, 4, 5):
        frame, T = _half_hidden(mesh, model, seed)
        r = refine_pose(frame, model, T, occlusion=1.0)
        te = np.linalg.norm(r.T_cam_obj[:3, 3] - T[:3, 3])
        assert te < 0.006 and rotation_error_deg(r.T_cam_obj[:3, :3], T[:3, :3]) < 2.0, (seed, te)
        facing = refine_pose(frame, model, T)  # the reference
        assert np.linalg.norm(facing.T_cam_obj[:3, 3] - T[:3, 3]) > 0.015, seed


def _spied_refinement(monkeypatch, frame, model, start, option: str, config):
    """The refinement of two hypotheses at `start` (handcrafted, k = 2) under `config`, and the
    `option` each of its ICP calls was given (None where absent)."""
    from types import SimpleNamespace

    import app.estimation.stages as stages
    from app.core.types import PoseHypotheses
    from app.estimation.estimator import rate_and_refine

    calls = []

    def spy(scene, model, T, **options):
        calls.append(options.get(option))
        return refine_pose(scene, model, T, **options)

    monkeypatch.setattr(stages, "refine_pose", spy)
    hyps = PoseHypotheses(np.stack([start, start]), np.zeros(2), np.zeros(2, np.int8))
    est = rate_and_refine(frame, SimpleNamespace(name="box", model=model), hyps, "handcrafted", config, {})
    return calls, est


def _refinement_config():
    from app.estimation.estimator import EstimatorConfig

    return EstimatorConfig().replace(rating__free_space_threshold=None, rating__align_iterations=0, refine__top_k=2)


def test_the_seen_points_flag_reaches_the_refinement_and_only_it(textured, monkeypatch):
    """`--icp-seen-points` (RefineConfig.icp_seen_points) gives the refinement's ICP the seen
    points; off (the default), every ICP call is the reference's."""
    mesh, model = textured
    frame, T = _half_hidden(mesh, model, 3)
    cfg = _refinement_config()
    calls, _ = _spied_refinement(monkeypatch, frame, model, T, "occlusion", cfg)
    assert calls and set(calls) == {None}
    calls, est = _spied_refinement(monkeypatch, frame, model, T, "occlusion", cfg.replace(refine__icp_seen_points=True))
    assert calls == [1.0, 1.0]
    assert np.linalg.norm(est.T_cam_obj[:3, 3] - T[:3, 3]) < 0.006


def test_the_icp_method_flag_reaches_the_refinement_and_a_wrong_one_is_refused(textured, monkeypatch):
    """`--icp-method` (RefineConfig.icp_method) picks the refinement's pairing, generalized by
    default; a method refine_pose does not know is a clear error."""
    mesh, model = textured
    sc = render_scene(mesh, seed=2, depth_noise=0.0005)
    P = np.eye(4)
    P[:3, 3] = [0.006, -0.004, 0.0]
    start = sc.T_cam_obj @ P
    cfg = _refinement_config()
    calls, _ = _spied_refinement(monkeypatch, sc.frame, model, start, "method", cfg.replace(refine__icp_method="point_to_plane"))
    assert calls == ["point_to_plane", "point_to_plane"]
    calls, est = _spied_refinement(monkeypatch, sc.frame, model, start, "method", cfg)
    assert calls == ["generalized", "generalized"]
    assert np.linalg.norm(est.T_cam_obj[:3, 3] - sc.T_cam_obj[:3, 3]) < 0.003
    with pytest.raises(AppError, match="unknown ICP method"):
        refine_pose(sc.frame, model, start, method="plane_to_point")


def test_generalized_icp_holds_a_half_hidden_duck_that_point_to_plane_walks_off(tmp_path):
    """The demo's duck (pybullet_data's, as the catalogue scales it), 41 % seen behind the
    clutter: point-to-plane ICP started at the truth slides its rounded surface off the object;
    plane-to-plane (generalized) stays; on the fully seen scenes both hold."""
    from app.library.mesh import load_mesh
    from app.sim.catalog import get_object, materialize

    mesh = load_mesh(materialize(get_object("duck"), tmp_path))
    model = object_model_from_mesh(mesh, "duck")
    for seed, hidden in ((5, True), (0, False), (9, False)):
        sc = render_scene(mesh, seed=seed, depth_noise=0.001, n_distractors=6, distance=0.7)
        assert (sc.visible_fraction < 0.5) == hidden, seed
        for method in ("generalized", "point_to_plane"):
            r = refine_pose(sc.frame, model, sc.T_cam_obj, method=method)
            te = np.linalg.norm(r.T_cam_obj[:3, 3] - sc.T_cam_obj[:3, 3])
            held = te < 0.002 and rotation_error_deg(r.T_cam_obj[:3, :3], sc.T_cam_obj[:3, :3]) < 3.0
            assert held == (method == "generalized" or not hidden), (seed, method, te)
