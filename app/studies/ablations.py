"""Scorer studies: the cost of the inference shortcuts, and the paper's ablations.

    python -m app.studies.ablations test-cache --out runs/scorer/test_cache --images 96
    python -m app.studies.ablations shortcuts --weights assets/scorer/zephyr_scorer.pt \
        --data runs/scorer/test_cache --json runs/scorer/shortcuts.json
    python -m app.studies.ablations ppf-cache --src runs/scorer/test_cache --out runs/scorer/test_cache_ppf48
    python -m app.studies.ablations ppf-test --data runs/scorer/test_cache_ppf48
    python -m app.studies.ablations bench-cache --bench BENCH_OUT [--weights W] --k 1 5 --stride 2
    python -m app.studies.ablations validate --data CACHE... --weights W1 W2 --json val.json
    python -m app.studies.ablations variants --train runs/scorer/cache/gen_... \
        --test runs/scorer/test_cache --epochs 8 --json runs/scorer/ablations.json

`test-cache` renders scenes of HELD-OUT procedural objects (seeds from TEST_SEED_BASE, never
used in training). `shortcuts` compares, on the same images and weights: the exact network
(per-hypothesis FPS + ball query on (u, v)), the per-view grouping (42 precomputed viewing
directions, the default fast path), one shared model-space grouping, the grouping of the first
hypothesis's (u, v), and bfloat16 for the widest matmul: rank correlation of the scores with the exact network's, agreement of
the top-1 choice, and the top-1 pose error of each. `variants` trains small models (PointNet vs
PointNet++, without colour / depth / normals / coordinates) with the same data and seed and
reports their top-1 error and recall on the held-out objects. `validate` rates the validation
samples of training caches (seen objects, held-out scenes) with several weights files, so that
weights are chosen there and not on the benchmark.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from app.bop import BopDataset
from app.core.errors import AppError
from app.core.io import atomic_write_json
from app.estimation.config import EstimatorConfig
from app.geometry.pose_error import adds_or_add
from app.scoring.features import observation_from_arrays, point_differences
from app.scoring.grouping import model_grouping, reference_grouping
from app.scoring.samples import cache_folders, load_objects, load_samples
from app.scoring.weights import load_scorer
from app.studies.benchmark import _library_getter
from app.studies.hypothesis_cache import CachedEstimator
from app.studies.train import TrainConfig, evaluate, prepare, sample_features, train
from app.studies.training_data import align_samples


def _spearman(a: np.ndarray, b: np.ndarray) -> float:
    ra = np.argsort(np.argsort(a))
    rb = np.argsort(np.argsort(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def _load(folder: Path):
    return prepare(load_samples(Path(folder)), load_objects(Path(folder)))


def shortcuts(weights: Path | None, data: Path, max_samples: int = 40) -> dict:
    net = load_scorer(weights)
    cfg = TrainConfig()
    data_ = _load(data)[:max_samples]
    ways = {
        "exact": lambda f, ps: net.score(f, exact=True),
        "view_grouping (default)": lambda f, ps: net.score(f, views=ps.views, poses=ps.sample.T_hyps),
        "view_grouping_bf16": lambda f, ps: net.score(f, views=ps.views, poses=ps.sample.T_hyps),
        "model_grouping": lambda f, ps: net.score(f, grouping=model_grouping(ps.model.points)),
        "first_hyp_grouping": lambda f, ps: net.score(f, grouping=reference_grouping(f)),
    }
    rows = {k: {"top1_err": [], "rho": [], "agree": [], "s": 0.0} for k in ways}
    for ps in data_:
        f = sample_features(ps, cfg, None)
        e = ps.errors.numpy()
        out = {}
        for k, fn in ways.items():
            net.low_precision = k.endswith("bf16")
            t = time.perf_counter()
            out[k] = fn(f, ps).numpy()
            rows[k]["s"] += time.perf_counter() - t
        net.low_precision = False
        for k, s in out.items():
            rows[k]["top1_err"].append(float(e[int(np.argmax(s))]))
            rows[k]["rho"].append(_spearman(s, out["exact"]))
            rows[k]["agree"].append(float(np.argmax(s) == np.argmax(out["exact"])))
    n = len(data_)
    res = {
        "data": str(data),
        "weights": str(weights or "shipped"),
        "samples": n,
        "hypotheses_per_sample": int(len(data_[0].errors)) if n else 0,
        "oracle_top1_err_mm": float(np.mean([ps.errors.min() for ps in data_]) * 1000),
    }
    for k, r in rows.items():
        res[k] = {
            "top1_err_mm": float(np.mean(r["top1_err"]) * 1000),
            "median_top1_err_mm": float(np.median(r["top1_err"]) * 1000),
            "recall_0.1d": float(np.mean([x < 0.1 * ps.model.diameter for x, ps in zip(r["top1_err"], data_, strict=True)])),
            "spearman_vs_exact": float(np.nanmean(r["rho"])),
            "top1_agreement_vs_exact": float(np.mean(r["agree"])),
            "scoring_s_total": r["s"],
        }
    return res


def ppf_test(weights: Path | None, data: Path, first: int = 48) -> dict:
    """Scorer vs PPF's own ranking on a cache made by `add_ppf_hypotheses`: only the PPF
    hypotheses (indices `first`:) are rated, so no ground-truth-like pose is there to find."""
    net = load_scorer(weights)
    r = {"scorer": [], "ppf_top1": [], "oracle": []}
    diam = []
    for ps in _load(data):
        T, e = ps.sample.T_hyps[first:], ps.errors.numpy()[first:]
        if len(T) == 0:
            continue
        obs = observation_from_arrays(ps.sample.rgb, ps.sample.depth, ps.sample.K)
        s = net.score(point_differences(obs, ps.model, T), views=ps.views, poses=T).numpy()
        r["scorer"].append(e[int(np.argmax(s))])
        r["ppf_top1"].append(e[0])
        r["oracle"].append(e.min())
        diam.append(ps.model.diameter)
    d = np.array(diam)
    return {"data": str(data), "weights": str(weights or "shipped"), "images": len(d),
            **{k: {"mean_mm": float(np.mean(v) * 1000), "median_mm": float(np.median(v) * 1000),
                   "recall_0.1d": float(np.mean(np.array(v) < 0.1 * d))} for k, v in r.items()}}


VARIANTS = {
    "pointnet2 (full)": {},
    "pointnet (no grouping)": {"variant": "pointnet"},
    "no colour": {"drop_channels": (2, 3, 4)},
    "no depth": {"drop_channels": (5,)},
    "no normals": {"drop_channels": (6,)},
    "no coordinates": {"drop_channels": (0, 1)},
    "concatenation (no differences)": {"concat": True},
}


def variants(
    train_dir: Path,
    test_dir: Path,
    epochs: int,
    seed: int,
    names: list[str] | None,
    hyps_per_step: int,
    threads: int,
    max_train: int | None = None,
) -> dict:
    data = _load(train_dir)
    tr = [p for p in data if not p.sample.is_val][:max_train]
    va = [p for p in data if p.sample.is_val]
    test = _load(test_dir)
    out = {
        "train": str(train_dir),
        "test": str(test_dir),
        "epochs": epochs,
        "seed": seed,
        "n_train": len(tr),
        "n_val": len(va),
        "n_test": len(test),
        "results": {},
    }
    for name, kw in VARIANTS.items():
        if names and name.split(" ")[0] not in names and name not in names:
            continue
        cfg = TrainConfig(epochs=epochs, seed=seed, threads=threads, max_hypotheses=hyps_per_step, **kw)
        t = time.perf_counter()
        net, log = train(tr, va, cfg, progress=False)
        ev = evaluate(net, test, cfg)
        out["results"][name] = {
            "test_top1_err_mm": ev["val_error_m"] * 1000,
            "test_median_top1_err_mm": ev["val_median_error_m"] * 1000,
            "test_recall_0.1d": ev["val_recall_0.1d"],
            "test_oracle_err_mm": ev["val_oracle_error_m"] * 1000,
            "val_err_mm (seen objects)": min(r["val_error_m"] for r in log) * 1000,
            "train_s": time.perf_counter() - t,
        }
        print(name, json.dumps(out["results"][name]), flush=True)
    return out


def bench_cache(bench_dir: Path, weights: Path | None, names: list[str], ks: list[int], stride: int = 1,
                rater: str = "zephyr", align: int | None = None, exact_top_n: int | None = None,
                exact_subsets: int | None = None) -> dict:
    """Share of final poses within 0.1 d and 0.05 d (ADD(-S) to the nearest GT instance of the
    object) on the hypotheses a benchmark run cached (REPORT/cache), for each refine_top_k in
    `ks`: a check of new weights or settings in minutes, without a full AR run."""
    scorer = load_scorer(weights) if rater == "zephyr" else None
    overrides = {"align_iterations": align, "exact_top_n": exact_top_n, "exact_subsets": exact_subsets}
    base = EstimatorConfig().replace(**{f"rating__{k}": v for k, v in overrides.items() if v is not None})
    out: dict = {"weights": str(weights) if weights else "shipped", "rater": rater, "stride": stride,
                 "align_iterations": base.rating.align_iterations, "exact_top_n": base.rating.exact_top_n,
                 "exact_subsets": base.rating.exact_subsets}
    for name in names:
        ds_dir = Path(bench_dir) / "datasets" / name
        ds = BopDataset(ds_dir)
        targets = ds.targets("test")[::stride]
        est = CachedEstimator(Path(bench_dir) / "cache" / name)
        get_object = _library_getter(ds_dir, sorted({t.obj_id for t in targets}), progress=False)
        errs: dict[int, list[float]] = {k: [] for k in ks}
        t0 = time.perf_counter()
        for t in targets:
            frame = ds.load_frame("test", t.scene_id, t.im_id)
            obj = get_object(t.obj_id)
            gts = [g.T_cam_obj for g in ds.gt("test", t.scene_id, t.im_id) if g.obj_id == t.obj_id]
            for k in ks:  # the cached hypotheses, rated and refined as the benchmark's both+RATER runs
                e = est(frame, obj, f"both+{rater}", scorer=scorer,
                        gt_T_cam_obj=gts[0] if rater == "oracle" else None,
                        config=base.replace(refine__top_k=k))
                err = np.inf if e is None else min(float(adds_or_add(obj.model, e.T_cam_obj[None], g)[0]) for g in gts)
                errs[k].append(err / obj.model.diameter)
        out[name] = {"targets": len(targets), "seconds": time.perf_counter() - t0,
                     **{f"k{k}": {"recall_0.1d": float(np.mean(np.array(v) < 0.1)),
                                  "recall_0.05d": float(np.mean(np.array(v) < 0.05))} for k, v in errs.items()}}
    return out


def validate(caches: list[Path], weights: list[Path | None], align: int = 3, without_gt_like: bool = True,
             exact_top_n: int = 16) -> dict:
    """Validation figures of several weights on the same aligned validation samples, rated as the
    estimator rates before ICP: the fast path alone, and with the exact network on its best
    `exact_top_n` (without the estimator's subset averaging). `train` logs the first for one
    run; this compares runs and soups on one set."""
    samples, models = [], {}
    for c in caches:
        for f in cache_folders(c):
            samples += [x for x in load_samples(f) if x.is_val]
            models.update(load_objects(f))
    if not samples:
        raise AppError("these caches hold no validation samples")
    t = time.perf_counter()
    align_samples(samples, models, align)
    data = prepare(samples, models)
    out = {"caches": [str(c) for c in caches], "n_samples": len(data), "align": align,
           "without_gt_like": without_gt_like, "exact_top_n": exact_top_n,
           "prepare_s": time.perf_counter() - t, "weights": {}}
    for w in weights:
        net = load_scorer(w)
        res = {}
        for name, grouping in (("fast", "views"), (f"exact_top{exact_top_n}", "exact")):
            cfg = TrainConfig(grouping=grouping, val_without_gt_like=without_gt_like, val_exact_top_n=exact_top_n)
            res[name] = evaluate(net, data, cfg)
        out["weights"][str(w) if w else "shipped"] = res
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.studies.ablations", description=__doc__.split("\n")[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    a = sub.add_parser("test-cache", help="render scenes of held-out (test) objects")
    a.add_argument("--out", type=Path, required=True)
    a.add_argument("--images", type=int, default=96)
    a.add_argument("--objects", type=int, default=8)
    a.add_argument("--hypotheses-per-image", type=int, default=96)
    a.add_argument("--points", type=int, default=600)
    a.add_argument("--seed", type=int, default=1)
    b = sub.add_parser("shortcuts", help="accuracy cost of the inference shortcuts")
    b.add_argument("--weights", type=Path, default=None)
    b.add_argument("--data", type=Path, required=True)
    b.add_argument("--max-samples", type=int, default=40)
    b.add_argument("--json", type=Path, default=None)
    e = sub.add_parser("ppf-test", help="scorer vs PPF's own ranking, PPF hypotheses only")
    e.add_argument("--weights", type=Path, default=None)
    e.add_argument("--data", type=Path, required=True, help="a cache made by add_ppf_hypotheses")
    e.add_argument("--json", type=Path, default=None)
    d = sub.add_parser("ppf-cache", help="add top-K PPF hypotheses to a cache")
    d.add_argument("--src", type=Path, required=True)
    d.add_argument("--out", type=Path, required=True)
    d.add_argument("--k", type=int, default=48)
    f = sub.add_parser("bench-cache", help="final-pose recall on a benchmark's cached hypotheses, per refine_top_k")
    f.add_argument("--bench", type=Path, required=True, help="the --out folder of `python -m app benchmark`")
    f.add_argument("--weights", type=Path, default=None)
    f.add_argument("--only", nargs="*", default=["lmo-like", "ycbv-like"])
    f.add_argument("--k", type=int, nargs="+", default=[1, 5], help="refine_top_k settings to compare")
    f.add_argument("--stride", type=int, default=1, help="every n-th target only")
    f.add_argument("--rater", choices=("zephyr", "handcrafted", "oracle"), default="zephyr")
    f.add_argument("--align", type=int, default=None, metavar="ITERS",
                   help="projective alignment iterations before rating (default: the estimator's)")
    f.add_argument("--exact", type=int, default=None, metavar="N",
                   help="EstimatorConfig.rating.exact_top_n (default: the estimator's)")
    f.add_argument("--exact-subsets", type=int, default=None, metavar="R",
                   help="EstimatorConfig.rating.exact_subsets (default: the estimator's)")
    f.add_argument("--json", type=Path, default=None)
    v = sub.add_parser("validate", help="several weights on the validation samples of training caches")
    v.add_argument("--data", type=Path, nargs="+", required=True, help="sample caches written by `train`")
    v.add_argument("--weights", type=Path, nargs="+", default=[None], help="weights files (default: the shipped)")
    v.add_argument("--align", type=int, default=3, metavar="ITERS",
                   help="projective alignment first, as the estimator does (its default: 3)")
    v.add_argument("--with-gt-like", action="store_true",
                   help="keep each sample's ground-truth-like hypothesis (the estimator never has it)")
    v.add_argument("--json", type=Path, default=None)
    c = sub.add_parser("variants", help="train and test the ablation variants")
    c.add_argument("--train", type=Path, required=True)
    c.add_argument("--test", type=Path, required=True)
    c.add_argument("--epochs", type=int, default=8)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--only", nargs="*", default=None)
    c.add_argument("--hypotheses-per-step", type=int, default=32)
    c.add_argument("--threads", type=int, default=1)
    c.add_argument("--max-train", type=int, default=None, help="use only the first N training samples")
    c.add_argument("--json", type=Path, default=None)
    args = p.parse_args(argv)
    torch.set_num_threads(getattr(args, "threads", 1))
    if args.cmd == "test-cache":
        from app.studies.training_data import TEST_SEED_BASE, generate_cache

        generate_cache(
            args.out,
            args.images,
            args.seed,
            args.hypotheses_per_image,
            args.points,
            n_objects=args.objects,
            val_fraction=0.0,
            seed_base=TEST_SEED_BASE,
        )
        return 0
    if args.cmd == "ppf-cache":
        from app.studies.training_data import add_ppf_hypotheses

        add_ppf_hypotheses(args.src, args.out, args.k)
        return 0
    if args.cmd == "bench-cache":
        res = bench_cache(args.bench, args.weights, args.only, args.k, args.stride, args.rater, args.align,
                          args.exact, args.exact_subsets)
        print(json.dumps(res, indent=2))
        if args.json:
            atomic_write_json(args.json, res)
        return 0
    if args.cmd == "validate":
        from app.core.errors import AppError

        if args.align < 0:
            print("error: --align must be >= 0")
            return 2
        try:
            res = validate(args.data, args.weights, args.align, not args.with_gt_like)
        except AppError as err:
            print(f"error: {err}")
            return 2
        for w, r in res["weights"].items():
            print(w, {k: round(v["val_recall_0.1d"], 3) for k, v in r.items()})
        if args.json:
            atomic_write_json(args.json, res)
        return 0
    if args.cmd == "ppf-test":
        res = ppf_test(args.weights, args.data)
        print(json.dumps(res, indent=2))
        if args.json:
            atomic_write_json(args.json, res)
        return 0
    res = (
        shortcuts(args.weights, args.data, args.max_samples)
        if args.cmd == "shortcuts"
        else variants(
            args.train,
            args.test,
            args.epochs,
            args.seed,
            args.only,
            args.hypotheses_per_step,
            args.threads,
            args.max_train,
        )
    )
    print(json.dumps(res, indent=2))
    if args.json:
        atomic_write_json(args.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
