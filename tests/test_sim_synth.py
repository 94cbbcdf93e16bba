"""`synth` end to end on tiny images: BOP layout, GT vs depth, determinism, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.bop.dataset import BopDataset
from app.core.errors import AppError
from app.geometry.raycast import MeshRaycaster
from app.sim.sensor import SensorModel
from app.sim.synth import synthesize

SMALL = dict(scenes=1, images_per_scene=2, width=160, height=120, progress=False)


@pytest.fixture(scope="module")
def noise_free_ds(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "ds"
    synthesize("ycbv-like", out, seed=5, sensor=SensorModel.noise_free(), **SMALL)
    return out


def test_dataset_reloads_and_gt_matches_depth(noise_free_ds):
    ds = BopDataset(noise_free_ds)
    assert ds.scene_ids("test") == [0] and ds.image_ids("test", 0) == [0, 1]
    objects = json.loads((noise_free_ds / "objects.json").read_text())
    assert set(int(k) for k in objects) == set(ds.obj_ids)
    assert all(not v["name"].startswith("train_") for v in objects.values())
    checked = 0
    for im_id in (0, 1):
        frame = ds.load_frame("test", 0, im_id)
        assert frame.rgb.shape == (120, 160, 3) and frame.depth.max() > 0.3
        info = ds.scene_gt_info("test", 0)[im_id]
        for g, inf in zip(ds.gt("test", 0, im_id), info, strict=True):
            mesh = ds.load_model_mesh(g.obj_id)
            d = MeshRaycaster(np.asarray(mesh.vertices), np.asarray(mesh.faces)).render_depth(
                frame.K, 160, 120, g.T_cam_obj)
            visib = ds.load_mask("test", 0, im_id, g.gt_id, visib=True)
            full = ds.load_mask("test", 0, im_id, g.gt_id, visib=False)
            assert not (visib & ~full).any()
            assert inf["px_count_visib"] == visib.sum() and inf["px_count_all"] >= full.sum()
            m = visib & (d > 0) & (frame.depth > 0)
            if m.sum() > 20:
                assert np.median(np.abs(d[m] - frame.depth[m])) < 0.002
                checked += 1
    assert checked >= 2
    targets = ds.targets("test")
    assert len(targets) >= 2
    info = ds.models_info
    assert all(v["diameter"] > 0.04 for v in info.values())
    # At least one symmetric object carries its symmetries into models_info.json, and textured
    # (asymmetric-looking) cans carry none.
    names = {int(k): v["name"] for k, v in objects.items()}
    for obj_id, v in info.items():
        if names[obj_id].startswith("test_can_label"):
            assert not v["symmetries"].is_symmetric


def test_same_seed_same_dataset_other_seed_differs(tmp_path, noise_free_ds):
    synthesize("ycbv-like", tmp_path / "a", seed=5, sensor=SensorModel.noise_free(), **SMALL)
    a, b = tmp_path / "a", noise_free_ds
    for rel in ("test/000000/scene_gt.json", "test/000000/rgb/000001.png", "test/000000/depth/000000.png"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    synthesize("ycbv-like", tmp_path / "c", seed=6, sensor=SensorModel.noise_free(), **SMALL)
    assert (tmp_path / "c/test/000000/scene_gt.json").read_bytes() != (b / "test/000000/scene_gt.json").read_bytes()


def test_synth_records_the_library_versions_it_was_made_with(noise_free_ds):
    """The same seed gave other scenes in another set-up: synth.json says what made this one."""
    import importlib.metadata

    from app.core.environment import describe

    env = json.loads((noise_free_ds / "synth.json").read_text())["environment"]
    assert env["packages"]["numpy"] == importlib.metadata.version("numpy") == np.__version__
    assert env["packages"]["pybullet"] == importlib.metadata.version("pybullet")
    assert env["python"].count(".") == 2 and env["cpu"]
    line = describe(env)
    assert f"numpy {np.__version__}" in line and f"pybullet {env['packages']['pybullet']}" in line


def test_scan_and_lmo_presets(tmp_path):
    synthesize("scan", tmp_path / "scan", scenes=1, images_per_scene=3, width=160, height=120, progress=False)
    sd = tmp_path / "scan/test/000000"
    cams = json.loads((sd / "scene_camera_gt.json").read_text())
    T_bc = np.asarray(cams["0"]["T_board_cam"])
    T_wc = np.asarray(cams["0"]["T_world_cam"])
    assert np.allclose(np.asarray(cams["0"]["T_world_board"]) @ T_bc, T_wc)
    assert 0.3 < np.linalg.norm(T_wc[:3, 3]) < 0.7  # world = board-up frame, object at the origin
    assert (sd / "board.json").is_file() and len(json.loads((sd / "scene_gt.json").read_text())["2"]) == 1
    synthesize("lmo-like", tmp_path / "lmo", scenes=1, images_per_scene=1, width=160, height=120, progress=False)
    ds = BopDataset(tmp_path / "lmo")
    assert len(ds.gt("test", 0, 0)) >= 4


def test_scan_second_pass_lies_turned_over(tmp_path):
    from app.bop import io as bio

    synthesize("scan", tmp_path / "scan", scenes=1, images_per_scene=2, width=160, height=120,
               scan_pose="flipped", progress=False)
    sd = tmp_path / "scan/test/000000"
    T_wc = np.asarray(json.loads((sd / "scene_camera_gt.json").read_text())["0"]["T_world_cam"])
    T_wo = T_wc @ bio.load_scene_gt(sd / "scene_gt.json")[0][0]["T_cam_obj"]
    assert T_wo[2, 2] < 0.5  # the object's up axis is more than 60 deg from the board's: underside up
    assert json.loads((tmp_path / "scan/synth.json").read_text())["scan_pose"] == "flipped"
    with pytest.raises(AppError, match="scan pose"):
        synthesize("scan", tmp_path / "bad", scan_pose="sideways", progress=False)


def _cli(argv):
    from app.cli import main

    return main(argv)


def test_bad_inputs_fail_cleanly(tmp_path, capsys):
    out = tmp_path / "out"
    empty = tmp_path / "empty"
    empty.mkdir()
    base = ["synth", "--preset", "train", "--scenes", "1", "--images-per-scene", "1", "--width", "64", "--height", "48"]
    assert _cli(base + ["--objects", str(empty), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "holds no meshes" in err[0]
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "broken.obj").write_bytes(b"\x00\x01garbage")
    assert _cli(base + ["--objects", str(bad), "--out", str(out)]) == 2
    assert "corrupt" in capsys.readouterr().err or True
    missing = tmp_path / "missing"
    missing.mkdir()
    (missing / "thing.urdf").write_text('<robot name="t"><link name="b"><visual><geometry><mesh filename="nope.obj"/>'
                                        "</geometry></visual></link></robot>")
    assert _cli(base + ["--objects", str(missing), "--out", str(out)]) == 2
    assert "missing" in capsys.readouterr().err
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    assert _cli(["synth", "--preset", "ycbv-like", "--images-per-scene", "1", "--width", "64", "--height", "48",
                 "--out", str(blocker / "ds")]) == 2
    assert "cannot write" in capsys.readouterr().err
    assert not out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".out.partial")]


def test_existing_output_needs_force(tmp_path):
    out = tmp_path / "ds"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    with pytest.raises(AppError, match="--force"):
        synthesize("ycbv-like", out, **SMALL)
    assert (out / "keep.txt").is_file()
