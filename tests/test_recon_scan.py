"""`scan` end to end on a small synthetic scan, each bad input's error, and `bench scan`."""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.cli import main as cli
from app.core.errors import AppError
from app.geometry.board import DEFAULT_BOARD, load_board
from reconstruction.scan import ScanOptions, reconstruct
from reconstruction.synthetic import procedural_object, write_synthetic_scan

SPEC = load_board(DEFAULT_BOARD)


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("scan") / "box"
    write_synthetic_scan(d, procedural_object("box", seed=3), SPEC, n_frames=10, seed=3, supersample=1)
    return d


def _copy(scan_dir: Path, tmp_path: Path) -> Path:
    d = tmp_path / "scan"
    shutil.copytree(scan_dir, d)
    return d


def test_scan_command_writes_textured_mesh_report_and_picture(scan_dir, tmp_path, capsys):
    import trimesh

    out = tmp_path / "out"
    assert cli(["scan", str(scan_dir), "--out", str(out), "--quiet"]) == 0
    summary = json.loads(capsys.readouterr().out)
    for name in ("mesh.obj", "mesh.mtl", "mesh_texture.png", "mesh.ply", "report.json", "preview.png"):
        assert (out / name).is_file(), name
    rep = json.loads((out / "report.json").read_text())
    assert rep["frames"]["total"] == 10 and rep["frames"]["used"] >= 8
    assert rep["gt_camera_pose_error"]["median_mm"] < 2.0 and rep["gt_camera_pose_error"]["median_deg"] < 0.5
    assert summary["frames_used"] == rep["frames"]["used"]
    mesh = trimesh.load(out / "mesh.obj", force="mesh")
    assert mesh.visual.kind == "texture"
    size = mesh.bounds[1] - mesh.bounds[0]
    assert np.allclose(size, [0.12, 0.08, 0.16], atol=0.008), size
    # object frame: bottom centre at the origin, z up
    assert abs(mesh.bounds[0][2]) < 1e-6 and np.allclose((mesh.bounds[0] + mesh.bounds[1])[:2] / 2, 0, atol=1e-6)
    ply = trimesh.load(out / "mesh.ply", force="mesh")
    assert ply.visual.kind == "vertex" and np.asarray(ply.visual.vertex_colors)[:, :3].std() > 10


def _expect_error(scan: Path, tmp_path: Path, words: str, *extra: str) -> None:
    out = tmp_path / "out"
    with pytest.raises(AppError, match=words):
        from app.commands import scan as scan_cmd

        p = argparse.ArgumentParser()
        scan_cmd.add_arguments(p)
        scan_cmd.run(p.parse_args([str(scan), "--out", str(out), "--quiet", *extra]))
    assert not out.exists(), "no mesh may be written on a bad input"


def test_no_board_in_any_frame(scan_dir, tmp_path):
    d = _copy(scan_dir, tmp_path)
    for p in (d / "rgb").glob("*.png"):
        cv2.imwrite(str(p), np.full((480, 640, 3), 128, np.uint8))
    _expect_error(d, tmp_path, "no board found in any")


def test_board_in_too_few_frames(scan_dir, tmp_path):
    _expect_error(scan_dir, tmp_path, "usable in only", "--min-frames", "50")


def test_depth_of_another_size(scan_dir, tmp_path):
    d = _copy(scan_dir, tmp_path)
    p = d / "depth" / "000003.png"
    dep = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
    cv2.imwrite(str(p), cv2.resize(dep, (320, 240), interpolation=cv2.INTER_NEAREST))
    _expect_error(d, tmp_path, "depth is 320x240 but rgb is 640x480")


def test_depth_in_the_wrong_unit(scan_dir, tmp_path):
    d = _copy(scan_dir, tmp_path)
    cams = json.loads((d / "scene_camera.json").read_text())
    for c in cams.values():
        c["depth_scale"] = 1.0  # the PNGs hold 0.1 mm units
    (d / "scene_camera.json").write_text(json.dumps(cams))
    _expect_error(d, tmp_path, r"wrong unit.*10\^1.*depth_scale to 0.1")


def test_empty_crop_when_nothing_stands_on_the_board(tmp_path):
    import trimesh

    speck = trimesh.creation.box(extents=(0.001, 0.001, 0.001))
    speck.apply_translation((3.0, 3.0, 0.0005))  # far off the board
    speck.visual = trimesh.visual.ColorVisuals(speck, vertex_colors=np.full((8, 4), 200, np.uint8))
    d = tmp_path / "empty"
    write_synthetic_scan(d, speck, SPEC, n_frames=6, seed=4, supersample=1, target_z=0.0)
    _expect_error(d, tmp_path, "empty crop")


def test_rejected_frames_are_counted(scan_dir, tmp_path):
    d = _copy(scan_dir, tmp_path)
    for name in ("000001.png", "000005.png"):
        cv2.imwrite(str(d / "rgb" / name), np.full((480, 640, 3), 128, np.uint8))
    r = reconstruct(d, SPEC, ScanOptions(), progress=False)
    assert r.report["frames"]["rejected_by_reason"]["no_board"] == 2
    assert {f["im_id"] for f in r.report["frames"]["rejected_frames"]} >= {1, 5}


def test_bench_scan_reports_frames_per_s():
    from app.bench import scan as bench

    p = argparse.ArgumentParser()
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    bench.add_arguments(p)
    res = bench.run(p.parse_args(["--frames", "3"]))
    assert res["frames_per_s"] > 0 and res["voxel_mm"] == 2.0 and res["fused_vertices"] > 1000


def test_scan_frames_are_read_by_the_bop_readers(scan_dir, tmp_path):
    """A scan folder's frames come out of `read_scan_folder`/`load_frame` exactly as the BOP
    reader gives them (a .jpg colour image too), and the simulated scan's true pose out of the
    BOP scene files (object frame = board-up frame in `write_synthetic_scan`)."""
    from app.bop.dataset import load_scene_frame
    from app.bop.io import load_scene_camera
    from reconstruction.measure import true_pose_of_bop_scene
    from reconstruction.scan import load_frame, read_scan_folder

    d = _copy(scan_dir, tmp_path)
    cv2.imwrite(str(d / "rgb" / "000002.jpg"), cv2.imread(str(d / "rgb" / "000002.png")))
    (d / "rgb" / "000002.png").unlink()
    folder = read_scan_folder(d)
    cams = load_scene_camera(d / "scene_camera.json")
    assert folder.rgb_paths[2].name == "000002.jpg" and len(folder.T_cam_world_gt) == len(folder.im_ids)
    for k in (0, 2):
        rgb, depth = load_frame(folder, k)
        f = load_scene_frame(d, folder.im_ids[k], cams)
        assert np.array_equal(rgb, f.rgb) and np.array_equal(depth, f.depth) and depth.dtype == np.float32
    T_up_obj, model, _ = true_pose_of_bop_scene(d)
    assert np.allclose(T_up_obj, np.eye(4), atol=1e-6) and model.name == "obj_000001.ply"
