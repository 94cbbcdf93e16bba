"""Grasp trials on app.sim clutter, the summary contract and the `grasp` command's bad input."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import trimesh

from app.cli import main
from grasping.annotate import annotate_grasps
from grasping.io import save_grasps

CONTRACT = ("trials", "successes", "success_rate", "time_per_trial_s", "per_trial")


@pytest.fixture(scope="module")
def can_library(tmp_path_factory):
    """A one-object library in the design.md layout, written directly (no PPF/SIFT: GT poses only)."""
    from app.sim.catalog import ObjectSpec, materialize

    cache = tmp_path_factory.mktemp("cache")
    spec = ObjectSpec(
        "small_can", "procedural", True, params={"kind": "can", "seed": 5, "style": "bands"}, split="test"
    )
    src = materialize(spec, cache)
    lib = tmp_path_factory.mktemp("lib")
    d = lib / "small_can"
    d.mkdir()
    for f in src.parent.iterdir():
        if f.suffix in (".obj", ".mtl", ".png"):
            shutil.copy(f, d / f.name)
    mesh = trimesh.load(d / src.name, force="mesh")
    if min(mesh.extents) > 0.07:
        pytest.skip("procedural can came out wider than the hand")
    pts, face = trimesh.sample.sample_surface(mesh, 500, seed=0)
    np.savez(
        d / "points.npz",
        points=pts.astype(np.float32),
        normals=mesh.face_normals[face].astype(np.float32),
        colors=np.zeros((500, 3), np.float32),
    )
    diameter = float(np.linalg.norm(mesh.extents))
    (d / "manifest.json").write_text(
        json.dumps(
            {"name": "small_can", "mesh_file": src.name, "diameter": diameter, "symmetries": {}, "has_color": True}
        )
    )
    save_grasps(d / "grasps.json", annotate_grasps(mesh, seed=0))
    return lib


def test_gt_trial_in_clutter_succeeds_and_summary_has_contract_keys(can_library, tmp_path):
    out = tmp_path / "s.json"
    rc = main(
        [
            "grasp",
            "--library",
            str(can_library),
            "--object",
            "small_can",
            "--scenes",
            "1",
            "--pose-source",
            "gt",
            "--distractors",
            "1",
            "1",
            "--json",
            str(out),
            "--quiet",
        ]
    )
    assert rc == 0
    s = json.loads(out.read_text())
    assert all(k in s for k in CONTRACT)
    assert s["trials"] == 1 and len(s["per_trial"]) == 1
    t = s["per_trial"][0]
    assert t["pose_error"]["te_m"] < 1e-6
    assert t["outcome"] == "success", t
    assert s["success_rate"] == 1.0 and s["time_per_trial_s"] < 5.0


def test_grasp_command_bad_input(can_library, tmp_path, capsys):
    assert main(["grasp", "--library", str(tmp_path / "nope"), "--object", "x", "--scenes", "1"]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert (
        main(["grasp", "--library", str(can_library), "--object", "missing", "--scenes", "1", "--pose-source", "gt"])
        == 2
    )
    assert "not in the library" in capsys.readouterr().err
    # the same object without its grasp file: a message, not a traceback
    lib2 = tmp_path / "lib2"
    shutil.copytree(can_library, lib2)
    (lib2 / "small_can" / "grasps.json").unlink()
    assert main(["grasp", "--library", str(lib2), "--object", "small_can", "--scenes", "1", "--pose-source", "gt"]) == 2
    assert "grasps.json is missing" in capsys.readouterr().err
    # an object with no feasible grasp (an empty list)
    save_grasps(lib2 / "small_can" / "grasps.json", [])
    assert (
        main(
            [
                "grasp",
                "--library",
                str(lib2),
                "--object",
                "small_can",
                "--scenes",
                "1",
                "--pose-source",
                "gt",
                "--grasps",
                "library",
            ]
        )
        == 2
    )
    assert "no feasible grasp" in capsys.readouterr().err


def test_summary_counts_unreachable_apart():
    from app.studies.grasp_summary import TrialRecord, summarize, summary_markdown

    err = {"add_m": 0.004, "te_m": 0.003, "re_deg": 1.0}
    recs = [
        TrialRecord(0, 0, "success", True, err, 0.15, 1.0),
        TrialRecord(1, 0, "unreachable", False, err),
        TrialRecord(2, 0, "dropped", False, {"add_m": 0.03, "te_m": 0.02, "re_deg": 9.0}, 0.0, 2.0),
    ]
    s = summarize(recs, "gt", "thing")
    assert s["trials"] == 3 and s["successes"] == 1 and s["outcomes"]["unreachable"] == 1
    assert s["success_rate_of_attempts"] == pytest.approx(0.5)
    assert s["success_rate"] == pytest.approx(1 / 3) and s["success_rate_reachable"] == pytest.approx(0.5)
    assert [b["trials"] for b in s["success_by_pose_error"]] == [2, 0, 1, 0]
    assert "unreachable" in summary_markdown(s)
    assert s["redrawn_scenes"] == 0 and s["median_visib_fract"] == 1.0
    recs[1].visib_fract, recs[1].redraws = 0.12, 3
    s = summarize(recs, "gt", "thing")
    assert s["redrawn_scenes"] == 1 and "drawn again because the camera saw too little of it: 1" in summary_markdown(s)


def test_scene_is_drawn_again_while_the_target_is_out_of_view(can_library):
    from app.library.library import ObjectLibrary
    from app.studies.grasp_trials import CellConfig, _observed_scene

    obj = ObjectLibrary(can_library).load("small_can")
    cell = CellConfig(n_distractors=(1, 1), width=160, height=120, sensor_noise=False)
    world, scene, frame, _, redraws, visib = _observed_scene(obj, 0, 0, cell, None)
    world.close()
    assert redraws == 0 and visib > 0.5 and (frame.depth > 0).any()
    # the camera looks away from the table: every draw is rejected, the last one is kept and says so
    away = CellConfig(n_distractors=(1, 1), width=160, height=120, sensor_noise=False,
                      camera_eye_base=(0.5, 0.0, 0.5), camera_target_base=(0.5, 3.0, 0.8), max_redraws=2)
    world, _, _, _, redraws, visib = _observed_scene(obj, 0, 0, away, None)
    world.close()
    assert redraws == 2 and visib == 0.0
    # and the rule can be switched off
    world, _, _, _, redraws, visib = _observed_scene(obj, 0, 0, CellConfig(**{**away.__dict__, "min_visib_fract": 0.0}), None)
    world.close()
    assert redraws == 0 and visib == 0.0


def test_target_rolling_off_the_table_is_drawn_again_not_an_abort(can_library, monkeypatch):
    """Bug: one target rolling off the table ended a whole `grasp --scenes N` run with an error."""
    import app.sim.scenes as scenes
    import app.studies.grasp_trials as trials
    from app.library.library import ObjectLibrary
    from app.studies.grasp_trials import CellConfig, _observed_scene

    real, calls = scenes.build_clutter_scene, []

    def first_draw_loses_the_target(world, *a, **k):
        sc = real(world, *a, **k)
        calls.append(1)
        if len(calls) == 1:
            sc.objects = [o for o in sc.objects if not o.is_target]
        return sc

    monkeypatch.setattr(trials, "build_clutter_scene", first_draw_loses_the_target)
    obj = ObjectLibrary(can_library).load("small_can")
    cell = CellConfig(n_distractors=(1, 1), width=160, height=120, sensor_noise=False)
    world, scene, _, _, redraws, visib = _observed_scene(obj, 0, 0, cell, None)
    world.close()
    assert redraws == 1 and scene.targets and visib > 0.1
    monkeypatch.setattr(trials, "build_clutter_scene", lambda world, *a, **k: scenes.ClutterScene([], -1, np.zeros(3)))
    with pytest.raises(Exception, match="rolled off the table in all 3 draws"):
        _observed_scene(obj, 0, 0, CellConfig(**{**cell.__dict__, "max_redraws": 2}), None)


def test_only_grasps_with_contacts_on_the_hull_go_to_the_simulator():
    """Two 4 cm cubes joined by a 1 cm bar: the simulator's body is their convex hull, so a
    grasp across the bar touches nothing and is dropped; one across a cube is kept."""
    from app.core.types import Grasp
    from app.studies.grasp_trials import grasps_on_hull

    parts = [trimesh.creation.box((0.04, 0.04, 0.04)), trimesh.creation.box((0.04, 0.04, 0.04)),
             trimesh.creation.box((0.06, 0.01, 0.01))]
    parts[0].apply_translation((-0.05, 0, 0))
    parts[1].apply_translation((0.05, 0, 0))
    mesh = trimesh.util.concatenate(parts)

    def across_y(x, width):  # closing along y, approaching from above
        T = np.eye(4)
        T[:3, :3] = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
        T[:3, 3] = (x, 0.0, 0.0)
        return Grasp(T_obj_grasp=T, width=width, quality=0.5)

    cube, bar = across_y(-0.05, 0.04), across_y(0.0, 0.01)
    kept = grasps_on_hull([cube, bar], mesh)
    assert kept == [cube]
    assert grasps_on_hull([], mesh) == []
