"""`estimate --object A B` / `--all`: every object on one scene, each as it is alone.

A robot asks for every known object of a frame. Several objects give one JSON entry each in
the order asked, and each entry is the one a run for that object alone prints (same seeds).
"""

import json

import pytest
from _cli_world import build_world

from app.cli import main
from app.registration import register_object


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    w = build_world(tmp_path_factory.mktemp("objects"))
    register_object(w / "box.obj", "box", w / "ppf_lib", skip=("sift", "grasps"), progress=False)
    register_object(w / "toy" / "models" / "obj_000001.ply", "obj1", w / "ppf_lib", units="mm",
                    skip=("sift", "grasps"), progress=False)
    return w


def _run(world, tmp_path, name, *which):
    out = tmp_path / f"{name}.json"
    rc = main(["estimate", "--library", str(world / "ppf_lib"), *which, "--method", "ppf", "--no-icp",
               "--rgb", str(world / "rgb.png"), "--depth", str(world / "depth.png"), "--camera",
               str(world / "camera.json"), "--json", str(out)])
    assert rc == 0
    return json.loads(out.read_text())


def _pose(entry):
    return entry["T_cam_obj"], entry["score"], entry["n_hypotheses"]


def test_several_objects_give_each_the_answer_it_gets_alone(world, tmp_path):
    both = _run(world, tmp_path, "both", "--object", "obj1", "box")
    every = _run(world, tmp_path, "all", "--all")
    assert [e["object"] for e in both["objects"]] == ["obj1", "box"]
    assert sorted(e["object"] for e in every["objects"]) == ["box", "obj1"]
    assert set(both["found"]) <= {"obj1", "box"} and both["seconds"] > 0
    for entry in both["objects"]:
        alone = _run(world, tmp_path, entry["object"], "--object", entry["object"])
        assert "objects" not in alone  # one object: its own JSON, as before
        assert _pose(entry) == _pose(alone)
        assert _pose(entry) == _pose(next(e for e in every["objects"] if e["object"] == entry["object"]))


def test_an_object_not_in_the_library_is_a_clean_error(world, tmp_path, capfd):
    rc = main(["estimate", "--library", str(world / "ppf_lib"), "--object", "box", "nothere", "--rgb",
               str(world / "rgb.png"), "--depth", str(world / "depth.png"), "--camera", str(world / "camera.json")])
    assert rc != 0
    err = capfd.readouterr().err
    assert "nothere" in err and "Traceback" not in err


def test_the_picture_of_several_objects_draws_only_the_ones_found(tmp_path, monkeypatch):
    from types import SimpleNamespace

    import numpy as np

    import app.viewers.pictures as pictures
    from app.commands.estimate import _picture

    drawn = []
    monkeypatch.setattr(pictures, "hypotheses_overlay", lambda img, *a, **k: drawn.append(k.get("label")) or img)
    frame = SimpleNamespace(rgb=np.zeros((8, 8, 3), np.uint8), K=np.eye(3))

    def obj(name):
        return SimpleNamespace(name=name, model=SimpleNamespace(points=np.zeros((3, 3))))

    def est(found):
        return SimpleNamespace(found=found, hypotheses=SimpleNamespace(T_cam_obj=np.zeros((0, 4, 4))),
                               hypothesis_scores=np.zeros(0), T_cam_obj=np.eye(4))

    _picture(tmp_path / "p.png", frame, [(obj("a"), est(True)), (obj("b"), est(False))], several=True)
    assert drawn == ["1 of 2 objects found: a"] and (tmp_path / "p.png").is_file()
    drawn.clear()
    _picture(tmp_path / "q.png", frame, [(obj("b"), est(False))], several=True)
    assert drawn == ["0 of 1 objects found"]  # the frame with the label, no pose
