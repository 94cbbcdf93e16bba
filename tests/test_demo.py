"""run_demo.py end to end (--quick, tiny) and its bad-input handling."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "OMP_NUM_THREADS": "2", "PYTHONUNBUFFERED": "1"}


def run_demo(*args, timeout=600):
    return subprocess.run([sys.executable, str(ROOT / "run_demo.py"), *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, env=ENV, cwd=ROOT)


def test_quick_demo_end_to_end(tmp_path):
    out = tmp_path / "run"
    r = run_demo("--quick", "--scenes", 1, "--frames", 12, "--out", out)
    assert r.returncode == 0, r.stderr[-3000:]
    s = json.loads((out / "summary.json").read_text())
    assert s["complete"] is True
    assert (out / "scan" / "mesh.obj").is_file() and (out / "library" / "duck" / "manifest.json").is_file()
    assert s["scan"]["chamfer_mm"]["scan_to_true"] < 3.0  # the scan is geometrically right
    assert s["register_s"] > 0 and len(s["pose"]["per_scene"]) == 1
    assert s["pose"]["found"] + s["pose"]["not_found"] == 1  # a pose not found is counted, not grasped
    assert 0.0 <= s["pose"]["mssd_recall"] <= 1.0
    assert s["grasp"]["trials"] == 1 and s["grasp"]["per_scene"][0]["outcome"]
    assert set(s["timings_s"]) >= {"scan", "register", "scenes", "total"}
    assert (out / "run.rrd").stat().st_size > 0 and list((out / "pictures").glob("*.png"))
    assert list((out / "frames").glob("*/meta.json"))
    from app.viewers.run_folder import load_run

    frames = load_run(out).frames
    assert len(frames) == 1 and frames[0].grasps  # the viewer gets the grasp candidates
    executed = s["grasp"]["per_scene"][0]["outcome"] not in ("no_feasible_grasp", "unreachable", "no_estimate",
                                                             "not_found")
    assert executed or s["pose"]["found"] == 1 or s["grasp"]["per_scene"][0]["outcome"] == "not_found"
    assert (frames[0].executed_grasp is not None) == executed


def _one_line_error(r):
    assert r.returncode == 2, (r.returncode, r.stderr[-2000:])
    lines = [ln for ln in r.stderr.strip().splitlines() if ln.startswith("error:")]
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
    return lines[0]


def test_missing_scan_folder(tmp_path):
    msg = _one_line_error(run_demo("--scan-dir", tmp_path / "nope", "--out", tmp_path / "run"))
    assert "does not exist" in msg and not (tmp_path / "run").exists()


def test_unknown_mesh_format(tmp_path):
    bad = tmp_path / "thing.xyz"
    bad.write_text("1 2 3\n")
    msg = _one_line_error(run_demo("--mesh", bad, "--out", tmp_path / "run"))
    assert "unknown mesh format" in msg and not (tmp_path / "run").exists()


def _write_scene(folder, rgb, depth, K):
    from app.bop import io as bio

    (folder / "rgb").mkdir(parents=True)
    (folder / "depth").mkdir()
    bio.save_image(folder / "rgb" / "000000.png", rgb)
    bio.save_depth(folder / "depth" / "000000.png", depth, 0.1)
    bio.save_scene_camera(folder / "scene_camera.json", {0: {"K": K, "depth_scale": 0.1}})


def test_scan_without_board(tmp_path):
    from app.core.types import CameraIntrinsics

    cam = CameraIntrinsics.from_fov(160, 120, 45)
    rgb = np.full((120, 160, 3), 128, np.uint8)
    depth = np.full((120, 160), 0.5, np.float32)
    scan = tmp_path / "scan"
    _write_scene(scan, rgb, depth, cam.K)
    board = ROOT / "assets" / "boards" / "charuco_5x7.json"
    msg = _one_line_error(run_demo("--scan-dir", scan, "--board", board, "--out", tmp_path / "run"))
    assert "board" in msg and not (tmp_path / "run").exists()


def test_scene_without_the_object(tmp_path):
    import trimesh

    from app.core.types import CameraIntrinsics
    from app.geometry.raycast import TexturedRenderer
    from app.geometry.transforms import make_T

    stick = trimesh.creation.box((0.16, 0.02, 0.02))
    stick.visual.vertex_colors = np.tile([200, 40, 40, 255], (len(stick.vertices), 1))
    mesh = tmp_path / "stick.ply"
    stick.export(mesh)
    ball = trimesh.creation.icosphere(subdivisions=3, radius=0.04)
    ball.visual.vertex_colors = np.tile([40, 200, 40, 255], (len(ball.vertices), 1))
    cam = CameraIntrinsics.from_fov(160, 120, 45)
    rgb, depth, _, _ = TexturedRenderer(ball).render(cam.K, 160, 120, make_T(np.eye(3), [0, 0, 0.45]))
    scene = tmp_path / "scene"
    _write_scene(scene, rgb, depth, cam.K)
    msg = _one_line_error(run_demo("--mesh", mesh, "--scene-dir", scene, "--method", "both+handcrafted",
                                   "--out", tmp_path / "run"))
    assert "not found" in msg and not (tmp_path / "run").exists()


def test_interrupted_run_leaves_nothing_complete(tmp_path):
    out = tmp_path / "run"
    # The child starts with SIGINT at its default, as from a terminal. Bug: a suite started in
    # the background (`make test &`) ignores SIGINT, the demo inherited that, never saw the
    # Ctrl-C and finished with 0.
    # 8 scenes (~1.6 s each): the scene stage outlasts three presses 5 s apart, so a press that
    # goes unseen (below) is followed by one that lands while there is still work (with the
    # quick run's 2 scenes, the faster estimator finished before a second press: a clean-clone
    # run exited 0).
    p = subprocess.Popen([sys.executable, str(ROOT / "run_demo.py"), "--quick", "--scenes", "8", "--out", str(out)],
                         cwd=ROOT, env=ENV,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # Interrupt in the middle of the work, whatever the machine's speed: once the stage line
    # of the scenes is printed (a fixed 8 s sleep let a quick run finish first on an idle machine).
    for line in p.stdout:
        if line.startswith("[3/4]"):
            break
    time.sleep(0.5)
    # Python drops a KeyboardInterrupt that lands inside a finaliser ("Exception ignored in"),
    # so one Ctrl-C can go unseen (a clean-clone run finished with 0): press again, as a user
    # would, with time between presses for the clean-up to finish.
    for _ in range(5):
        p.send_signal(signal.SIGINT)
        try:
            p.wait(timeout=5)
            break
        except subprocess.TimeoutExpired:
            continue
    _, err = p.communicate(timeout=120)
    assert p.returncode == 130, err[-2000:]
    assert not out.exists() and not list(tmp_path.glob(".run.partial*"))


def test_demo_object_and_benchmark_objects_never_train_the_shipped_scorer():
    """The shipped weights' training objects (recorded in their log) are disjoint from the demo's
    duck and from every catalogue test object used by the benchmarks."""
    from app.sim.catalog import is_test_procedural, is_training_object, list_objects
    from app.studies.training_data import KIND_STYLES, TRAIN_SEED_BASE

    log = json.loads((ROOT / "assets" / "scorer" / "training_log.json").read_text())
    trained = list(log["meta"]["objects"])  # the catalogue names of every object in the training samples
    assert trained and not any("duck" in n for n in trained)
    assert all(is_training_object(n) for n in trained)
    assert not is_training_object("duck")
    test_names = {s.name for s in list_objects("test")}
    assert "duck" in test_names and not test_names & set(trained)
    for i in range(64):  # the training builder's procedural objects are never catalogue test objects
        kind, style = KIND_STYLES[i % len(KIND_STYLES)]
        assert not is_test_procedural(kind, TRAIN_SEED_BASE + i, style)
        assert f"{kind}_{style}_{TRAIN_SEED_BASE + i}" not in test_names
