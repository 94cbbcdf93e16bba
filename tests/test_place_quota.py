"""PPF's place quota: poses crowding one place must not push a small object's place out of the
kept list (the demo's half-hidden duck behind a box: its right pose re-scored 300th of 400)."""

from __future__ import annotations

import numpy as np

from app.hypotheses.pose_clusters import place_quota_order


def _crowded(rng):
    face = np.array([0.3, 0.0, 1.0]) + rng.uniform(-0.03, 0.03, size=(40, 3))  # one box face
    duck = np.array([0.0, 0.1, 1.0]) + rng.uniform(-0.005, 0.005, size=(3, 3))  # the object's place
    return np.concatenate([face, duck])  # re-score order: the face's poses first


def test_a_crowded_place_leaves_room_for_another():
    centres = _crowded(np.random.default_rng(0))
    order = np.arange(len(centres))
    plain = order[:10]
    assert not np.isin(plain, [40, 41, 42]).any()  # without a quota the face fills the top ten
    q = place_quota_order(centres, order, radius=0.1, quota=5)
    assert sorted(q.tolist()) == order.tolist()  # a reordering, nothing lost
    assert q[0] == 0 and set(q[:8].tolist()) == {0, 1, 2, 3, 4, 40, 41, 42}
    assert np.all(np.diff(q[:8]) > 0) and np.all(np.diff(q[8:]) > 0)  # each part keeps its order


def test_no_quota_keeps_the_order():
    centres = _crowded(np.random.default_rng(1))
    order = np.random.default_rng(2).permutation(len(centres))
    assert np.array_equal(place_quota_order(centres, order, radius=0.1, quota=0), order)
    assert np.array_equal(place_quota_order(centres, order, radius=0.1, quota=len(centres)), order)


def test_the_quota_counts_the_poses_taken_not_all_poses():
    # two poses 0.15 apart with a third between them: the third is near both, the ends are not
    centres = np.array([[0.0, 0, 1], [0.15, 0, 1], [0.075, 0, 1], [1.0, 0, 1]])
    q = place_quota_order(centres, np.array([0, 2, 1, 3]), radius=0.1, quota=1)
    assert q.tolist() == [0, 1, 3, 2]  # 2 deferred behind 0; 1 is not near 0, so it is taken
    q = place_quota_order(centres, np.array([2, 0, 1, 3]), radius=0.1, quota=1)
    assert q.tolist() == [2, 3, 0, 1]  # 2 taken first defers both ends
