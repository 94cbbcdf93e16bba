"""The malformed inputs of issue 25, one test each, and the depth-scale warnings: every bad file
or flag ends in one clear line that names it, exit 2, nothing written (the contract of
`test_fuzz_cli.py`, here case by case with the expected message).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from _cli_world import build_world, clean_error, json_edit, run_cli, write_text  # noqa: E402

from app.bop import BopDataset
from app.bop import io as bio
from app.commands.estimate import load_input
from app.core.types import CameraIntrinsics
from app.core.validate import float_in, int_in, positive_int
from app.studies.bop_runner import run_bop


@pytest.fixture(scope="module")
def world(tmp_path_factory) -> Path:
    return build_world(tmp_path_factory.mktemp("world"))


def _camera(world: Path, c: Path, **change) -> Path:
    d = json.loads((world / "camera.json").read_text())
    d.update(change)
    p = c / "camera.json"
    p.write_text(json.dumps(d))
    return p


def _estimate(world: Path, c: Path, camera=None, library=None, obj="box", rgb=None) -> list:
    return ["estimate", "--library", library or world / "lib", "--object", obj, "--rgb", rgb or world / "rgb.png",
            "--depth", world / "depth.png", "--camera", camera or world / "camera.json", "--json", c / "e.json"]


def _toy_copy(world: Path, c: Path) -> Path:
    shutil.copytree(world / "toy", c / "toy")
    return c / "toy"


def _case_fx_text(w, c):
    return _estimate(w, c, camera=_camera(w, c, fx="abc")), "camera.json: 'fx' must be a number, got 'abc'"


def _case_manifest_without_diameter(w, c):
    shutil.copytree(w / "lib", c / "lib")
    json_edit(c / "lib" / "box" / "manifest.json", lambda d: d.pop("diameter"))
    return _estimate(w, c, library=c / "lib"), "manifest.json: missing key 'diameter'"


def _case_gt_translation_text(w, c):
    toy = _toy_copy(w, c)
    json_edit(toy / "test/000001/scene_gt.json", lambda d: d["1"][0].__setitem__("cam_t_m2c", "0 0 500"))
    return (["evaluate", "--dataset", toy, "--results", w / "gt.csv", "--quiet"],
            "scene_gt.json, image 1, pose 0: 'cam_t_m2c' must be a list of 3 numbers")


def _case_target_without_model(w, c):
    toy = _toy_copy(w, c)
    (toy / "test_targets_bop19.json").write_text(json.dumps([{"scene_id": 1, "im_id": 0, "obj_id": 9,
                                                              "inst_count": 1}]))
    return ["bop", "--dataset", toy, "--method", "ppf", "--out", c / "r.csv", "--quiet"], \
        "object 9 is a target of"


def _case_models_info_without_diameters(w, c):
    toy = _toy_copy(w, c)
    json_edit(toy / "models/models_info.json", lambda d: [e.pop("diameter") for e in d.values()])
    return (["evaluate", "--dataset", toy, "--results", w / "gt.csv", "--quiet"],
            "models_info.json, object 1: missing key 'diameter'")


def _case_camera_eye_nan(w, c):
    return (["grasp", "--library", w / "lib", "--object", "box", "--camera-eye", "nan", "nan", "nan"],
            "argument --camera-eye: 'nan' is not a finite number")


def _case_voxel_zero(w, c):
    return (["scan", c / "scan", "--board", w / "board.json", "--out", c / "out", "--voxel-mm", "0"],
            "argument --voxel-mm: must be at least 0.5 and at most 20, got 0")


def _case_negative_fx(w, c):
    return _estimate(w, c, camera=_camera(w, c, fx=-120.0)), "focal length fx = -120.0 must be a finite positive"


def _case_cx_outside(w, c):
    return (_estimate(w, c, camera=_camera(w, c, width=640, height=480, cx=5000.0)),
            "principal point cx = 5000.0 lies outside the 640x480 image")


def _case_pose_noise_negative(w, c):
    return (["grasp", "--library", w / "lib", "--object", "box", "--pose-noise", "-5", "-5"],
            "argument --pose-noise: must be >= 0, got -5")


def _case_stride_zero(w, c):
    return (["scan", c / "scan", "--board", w / "board.json", "--out", c / "out", "--stride", "0"],
            "argument --stride: must be >= 1, got 0")


def _case_estimate_outside_library(w, c):
    return _estimate(w, c, obj="../lib/box"), "object name '../lib/box' is not allowed"


def _case_grasp_outside_library(w, c):
    return (["grasp", "--library", w / "lib", "--object", "../lib/box", "--scenes", "1"],
            "object name '../lib/box' is not allowed")


@pytest.mark.parametrize("focal", ["nan", "inf", "0"])
def test_bad_focal_lengths_name_the_camera_file(world, tmp_path, capfd, focal):
    cam = tmp_path / "camera.json"
    cam.write_text((world / "camera.json").read_text().replace('"fy": 120.0', f'"fy": {focal}'.replace("nan", "NaN")
                                                                .replace("inf", "Infinity")))
    o = run_cli(_estimate(world, tmp_path, camera=cam), capfd, (tmp_path, world))
    assert not clean_error(o, f"{cam}: ")
    assert "fy" in o.err and "no pose hypotheses" not in o.err


def _case_nan_vertex(w, c):
    m = write_text(c / "m.obj", "v 0 0 0\nv 0.1 0 0\nv nan 0.1 0\nf 1 2 3\n")
    return (["register", m, "--name", "m", "--library", c / "lib", "--quiet"],
            "has non-finite (NaN or infinite) vertex coordinates")


def _case_mesh_folder(w, c):
    (c / "meshes").mkdir()
    return (["register", c / "meshes", "--name", "m", "--library", c / "lib", "--quiet"],
            "is a folder, not a mesh file")


def _case_corrupt_image(w, c):
    good = (w / "rgb.png").read_bytes()
    bad = bytearray(good)
    bad[60:120] = b"x" * 60  # inside the first chunk: libpng's CRC check fails
    (c / "rgb.png").write_bytes(bytes(bad))
    return _estimate(w, c, rgb=c / "rgb.png"), "cannot read image"


def _case_port_80(w, c):
    return ["view", c, "--port", "80"], "argument --port: must be at least 1024 and at most 65535, got 80"


def _case_scan_register_bad_name(w, c):
    return (["scan", c / "scan", "--board", w / "board.json", "--out", c / "out", "--register", "BAD/NAME",
             "--library", c / "lib", "--quiet"], "object name 'BAD/NAME' is not allowed")


ISSUE_CASES = {f.__name__[len("_case_"):]: f for f in (
    _case_fx_text, _case_manifest_without_diameter, _case_gt_translation_text, _case_target_without_model,
    _case_models_info_without_diameters, _case_camera_eye_nan, _case_voxel_zero, _case_negative_fx,
    _case_cx_outside, _case_pose_noise_negative, _case_stride_zero, _case_estimate_outside_library,
    _case_grasp_outside_library, _case_nan_vertex, _case_mesh_folder, _case_corrupt_image, _case_port_80,
    _case_scan_register_bad_name,
)}


@pytest.mark.parametrize("name", list(ISSUE_CASES))
def test_issue_case_is_one_clear_line(world, tmp_path, capfd, name):
    argv, message = ISSUE_CASES[name](world, tmp_path)
    o = run_cli(argv, capfd, (tmp_path, world))
    assert not clean_error(o, message), (clean_error(o, message), o.err)
    assert not (tmp_path / "out").exists() and not (tmp_path / "lib").exists() or name == "manifest_without_diameter"


def test_bop_registers_nothing_when_a_target_has_no_model(world, tmp_path, capfd):
    toy = _toy_copy(world, tmp_path)
    (toy / "models" / "obj_000002.ply").unlink()
    o = run_cli(["bop", "--dataset", toy, "--method", "ppf", "--out", tmp_path / "r.csv", "--quiet"], capfd)
    assert not clean_error(o, "has no model")
    assert not (toy / "library").exists() and not (tmp_path / "r.csv").exists()  # obj 1 was not registered either


def test_missing_depth_scale_is_taken_as_mm_with_a_warning(world, tmp_path, capfd):
    toy = _toy_copy(world, tmp_path)
    json_edit(toy / "test/000001/scene_camera.json", lambda d: [e.pop("depth_scale") for e in d.values()])
    capfd.readouterr()
    s = run_bop(toy, "ppf", tmp_path / "r.csv", estimator=lambda *a, **k: None, get_object=lambda o: o,
                progress=False)
    err = capfd.readouterr().err
    assert s.n_images == 2 and (tmp_path / "r.csv").is_file()
    assert [line for line in err.splitlines() if line.startswith("warning:")] == [
        f"warning: {toy / 'test/000001/scene_camera.json'}: 2 of 2 images have no depth_scale (first: image 0); "
        'taking 1.0, depth PNG values in millimetres; add "depth_scale" if not (0.1 for 0.1 mm)']
    frame = BopDataset(toy).load_frame("test", 1, 0)
    assert frame.depth.max() > 4.0  # the toy's 0.1 mm depth read as mm: ten times too far, as warned


def test_missing_depth_scale_warns_once_in_evaluate(world, tmp_path, capfd):
    toy = _toy_copy(world, tmp_path)
    json_edit(toy / "test/000001/scene_camera.json", lambda d: d["1"].pop("depth_scale"))
    o = run_cli(["evaluate", "--dataset", toy, "--results", world / "gt.csv", "--json", tmp_path / "r.json",
                 "--quiet"], capfd)
    assert o.rc == 0 and (tmp_path / "r.json").is_file()
    assert [x for x in o.err_lines if x.startswith("warning:")] == [
        f"warning: {toy / 'test/000001/scene_camera.json'}: 1 of 2 images have no depth_scale (first: image 1); "
        'taking 1.0, depth PNG values in millimetres; add "depth_scale" if not (0.1 for 0.1 mm)']


def test_camera_json_without_depth_scale_warns(world, tmp_path, capfd):
    d = json.loads((world / "camera.json").read_text())
    d.pop("depth_scale")
    (tmp_path / "camera.json").write_text(json.dumps(d))
    args = argparse.Namespace(dataset=None, rgb=world / "rgb.png", depth=world / "depth.png",
                              camera=tmp_path / "camera.json", depth_scale=None)
    capfd.readouterr()
    frame, _ = load_input(args)
    assert "has no depth_scale and no --depth-scale was given; taking 1.0" in capfd.readouterr().err
    args.depth_scale = 0.1
    assert np.allclose(load_input(args)[0].depth * 10, frame.depth)


def test_valid_camera_json_loads_unchanged(world):
    camera, scale = bio.load_camera_json(world / "camera.json")
    assert camera == CameraIntrinsics(120.0, 120.0, 63.5, 47.5, 128, 96) and scale > 0


def test_flag_types_accept_their_bounds_and_refuse_beyond():
    f = float_in(0.5, 20.0)
    assert f("0.5") == 0.5 and f("20") == 20.0
    for bad in ("0.49", "20.01", "nan", "-inf", "x"):
        with pytest.raises(argparse.ArgumentTypeError):
            f(bad)
    assert positive_int("1") == 1 and int_in(4)("4") == 4
    for bad in ("0", "1.0", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            positive_int(bad)
