"""The `bop` runner with a stub estimator: rows, times, resume, interruption safety."""

import time

import numpy as np
import pytest

from app.bop import BopDataset, load_results_csv
from app.core.errors import AppError
from app.core.types import PoseEstimate, PoseHypotheses
from app.evaluation import ar
from app.evaluation.toy import write_toy_dataset
from app.studies.bop_runner import run_bop, stages_path


@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    return write_toy_dataset(tmp_path_factory.mktemp("toy") / "ds", n_images=4, seed=1)


class StubEstimator:
    """Returns the GT pose (when given, i.e. for the oracle) or the GT looked up in the dataset."""

    def __init__(self, ds, fail_on=None, interrupt_after=None):
        self.ds, self.calls, self.fail_on, self.interrupt_after = ds, [], fail_on, interrupt_after

    def __call__(self, frame, obj, method, scorer=None, config=None, gt_T_cam_obj=None):
        if self.interrupt_after is not None and len(self.calls) >= self.interrupt_after:
            raise KeyboardInterrupt
        self.calls.append((frame.scene_id, frame.im_id, obj))
        time.sleep(0.002)  # so the CSV's 4-decimal time of an image is never 0
        if (frame.im_id, obj) == self.fail_on:
            return None
        T = gt_T_cam_obj
        if T is None:
            T = next(g.T_cam_obj for g in self.ds.gt("test", frame.scene_id, frame.im_id) if g.obj_id == obj)
        hyps = PoseHypotheses(T[None], np.ones(1), np.zeros(1, dtype=np.int8))
        return PoseEstimate(str(obj), T, 0.9, hyps, np.ones(1), 0, {"ppf": 0.01, "scoring": 0.002})


def _run(toy, out, est, **kw):
    return run_bop(toy, "ppf", out, estimator=est, get_object=lambda o: o, config=object(), progress=False, **kw)


def test_runner_writes_every_target_and_resumes(toy, tmp_path):
    ds = BopDataset(toy)
    out = tmp_path / "res.csv"
    est = StubEstimator(ds)
    s = _run(toy, out, est, limit=2)
    assert s.n_images == 2 and len(est.calls) == 3  # image 0 has 1 target, image 1 has 2
    s = _run(toy, out, est)
    assert s.n_images == 2 and s.n_images_skipped == 2 and len(est.calls) == 7
    rows = load_results_csv(out)
    assert len(rows) == 7
    by_im = {}
    for r in rows:
        by_im.setdefault(r.im_id, set()).add(r.time)
    assert all(len(v) == 1 and next(iter(v)) > 0 for v in by_im.values())  # one real time per image
    assert set(s.stage_seconds) == {"ppf", "scoring"}
    assert stages_path(out).is_file()
    assert ar.evaluate(toy, out, progress=False)["AR"] == pytest.approx(1.0)
    # nothing left: a rerun calls nothing
    assert _run(toy, out, est).n_images == 0 and len(est.calls) == 7


def test_runner_interrupt_leaves_a_valid_csv(toy, tmp_path):
    ds = BopDataset(toy)
    out = tmp_path / "res.csv"
    with pytest.raises(KeyboardInterrupt):
        _run(toy, out, StubEstimator(ds, interrupt_after=4))  # dies inside image 2
    rows = load_results_csv(out)  # complete images only
    assert sorted({r.im_id for r in rows}) == [0, 1]
    assert not list(tmp_path.glob(".*tmp"))
    est = StubEstimator(ds, fail_on=(3, 2))
    s = _run(toy, out, est)
    assert s.n_images == 2 and s.n_failed == 1 and len(load_results_csv(out)) == 6


def test_runner_refuses_to_mix_methods(toy, tmp_path):
    ds = BopDataset(toy)
    out = tmp_path / "res.csv"
    _run(toy, out, StubEstimator(ds), limit=1)
    with pytest.raises(AppError, match="--overwrite"):
        run_bop(toy, "sift", out, estimator=StubEstimator(ds), get_object=lambda o: o, config=object(), progress=False)


def test_oracle_gets_ground_truth(toy, tmp_path):
    ds = BopDataset(toy)
    seen = []

    def est(frame, obj, method, scorer=None, config=None, gt_T_cam_obj=None):
        seen.append(gt_T_cam_obj is not None)
        return StubEstimator(ds)(frame, obj, method, gt_T_cam_obj=gt_T_cam_obj)

    run_bop(toy, "both+oracle", tmp_path / "o.csv", estimator=est, get_object=lambda o: o, config=object(),
            progress=False)
    assert seen and all(seen)


def test_runner_shows_every_estimate_to_the_recorder_with_gt(toy, tmp_path):
    """`bop --record` logs through `on_estimate`; it must see each estimate with its GT."""
    seen = []
    est = StubEstimator(BopDataset(toy))
    _run(toy, tmp_path / "rec.csv", est, on_estimate=lambda frame, obj, e, gt, i: seen.append((frame.im_id, obj, gt, i)))
    rows = load_results_csv(tmp_path / "rec.csv")
    assert len(seen) == len(rows) == 7
    assert all(gt is not None and gt.shape == (4, 4) for _, _, gt, _ in seen)
    assert [i for *_, i in seen] == sorted(i for *_, i in seen)  # frame index follows the images


def test_bop_command_passes_the_estimator_settings(tmp_path, monkeypatch):
    import argparse

    from app.commands import bop as cmd
    from app.estimation.config import EstimatorConfig
    from app.studies import bop_runner as runner

    seen = {}

    def fake_run_bop(*a, config=None, **k):
        seen["config"] = config
        return argparse.Namespace(out=a[2], n_rows=0, n_images=0, n_images_skipped=0, n_failed=0, seconds=0.0,
                                  stage_seconds={})

    monkeypatch.setattr(runner, "run_bop", fake_run_bop)
    parser = argparse.ArgumentParser()
    cmd.add_arguments(parser)
    base = ["--dataset", str(tmp_path), "--method", "both+zephyr", "--out", str(tmp_path / "r.csv"), "--quiet"]
    cmd.run(parser.parse_args(base))
    assert seen["config"] == EstimatorConfig()  # the estimator's defaults
    cmd.run(parser.parse_args(base + ["--no-support-plane", "--align", "1"]))
    c = seen["config"]
    assert c.rating.support_plane_threshold is None and c.rating.align_iterations == 1 and c.refine.turn_by_colour
    cmd.run(parser.parse_args(base + ["--no-turns"]))
    c = seen["config"]
    assert not c.refine.turn_by_colour and c.rating == EstimatorConfig().rating
    assert c.refine.top_k == EstimatorConfig().refine.top_k
