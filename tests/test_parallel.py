"""`bop --workers N` on Ray: the same rows as in process, resumed runs, clear errors.

Small on purpose (CI): one tiny simulated set, at most two local Ray instances. The real
estimator runs with SIFT hypotheses (`sift+zephyr`), which need no PPF table (quick to register);
PPF's poses are reproducible between processes too since docs/notes/determinism.md.
"""

import os
import time
from pathlib import Path

import numpy as np
import pytest

from app.bop import BopDataset, load_results_csv
from app.core.types import PoseEstimate, PoseHypotheses

pytest.importorskip("ray")

METHOD = "sift+zephyr"


def _cli(argv):
    from app.cli import main

    return main(argv)


def _poses_and_scores(csv):
    return [(r.scene_id, r.im_id, r.obj_id, round(r.score, 6), np.round(r.T_cam_obj, 7).tolist())
            for r in load_results_csv(csv)]


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Three 320x240 ycbv-like images (four objects), their library without PPF tables and
    grasps (SIFT features of 12 views instead of 60, to register quickly), and the in-process
    run's CSV."""
    import functools

    import app.hypotheses.sift as sift
    from app.sim.synth import synthesize
    from app.studies.bop_runner import prepare_library

    root = tmp_path_factory.mktemp("par") / "ds"
    synthesize("ycbv-like", root, scenes=1, images_per_scene=3, width=320, height=240, seed=0, progress=False)
    ds = BopDataset(root)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(sift, "build_sift_model", functools.partial(sift.build_sift_model, n_views=12))
        prepare_library(ds, sorted({t.obj_id for t in ds.targets("test")}), root / "library", progress=False,
                        skip=("ppf", "grasps"))
    serial = root.parent / "serial.csv"
    assert _cli(["bop", "--dataset", str(root), "--method", METHOD, "--out", str(serial), "--quiet"]) == 0
    return root, serial


class DyingEstimator:
    """Answers at once, except on image `die_on`, where its worker process exits."""

    def __init__(self, die_on):
        self.die_on = die_on

    def __call__(self, frame, obj, method, scorer=None, config=None, gt_T_cam_obj=None):
        if frame.im_id == self.die_on:
            time.sleep(0.5)  # let the other worker finish its images first
            os._exit(3)
        T = np.eye(4)
        T[2, 3] = 0.5
        hyps = PoseHypotheses(T[None], np.ones(1), np.zeros(1, dtype=np.int8))
        return PoseEstimate(str(obj), T, 0.5, hyps, np.ones(1), 0, {"ppf": 0.01})


def test_unreachable_cluster_is_a_one_line_error(tmp_path, capsys):
    from app.evaluation.toy import write_toy_dataset

    ds = write_toy_dataset(tmp_path / "toy", n_images=1)
    t0 = time.perf_counter()
    rc = _cli(["bop", "--dataset", str(ds), "--method", "ppf", "--out", str(tmp_path / "r.csv"),
               "--ray-address", "127.0.0.1:1", "--quiet"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2 and err[-1].startswith("error: cannot reach the Ray cluster at '127.0.0.1:1'")
    assert "Traceback" not in "\n".join(err) and time.perf_counter() - t0 < 30
    assert not (tmp_path / "r.csv").exists()


def test_one_worker_runs_in_process_without_importing_ray(tmp_path):
    import subprocess
    import sys

    from app.evaluation.toy import write_toy_dataset

    ds = write_toy_dataset(tmp_path / "toy", n_images=1)
    code = ("import sys; from app.cli import main; "
            f"rc = main(['bop', '--dataset', {str(ds)!r}, '--method', 'ppf', '--out', {str(tmp_path / 'r.csv')!r}, "
            "'--limit', '1', '--quiet', '--workers', '1']); print(rc, 'ray' in sys.modules)")
    root = str(Path(__file__).resolve().parents[1])
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120)
    assert out.stdout.split()[-2:] == ["0", "False"], out.stderr[-2000:]


def test_two_workers_write_the_rows_of_the_serial_run(scenes, tmp_path):
    root, serial = scenes
    out = tmp_path / "par.csv"
    assert _cli(["bop", "--dataset", str(root), "--method", METHOD, "--out", str(out), "--quiet",
                 "--workers", "2"]) == 0
    assert len(load_results_csv(serial)) > 0
    assert _poses_and_scores(out) == _poses_and_scores(serial)  # identical poses and scores; times differ


def test_the_flags_are_one_set_on_every_command():
    import argparse

    from app.cli import _load

    for name in ("bop", "benchmark", "train"):
        p = argparse.ArgumentParser()
        _load(name).add_arguments(p)
        a = p.parse_args(_required(name) + ["--workers", "3", "--ray-address", "auto"])
        assert (a.workers, a.ray_address) == (3, "auto")
        with pytest.raises(SystemExit):
            p.parse_args(_required(name) + ["--workers", "0"])


def _required(name):
    return {"bop": ["--dataset", "d", "--method", "ppf", "--out", "o.csv"], "benchmark": ["--out", "o"],
            "train": ["--out", "w.pt"]}[name]


@pytest.fixture(scope="module")
def pool():
    """One local Ray instance for the tests below (the CLI tests above start their own)."""
    from app.studies.parallel import WorkerPool

    with WorkerPool(2, progress=False) as p:
        yield p


def test_a_partial_csv_is_completed_on_two_workers_as_in_process(scenes, pool, tmp_path):
    """An interrupted run: the CSV and the stages file hold the first image only (the state the
    runner leaves after each image); two workers complete it as the serial run did."""
    import json

    from app.bop import save_results_csv
    from app.studies.bop_runner import run_bop, stages_path

    root, serial = scenes
    part = tmp_path / "part.csv"
    first = [r for r in load_results_csv(serial) if (r.scene_id, r.im_id) == (0, 0)]
    stages = json.loads(stages_path(serial).read_text())
    stages["images"] = {"0_0": stages["images"]["0_0"]}
    save_results_csv(part, first)
    stages_path(part).write_text(json.dumps(stages))
    s = run_bop(root, METHOD, part, progress=False, pool=pool)
    assert (s.n_images, s.n_images_skipped) == (2, 1)
    assert _poses_and_scores(part) == _poses_and_scores(serial)
    assert len(json.loads(stages_path(part).read_text())["images"]) == 3
    assert [r.time for r in load_results_csv(part)][: len(first)] == [r.time for r in first]  # kept, not redone


def test_the_benchmark_on_two_workers_reports_what_it_reports_in_process(pool, tmp_path):
    from test_eval_benchmark import Stub, _toy_maker

    from app.evaluation.toy import toy_meshes
    from app.studies import benchmark as B

    meshes = toy_meshes()

    def get_object(obj_id):
        from types import SimpleNamespace

        pts = np.asarray(meshes[obj_id][0].vertices, dtype=np.float32)
        return SimpleNamespace(obj_id=obj_id, model=SimpleNamespace(points=pts))

    spec = B.BenchSpec("toy-like", "toy", 1, 3, 7, 5, {"ppf": 0.5})
    reps = {}
    for name, p in (("serial", None), ("parallel", pool)):
        stub = Stub()
        stub.root = tmp_path / name / "datasets" / "toy-like"
        reps[name] = B.run_benchmark(tmp_path / name, quick=True, benchmarks=(spec,), make_dataset=_toy_maker,
                                     estimator=stub, get_object=get_object, progress=False, methods=B.TABLE1,
                                     pool=p)
    a, b = (reps[n]["benchmarks"]["toy-like"] for n in ("serial", "parallel"))
    assert b["n_targets"] == a["n_targets"] >= 3
    for m in B.TABLE1:
        assert (b["methods"][m]["AR"], b["methods"][m]["n_failed"]) == (a["methods"][m]["AR"], a["methods"][m]["n_failed"])
        csv = Path(b["methods"][m]["csv"])
        assert _poses_and_scores(csv) == _poses_and_scores(Path(a["methods"][m]["csv"]))


def test_training_samples_from_a_bop_set_are_the_same_parts_on_two_workers(pool, tmp_path):
    from app.scoring.samples import load_samples
    from app.sim.synth import synthesize
    from app.studies.training_data import build_bop_cache, cache_from_bop

    data = tmp_path / "train"
    synthesize("train", data, scenes=2, images_per_scene=1, width=160, height=120, seed=4, progress=False)
    parts = build_bop_cache(data, tmp_path / "cache", 0, 8, 64, pool=pool, progress=False)
    assert [p.name for p in parts] == ["part_0", "part_1"]
    for i, p in enumerate(parts):
        here = cache_from_bop(data, tmp_path / f"here_{i}", 0, 8, 64, part=(i, 2), progress=False)
        a, b = load_samples(p), load_samples(here)
        assert a and [s.image_key for s in a] == [s.image_key for s in b]
        assert all(np.array_equal(x.T_hyps, y.T_hyps) and np.array_equal(x.errors, y.errors) for x, y in zip(a, b, strict=True))


def test_a_dead_worker_stops_the_run_and_keeps_the_finished_images(pool, tmp_path):
    """Last in the file: it leaves the module's pool with a dead worker."""
    from app.evaluation.toy import write_toy_dataset
    from app.studies.bop_runner import run_bop
    from app.studies.parallel import WorkerLost

    ds = write_toy_dataset(tmp_path / "toy", n_images=4, seed=1)
    out = tmp_path / "r.csv"
    with pytest.raises(WorkerLost, match="rerun the same command"):
        run_bop(ds, "ppf", out, estimator=DyingEstimator(die_on=2), get_object=lambda o: o, config=object(),
                progress=False, pool=pool)
    done = {r.im_id for r in load_results_csv(out)}
    assert done and 2 not in done  # the CSV is whole and holds what finished before the crash
    s = run_bop(ds, "ppf", out, estimator=DyingEstimator(die_on=None), get_object=lambda o: o, config=object(),
                progress=False)
    assert s.n_images_skipped == len(done) and {r.im_id for r in load_results_csv(out)} == {0, 1, 2, 3}
