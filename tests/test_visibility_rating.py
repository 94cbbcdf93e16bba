"""Visibility-aware rating: poses whose points land off the image, over depth holes or behind the
observed surface never outrank a pose that explains the frame (network and hand-written score)."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch
from _objects import box_on_plane  # noqa: E402

from app.core.types import PoseHypotheses, RGBDFrame
from app.estimation.estimator import EstimatorConfig, rate_hypotheses
from app.scoring.features import point_differences_full, prepare_observation
from app.scoring.visibility import demote_unsupported, move_below, visible_support


@pytest.fixture(scope="module")
def holey_scene():
    """The box on a plane; a band of the plane to the box's right has no depth (a real sensor's
    hole), and the hypotheses: [0] the true pose 4 mm off, then copies moved off the image, onto
    the hole, and far behind the observed surface."""
    frame, model, T = box_on_plane()
    depth = frame.depth.copy()
    depth[:, 110:] = 0.0  # the hole: every pixel right of column 110
    frame = RGBDFrame(frame.rgb, depth, frame.camera)
    K = frame.K

    def moved_to(u: float, v: float, z: float) -> np.ndarray:
        """T with its origin moved to pixel (u, v) at depth z."""
        T2 = T.copy()
        T2[:3, 3] = z * np.linalg.inv(K) @ np.array([u, v, 1.0])
        return T2

    z0 = T[2, 3]
    near = T.copy()
    near[:3, 3] += (0.004, 0.0, 0.0)
    hyps = [near]
    hyps += [moved_to(u, 60, z0) for u in (-60.0, -120.0, 230.0)]  # off the image
    hyps += [moved_to(u, v, z0) for u, v in ((130.0, 40.0), (140.0, 80.0), (150.0, 60.0))]  # over the hole
    hyps += [moved_to(80.0, 60.0, z0 + d) for d in (0.4, 0.8)]  # far behind the observed surface
    hyps = np.stack(hyps)
    return frame, SimpleNamespace(name="box", model=model), PoseHypotheses(hyps, np.zeros(len(hyps)), np.zeros(len(hyps), np.int8))


def test_support_is_the_explained_share_of_all_points(holey_scene):
    frame, obj, hyps = holey_scene
    pd = point_differences_full(prepare_observation(frame), obj.model, hyps, need_mask=True)
    s = visible_support(pd.features, pd.valid)
    assert s[0] > 0.3  # about the camera-facing half of the box
    assert np.all(s[1:] < 0.025)  # off the image, over the hole or behind the surface: nothing explained


@pytest.mark.parametrize("rater", ["zephyr", "handcrafted"])
def test_only_the_visible_pose_can_rank_first(holey_scene, rater):
    frame, obj, hyps = holey_scene
    # Free-space and support-plane pruning off, so that the support rule alone is tested.
    cfg = EstimatorConfig().replace(rating__free_space_threshold=None, rating__support_plane_threshold=None,
                                  rating__exact_top_n=4)
    ratings = rate_hypotheses(frame, obj, hyps, rater, cfg, {})
    assert int(np.argmax(ratings)) == 0
    assert np.all(ratings[1:] < ratings[0])


def test_move_below_keeps_order_and_pruned():
    s = np.array([3.0, 9.0, -np.inf, 1.0, 5.0])
    out = move_below(s, np.array([False, True, True, False, True]))
    assert np.isneginf(out[2])
    assert out[1] < min(out[0], out[3]) and out[4] < out[1]  # below the rest, order kept
    assert out[0] == 3.0 and out[3] == 1.0


def test_demote_unsupported_relative_to_the_best():
    s = np.array([1.0, 5.0, 4.0, -np.inf])
    sup = np.array([0.40, 0.10, 0.30, 0.9])  # the pruned one's support does not count
    out = demote_unsupported(s, sup, ratio=0.5)
    assert np.argsort(-out).tolist()[:3] == [2, 0, 1]
    assert np.array_equal(demote_unsupported(s, np.zeros(4), ratio=0.5), s)  # nothing supported: as it was


def test_demote_unsupported_below_the_least_support():
    s = np.array([1.0, 5.0, 4.0, 3.0])
    sup = np.array([0.30, 0.01, 0.02, 0.03])
    assert np.argsort(-demote_unsupported(s, sup, least=0.025)).tolist() == [3, 0, 1, 2]
    assert np.array_equal(demote_unsupported(s, sup), s)  # both rules off


def test_gate_off_leaves_the_scores_alone(holey_scene):
    frame, obj, hyps = holey_scene
    cfg = EstimatorConfig().replace(rating__free_space_threshold=None, rating__support_plane_threshold=None,
                                    rating__min_support=None, rating__exact_top_n=0)
    a = rate_hypotheses(frame, obj, hyps, "handcrafted", cfg, {})
    from app.scoring.handcrafted import handcrafted_scores

    with torch.no_grad():
        b = handcrafted_scores(prepare_observation(frame), obj.model, hyps)
    assert np.array_equal(a, b)
