"""Recall / AR on a hand-made mini dataset with known answers, matching, CSV checks, the CLI."""

import json
import shutil

import numpy as np
import pytest

from app.bop import BopDataset, ResultRow, load_results_csv, save_results_csv
from app.cli import main
from app.core.errors import AppError
from app.evaluation import ar
from app.evaluation.toy import write_toy_dataset


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", n_images=4, seed=0)


def _gt_rows(ds, score=1.0, time=0.5, objs=(1, 2)):
    return [ResultRow(1, im, g.obj_id, score, g.T_cam_obj, time) for im in range(4) for g in ds.gt("test", 1, im)
            if g.obj_id in objs]


def test_toy_targets(toy):
    ds = BopDataset(toy)
    # image 0 hides obj 2 behind a blocker (visib_fract < 0.1), so 7 targets, not 8
    assert len(ds.targets("test")) == 7
    assert ds.gt("test", 1, 0)[1].visib_fract < 0.1


def test_ground_truth_scores_one_and_half_the_objects_scores_known_recall(toy):
    ds = BopDataset(toy)
    rep = ar.evaluate(toy, _gt_rows(ds), progress=False)
    assert rep["AR"] == pytest.approx(1.0) and rep["AR_VSD"] == pytest.approx(1.0)
    assert rep["n_targets"] == 7 and rep["time_per_image"] == pytest.approx(0.5)
    # only obj 1 estimated: 4 of 7 targets at every threshold
    rep = ar.evaluate(toy, _gt_rows(ds, objs=(1,)), progress=False)
    for k in ("AR", "AR_VSD", "AR_MSSD", "AR_MSPD"):
        assert rep[k] == pytest.approx(4 / 7)
    assert rep["per_object"]["1"]["AR"] == pytest.approx(1.0)
    assert rep["per_object"]["2"]["AR"] == 0.0 and rep["per_object"]["2"]["n_targets"] == 3


def test_known_translation_gives_known_ar_mssd(toy):
    ds = BopDataset(toy)
    rows = []
    for r in _gt_rows(ds, objs=(1,)):
        T = r.T_cam_obj.copy()
        T[0, 3] += 0.01  # MSSD = 1 cm exactly
        rows.append(ResultRow(r.scene_id, r.im_id, r.obj_id, r.score, T, r.time))
    rep = ar.evaluate(toy, rows, progress=False)
    e = 0.01 / ds.diameter(1)  # ~0.128 of the diameter: thresholds 0.15 .. 0.5 pass
    expected = np.mean(np.asarray(ar.MSSD_THRESHOLDS) > e)
    assert expected == pytest.approx(0.8)
    assert rep["per_object"]["1"]["AR_MSSD"] == pytest.approx(expected)


def test_only_the_top_scoring_estimate_counts_per_instance(toy):
    ds = BopDataset(toy)
    good = _gt_rows(ds, score=0.5, objs=(1,))
    bad = []
    for r in good:
        T = r.T_cam_obj.copy()
        T[:3, 3] += [0.2, 0.0, 0.0]
        bad.append(ResultRow(r.scene_id, r.im_id, r.obj_id, 0.9, T, r.time))
    rep = ar.evaluate(toy, bad + good, progress=False)  # the wrong one scores higher: nothing found
    assert rep["per_object"]["1"]["AR"] == 0.0
    rep = ar.evaluate(toy, [ResultRow(r.scene_id, r.im_id, r.obj_id, 0.1, r.T_cam_obj, r.time) for r in bad] + good,
                      progress=False)
    assert rep["per_object"]["1"]["AR"] == pytest.approx(1.0)


def test_greedy_matching_by_score():
    th = np.array([0.4])
    # est 0 (higher score) takes its lowest-error GT (1); est 1 then gets GT 0.
    errs = np.array([[[0.3], [0.1]], [[0.05], [0.2]]])
    m = ar.greedy_match(errs, np.array([True, True]), th)
    assert m[:, 0].tolist() == [1, 0]
    # one GT: the higher-scoring estimate takes it although the other is closer
    m = ar.greedy_match(errs[:, :1], np.array([True]), th)
    assert m[:, 0].tolist() == [0, -1]
    # invalid GT never matches; thresholds are strict
    assert ar.greedy_match(errs, np.array([False, False]), th).max() == -1
    assert ar.greedy_match(np.array([[[0.4]]]), np.array([True]), th)[0, 0] == -1


def test_csv_round_trip_and_bad_csv_errors(toy, tmp_path):
    ds = BopDataset(toy)
    rows = _gt_rows(ds)
    p = tmp_path / "r.csv"
    save_results_csv(p, rows)
    back = load_results_csv(p)
    assert len(back) == len(rows)
    for a, b in zip(rows, back, strict=True):
        assert (a.scene_id, a.im_id, a.obj_id) == (b.scene_id, b.im_id, b.obj_id)
        assert np.allclose(a.T_cam_obj, b.T_cam_obj, atol=1e-6)
    assert ar.evaluate(toy, p, progress=False)["AR"] == pytest.approx(1.0)

    lines = p.read_text().splitlines()
    good = lines[2]
    f = good.split(",")

    def bad(line, *msg):
        q = tmp_path / "bad.csv"
        q.write_text("\n".join(lines[:3] + [line] + lines[3:]) + "\n")  # the bad row is line 4
        with pytest.raises(AppError) as e:
            ar.evaluate(toy, q, progress=False)
        assert "line 4" in str(e.value)
        for m in msg:
            assert m in str(e.value)

    bad(",".join(f[:6]), "7 columns")
    bad(",".join(f[:4] + ["1 0 0 0 2 0 0 0 1"] + f[5:]), "rotation")
    bad(",".join(f[:1] + ["99"] + f[2:]), "image 99")
    bad(",".join(f[:1] + ["99"] + f[2:]).replace(f[0] + ",99", "7,99", 1), "scene 7")
    bad(",".join(f[:3] + ["nan"] + f[4:]), "NaN")
    bad(",".join(f[:5] + ["nan 0 500"] + f[6:]), "NaN")
    bad(",".join(f[:6] + ["9.0"]), "time")


def test_missing_models_info_is_a_clear_error(toy, tmp_path):
    d = tmp_path / "copy"
    shutil.copytree(toy, d)
    (d / "models" / "models_info.json").unlink()
    with pytest.raises(AppError, match="models_info.json"):
        ar.evaluate(d, [], progress=False)


def test_evaluate_cli_writes_json_and_markdown(toy, tmp_path, capsys):
    ds = BopDataset(toy)
    p = tmp_path / "r.csv"
    save_results_csv(p, _gt_rows(ds, objs=(1,)))
    out = tmp_path / "rep" / "ar.json"
    assert main(["evaluate", "--dataset", str(toy), "--results", str(p), "--json", str(out), "--quiet"]) == 0
    rep = json.loads(out.read_text())
    assert {"AR", "AR_VSD", "AR_MSSD", "AR_MSPD", "per_object", "time_per_image"} <= set(rep)
    assert rep["AR"] == pytest.approx(4 / 7)
    assert "| all |" in out.with_suffix(".md").read_text()
    assert "0.571" in capsys.readouterr().out
    # a bad file: exit 2 with the line in the message, no traceback
    p.write_text(p.read_text() + "1,2,3\n")
    assert main(["evaluate", "--dataset", str(toy), "--results", str(p), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "line 6" in err and "Traceback" not in err
