"""Smoke test of the benchmark chain (datasets -> runs -> AR -> report) on the toy dataset."""

import json
from types import SimpleNamespace

import numpy as np

from app.bop import BopDataset
from app.core.types import PoseEstimate, PoseHypotheses
from app.evaluation.toy import toy_meshes, write_toy_dataset
from app.studies import benchmark as B


def _toy_maker(spec, out_dir, scenes, images_per_scene):
    write_toy_dataset(out_dir, n_images=scenes * images_per_scene, seed=spec.seed)


class Stub:
    """GT pose for oracles, 1 cm off for ZePHyR, 3 cm off for the rest; SIFT finds nothing."""

    def __init__(self):
        self.ds = {}

    def __call__(self, frame, obj, method, scorer=None, config=None, gt_T_cam_obj=None):
        if method in ("sift", "sift+zephyr"):
            return None
        T = gt_T_cam_obj
        if T is None:
            ds = self.ds.setdefault(frame.scene_id, BopDataset(self.root))
            T = next(g.T_cam_obj for g in ds.gt("test", frame.scene_id, frame.im_id) if g.obj_id == obj.obj_id)
        T = T.copy()
        T[0, 3] += 0.0 if "oracle" in method else 0.01 if "zephyr" in method else 0.03
        hyps = PoseHypotheses(np.stack([T, T]), np.array([1.0, 0.5]), np.zeros(2, dtype=np.int8))
        return PoseEstimate("x", T, 1.0, hyps, np.array([1.0, 0.5]), 0,
                            {"ppf": 0.02, "sift": 0.01, "projection": 0.003, "scoring": 0.004, "icp": 0.005})


def test_benchmark_quick_writes_tables_plot_and_pictures(tmp_path):
    stub = Stub()
    spec = B.BenchSpec("toy-like", "toy", 1, 3, 7, 5, {"ppf": 0.5})
    stub.root = tmp_path / "rep" / "datasets" / "toy-like"
    meshes = toy_meshes()

    def get_object(obj_id):
        pts = np.asarray(meshes[obj_id][0].vertices, dtype=np.float32)
        return SimpleNamespace(obj_id=obj_id, model=SimpleNamespace(points=pts))

    rep = B.run_benchmark(tmp_path / "rep", quick=True, benchmarks=(spec,), make_dataset=_toy_maker,
                          estimator=stub, get_object=get_object, progress=False)
    r = rep["benchmarks"]["toy-like"]
    m = r["methods"]
    assert r["n_targets"] >= 3
    assert m["both+oracle"]["AR"] == 1.0
    assert m["both+oracle"]["AR"] > m["both+zephyr"]["AR"] > m["ppf"]["AR"]
    assert m["sift+zephyr"]["AR"] == 0.0 and m["sift+zephyr"]["n_failed"] > 0
    st = m["both+zephyr"]["stages"]
    assert st["ppf"] > 0 and set(B.STAGES) <= set(st)
    assert len(r["ppf_sweep"]) == len(B.PPF_SWEEP_QUICK)
    md = (tmp_path / "rep" / "report.md").read_text()
    assert "Table 1" in md and "| both+oracle | 1.000" in md and "Hypothesis ablation" in md
    assert (tmp_path / "rep" / "ppf_time_accuracy.png").stat().st_size > 1000
    assert r["pictures"] and (tmp_path / "rep" / "pictures" / r["pictures"][0]).is_file()
    assert json.loads((tmp_path / "rep" / "report.json").read_text())["quick"] is True
    # a second call reuses datasets and finished runs
    rep2 = B.run_benchmark(tmp_path / "rep", quick=True, benchmarks=(spec,), make_dataset=_toy_maker,
                           estimator=stub, get_object=get_object, progress=False)
    m2 = rep2["benchmarks"]["toy-like"]["methods"]
    assert m2["ppf"]["AR"] == m["ppf"]["AR"]
    # failures are counted from the run's file: a resumed run reports them too (it said 0)
    assert m2["sift+zephyr"]["n_failed"] == m["sift+zephyr"]["n_failed"] == r["n_targets"]


def test_benchmark_keeps_runs_per_weights_and_reports_the_refinement_ablation(tmp_path):
    import torch

    from app.scoring.network import ZephyrScorer
    from app.scoring.weights import save_scorer
    from app.studies.run_names import run_name

    stub = Stub()
    spec = B.BenchSpec("toy-like", "toy", 1, 2, 7, 5, {})
    stub.root = tmp_path / "rep" / "datasets" / "toy-like"
    meshes = toy_meshes()

    def get_object(obj_id):
        pts = np.asarray(meshes[obj_id][0].vertices, dtype=np.float32)
        return SimpleNamespace(obj_id=obj_id, model=SimpleNamespace(points=pts))

    kw = dict(quick=True, benchmarks=(spec,), make_dataset=_toy_maker, estimator=stub, get_object=get_object,
              progress=False, methods=("ppf", "both+zephyr", "both+handcrafted"), sweep=(), n_pictures=0)
    rep = B.run_benchmark(tmp_path / "rep", **kw)
    k = 5
    abl = rep["benchmarks"]["toy-like"]["refine_ablation"]
    assert abl["default_k"] == k and set(abl["methods"]) == {"both+zephyr", "both+handcrafted"}
    assert "Refinement" in (tmp_path / "rep" / "report.md").read_text()
    runs = tmp_path / "rep" / "runs" / "toy-like"
    assert run_name("both+handcrafted") == "both+handcrafted.k5.a3.s5.t6.igen.g5"  # the defaults' names (test below)
    assert (runs / "both+handcrafted.k5.a3.s5.t6.igen.g5.csv").is_file()
    assert (runs / "both+handcrafted.k1.a3.s5.t6.igen.g5.csv").is_file()
    shipped = {p.name for p in runs.glob("both+zephyr.k*.w*.csv")}
    assert len(shipped) == 2  # k and k = 1, tagged with the shipped weights
    torch.manual_seed(0)
    other = tmp_path / "other.pt"
    save_scorer(ZephyrScorer(), other)
    rep2 = B.run_benchmark(tmp_path / "rep", weights=other, **kw)
    assert len({p.name for p in runs.glob("both+zephyr.k*.w*.csv")} - shipped) == 2  # re-rated, not reused
    assert rep2["weights"]["path"] == str(other)
    # the report's "Regenerate" command is the one that made it: the subset of methods and
    # benchmarks given (it left them out, so the command redid every method)
    assert rep2["command"] == (f"python -m app benchmark --out {tmp_path / 'rep'} --quick --weights {other}"
                               " --methods ppf,both+zephyr,both+handcrafted --only toy-like")
