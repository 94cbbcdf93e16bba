"""Point-difference features, the free-space rule and the hand-written score on a rendered scene.

The scene: a box with one flat colour per side (texture atlas) standing on a grey plane, ray-cast
into a 160x120 frame; the model is sampled from the same mesh as registration does.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh
from _objects import EXTENTS, box_on_plane, textured_box  # noqa: E402
from scipy.spatial.transform import Rotation

from app.core.types import PoseHypotheses
from app.geometry.transforms import look_at
from app.library.mesh import sample_model_points
from app.scoring.augmentation import augment_observation, joint_color_jitter
from app.scoring.features import (
    CHANNELS,
    free_space_from_features,
    free_space_violation,
    point_differences,
    point_differences_full,
    prepare_observation,
    rgb_to_hsv,
)
from app.scoring.handcrafted import handcrafted_scores

H_, S_, V_, D_, C_ = (CHANNELS.index(c) for c in ("H_diff", "S_diff", "V_diff", "D_diff", "norm_cos"))


@pytest.fixture(scope="module")
def scene():
    """(frame, model, T_cam_obj true) of the box on a plane, seen obliquely at ~0.36 m."""
    return box_on_plane()


def _jittered(T, n, seed, t_sigma, deg):
    """n poses around T: camera-frame shifts N(0, t_sigma) and turns of uniform(deg) degrees."""
    rng = np.random.default_rng(seed)
    return np.stack([_shift(T, rng.normal(0, t_sigma, 3), rng.uniform(*deg), rng.normal(size=3)) for _ in range(n)])


def _shift(T, dt_cam=(0, 0, 0), rot_deg=0.0, axis=(0, 0, 1)):
    """T moved by dt in the camera frame and rotated about the object's axis."""
    T2 = T.copy()
    T2[:3, 3] += np.asarray(dt_cam)
    if rot_deg:
        T2[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(np.radians(rot_deg) * np.asarray(axis, float)).as_matrix()
    return T2


def _visible_stats(f: torch.Tensor, valid: torch.Tensor):
    """Median |channel| over points whose depth agrees (the visible surface) and their share."""
    f, valid = f.numpy(), valid.numpy()
    vis = valid & (np.abs(f[:, D_]) < 0.005)
    return vis.mean(), {c: float(np.median(np.abs(f[vis, i]))) for i, c in enumerate(CHANNELS)}


def test_features_near_zero_at_true_pose_and_large_at_wrong(scene):
    frame, model, T = scene
    obs = prepare_observation(frame)
    wrong = _shift(T, (0.03, 0.0, 0.0), rot_deg=40)
    f, valid = point_differences(obs, model, np.stack([T, wrong]), return_valid=True)
    assert f.shape == (2, len(model.points), 7) and f.dtype == torch.float32
    share, med = _visible_stats(f[0], valid[0])
    # About half the box's surface faces the camera.
    assert share > 0.35
    assert med["H_diff"] < 0.01 and med["S_diff"] < 0.02 and med["V_diff"] < 0.02
    assert med["D_diff"] < 0.002 and med["norm_cos"] > 0.97
    # The wrong pose: fewer points on the surface, large depth and colour differences.
    f1, v1 = f[1].numpy(), valid[1].numpy()
    f0, v0 = f[0].numpy(), valid[0].numpy()
    front0 = v0 & (np.abs(f0[:, D_]) < 0.005)
    assert np.mean(v1 & (np.abs(f1[:, D_]) < 0.005)) < 0.6 * front0.mean()
    assert np.median(np.abs(f1[v1, D_])) > 5 * np.median(np.abs(f0[v0, D_]))
    colour1 = np.abs(f1[v1][:, [H_, S_, V_]]).sum(1).mean()
    colour0 = np.abs(f0[front0][:, [H_, S_, V_]]).sum(1).mean()
    assert colour1 > 4 * colour0


def test_channels_match_a_plain_per_point_implementation(scene):
    frame, model, T = scene
    obs = prepare_observation(frame)
    rng = np.random.default_rng(1)
    poses = np.stack([T] + [_shift(T, rng.normal(0, 0.02, 3), rng.normal(0, 20), rng.normal(size=3)) for _ in range(4)])
    f = point_differences(obs, model, poses, chunk=2).numpy()  # chunk 2: blocks of 2, 2, 1
    K = frame.K
    hsv_m = rgb_to_hsv(model.colors)
    depth, normals, hsv_o = obs.depth.numpy(), obs.normals.numpy(), obs.hsv.numpy()
    for m, Tm in enumerate(poses):
        x = model.points @ Tm[:3, :3].T + Tm[:3, 3]
        n = model.normals @ Tm[:3, :3].T
        u = K[0, 0] * x[:, 0] / x[:, 2] + K[0, 2]
        v = K[1, 1] * x[:, 1] / x[:, 2] + K[1, 2]
        ui = np.clip(np.round(u).astype(int), 0, frame.camera.width - 1)
        vi = np.clip(np.round(v).astype(int), 0, frame.camera.height - 1)
        hd = np.abs(hsv_m[:, 0] - hsv_o[vi, ui, 0])
        expect = np.stack(
            [
                (u - u.mean()) / u.std(),
                (v - v.mean()) / v.std(),
                np.minimum(hd, 1 - hd),
                hsv_m[:, 1] - hsv_o[vi, ui, 1],
                hsv_m[:, 2] - hsv_o[vi, ui, 2],
                x[:, 2] - depth[vi, ui],
                np.sum(n * normals[vi, ui], axis=1),
            ],
            axis=1,
        )
        # Rounding at exact .5 pixels may differ in float32; allow a handful of such points.
        close = np.isclose(f[m], expect, atol=2e-4).all(axis=1)
        assert close.mean() > 0.99, (m, np.abs(f[m] - expect).max(axis=0))
    assert np.allclose(f[:, :, 0].mean(1), 0, atol=1e-4) and np.allclose(f[:, :, 0].std(1), 1, atol=1e-3)
    assert np.all((f[:, :, H_] >= 0) & (f[:, :, H_] <= 0.5))


def test_worker_threads_give_the_same_features_and_masks(scene):
    """Parts on job-level threads (`workers`) fill the same rows as one thread, masks included,
    for both off-image modes, wherever the part boundaries fall."""
    frame, model, T = scene
    obs = prepare_observation(frame)
    rng = np.random.default_rng(3)
    poses = np.stack([_shift(T, rng.normal(0, 0.03, 3), rng.normal(0, 30), rng.normal(size=3)) for _ in range(11)])
    for off_image in ("clamp", "zero"):
        one = point_differences_full(obs, model, poses, off_image=off_image, chunk=2, workers=1)
        for w in (2, 3):
            many = point_differences_full(obs, model, poses, off_image=off_image, chunk=2, workers=w)
            # equal up to float rounding: a block of one hypothesis takes another BLAS kernel
            assert torch.allclose(one.features, many.features, atol=5e-5, rtol=0), (off_image, w)
            assert torch.equal(one.valid, many.valid) and torch.equal(one.in_image, many.in_image)


def test_off_image_points_are_finite_and_flagged(scene):
    frame, model, T = scene
    obs = prepare_observation(frame)
    away = _shift(T, (5.0, 0.0, 0.0))  # far to the right of the image
    behind = _shift(T, (0.0, 0.0, -1.0))  # behind the camera
    poses = np.stack([T, away, behind])
    pd = point_differences_full(obs, model, poses)
    assert torch.isfinite(pd.features).all()
    assert pd.in_image[0].float().mean() == 1.0
    assert not pd.in_image[1].any() and not pd.valid[2].any()
    zeroed = point_differences(obs, model, poses, off_image="zero")
    assert torch.all(zeroed[1, :, 2:] == 0) and torch.allclose(zeroed[0], pd.features[0])
    assert torch.allclose(zeroed[1, :, :2], pd.features[1, :, :2])


def test_free_space_flags_a_pose_in_front_of_the_surface(scene):
    frame, model, T = scene
    obs = prepare_observation(frame)
    toward = T.copy()
    toward[:3, 3] *= 0.8  # 20 % closer to the camera along the viewing ray: floats in free space
    poses = np.stack([T, toward, _shift(T, (0, 0, 0.1))])
    share = free_space_violation(obs, model, poses).numpy()
    assert share[0] < 0.02
    assert share[1] > 0.3
    assert share[2] < 0.02  # behind the surface is occluded, not impossible
    f, valid = point_differences(obs, model, poses, return_valid=True)
    assert np.allclose(free_space_from_features(f, valid).numpy(), share)


def test_handcrafted_score_prefers_the_true_pose(scene):
    frame, model, T = scene
    obs = prepare_observation(frame)
    rng = np.random.default_rng(0)
    perturbed = [
        _shift(T, rng.normal(0, 0.015, 3), rng.uniform(8, 30) * rng.choice([-1, 1]), rng.normal(size=3))
        for _ in range(12)
    ]
    perturbed.append(_shift(T, rot_deg=180))  # the box turned around: same shape, other colours
    s = handcrafted_scores(obs, model, PoseHypotheses(np.stack([T] + perturbed), np.zeros(14), np.zeros(14, np.int8)))
    assert s.shape == (14,) and np.argmax(s) == 0
    assert s[0] > 0.3 and s[0] > s[1:].max() + 0.05


def test_augmentations_are_seeded_and_keep_differences_small(scene):
    frame, model, T = scene
    obs = prepare_observation(frame)
    a1 = augment_observation(obs, np.random.default_rng(5))
    a2 = augment_observation(obs, np.random.default_rng(5))
    assert np.array_equal(a1.lut_color, a2.lut_color) and np.array_equal(a1.lut_geom, a2.lut_geom)
    assert not torch.equal(a1.hsv, obs.hsv)
    noisy = a1.depth.numpy()[obs.depth.numpy() > 0] - obs.depth.numpy()[obs.depth.numpy() > 0]
    assert 0.001 < noisy.std() < 0.004
    # Jointly jittered observation and model colours still agree at the true pose.
    j_obs, j_col = joint_color_jitter(obs, model.colors, np.random.default_rng(2))
    assert j_col.shape == model.colors.shape and not np.allclose(j_col, model.colors)
    f, valid = point_differences(j_obs, model, T[None], return_valid=True, model_colors=j_col)
    _, med = _visible_stats(f[0], valid[0])
    assert med["S_diff"] < 0.05 and med["V_diff"] < 0.05 and med["H_diff"] < 0.02
    # ...while jittering the observation alone moves them apart more.
    f2, valid2 = point_differences(j_obs, model, T[None], return_valid=True)
    _, med2 = _visible_stats(f2[0], valid2[0])
    assert med2["V_diff"] + med2["S_diff"] + med2["H_diff"] > med["V_diff"] + med["S_diff"] + med["H_diff"]


def test_empty_hypotheses(scene):
    frame, model, _ = scene
    obs = prepare_observation(frame)
    assert point_differences(obs, model, np.zeros((0, 4, 4))).shape == (0, len(model.points), 7)
    assert free_space_violation(obs, model, np.zeros((0, 4, 4))).shape == (0,)
    assert handcrafted_scores(obs, model, np.zeros((0, 4, 4))).shape == (0,)


def test_refine_top_k_rerates_the_refined_poses(scene):
    """refine_top_k = k: the k best-rated hypotheses are refined by ICP and rated again, and the
    best refined one is kept; k = 1 is the paper's pipeline (only the top-rated one refined)."""
    from types import SimpleNamespace

    from app.estimation.estimator import EstimatorConfig, rate_and_refine
    from app.hypotheses.icp import refine_pose

    frame, model, T = scene
    rng = np.random.default_rng(1)
    Ts = np.stack([_shift(T, rng.normal(0, 0.006, 3), rng.uniform(4, 12), rng.normal(size=3)) for _ in range(8)])
    hyps = PoseHypotheses(Ts, np.zeros(8), np.zeros(8, np.int8))
    obj = SimpleNamespace(name="box", model=model)
    # point-to-plane: with it, in this set, re-rating after ICP changes the pick (generalized ICP
    # brings the top-rated one among the best refined already)
    cfg1 = EstimatorConfig().replace(refine__top_k=1, rating__free_space_threshold=None, rating__align_iterations=0,
                                     refine__icp_method="point_to_plane")
    e1 = rate_and_refine(frame, obj, hyps, "handcrafted", cfg1, {})
    assert e1.chosen_index == int(np.argmax(e1.hypothesis_scores))
    e8 = rate_and_refine(frame, obj, hyps, "handcrafted",
                         cfg1.replace(refine__top_k=8), {})
    runs = [refine_pose(frame, model, t, method=cfg1.refine.icp_method) for t in Ts]
    refined = np.stack([r.T_cam_obj if r.converged else t for r, t in zip(runs, Ts, strict=True)])  # as the estimator keeps them
    again = handcrafted_scores(prepare_observation(frame), model, PoseHypotheses(refined, np.zeros(8), np.zeros(8, np.int8)))
    best = np.flatnonzero(again >= again.max() - 1e-6)  # ICP may bring several to one pose
    assert e8.chosen_index in best
    assert np.allclose(e8.T_cam_obj, refined[e8.chosen_index], atol=1e-9)
    assert e1.chosen_index not in best  # in this set, re-rating after ICP changes the pick
    assert np.linalg.norm(e8.T_cam_obj[:3, 3] - T[:3, 3]) < 0.004


def test_hypotheses_are_aligned_before_rating_but_not_for_a_bare_generator(scene):
    from types import SimpleNamespace

    from app.estimation.estimator import EstimatorConfig, rate_and_refine

    frame, model, T = scene
    Ts = _jittered(T, 8, seed=2, t_sigma=0.005, deg=(2, 5))
    hyps = PoseHypotheses(Ts, np.arange(8.0), np.zeros(8, np.int8))
    obj = SimpleNamespace(name="box", model=model)
    dist = lambda Tx: np.linalg.norm(Tx[:, :3, 3] - T[:3, 3], axis=1)  # noqa: E731
    timings: dict = {}
    e = rate_and_refine(frame, obj, hyps, "handcrafted", EstimatorConfig().replace(rating__align_iterations=3), timings)
    assert "align" in timings and np.median(dist(e.hypotheses.T_cam_obj)) < 0.5 * np.median(dist(Ts))
    g = rate_and_refine(frame, obj, hyps, "generator",
                        EstimatorConfig().replace(rating__align_iterations=3, refine__icp=False), {})
    assert np.allclose(g.hypotheses.T_cam_obj, Ts) and g.chosen_index == 7


def test_stage_timings_do_not_count_the_alignment_twice(scene, monkeypatch):
    """Bug: `observation` was timed from the start of the rating stage, so it included `align`."""
    import time as _time
    from types import SimpleNamespace

    import app.estimation.estimator as E
    import app.estimation.stages as S

    frame, model, T = scene
    real = S.align_hypotheses

    def slow_align(*a, **k):
        _time.sleep(0.3)
        return real(*a, **k)

    monkeypatch.setattr(S, "align_hypotheses", slow_align)
    hyps = PoseHypotheses(T[None], np.zeros(1), np.zeros(1, np.int8))
    timings: dict = {}
    E.rate_and_refine(frame, SimpleNamespace(name="box", model=model), hyps, "handcrafted",
                      E.EstimatorConfig().replace(rating__align_iterations=3, refine__icp=False), timings)
    assert timings["align"] >= 0.3 and timings["observation"] < 0.3


class _SetsOneByOne:
    """A stub scorer's `score_point_sets`: its exact `score` on each point set."""

    def score_point_sets(self, feats, sets):
        return [self.score(feats if i is None else feats[:, i], exact=True) for i in sets]


def test_exact_cascade_ranks_the_exactly_rated_first():
    """The n best fast ratings are replaced by the exact network's; the rest keep their order
    below them, and pruned hypotheses stay pruned."""
    from app.estimation.cascade import exact_cascade

    class Stub(_SetsOneByOne):
        def score(self, feats, exact=False):
            assert exact
            return feats[:, 0, 0] * 10.0  # the "exact" score of each row

    fast = np.array([3.0, -np.inf, 1.0, 2.0, 0.5, 5.0])
    feats = torch.tensor([0.1, 0.0, 0.7, 0.9, 0.2, -0.3])[:, None, None].expand(6, 4, 7).clone()
    out = exact_cascade(Stub(), feats, fast, 3)  # top 3 by the fast rating: 5, 0, 3
    assert np.allclose(out[[5, 0, 3]], [-3.0, 1.0, 9.0])
    assert np.argmax(out) == 3 and np.isneginf(out[1])
    assert out[2] > out[4] and max(out[2], out[4]) < out[[5, 0, 3]].min()
    assert np.allclose(exact_cascade(Stub(), feats, fast, 50)[[0, 2, 3, 4, 5]], [1.0, 7.0, 9.0, 2.0, -3.0])
    assert np.isneginf(exact_cascade(Stub(), feats, np.full(6, -np.inf), 3)).all()


def test_zephyr_rating_rerates_the_top_n_exactly(scene):
    from types import SimpleNamespace

    from app.estimation.estimator import EstimatorConfig, rate_hypotheses
    from app.scoring.weights import load_scorer

    frame, model, T = scene
    Ts = _jittered(T, 10, seed=3, t_sigma=0.01, deg=(0, 30))
    hyps = PoseHypotheses(Ts, np.zeros(10), np.zeros(10, np.int8))
    obj = SimpleNamespace(name="box", model=model)
    scorer = load_scorer()
    cfg = EstimatorConfig().replace(rating__free_space_threshold=None, rating__exact_top_n=0, rating__exact_subsets=0)
    fast = rate_hypotheses(frame, obj, hyps, "zephyr", cfg, {}, scorer)
    timings: dict = {}
    cfg = cfg.replace(rating__exact_top_n=4)
    casc = rate_hypotheses(frame, obj, hyps, "zephyr", cfg, timings, scorer)
    top = np.argsort(-fast, kind="stable")[:4]
    feats = point_differences(prepare_observation(frame), model, hyps)
    exact = scorer.score(feats[torch.as_tensor(top)], exact=True).numpy()
    assert np.allclose(casc[top], exact, atol=1e-4) and "scoring_exact" in timings
    assert set(np.argsort(-casc)[:4]) == set(top)


def test_exact_cascade_averages_over_point_subsets_deterministically():
    from app.estimation.cascade import exact_cascade

    seen = []

    class Stub(_SetsOneByOne):
        def score(self, feats, exact=False):
            seen.append(feats.shape[1])
            return feats[..., 0].mean(dim=1)

    g = torch.Generator().manual_seed(0)
    feats = torch.rand(5, 40, 7, generator=g)
    fast = np.arange(5.0)
    a = exact_cascade(Stub(), feats, fast, 3, subsets=4, seed=7)
    assert seen == [40, 30, 30, 30, 30]  # all points, then 4 subsets of 3/4
    b = exact_cascade(Stub(), feats, fast, 3, subsets=4, seed=7)
    assert np.array_equal(a, b)  # fixed seed: the same ratings every call
    full = feats[[4, 3, 2], :, 0].mean(dim=1).numpy()
    assert not np.allclose(a[[4, 3, 2]], full)  # the subsets moved the scores ...
    assert np.allclose(a[[4, 3, 2]], full, atol=0.1)  # ... but only by their sampling noise


def test_a_pose_sunk_into_the_table_is_pruned(scene):
    """The support-plane rule: a pose that puts the box half into the table it stands on is
    dropped (-inf) by the rated methods, the true pose is not, and the rule never drops all."""
    from types import SimpleNamespace

    from app.estimation.estimator import EstimatorConfig, rate_hypotheses
    from app.estimation.support_plane import plane_penetration, support_plane

    frame, model, T = scene
    plane = support_plane(frame)
    assert plane is not None and plane[3] > 0  # the camera on the positive side
    T_world_cam = look_at([0.25, -0.15, 0.2], [0, 0, 0], up=(0, 0, 1))  # as in the fixture
    down = T_world_cam[:3, :3].T @ np.array([0.0, 0.0, -1.0])  # world -z in the camera frame
    assert abs(abs(float(plane[:3] @ down)) - 1.0) < 0.05  # the fitted plane is the table
    sunk = _shift(T, down * EXTENTS[2] * 0.6)
    pen = plane_penetration(model.points, np.stack([T, sunk]), plane)
    assert pen[0] < 0.01 and pen[1] > 0.3
    hyps = PoseHypotheses(np.stack([T, sunk, _shift(T, (0.002, 0, 0))]), np.zeros(3), np.zeros(3, np.int8))
    obj = SimpleNamespace(name="box", model=model)
    timings: dict = {}
    r = rate_hypotheses(frame, obj, hyps, "handcrafted", EstimatorConfig().replace(rating__free_space_threshold=None), timings)
    assert np.isfinite(r[[0, 2]]).all() and r[1] == -np.inf and "support_plane" in timings
    off = rate_hypotheses(frame, obj, hyps, "handcrafted",
                          EstimatorConfig().replace(rating__free_space_threshold=None, rating__support_plane_threshold=None), {})
    assert np.isfinite(off).all()
    only_sunk = PoseHypotheses(sunk[None], np.zeros(1), np.zeros(1, np.int8))
    assert np.isfinite(rate_hypotheses(frame, obj, only_sunk, "handcrafted", EstimatorConfig().replace(rating__free_space_threshold=None), {})).all()


def test_shape_turns_follow_the_shape():
    from app.estimation.turns import shape_turns

    def turns(mesh):
        sp = sample_model_points(mesh, seed=0)
        return shape_turns(sp.points, sp.normals)

    can = turns(trimesh.creation.cylinder(radius=0.03, height=0.1, sections=64))
    axis_turns = [T for T in can if T[2, 2] > 0.999]  # about the can's z axis (the PCA axis, within 2.6 deg)
    assert len(axis_turns) >= 20 and len(can) >= 22  # 23 about the axis, plus end-over-end flips
    box = turns(textured_box())  # distinct extents: the three half turns
    assert len(box) == 3 and np.allclose([np.trace(T[:3, :3]) for T in box], -1.0)
    rng = np.random.default_rng(0)
    blob = trimesh.convex.convex_hull(rng.normal(size=(60, 3)) * (0.05, 0.03, 0.02))
    assert len(turns(blob)) == 0


def test_the_colour_test_holds_under_another_light(monkeypatch):
    """A box whose opposite sides differ by what a tinted light does to a colour, seen under
    that light: raw hue and saturation take the half turn that swaps the sides (the real
    frames' gelatin box, scorer note, eighteenth session); with the lighting taken out the
    colour test keeps the truth, from every turn."""
    import _objects

    from app.core.types import RGBDFrame
    from app.estimation.turns import choose_turn, colour_disagreement_of, shape_turns, turn_candidates

    light = np.array([1.0, 0.7, 1.3])
    sides = np.array([[150, 110, 60], [60, 150, 100], [120, 90, 150]], float)
    monkeypatch.setattr(_objects, "SIDE_COLORS", np.stack([sides, (sides * light).round()], axis=1).reshape(6, 3).astype(np.uint8))
    frame, model, T = _objects.box_on_plane()
    lit = RGBDFrame(np.clip(frame.rgb * light, 0, 255).astype(np.uint8), frame.depth, frame.camera)
    obs = prepare_observation(lit)
    turns = shape_turns(model.points, model.normals)
    cand = turn_candidates(T, turns)
    f, valid = point_differences(obs, model, PoseHypotheses(cand, np.zeros(len(cand)), np.zeros(len(cand), np.int8)),
                                 return_valid=True)
    assert int(np.argmin(colour_disagreement_of(f.numpy(), valid.numpy()))) != 0  # raw colours pick a wrong turn
    for start in [T] + [T @ S for S in turns]:
        assert np.allclose(choose_turn(obs, model, start, turns)[1], T, atol=1e-9)


def test_the_colour_test_undoes_a_turn_the_shape_cannot_see(scene):
    """The textured box (one colour per side) turned half way about an axis fits depth and
    normals exactly; choose_turn brings back the true pose, and the estimator does the same
    after refinement unless turn_by_colour is off."""
    from types import SimpleNamespace

    from app.estimation.estimator import EstimatorConfig, rate_and_refine
    from app.estimation.turns import choose_turn, shape_turns

    frame, model, T = scene
    turns = shape_turns(model.points, model.normals)
    obs = prepare_observation(frame)
    j, kept = choose_turn(obs, model, T, turns)
    assert j == 0 and np.allclose(kept, T)
    for S in turns:  # from every wrong turn, back to the truth (the turns form a group)
        _, back = choose_turn(obs, model, T @ S, turns)
        assert np.allclose(back, T, atol=1e-9)
    wrong = np.stack([T @ turns[0]] * 2)
    hyps = PoseHypotheses(wrong, np.zeros(2), np.zeros(2, np.int8))
    obj = SimpleNamespace(name="box", model=model)
    cfg = EstimatorConfig().replace(rating__free_space_threshold=None, rating__align_iterations=0, refine__top_k=1)
    on = rate_and_refine(frame, obj, hyps, "handcrafted", cfg, {})
    off = rate_and_refine(frame, obj, hyps, "handcrafted", cfg.replace(refine__turn_by_colour=False), {})
    assert np.linalg.norm(on.T_cam_obj[:3, :3] - T[:3, :3]) < 0.05 and "turns" in on.timings_s
    assert np.linalg.norm(off.T_cam_obj[:3, :3] - T[:3, :3]) > 1.0
