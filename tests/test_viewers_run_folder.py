"""Run folder format: round trip, grasp additions, and clear errors for bad folders."""

import json

import numpy as np
import pytest

from app.core.errors import AppError
from app.core.types import Grasp
from app.viewers.run_folder import add_grasp_trial, load_run, save_run_frame
from app.viewers.synthetic import make_synthetic_frame


@pytest.fixture(scope="module")
def synth():
    return make_synthetic_frame(width=64, height=48, n_hyps=12, seed=3)


def test_round_trip_keeps_every_array(tmp_path, synth):
    folder = save_run_frame(tmp_path, **synth)
    assert folder.parent.name == "frames" and (folder / "meta.json").is_file()
    run = load_run(tmp_path)
    assert run.names() == [folder.name]
    rf = run.frames[0]
    e0, e1 = synth["estimate"], rf.estimate
    assert np.array_equal(rf.frame.rgb, synth["frame"].rgb) and np.array_equal(rf.frame.depth, synth["frame"].depth)
    assert np.allclose(e1.hypotheses.T_cam_obj, e0.hypotheses.T_cam_obj)
    assert np.allclose(e1.hypothesis_scores, e0.hypothesis_scores)
    assert np.array_equal(e1.hypotheses.source, e0.hypotheses.source)
    assert e1.chosen_index == e0.chosen_index and e1.timings_s == e0.timings_s
    assert np.allclose(rf.gt_T_cam_obj, synth["gt_T_cam_obj"]) and np.allclose(rf.T_world_cam, synth["T_world_cam"])
    assert len(rf.grasps) == len(synth["grasps"]) and rf.executed_success is True
    assert np.allclose(rf.executed_grasp.T_obj_grasp, synth["executed_grasp"].T_obj_grasp)
    assert rf.joint_trajectory.shape == synth["joint_trajectory"].shape
    # A single frame folder loads too.
    assert load_run(folder).names() == [folder.name]


def test_add_grasp_trial_updates_only_what_is_given(tmp_path, synth):
    kw = dict(synth, grasps=None, executed_grasp=None, executed_success=None, joint_trajectory=None)
    folder = save_run_frame(tmp_path, **kw, name="a")
    assert load_run(tmp_path).frames[0].executed_grasp is None
    g = Grasp(np.eye(4), 0.05, 0.7)
    add_grasp_trial(tmp_path, "a", grasps=[g, g], executed_grasp=g, executed_success=False)
    rf = load_run(tmp_path).frames[0]
    assert len(rf.grasps) == 2 and rf.executed_success is False and rf.executed_grasp.width == 0.05
    assert np.allclose(rf.gt_T_cam_obj, synth["gt_T_cam_obj"])  # kept
    assert not any(p.name.startswith(".") for p in folder.parent.iterdir())  # no partial folders left


def test_missing_and_empty_run_folders_say_what_to_do(tmp_path):
    with pytest.raises(AppError, match="does not exist"):
        load_run(tmp_path / "nope")
    with pytest.raises(AppError, match="holds no results"):
        load_run(tmp_path)
    (tmp_path / "frames" / "x").mkdir(parents=True)
    with pytest.raises(AppError, match="holds no results"):
        load_run(tmp_path)


def test_corrupt_frame_names_the_folder(tmp_path, synth):
    folder = save_run_frame(tmp_path, **synth, name="bad")
    (folder / "arrays.npz").write_bytes(b"not a zip")
    with pytest.raises(AppError, match="bad.*corrupt"):
        load_run(tmp_path)
    meta = json.loads((folder / "meta.json").read_text())
    meta["format"] = "something-else"
    (folder / "meta.json").write_text(json.dumps(meta))
    with pytest.raises(AppError, match="not a zephyr-run-frame"):
        load_run(tmp_path)
