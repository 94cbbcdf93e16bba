"""A scanned model that rates like a true one: found in a scene, and the bad scans it meets.

All on small ray-cast scans of the procedural box (reconstruction.synthetic), no simulator.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from app.core.errors import AppError
from app.geometry.board import DEFAULT_BOARD, load_board
from reconstruction.evaluate import reconstruction_errors
from reconstruction.scan import ScanOptions, reconstruct, write_outputs
from reconstruction.synthetic import ScanCamera, ScanRenderer, procedural_object, write_synthetic_scan

SPEC = load_board(DEFAULT_BOARD)


@pytest.fixture(scope="module")
def box():
    return procedural_object("box", seed=3)


@pytest.fixture(scope="module")
def scan_dir(tmp_path_factory, box) -> Path:
    d = tmp_path_factory.mktemp("scan_model") / "box"
    write_synthetic_scan(d, box, SPEC, n_frames=12, seed=3, supersample=1)
    return d


@pytest.fixture(scope="module")
def scanned(scan_dir):
    return reconstruct(scan_dir, SPEC, ScanOptions(), progress=False)


def _colour_mae(result, box) -> float:
    m = result.mesh
    return reconstruction_errors(m.vertices + m.T_up_obj[:3, 3], m.faces, m.vertex_colors, box, n=5000)["colour_mae_rgb"]


def test_scanned_box_registers_and_is_found_in_a_scene(scanned, box, tmp_path):
    """Scan -> register -> estimate in a new view of the box turned and moved on the table."""
    from app.core.types import CameraIntrinsics, RGBDFrame
    from app.demo.stages import mssd_recall
    from app.estimation.estimator import estimate_pose
    from app.geometry.transforms import look_at
    from app.library.library import ObjectLibrary
    from app.registration import register_object

    write_outputs(scanned, tmp_path / "scan")
    register_object(tmp_path / "scan" / "mesh.obj", "box", tmp_path / "lib", progress=False, skip=("sift", "grasps"))
    obj = ObjectLibrary(tmp_path / "lib").load("box")
    yaw = np.deg2rad(50.0)
    T_world_true = np.eye(4)
    T_world_true[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
    T_world_true[:3, 3] = [0.03, -0.02, 0.0]
    moved = box.copy()
    moved.apply_transform(T_world_true)
    cam = ScanCamera()
    T_world_cam = look_at(np.array([0.35, 0.25, 0.4]), np.array([0.03, -0.02, 0.07]))
    rgb, depth = ScanRenderer(moved, SPEC, cam, supersample=1).render(T_world_cam, np.random.default_rng(5))
    K = cam.K
    frame = RGBDFrame(rgb, depth, CameraIntrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], cam.width, cam.height))
    est = estimate_pose(frame, obj, "ppf+zephyr", scorer=_scorer())
    # The scanned mesh's frame is T_up_obj in the scan's board-up frame, where the box stood at T = I.
    T_gt = np.linalg.inv(T_world_cam) @ T_world_true @ scanned.mesh.T_up_obj
    e, _ = mssd_recall(obj.model, est.T_cam_obj, T_gt)
    assert e < 0.1 * obj.model.diameter, f"MSSD {e * 1000:.1f} mm, diameter {obj.model.diameter * 1000:.0f} mm"


def _scorer():
    from app.scoring.weights import load_scorer

    return load_scorer()


def test_greyscale_scan_is_refused(scan_dir, tmp_path):
    """A colourless scan would give a grey model that matches nothing in a colour scene."""
    d = tmp_path / "scan"
    shutil.copytree(scan_dir, d)
    for p in sorted((d / "rgb").glob("*.png")):
        g = cv2.cvtColor(cv2.imread(str(p)), cv2.COLOR_BGR2GRAY)
        cv2.imwrite(str(p), g)
    with pytest.raises(AppError, match="greyscale"):
        reconstruct(d, SPEC, ScanOptions(), progress=False)


def test_frames_of_different_exposure_give_the_same_colours(scan_dir, scanned, box, tmp_path):
    """Every frame darkened or brightened and white-balanced differently: the board reference
    undoes it, so the colours stay as close to the albedo as in the evenly exposed scan."""
    d = tmp_path / "scan"
    shutil.copytree(scan_dir, d)
    rng = np.random.default_rng(0)
    for p in sorted((d / "rgb").glob("*.png")):
        img = cv2.imread(str(p)).astype(np.float64)
        gain = rng.uniform(0.55, 0.95) * rng.uniform(0.9, 1.1, 3)
        cv2.imwrite(str(p), np.clip(img * gain + rng.uniform(-8, 8), 0, 255).astype(np.uint8))
    r = reconstruct(d, SPEC, ScanOptions(), progress=False)
    assert r.report["colour"]["frames_with_board_reference"] == 12
    even, uneven = _colour_mae(scanned, box), _colour_mae(r, box)
    assert uneven < even + 3.0, (even, uneven)


def test_inverted_mesh_registers_with_outward_normals(scanned, tmp_path):
    """A scanned mesh written with its faces wound inwards: its model normals still point out."""
    import trimesh

    from app.registration import register_object

    m = scanned.mesh
    good = trimesh.Trimesh(m.vertices, m.faces, process=False)
    bad = trimesh.Trimesh(m.vertices, m.faces[:, ::-1], process=False)
    good.export(tmp_path / "good.ply")
    bad.export(tmp_path / "bad.ply")
    reports = [register_object(tmp_path / f"{n}.ply", n, tmp_path / "lib", progress=False,
                               skip=("ppf", "sift", "grasps")) for n in ("good", "bad")]
    assert any("flipped" in w for w in reports[1].warnings)
    from app.library.library import ObjectLibrary

    lib = ObjectLibrary(tmp_path / "lib")
    a, b = lib.load("good").model, lib.load("bad").model
    from scipy.spatial import cKDTree

    near = cKDTree(a.points).query(b.points)[1]
    assert np.mean(np.sum(a.normals[near] * b.normals, axis=1) > 0.9) > 0.9
    outward = np.sum((a.points - a.points.mean(0)) * a.normals, axis=1) > 0
    assert outward.mean() > 0.8
