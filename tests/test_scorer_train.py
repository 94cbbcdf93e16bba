"""Scorer training: the DSAC loss, pose errors, hypotheses, one step, the train command."""

from __future__ import annotations

import argparse
import json

import numpy as np
import pytest
import torch

from app.core.types import ObjectModel, Symmetries
from app.geometry.pose_error import adds_or_add_torch as pose_errors
from app.scoring.grouping import model_grouping
from app.scoring.network import ZephyrScorer
from app.scoring.samples import perturbed_poses
from app.scoring.weights import DEFAULT_WEIGHTS, load_scorer, save_scorer
from app.studies.train import dsac_loss


def test_dsac_loss_is_expected_log_error():
    s = torch.tensor([0.0, 1.0, 2.0])
    e = torch.tensor([0.1, 0.01, 0.001])
    p = torch.softmax(s, 0)
    assert torch.isclose(dsac_loss(s, e), (p * torch.log(e + 1e-6)).sum())
    # scoring the best hypothesis higher lowers the loss
    assert dsac_loss(torch.tensor([0.0, 0.0, 5.0]), e) < dsac_loss(torch.tensor([5.0, 0.0, 0.0]), e)


def test_one_training_step_reduces_the_loss():
    torch.manual_seed(0)
    net = ZephyrScorer()
    net.drop.p = 0.0  # deterministic forward for the comparison
    x = torch.randn(16, 256, 7)
    x[:4, :, 2:] *= 0.05  # the low-error hypotheses have small differences
    e = torch.cat([torch.full((4,), 0.002), torch.full((12,), 0.05)])
    grp = model_grouping(torch.randn(256, 3))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    net.train()
    before = dsac_loss(net(x, grp), e)
    opt.zero_grad()
    before.backward()
    opt.step()
    with torch.no_grad():
        after = dsac_loss(net(x, grp), e)
    assert after < before - 1e-4, (float(before), float(after))


def _model(sym: bool) -> ObjectModel:
    rng = np.random.default_rng(0)
    p = rng.normal(size=(300, 3)).astype(np.float32) * 0.03
    n = p / np.linalg.norm(p, axis=1, keepdims=True)
    syms = Symmetries(continuous_axes=np.array([[0.0, 0.0, 1.0]]), continuous_offsets=np.zeros((1, 3))) if sym else Symmetries()
    return ObjectModel("m", p, n.astype(np.float32), np.full_like(p, 0.5), 0.2, symmetries=syms)


def test_perturbed_poses_and_errors():
    rng = np.random.default_rng(0)
    T_gt = np.eye(4)
    T_gt[:3, 3] = [0.0, 0.0, 0.6]
    T = perturbed_poses(T_gt, 64, 0.2, rng)
    assert T.shape == (64, 4, 4)
    assert np.allclose(np.linalg.det(T[:, :3, :3]), 1.0, atol=1e-6)
    m = _model(False)
    e = pose_errors(m, T, T_gt)
    assert e[0] < 0.003  # the ground-truth-like hypothesis
    assert np.median(e) > 0.01 and e.max() > 0.05  # a spread from near to far
    assert pose_errors(m, T_gt[None], T_gt)[0] < 1e-9
    es = pose_errors(_model(True), T, T_gt)
    assert (es <= e + 1e-9).all()  # ADD-S never exceeds ADD


def test_train_command_end_to_end(tmp_path):
    from app.commands import train as cmd

    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    out = tmp_path / "w.pt"
    args = parser.parse_args(["--generate", "6", "--n-objects", "2", "--epochs", "2", "--out", str(out),
                              "--hypotheses-per-image", "12", "--hypotheses-per-step", "8", "--points", "128",
                              "--threads", "1", "--quiet", "--seed", "3"])
    assert cmd.run(args) == 0
    log = json.loads((tmp_path / "w.pt.log.json").read_text())
    assert len(log["epochs"]) == 2 and all("val_error_m" in r for r in log["epochs"])
    assert (tmp_path / "w.pt.ckpt" / "last.pt").is_file()
    net = load_scorer(out)
    assert net.meta["selected_epoch"] in (1, 2)
    assert net.score(torch.randn(5, 128, 7)).shape == (5,)
    # the recorded command can be run again: tuple defaults are written as plain values
    cmdline = log["meta"]["command"]
    assert "--milestones 0.3 0.8" in cmdline and "--color-jitter 0.2 0.2 0.2 0.05" in cmdline, cmdline
    assert "(" not in cmdline
    assert log["config"]["color_jitter"] == [0.2, 0.2, 0.2, 0.05]


def test_train_command_rejects_bad_arguments(tmp_path):
    from app.commands import train as cmd
    from app.core.errors import AppError

    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    with pytest.raises(AppError, match="exactly one"):
        cmd.run(parser.parse_args(["--out", str(tmp_path / "w.pt")]))
    with pytest.raises(AppError, match=".pt"):
        cmd.run(parser.parse_args(["--generate", "4", "--out", str(tmp_path / "w.bin")]))
    with pytest.raises(SystemExit):  # a jitter above 1 is refused while parsing, before any work
        parser.parse_args(["--generate", "4", "--out", str(tmp_path / "w.pt"), "--color-jitter", "0.2", "0.2",
                           "1.5", "0.05"])
    with pytest.raises(AppError, match="--color-jitter"):
        cmd.run(parser.parse_args(["--generate", "4", "--out", str(tmp_path / "w.pt"), "--color-jitter", "0.2", "0.2",
                                   "0.2", "0.8"]))


def test_train_on_simulated_bop_scenes_with_real_hypotheses(tmp_path):
    """`train --data BOP --real P S`: training objects registered, PPF/SIFT hypotheses of the
    estimator's own generators appended to every sample, validation by whole scenes, and
    fine-tuning from saved weights."""
    from app.commands import train as cmd
    from app.scoring.samples import load_samples
    from app.sim.synth import synthesize
    from app.studies.training_data import object_names

    data = tmp_path / "sim"
    synthesize("train", data, scenes=2, images_per_scene=1, width=160, height=120, seed=4, progress=False)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    out = tmp_path / "w.pt"
    args = parser.parse_args(["--data", str(data), "--real", "6", "3", "--epochs", "1", "--out", str(out),
                              "--hypotheses-per-image", "8", "--hypotheses-per-step", "6", "--points", "96",
                              "--threads", "1", "--quiet", "--val-fraction", "0.5", "--init", str(_shipped()),
                              "--scene-negatives", "5"])
    assert cmd.run(args) == 0
    cache = next((tmp_path / "cache").glob("sim_h8_ppf6_sift3_p96_s0"))
    samples = load_samples(cache)
    assert samples and max(len(s.T_hyps) for s in samples) > 8  # the real hypotheses were added
    assert all(len(s.T_hyps) <= 8 + 6 + 3 for s in samples)
    assert set(s.obj for s in samples) <= set(object_names(data).values())  # catalogue names, not obj_ids
    by_scene = {}
    for s in samples:
        by_scene.setdefault(s.image_key.split("/")[0], set()).add(s.is_val)
    assert all(len(v) == 1 for v in by_scene.values())  # a scene is all train or all validation
    assert (data / "library").is_dir()
    log = json.loads((tmp_path / "w.pt.log.json").read_text())
    assert log["config"]["init"] == str(_shipped()) and log["config"]["val_without_gt_like"]
    # a fine-tune rates its start first and keeps it unless an epoch beats it
    assert [r["epoch"] for r in log["epochs"]] == [0, 1] and np.isfinite(log["epochs"][0]["val_error_m"])
    assert log["meta"]["scene_negatives"] == 5 * log["meta"]["n_train_samples"]
    assert load_scorer(out).score(torch.randn(3, 96, 7)).shape == (3,)


def _shipped():

    return DEFAULT_WEIGHTS


def test_epoch_selection_prefers_recall_then_error():
    from app.studies.train import TrainConfig, selection_key

    log = [{"epoch": 1, "val_error_m": 0.010, "val_recall_0.1d": 0.80, "train_loss": 0.0},
           {"epoch": 2, "val_error_m": 0.020, "val_recall_0.1d": 0.85, "train_loss": 0.0},
           {"epoch": 3, "val_error_m": 0.015, "val_recall_0.1d": 0.85, "train_loss": 0.0}]
    assert min(log, key=lambda r: selection_key(r, TrainConfig(select_by="recall")))["epoch"] == 3
    assert min(log, key=lambda r: selection_key(r, TrainConfig(select_by="error")))["epoch"] == 1


def test_training_is_the_same_with_and_without_loader_workers(tmp_path):
    from app.commands import train as cmd

    losses = []
    for workers in ("0", "1"):
        parser = argparse.ArgumentParser()
        cmd.add_arguments(parser)
        out = tmp_path / f"w{workers}.pt"
        args = parser.parse_args(["--generate", "6", "--n-objects", "2", "--epochs", "1", "--out", str(out),
                                  "--cache", str(tmp_path / "cache"), "--hypotheses-per-image", "12",
                                  "--hypotheses-per-step", "8", "--points", "128", "--threads", "1", "--quiet",
                                  "--seed", "3", "--loader-workers", workers])
        assert cmd.run(args) == 0
        losses.append(json.loads((tmp_path / f"w{workers}.pt.log.json").read_text())["epochs"][0]["train_loss"])
    assert losses[0] == pytest.approx(losses[1], rel=1e-5)


@pytest.mark.parametrize("mode", ["exact", "mixed"])
def test_training_with_exact_grouping_groups_each_hypothesis_and_validates_like_the_estimator(tmp_path, monkeypatch,
                                                                                             mode):
    """--grouping exact: every step's grouping is each hypothesis's own (u, v) FPS + ball query
    (mixed: some steps, from the step's seeded draw), and validation rates as the estimator does
    (fast for all, exact for the best few)."""
    import app.studies.train as T
    from app.commands import train as cmd

    grouped, cascaded = [], []
    real_grouping, real_cascade = T.exact_grouping, T.exact_cascade
    monkeypatch.setattr(T, "exact_grouping", lambda f: grouped.append(f.shape[0]) or real_grouping(f))
    monkeypatch.setattr(T, "exact_cascade", lambda *a: cascaded.append(a[3]) or real_cascade(*a))
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    out = tmp_path / "x.pt"
    args = parser.parse_args(["--generate", "6", "--n-objects", "2", "--epochs", "1", "--out", str(out),
                              "--cache", str(tmp_path / "cache"), "--hypotheses-per-image", "12",
                              "--hypotheses-per-step", "8", "--points", "128", "--threads", "1", "--quiet",
                              "--seed", "3", "--grouping", mode])
    assert cmd.run(args) == 0
    log = json.loads((tmp_path / "x.pt.log.json").read_text())
    n_train = log["meta"]["n_train_samples"]
    assert set(grouped) == {8} and cascaded == [16] * log["meta"]["n_val_samples"]
    if mode == "exact":
        assert len(grouped) == n_train
    else:  # this seed's draws give both kinds of step
        assert 0 < len(grouped) < n_train
    assert np.isfinite(log["epochs"][0]["val_error_m"]) and log["config"]["grouping"] == mode


def test_cli_module_does_not_run_when_a_spawned_worker_imports_it():
    """`train --workers N` starts its processes by spawn, which imports the main module again
    under another name; the CLI must not run then (it did: `python -m app` was unguarded)."""
    import runpy

    runpy.run_module("app.__main__", run_name="__mp_main__")  # returns instead of raising SystemExit
    with pytest.raises(SystemExit):
        import sys

        argv, sys.argv = sys.argv, ["app", "--help"]
        try:
            runpy.run_module("app.__main__", run_name="__main__")
        finally:
            sys.argv = argv


def _can_model(symmetric: bool) -> ObjectModel:
    """Points on a 3 cm x 12 cm cylinder around z, off the origin (a can whose frame is not centred)."""
    rng = np.random.default_rng(0)
    a = rng.uniform(0, 2 * np.pi, 800)
    z = rng.uniform(-0.06, 0.06, 800)
    p = np.stack([0.03 * np.cos(a), 0.03 * np.sin(a), z], 1) + [0.01, 0.02, 0.05]
    n = np.stack([np.cos(a), np.sin(a), 0 * a], 1)
    syms = Symmetries(continuous_axes=np.array([[0.0, 0.0, 1.0]]), continuous_offsets=np.array([[0.01, 0.02, 0.0]])) \
        if symmetric else Symmetries()
    return ObjectModel("can", p.astype(np.float32), n.astype(np.float32), np.full_like(p, 0.5, dtype=np.float32),
                       0.13, symmetries=syms)


def test_axis_negatives_turn_the_shape_onto_itself_but_not_the_print():
    from scipy.spatial import cKDTree

    from app.scoring.samples import axis_rotations

    m = _can_model(symmetric=False)
    T_gt = np.eye(4)
    T_gt[:3, 3] = [0.1, -0.05, 0.7]
    T = axis_rotations(T_gt, m, 300, np.random.default_rng(1))
    R = T[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1.0)
    # every turn is about an axis through the centroid: the centroid stays put (2 mm noise)
    c = m.points.mean(0)
    moved = np.einsum("mij,j->mi", R, c) + T[:, :3, 3] - (c + T_gt[:3, 3])
    assert np.linalg.norm(moved, axis=1).max() < 0.012
    # the turns about the can's axis (a third) and the end-over-end flips (180 deg about a cross
    # axis, another ~1/9) are depth-perfect (points back on the surface) yet far by ADD
    gt_pts = m.points + T_gt[:3, 3]
    est = np.einsum("mij,nj->mni", R, m.points) + T[:, None, :3, 3]
    surface = cKDTree(gt_pts).query(est.reshape(-1, 3))[0].reshape(len(T), -1).mean(1)
    add = pose_errors(m, T, T_gt)
    on_surface = surface < 0.006
    assert 0.3 < on_surface.mean() < 0.6
    assert np.median(add[on_surface]) > 0.02
    # declared symmetric, the same turns cost ~nothing (ADD-S): no false lesson for plain cans
    assert np.median(pose_errors(_can_model(symmetric=True), T[on_surface], T_gt)) < 0.006


def test_axis_negatives_are_added_to_training_samples_only():
    from app.scoring.samples import Sample, add_axis_negatives

    m = _can_model(symmetric=False)

    def sample(is_val):
        return Sample(np.zeros((4, 4, 3), np.uint8), np.zeros((4, 4), np.float32), np.eye(3), np.repeat(np.eye(4)[None], 3, 0),
                      np.zeros(3, np.float32), np.eye(4), "can", np.arange(10), "k", is_val)

    tr, va = sample(False), sample(True)
    assert add_axis_negatives([tr, va], {"can": m}, 5, seed=0) == 5
    assert tr.T_hyps.shape == (8, 4, 4) and tr.errors.shape == (8,) and (tr.errors[3:] > 0).all()
    assert va.T_hyps.shape == (3, 4, 4) and va.errors.shape == (3,)


def test_validate_compares_weights_on_the_validation_samples_only(tmp_path, capsys):
    """`ablations validate`: the held-out samples of a cache, aligned and rated fast and with the
    exact top-n; the ground-truth-like hypothesis is left out unless asked for; bad input is an
    error message, not a traceback."""
    from app.scoring.samples import load_samples
    from app.studies.ablations import main, validate
    from app.studies.training_data import generate_cache

    cache = generate_cache(tmp_path / "c", 6, 5, 10, 96, n_objects=2, val_fraction=0.5, size=(160, 120),
                           progress=False)
    n_val = sum(s.is_val for s in load_samples(cache))
    assert 0 < n_val < 6
    torch.manual_seed(0)
    rnd = tmp_path / "random.pt"
    save_scorer(ZephyrScorer().eval(), rnd)
    res = validate([cache], [None, rnd], align=1, exact_top_n=4)
    assert res["n_samples"] == n_val and set(res["weights"]) == {"shipped", str(rnd)}
    for r in res["weights"].values():
        assert set(r) == {"fast", "exact_top4"}
        assert all(0.0 <= v["val_recall_0.1d"] <= 1.0 for v in r.values())
    # without the ground-truth-like pose the best remaining hypothesis is further off
    with_gt = validate([cache], [None], align=0, without_gt_like=False)["weights"]["shipped"]["fast"]
    without = validate([cache], [None], align=0)["weights"]["shipped"]["fast"]
    assert with_gt["val_oracle_error_m"] < 0.002 < without["val_oracle_error_m"]
    assert validate([cache], [None], align=0)["weights"]["shipped"]["fast"] == without  # deterministic
    assert main(["validate", "--data", str(tmp_path)]) == 2
    assert "not a sample cache" in capsys.readouterr().out


def _frame_with_a_hole(h: int = 120, w: int = 160):
    """A table 0.8 m away seen head-on, with a 20 x 20 pixel hole of missing depth."""
    depth = np.full((h, w), 0.8, np.float32)
    depth[10:30, 120:140] = 0.0
    K = np.array([[150.0, 0, w / 2], [0, 150.0, h / 2], [0, 0, 1]])
    return depth, K


def test_scene_negatives_lie_where_real_frames_mislead():
    """Each kind is where it says: behind the surface (every point hidden), off the image, over
    the hole, at another object; all far from the truth by ADD."""
    from app.scoring.samples import SCENE_NEGATIVE_KINDS, scene_negatives

    m = _can_model(symmetric=False)
    depth, K = _frame_with_a_hole()
    T_gt = np.eye(4)
    T_gt[:3, 3] = [0.0, 0.0, 0.65] - m.points.mean(0)
    other = np.array([[0.15, 0.05, 0.7]])
    T = scene_negatives(T_gt, m, depth, K, 5 * len(SCENE_NEGATIVE_KINDS), np.random.default_rng(3), other)
    R = T[:, :3, :3]
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9) and np.allclose(np.linalg.det(R), 1.0)
    c = np.einsum("mij,j->mi", R, m.points.mean(0)) + T[:, :3, 3]
    uv = (c @ K.T)[:, :2] / c[:, 2:]
    kind = np.array([SCENE_NEGATIVE_KINDS[i % len(SCENE_NEGATIVE_KINDS)] for i in range(len(T))])
    pts = np.einsum("mij,nj->mni", R, m.points) + T[:, None, :3, 3]
    assert (pts[kind == "behind"][..., 2] > 0.8).all()  # behind the table: nothing of it is seen
    u, v = uv[kind == "off_image"].T
    assert ((u < 0.05 * 160) | (u > 0.95 * 160) | (v < 0.05 * 120) | (v > 0.95 * 120)).all()
    u, v = uv[kind == "hole"].T
    assert ((u >= 119) & (u <= 141) & (v >= 9) & (v <= 31)).all()
    assert (np.linalg.norm(c[kind == "other"] - other[0], axis=1) < 0.05).all()
    clutter = c[kind == "clutter"]  # a third of a diameter beyond an observed point of the table
    assert (np.abs(clutter[:, 2] - 0.8) < 0.1).all()
    assert (pose_errors(m, T, T_gt) > 0.05).all()


def test_scene_negatives_are_added_to_training_samples_only_with_the_images_other_objects():
    from app.scoring.samples import SCENE_NEGATIVE_KINDS, Sample, add_scene_negatives

    m = _can_model(symmetric=False)
    depth, K = _frame_with_a_hole()

    def sample(name, x, is_val, key="0/0"):
        T = np.eye(4)
        T[:3, 3] = [x, 0.0, 0.6]
        return Sample(np.zeros((*depth.shape, 3), np.uint8), depth, K, np.repeat(T[None], 3, 0),
                      np.zeros(3, np.float32), T, name, np.arange(10), key, is_val)

    a, b, va = sample("can", 0.0, False), sample("can2", 0.2, False), sample("can", 0.0, True, key="1/0")
    n = len(SCENE_NEGATIVE_KINDS)
    assert add_scene_negatives([a, b, va], {"can": m, "can2": m}, n, seed=0) == 2 * n
    assert a.T_hyps.shape == (3 + n, 4, 4) and a.errors.shape == (3 + n,) and (a.errors[3:] > 0.05).all()
    assert va.T_hyps.shape == (3, 4, 4)
    other = a.T_hyps[3 + SCENE_NEGATIVE_KINDS.index("other")]  # placed at can2, the image's other object
    centre = other[:3, :3] @ m.points.mean(0) + other[:3, 3]
    assert np.linalg.norm(centre - (m.points.mean(0) + [0.2, 0.0, 0.6])) < 0.05
