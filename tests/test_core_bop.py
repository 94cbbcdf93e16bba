"""BOP reader/writer round trips on files written in the exact BOP format."""

import json

import numpy as np
import pytest
import trimesh

from app.bop import BopDataset, ResultRow, load_results_csv, save_results_csv
from app.bop import io as bio
from app.core.errors import AppError
from app.core.types import Symmetries
from app.geometry.transforms import make_T, random_rotation


def _write_raw_bop(root, rgb_ext=".png"):
    """A one-image dataset written with plain json/cv2, the way a BOP download looks."""
    import cv2

    (root / "models").mkdir(parents=True)
    mesh = trimesh.creation.box((0.05, 0.06, 0.07))
    bio.save_ply_model(root / "models" / "obj_000001.ply", mesh)
    info = {"1": {"diameter": 106.3, "min_x": -25.0, "min_y": -30.0, "min_z": -35.0, "size_x": 50.0, "size_y": 60.0,
                  "size_z": 70.0, "symmetries_discrete": [[-1, 0, 0, 0, 0, -1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 1]]},
            "5": {"diameter": 80.0, "symmetries_continuous": [{"axis": [0, 0, 1], "offset": [0, 0, 0]}]}}
    (root / "models" / "models_info.json").write_text(json.dumps(info))
    sd = root / "test" / "000048"
    for sub in ("rgb", "depth", "mask", "mask_visib"):
        (sd / sub).mkdir(parents=True)
    K = [57.24, 0.0, 32.53, 0.0, 57.36, 24.2, 0.0, 0.0, 1.0]  # LM-O's camera scaled to the 64x48 image
    (sd / "scene_camera.json").write_text(json.dumps({"3": {"cam_K": K, "depth_scale": 0.1}}))
    gt = {"3": [{"cam_R_m2c": [1, 0, 0, 0, 1, 0, 0, 0, 1], "cam_t_m2c": [10.0, -20.0, 700.0], "obj_id": 1},
                {"cam_R_m2c": [1, 0, 0, 0, -1, 0, 0, 0, -1], "cam_t_m2c": [0.0, 0.0, 900.0], "obj_id": 5}]}
    (sd / "scene_gt.json").write_text(json.dumps(gt))
    info_gt = {"3": [{"bbox_obj": [1, 2, 3, 4], "bbox_visib": [1, 2, 3, 4], "px_count_all": 100, "px_count_valid": 90,
                      "px_count_visib": 80, "visib_fract": 0.8},
                     {"bbox_obj": [1, 2, 3, 4], "bbox_visib": [-1, -1, 0, 0], "px_count_all": 100, "px_count_valid": 0,
                      "px_count_visib": 5, "visib_fract": 0.05}]}
    (sd / "scene_gt_info.json").write_text(json.dumps(info_gt))
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[..., 0] = 200  # red in RGB
    cv2.imwrite(str(sd / "rgb" / f"000003{rgb_ext}"), rgb[..., ::-1])
    depth = np.full((48, 64), 7000, np.uint16)  # 7000 * 0.1 mm = 0.7 m
    cv2.imwrite(str(sd / "depth" / "000003.png"), depth)
    m = np.zeros((48, 64), np.uint8)
    m[10:20, 10:20] = 255
    cv2.imwrite(str(sd / "mask_visib" / "000003_000000.png"), m)
    return root


@pytest.mark.parametrize("ext", [".png", ".jpg"])
def test_reader_loads_raw_bop_files(tmp_path, ext):
    ds = BopDataset(_write_raw_bop(tmp_path / "ds", ext))
    assert ds.obj_ids == [1, 5]
    assert ds.diameter(1) == pytest.approx(0.1063)
    sym = ds.symmetries(1)
    assert sym.discrete.shape == (1, 4, 4) and sym.is_symmetric
    assert ds.symmetries(5).continuous_axes.tolist() == [[0, 0, 1]]
    assert ds.scene_ids("test") == [48] and ds.image_ids("test", 48) == [3]
    f = ds.load_frame("test", 48, 3)
    assert f.depth.dtype == np.float32 and np.allclose(f.depth, 0.7)
    assert f.rgb[0, 0, 0] > 150 and f.rgb[0, 0, 2] < 50
    assert f.camera.fx == pytest.approx(57.24) and f.camera.width == 64
    gt = ds.gt("test", 48, 3)
    assert np.allclose(gt[0].T_cam_obj[:3, 3], [0.01, -0.02, 0.7]) and gt[1].obj_id == 5
    assert ds.load_mask("test", 48, 3, 0).sum() == 100
    # no test_targets file: enumerated with visib_fract >= 0.1 -> only the first instance
    assert [(t.obj_id, t.inst_count) for t in ds.targets("test")] == [(1, 1)]
    mesh = ds.load_model_mesh(1)
    assert np.allclose(mesh.extents, [0.05, 0.06, 0.07], atol=1e-6)


def test_writers_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    T = make_T(random_rotation(rng), [0.1, -0.05, 0.8])
    bio.save_scene_gt(tmp_path / "gt.json", {7: [{"obj_id": 3, "T_cam_obj": T}]})
    back = bio.load_scene_gt(tmp_path / "gt.json")
    assert np.allclose(back[7][0]["T_cam_obj"], T)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    bio.save_scene_camera(tmp_path / "cam.json", {7: {"K": K, "depth_scale": 0.1, "T_cam_world": T}})
    cam = bio.load_scene_camera(tmp_path / "cam.json")
    assert np.allclose(cam[7]["K"], K) and np.allclose(cam[7]["T_cam_world"], T)
    depth = rng.uniform(0.3, 2.0, (20, 30)).astype(np.float32)
    depth[0, 0] = 0
    bio.save_depth(tmp_path / "d.png", depth, 0.1)
    d2 = bio.load_depth(tmp_path / "d.png", 0.1)
    assert np.abs(d2 - depth).max() <= 0.5e-4 + 1e-7 and d2[0, 0] == 0
    sym = Symmetries(continuous_axes=np.array([[0.0, 0, 1]]), continuous_offsets=np.zeros((1, 3)))
    e = bio.models_info_entry(np.array([[0, 0, 0], [0.1, 0.2, 0.3]]), 0.37, sym)
    bio.save_models_info(tmp_path / "models_info.json", {2: e})
    mi = bio.load_models_info(tmp_path / "models_info.json")
    assert mi[2]["diameter"] == pytest.approx(0.37) and mi[2]["symmetries"].continuous_axes.shape == (1, 3)


def test_missing_models_info_is_clear(tmp_path):
    (tmp_path / "test").mkdir()
    with pytest.raises(AppError, match="models_info.json"):
        _ = BopDataset(tmp_path).models_info


def test_results_csv_round_trip_and_errors(tmp_path):
    rng = np.random.default_rng(1)
    rows = [ResultRow(48, i, 1, 0.5 + i, make_T(random_rotation(rng), [0.01, 0.02, 0.9]), 0.25) for i in range(3)]
    p = tmp_path / "r.csv"
    save_results_csv(p, rows)
    back = load_results_csv(p)
    assert len(back) == 3 and np.allclose(back[2].T_cam_obj, rows[2].T_cam_obj, atol=1e-6)
    lines = p.read_text().splitlines()
    cols = lines[1].split(",")

    def with_col(i, value):
        return ",".join(cols[:i] + [value] + cols[i + 1 :])

    bad_cases = {
        "expected 7 columns": lines[1] + ",1",
        "not a rotation": with_col(4, "1 0 0 0 2 0 0 0 1"),
        "NaN": with_col(3, "nan"),
    }
    for msg, bad in bad_cases.items():
        p.write_text("\n".join([lines[0], lines[1], bad]) + "\n")
        with pytest.raises(AppError, match=rf"line 3: .*{msg}"):
            load_results_csv(p)


def test_one_symmetry_parser_for_files_the_simulator_and_training_objects():
    """`symmetries_from_bop` turns mm into metres, takes a missing offset as the origin, and is
    what the procedural training objects carry (their old private parser is gone)."""
    from app.sim.procedural import generate
    from app.studies.training_data import KIND_STYLES, procedural_objects

    T = [0, -1, 0, 5.0, 1, 0, 0, -10.0, 0, 0, 1, 20.0, 0, 0, 0, 1]
    s = bio.symmetries_from_bop({"symmetries_discrete": [T], "symmetries_continuous": [{"axis": [0, 0, 1]}]})
    assert np.allclose(s.discrete[0][:3, 3], [0.005, -0.01, 0.02]) and s.discrete.dtype == np.float64
    assert s.continuous_offsets.tolist() == [[0.0, 0.0, 0.0]]
    e = bio.symmetries_from_bop({})
    assert e.discrete.shape == (0, 4, 4) and e.continuous_axes.shape == (0, 3) and not e.is_symmetric
    for i, o in enumerate(procedural_objects(3, 100)):
        kind, style = KIND_STYLES[i]
        want = bio.symmetries_from_bop(generate(kind, 100 + i, style).visual_symmetry or {})
        for a, b in zip(vars(o.model.symmetries).values(), vars(want).values(), strict=True):
            assert a.dtype == b.dtype and np.array_equal(a, b)
