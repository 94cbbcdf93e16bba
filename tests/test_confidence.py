"""The calibrated confidence, "not here" and several instances, on small ray-cast scenes.

The scenes: the textured box of `_objects` on a grey plane, once (present), not at all (the
plane alone: the object is absent) and twice (two instances). Hypotheses are handed to the
estimator in place of the generators' (which need a registered library object), so each test
runs the rating, refinement, confidence and suppression the commands run.
"""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from _objects import EXTENTS, box_on_plane, textured_box  # noqa: E402
from scipy.spatial.transform import Rotation

from app.core.types import PoseEstimate, PoseHypotheses, RGBDFrame
from app.estimation import estimator as est_mod
from app.estimation.confidence import FEATURES, LogisticCalibration, load_calibration
from app.estimation.estimator import EstimatorConfig, estimate_pose, estimate_poses


def _render(T_list, w=160, h=120):
    """RGB-D of the box at each pose of `T_list` (camera frame) on the plane of `box_on_plane`."""
    from app.geometry.raycast import MeshRaycaster, TexturedRenderer
    from app.geometry.transforms import invert_T, look_at

    _, _, T0 = box_on_plane(w, h)
    from app.core.types import CameraIntrinsics

    cam = CameraIntrinsics.from_fov(w, h, 45.0)
    T_cam_world = invert_T(look_at([0.25, -0.15, 0.2], [0, 0, 0], up=(0, 0, 1)))
    plane = trimesh.creation.box(extents=(1.0, 1.0, 0.01))
    plane.apply_translation([0, 0, -EXTENTS[2] / 2 - 0.005])
    depth = MeshRaycaster.from_trimesh(plane).render_depth(cam.K, w, h, T_cam_world).astype(np.float32)
    rgb = np.full((h, w, 3), 150, np.uint8)
    mesh = textured_box()
    for T in T_list:
        c, d, _, _ = TexturedRenderer(mesh).render(cam.K, w, h, T)
        m = (d > 0) & ((depth == 0) | (d < depth))
        depth = np.where(m, d, depth).astype(np.float32)
        rgb[m] = c[m]
    return RGBDFrame(rgb, depth, cam)


def _jitter(T, n, seed, t_sigma=0.01, deg=20.0):
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        T2 = T.copy()
        T2[:3, 3] += rng.normal(0, t_sigma, 3)
        T2[:3, :3] = T[:3, :3] @ Rotation.from_rotvec(np.radians(rng.uniform(0, deg)) * _unit(rng)).as_matrix()
        out.append(T2)
    return np.stack(out)


def _unit(rng):
    v = rng.normal(size=3)
    return v / np.linalg.norm(v)


def _hyps(T):
    return PoseHypotheses(T, np.zeros(len(T)), np.zeros(len(T), np.int8))


@pytest.fixture(scope="module")
def scenes():
    frame, model, T = box_on_plane()
    T2 = T.copy()
    T2[:3, 3] += T[:3, :3] @ np.array([0.0, 0.12, 0.0])  # a second box 12 cm beside the first
    return SimpleNamespace(present=frame, absent=_render([]), two=_render([T, T2]), model=model, T=T, T2=T2,
                           obj=SimpleNamespace(name="box", model=model))


@pytest.fixture()
def calibration(tmp_path):
    """A calibration that trusts visible support where the colours agree:
    P = sigmoid(12 (support - 0.3) - 10 (colour_gap - 0.5)). (Support alone would accept a pose
    lying flat on the plane of an empty scene, which the refinement, choosing the candidate most
    likely right, finds.)"""
    w = np.zeros(len(FEATURES))
    w[FEATURES.index("support")] = 12.0
    w[FEATURES.index("colour_gap")] = -10.0
    cal = LogisticCalibration(FEATURES, np.full(len(FEATURES), 0.0), np.ones(len(FEATURES)), w, -12.0 * 0.3 + 5.0)
    p = tmp_path / "calibration.json"
    p.write_text(json.dumps({"raters": {"handcrafted": cal.to_json(), "zephyr": cal.to_json()}}))
    return str(p)


def _config(calibration, **kw):
    return EstimatorConfig().replace(confidence__calibration=calibration, refine__turn_by_colour=False, **kw)


def _given(monkeypatch, T):
    """The generators propose T (PPF's share; SIFT nothing)."""
    monkeypatch.setattr(est_mod, "generate_source",
                        lambda scene, obj, source, config: (_hyps(T) if source == "ppf" else _hyps(T[:0]), 0.0, False))


@pytest.mark.parametrize("rater", ["handcrafted", "zephyr"])
def test_an_absent_object_is_not_found_and_raises_nothing(scenes, calibration, monkeypatch, rater):
    rng = np.random.default_rng(0)
    scattered = _jitter(scenes.T, 40, 1, t_sigma=0.08, deg=180.0)  # what generators propose for nothing
    scattered[:, :3, 3] += rng.normal(0, 0.02, (40, 3))
    _given(monkeypatch, scattered)
    absent = estimate_pose(scenes.absent, scenes.obj, f"both+{rater}", config=_config(calibration))
    _given(monkeypatch, np.concatenate([_jitter(scenes.T, 20, 2, 0.004, 5.0), scattered]))
    present = estimate_pose(scenes.present, scenes.obj, f"both+{rater}", config=_config(calibration))
    assert absent is not None and present is not None
    assert not absent.found and absent.confidence < 0.5
    assert present.found and present.confidence > absent.confidence
    assert set(absent.evidence) == set(FEATURES)


def test_without_a_calibration_entry_there_is_no_confidence_and_the_pose_counts_as_found(scenes, tmp_path,
                                                                                         monkeypatch):
    p = tmp_path / "empty.json"
    p.write_text(json.dumps({"raters": {}}))
    assert load_calibration("zephyr", p) is None
    _given(monkeypatch, _jitter(scenes.T, 10, 3, 0.004, 5.0))
    est = estimate_pose(scenes.present, scenes.obj, "both+handcrafted", config=_config(str(p)))
    assert est.confidence is None and est.found


def test_the_confidence_leaves_the_chosen_pose_alone(scenes, calibration, monkeypatch):
    _given(monkeypatch, _jitter(scenes.T, 30, 4, 0.006, 10.0))
    a = estimate_pose(scenes.present, scenes.obj, "both+handcrafted",
                      config=_config(calibration, refine__by_confidence=False))
    b = estimate_pose(scenes.present, scenes.obj, "both+handcrafted", config=_config(""))
    assert b.confidence is None
    np.testing.assert_array_equal(a.T_cam_obj, b.T_cam_obj)
    assert a.chosen_index == b.chosen_index and a.score == b.score


def test_refining_by_confidence_keeps_the_candidate_most_likely_right(scenes, tmp_path, monkeypatch):
    """A rater that prefers a wrong refined pose (a pose on something else, as the learned rater
    did on real frames) is overruled where the calibrated confidence of another candidate is
    higher; without the option the best re-rated is kept."""
    w = np.zeros(len(FEATURES))
    w[FEATURES.index("colour_fit_balanced")] = 50.0  # P = sigmoid(50 (colour fit - 0.3)): the print decides
    cal = LogisticCalibration(FEATURES, np.zeros(len(FEATURES)), np.ones(len(FEATURES)), w, -50.0 * 0.3)
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"raters": {"handcrafted": cal.to_json()}}))
    right = _jitter(scenes.T, 3, 8, 0.002, 2.0)
    wrong = scenes.T.copy()
    wrong[:3, :3] = wrong[:3, :3] @ Rotation.from_euler("z", 180, degrees=True).as_matrix()  # the shape's half turn
    _given(monkeypatch, np.concatenate([right, wrong[None]]))

    def prefer_far(self, c):  # the re-rating favours the pose farthest from the truth
        return -np.einsum("mij,ij->m", c.hyps.T_cam_obj[:, :3, :3], scenes.T[:3, :3])

    monkeypatch.setattr(est_mod.Estimator, "rerate", prefer_far)
    cfg = _config(str(path))
    by_rating = estimate_pose(scenes.present, scenes.obj, "both+handcrafted", config=cfg.replace(refine__by_confidence=False))
    by_conf = estimate_pose(scenes.present, scenes.obj, "both+handcrafted", config=cfg.replace(refine__by_confidence=True))
    assert by_rating.chosen_index == 3 and not by_rating.found
    assert by_conf.chosen_index in (0, 1, 2) and by_conf.found
    assert by_conf.confidence > by_rating.confidence
    assert np.linalg.norm(by_conf.T_cam_obj[:3, 3] - scenes.T[:3, 3]) < 0.005


def test_a_trusted_pick_gives_way_to_a_candidate_more_likely_right(scenes, calibration, monkeypatch):
    """Every refined candidate is weighed, not only where the rater's pick is untrusted: a pick
    of confidence 0.6 (found) yields to a candidate of 0.9; ties keep the best re-rated."""
    from app.estimation import stages

    _given(monkeypatch, _jitter(scenes.T, 8, 9, 0.004, 5.0))
    seen = []

    def weighed(self, c, T, chosen, ratings):  # the first (best re-rated) 0.6, the third 0.9
        seen.append(len(T))
        return np.array([0.6] if len(T) == 1 else [0.9 if j == 1 else 0.6 for j in range(len(T))])

    monkeypatch.setattr(stages.Confidence, "of_candidates", weighed)
    est = estimate_pose(scenes.present, scenes.obj, "both+handcrafted", config=_config(calibration))
    by_rating = estimate_pose(scenes.present, scenes.obj, "both+handcrafted",
                              config=_config(calibration, refine__by_confidence=False))
    assert seen[:2] == [1, 4]  # the first alone, then the other four
    assert est.chosen_index != by_rating.chosen_index

    monkeypatch.setattr(stages.Confidence, "of_candidates", lambda self, c, T, chosen, ratings: np.full(len(T), 0.6))
    tie = estimate_pose(scenes.present, scenes.obj, "both+handcrafted", config=_config(calibration))
    assert tie.chosen_index == by_rating.chosen_index


def test_suppression_keeps_distinct_instances_and_one_pose_each(scenes, calibration, monkeypatch):
    T = np.concatenate([_jitter(scenes.T, 15, 5, 0.004, 5.0), _jitter(scenes.T2, 15, 6, 0.004, 5.0)])
    _given(monkeypatch, T)
    ests = estimate_poses(scenes.two, scenes.obj, "both+handcrafted", instances=None, config=_config(calibration))
    assert len(ests) == 2 and all(e.found for e in ests)
    got = sorted(float(np.linalg.norm(e.T_cam_obj[:3, 3] - scenes.T[:3, 3])) for e in ests)
    assert got[0] < 0.01 and abs(got[1] - 0.12) < 0.01  # one on each box
    single = estimate_pose(scenes.two, scenes.obj, "both+handcrafted", config=_config(calibration))
    np.testing.assert_array_equal(single.T_cam_obj, ests[0].T_cam_obj)  # the first is the single answer
    one = estimate_poses(scenes.two, scenes.obj, "both+handcrafted", instances=1, config=_config(calibration))
    assert len(one) == 1


def test_the_bop_csv_score_is_the_confidence(tmp_path):
    from app.bop import load_results_csv
    from app.evaluation.toy import write_toy_dataset
    from app.studies.bop_runner import run_bop

    toy = write_toy_dataset(tmp_path / "ds", n_images=2, seed=1)
    from app.bop import BopDataset

    ds = BopDataset(toy)

    def stub(frame, obj, method, scorer=None, config=None, gt_T_cam_obj=None):
        T = next(g.T_cam_obj for g in ds.gt("test", frame.scene_id, frame.im_id) if g.obj_id == obj)
        return PoseEstimate(str(obj), T, 7.5, _hyps(T[None]), np.ones(1), 0, {}, confidence=0.25 + 0.01 * obj,
                            found=False)

    run_bop(toy, "ppf", tmp_path / "r.csv", estimator=stub, get_object=lambda o: o, config=object(), progress=False)
    rows = load_results_csv(tmp_path / "r.csv")
    assert rows and all(abs(r.score - (0.25 + 0.01 * r.obj_id)) < 1e-6 for r in rows)


def test_the_evidence_cache_is_rebuilt_for_retrained_weights_of_the_same_size(tmp_path, monkeypatch):
    """A retrained network has the same byte size as the old one; its evidence must not be
    mistaken for the old network's (the calibration cache was keyed by the size)."""
    from app.studies import calibration as cal

    w = tmp_path / "w.pt"
    w.write_bytes(b"a" * 64)
    monkeypatch.setattr(cal, "DEFAULT_WEIGHTS", w)
    before = cal._settings_key("both+zephyr", EstimatorConfig())
    w.write_bytes(b"b" * 64)
    assert cal._settings_key("both+zephyr", EstimatorConfig()) != before
    w.write_bytes(b"a" * 64)
    assert cal._settings_key("both+zephyr", EstimatorConfig()) == before


def test_the_evidence_cache_keeps_each_final_pose_and_an_older_layout_is_built_again(tmp_path):
    """The cache holds each query's final pose, so evidence of a new kind can be computed without
    estimating again; a cache of the older layout (no poses) is not taken for a complete one."""
    from app.studies import calibration as cal

    T = np.eye(4)
    T[:3, 3] = (0.1, -0.2, 0.7)
    row = {"scene_id": 1, "im_id": 2, "obj_id": 3, "inst_count": 1, "present": True, "mssd_d": 0.01, "right": True,
           "has_pose": True, "x": np.arange(len(FEATURES), dtype=np.float64), "T": T.reshape(16)}
    absent = dict(row, present=False, right=False, has_pose=False, mssd_d=np.inf, T=np.full(16, np.nan))
    path = tmp_path / "ev.npz"
    cal._save(path, [row, absent], "key")
    back = cal.cached_rows(path, "key")
    assert len(back) == 2 and np.array_equal(back[0]["T"].reshape(4, 4), T) and np.isnan(back[1]["T"]).all()
    assert cal.cached_rows(path, "other settings") == []
    old = {k: v for k, v in np.load(path).items() if k != "T"}
    np.savez(path, **old)
    assert cal.cached_rows(path, "key") == []


def test_the_colour_gap_tells_the_object_from_a_surface_of_its_shape_in_other_colours(scenes):
    """The same depth, the box's print replaced by one flat colour (what an absent object's best
    pose lies on: some other surface): the colour gap grows, the colour fit falls."""
    from app.estimation.confidence import pose_evidence
    from app.scoring.features import prepare_observation

    f = scenes.present
    painted = RGBDFrame(np.where((f.depth > 0)[..., None] & (f.rgb != 150).any(-1, keepdims=True),
                                 np.array([30, 160, 40], np.uint8), f.rgb), f.depth, f.camera)
    hyps = _hyps(scenes.T[None])
    ev = {k: pose_evidence(prepare_observation(fr), scenes.obj, scenes.T, hyps, np.zeros(1), 0, "handcrafted")
          for k, fr in (("there", f), ("painted", painted))}
    assert ev["there"]["colour_gap"] < 0.5 * ev["painted"]["colour_gap"]
    assert ev["there"]["colour_fit"] > ev["painted"]["colour_fit"]
    assert ev["there"]["support"] == ev["painted"]["support"]  # the geometry is the same


def test_the_balanced_colour_fit_holds_under_another_exposure_and_white_balance(scenes):
    """The same frame as a camera with another exposure and white balance would give it (every
    pixel darker, its blue cut): the raw colour fit falls by half or more, the balanced one stays
    near the evenly lit frame's and still tells the object from a surface in other colours."""
    import cv2

    from app.estimation.confidence import pose_evidence
    from app.scoring.features import prepare_observation

    f = scenes.present
    hsv = cv2.cvtColor(f.rgb, cv2.COLOR_RGB2HSV).astype(np.float32)
    hsv[..., 1] *= 0.6  # washed out
    hsv[..., 2] *= 0.7  # darker
    relit = RGBDFrame(cv2.cvtColor(np.clip(hsv, 0, 255).astype(np.uint8), cv2.COLOR_HSV2RGB), f.depth, f.camera)
    painted = RGBDFrame(np.where((f.depth > 0)[..., None] & (f.rgb != 150).any(-1, keepdims=True),
                                 np.array([30, 160, 40], np.uint8), f.rgb), f.depth, f.camera)
    hyps = _hyps(scenes.T[None])
    ev = {k: pose_evidence(prepare_observation(fr), scenes.obj, scenes.T, hyps, np.zeros(1), 0, "handcrafted")
          for k, fr in (("there", f), ("relit", relit), ("painted", painted))}
    assert ev["relit"]["colour_fit"] < 0.5 * ev["there"]["colour_fit"]
    assert ev["relit"]["colour_fit_balanced"] > 0.8 * ev["there"]["colour_fit_balanced"]
    assert ev["painted"]["colour_fit_balanced"] < 0.6 * ev["relit"]["colour_fit_balanced"]


def test_a_colourless_model_is_weighed_by_the_fit_without_colour(scenes, tmp_path):
    """A model without colours has no colour gap (NaN): its confidence comes from the rater's
    `/no_colour` entry, never from a colour it does not have; without that entry it gets none."""
    from app.estimation.confidence import NO_COLOUR, calibration_for, confidence_of, pose_evidence
    from app.scoring.features import prepare_observation

    plain = SimpleNamespace(name="box", model=replace_colours(scenes.model))
    ev = pose_evidence(prepare_observation(scenes.present), plain, scenes.T, _hyps(scenes.T[None]), np.zeros(1), 0,
                       "handcrafted")
    assert np.isnan(ev["colour_gap"]) and np.isfinite(ev["colour_fit"])
    with_colour = LogisticCalibration(("margin", "colour_gap"), np.zeros(2), np.ones(2), np.array([1.0, -5.0]), 0.0)
    without = LogisticCalibration(("margin",), np.zeros(1), np.ones(1), np.array([0.2]), -1.0)
    p = tmp_path / "c.json"
    p.write_text(json.dumps({"raters": {"handcrafted": with_colour.to_json(),
                                        "handcrafted" + NO_COLOUR: without.to_json()}}))
    assert calibration_for(ev, "handcrafted", p).features == ("margin",)
    assert confidence_of(ev, "handcrafted", p) == pytest.approx(without.probability(ev))
    coloured = {**ev, "colour_gap": 0.1}
    assert confidence_of(coloured, "handcrafted", p) == pytest.approx(with_colour.probability(coloured))
    p.write_text(json.dumps({"raters": {"handcrafted": with_colour.to_json()}}))
    assert confidence_of(ev, "handcrafted", p) is None


def replace_colours(model):
    from dataclasses import replace

    return replace(model, colors=np.zeros_like(model.colors), has_color=False)


def test_the_fit_and_its_colourless_twin_weigh_every_query():
    """Synthetic evidence where the colour gap tells right from wrong and the margin only
    partly: the colour fit separates better; queries of colourless models (NaN gap) get the
    twin's probability, not 0 and not NaN."""
    from app.studies import calibration as cal

    rng = np.random.default_rng(0)
    n = 400
    y = rng.random(n) < 0.4
    x = np.full((n, len(FEATURES)), 0.0)
    x[:, FEATURES.index("margin")] = np.where(y, 2.0, 0.0) + rng.normal(0, 1.5, n)
    x[:, FEATURES.index("colour_gap")] = np.where(y, 0.1, 0.5) + rng.normal(0, 0.08, n)
    x[:, FEATURES.index("colour_fit")] = rng.normal(0, 0.05, n)
    x[::10, FEATURES.index("colour_gap")] = np.nan  # colourless models
    data = {"x": x, "right": y, "present": np.ones(n, bool), "features": np.array(FEATURES)}
    feats = ("margin", "colour_fit", "colour_gap")
    model = cal.fit_logistic(x, y, features=feats)
    twin = cal.fit_logistic(x, y, features=cal.without_colour(feats))
    assert twin.features == ("margin", "colour_fit")
    p = cal.probabilities(model, data, twin)
    assert np.isfinite(p).all() and (p[::10] > 0).all()
    np.testing.assert_allclose(p[::10], cal.probabilities(twin, {**data, "x": x[::10], "right": y[::10]}))
    coloured = np.isfinite(x[:, FEATURES.index("colour_gap")])
    acc = lambda q: ((q > 0.5) == y)[coloured].mean()  # noqa: E731
    assert acc(p) > 0.95 and acc(p) > acc(cal.probabilities(twin, data)) + 0.1


def _bent_evidence(n: int, seed: int):
    """Evidence whose P(right) is a steep step in the margin (0.1 below 1, 0.9 above), which a
    logistic of the margin smooths into a slope: too high below the step, too low above."""
    rng = np.random.default_rng(seed)
    x = np.zeros((n, len(FEATURES)))
    m = rng.normal(1.0, 1.5, n)
    x[:, FEATURES.index("margin")] = m
    y = rng.random(n) < np.where(m > 1.0, 0.9, 0.1)
    return x, y, np.arange(n) // 10  # ten queries per "scene"


def test_the_isotonic_map_calibrates_what_the_logistic_cannot_and_keeps_its_ranking(tmp_path):
    from app.studies import calibration as cal

    x, y, groups = _bent_evidence(3000, 0)
    feats = ("margin",)
    plain = cal.fit_logistic(x, y, features=feats)
    bent = cal.fit_calibration(x, y, groups, features=feats)
    assert np.all(np.diff(bent.iso_x) > 0) and np.all(np.diff(bent.iso_y) > 0)  # strictly increasing
    xt, yt, _ = _bent_evidence(3000, 1)  # new queries
    data = {"x": xt, "right": yt, "present": np.ones(len(yt), bool), "features": np.array(FEATURES)}
    p0, p1 = cal.probabilities(plain, data), cal.probabilities(bent, data)
    e0, e1 = cal.expected_calibration_error(p0, yt), cal.expected_calibration_error(p1, yt)
    assert e1 < 0.03 < e0, (e0, e1)
    assert np.array_equal(np.argsort(p0, kind="stable"), np.argsort(p1, kind="stable"))  # the same ranking
    # the map travels in the calibration file; a file without it is read as the plain logistic
    path = tmp_path / "calibration.json"
    path.write_text(json.dumps({"raters": {"zephyr": bent.to_json(), "other": plain.to_json()}}))
    again, old = load_calibration("zephyr", path), load_calibration("other", path)
    ev = {"margin": 1.7}
    assert again.probability(ev) == bent.probability(ev) and old.iso_x is None
    assert old.probability(ev) == plain.probability(ev) != again.probability(ev)


def test_a_check_says_what_ece_a_perfect_calibration_would_show_on_its_set():
    """On a small set ECE is mostly noise: a calibrated confidence's own ECE sits at the noise
    figure the check reports, a miscalibrated one (every confidence 0.3 too high) far above it,
    and the noise figure falls as the set grows."""
    from app.studies import calibration as cal

    rng = np.random.default_rng(3)
    small = rng.uniform(0.0, 1.0, 180)
    floor = cal.ece_if_calibrated(small)
    assert 0.03 < floor["median"] < floor["p95"] < 0.12
    right = (rng.random(180) < small).astype(float)
    data = {"right": right, "present": np.ones(180, bool)}
    fig = cal.check(small, data, 0.5)
    assert fig["ece_if_calibrated"] == floor and fig["ece"] < 2 * floor["p95"]
    over = np.clip(small + 0.3, 0, 1)
    assert cal.check(over, data, 0.5)["ece"] > 2 * floor["p95"]
    assert cal.ece_if_calibrated(rng.uniform(0.0, 1.0, 5000))["median"] < floor["median"] / 3
