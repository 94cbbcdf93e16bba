"""The per-frame scene: what the stages derive from a frame is made once and changes no number.

Two objects (here: the box and a scaled copy, so their PPF tables differ) estimated on one
`Scene` must give exactly the poses each gets on its own frame, while the scene's normals, the
SIFT keypoints, the observation and the support plane are computed once, also when the objects
run on several threads (`estimate_scene`).
"""

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from types import SimpleNamespace

import numpy as np
import pytest
import trimesh
from _objects import box_on_plane

import app.geometry.scene as scene_mod
from app.core.types import replace
from app.estimation.estimator import EstimatorConfig, estimate_pose
from app.estimation.scene_estimate import estimate_scene
from app.geometry.scene import Scene
from app.hypotheses.ppf import ppf_hypotheses
from app.hypotheses.ppf_model import PPFModel, build_ppf_model
from app.hypotheses.sift import SiftModel
from app.studies.hypothesis_scenes import object_model_from_mesh


class _Obj(SimpleNamespace):
    def extra(self, file, what, loader):  # a library object's stage extras, already built
        return self.extras[file]


def _extras(m):
    return {"ppf.npz": build_ppf_model(m), "sift.npz": SiftModel.empty(m.diameter, "no texture in this test")}


@pytest.fixture(scope="module")
def world():
    frame, model, T = box_on_plane()
    small = replace(model, name="small", points=model.points * 0.8, diameter=model.diameter * 0.8)
    objs = [_Obj(name=m.name, model=m, extras=_extras(m)) for m in (model, small)]
    return SimpleNamespace(frame=frame, objs=objs, T=T)


def test_a_part_is_made_once_per_parameters_and_read_only():
    frame, _, _ = box_on_plane()
    s = Scene(frame)
    n5, n5b, n2 = s.normals(5), s.normals(5), s.normals(2)
    assert n5 is n5b and n2 is not n5
    assert not n5.flags.writeable and not s.points(2)[0].flags.writeable
    assert Scene.of(s) is s and Scene.of(frame) is not s
    with pytest.raises(TypeError):
        Scene(s)
    calls = []
    assert s.memo("k", lambda: calls.append(1) or 7) == 7 and s.memo("k", lambda: calls.append(1) or 8) == 7
    assert calls == [1]


def test_objects_on_one_scene_get_the_poses_they_get_alone(world, monkeypatch):
    made = []
    real = scene_mod.normals_from_depth
    monkeypatch.setattr(scene_mod, "normals_from_depth",
                        lambda *a, **k: made.append((k.get("step"), k.get("one_sided", False))) or real(*a, **k))
    cfg = EstimatorConfig(seed=0)
    alone = [estimate_pose(world.frame, o, "ppf+oracle", config=cfg, gt_T_cam_obj=world.T) for o in world.objs]
    shared = Scene(world.frame)
    made.clear()
    together = [estimate_pose(shared, o, "ppf+oracle", config=cfg, gt_T_cam_obj=world.T) for o in world.objs]
    for a, b in zip(alone, together, strict=True):
        np.testing.assert_array_equal(a.T_cam_obj, b.T_cam_obj)
        np.testing.assert_array_equal(a.hypotheses.T_cam_obj, b.hypotheses.T_cam_obj)
        assert a.score == b.score
    # PPF's (one-sided) and the alignment's (central) normals: one image each for both objects
    assert sorted(made) == [(5, False), (5, True)]


def test_ppf_on_a_used_scene_equals_ppf_on_the_frame(world):
    table: PPFModel = world.objs[0].extras["ppf.npz"]
    model = world.objs[0].model
    scene = Scene(world.frame)
    ppf_hypotheses(scene, world.objs[1].extras["ppf.npz"], world.objs[1].model, seed=0)  # the other object first
    a = ppf_hypotheses(world.frame, table, model, seed=0)
    b = ppf_hypotheses(scene, table, model, seed=0)
    np.testing.assert_array_equal(a.T_cam_obj, b.T_cam_obj)
    np.testing.assert_array_equal(a.scores, b.scores)


@pytest.mark.parametrize("threads", [1, 3])
def test_estimate_scene_gives_each_object_its_own_pose_and_says_not_here(world, threads):
    cfg = EstimatorConfig(seed=0)
    ball = replace(object_model_from_mesh(trimesh.creation.icosphere(3, 0.05), name="ball"), name="ball")
    far = _Obj(name="ball", model=ball, extras=_extras(ball))  # not in the image
    got = estimate_scene(world.frame, [*world.objs, far], "both+zephyr", config=cfg, threads=threads)
    assert list(got) == ["box", "small", "ball"]
    for o in world.objs:
        alone = estimate_pose(world.frame, o, "both+zephyr", config=cfg)
        np.testing.assert_array_equal(got[o.name].T_cam_obj, alone.T_cam_obj)
        np.testing.assert_array_equal(got[o.name].hypothesis_scores, alone.hypothesis_scores)
        assert got[o.name].confidence == alone.confidence
    assert got["ball"] is None or not got["ball"].found or got["ball"].confidence < got["box"].confidence


def test_a_part_asked_for_by_many_threads_at_once_is_built_once():
    frame, _, _ = box_on_plane()
    s = Scene(frame)
    calls, gate = [], threading.Barrier(6)

    def build():
        calls.append(1)
        time.sleep(0.05)  # long enough for every other thread to arrive meanwhile
        return object()

    def ask(_):
        gate.wait()
        return s.memo("slow", build), s.normals(5)

    with ThreadPoolExecutor(6) as ex:
        got = list(ex.map(ask, range(6)))
    assert len(calls) == 1 and len({id(a) for a, _ in got}) == 1 and len({id(n) for _, n in got}) == 1
