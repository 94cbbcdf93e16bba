"""`train`: train the zero-shot scorer on simulated images of training objects.

Examples:
    python -m app train --generate 400 --out runs/scorer/zephyr_scorer.pt --epochs 20 --seed 0
    python -m app train --data runs/synth_train --out runs/scorer/zephyr_scorer.pt

Writes FILE (best-validation weights, < 1 MB), FILE.log.json (loss and validation error per
epoch, the configuration) and FILE.ckpt/ (last epoch's weights and the running log). Only
training objects are used; validation is on held-out images of the same (seen) objects.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from app.core.errors import AppError
from app.core.validate import fraction, int_in, non_negative_int, output_file, positive_float, positive_int, seed_value

HELP = "train the zero-shot scorer on simulated scenes of training objects"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    src = parser.add_argument_group("data (one of)")
    src.add_argument("--data", type=Path, nargs="+", default=None,
                     help="sample cache folder(s) of this command, or BOP dataset(s) of training objects "
                          "(e.g. `synth --preset train`)")
    src.add_argument("--generate", type=positive_int, default=None, metavar="N",
                     help="render N training images here (procedural training objects, or --objects)")
    src.add_argument("--average", type=Path, nargs="+", default=None, metavar="WEIGHTS",
                     help="no training: write the mean of these saved scorers' weights (a model soup; "
                          "the shipped weights are run 5 and run 10 averaged, see the model card)")
    parser.add_argument("--objects", type=Path, default=None,
                        help="with --generate: a folder of meshes / an object library to use as training objects")
    parser.add_argument("--n-objects", type=positive_int, default=24, help="with --generate: procedural objects to make")
    parser.add_argument("--cache", type=Path, default=None,
                        help="where generated / converted samples are cached (default: next to --out)")
    parser.add_argument("--out", type=output_file, required=True, help="weights file to write (.pt)")
    parser.add_argument("--epochs", type=positive_int, default=20)
    parser.add_argument("--seed", type=seed_value, default=0)
    parser.add_argument("--hypotheses-per-image", type=int_in(2), default=96,
                        help="hypotheses cached per image (one ground-truth-like, the rest perturbed)")
    parser.add_argument("--hypotheses-per-step", type=non_negative_int, default=32,
                        help="random subset (GT-like always in) used per step; 0 = all")
    parser.add_argument("--points", type=int_in(16), default=600, help="model points per hypothesis")
    parser.add_argument("--ppf", type=non_negative_int, default=0, metavar="K",
                        help="with --generate: replace the last K perturbed hypotheses of each image by the "
                             "top-K PPF hypotheses (app.hypotheses.ppf)")
    parser.add_argument("--real", type=non_negative_int, nargs=2, default=None, metavar=("PPF", "SIFT"),
                        help="with a BOP --data: add the estimator's own hypotheses to every sample, the top "
                             "PPF poses and SIFT random single-match poses (the training objects are "
                             "registered into DATA/library first)")
    parser.add_argument("--axis-negatives", type=non_negative_int, default=0, metavar="N",
                        help="add N hard negatives per training sample: the ground truth turned about a "
                        "principal axis of the model (depth-perfect on cans and boxes, wrong print)")
    parser.add_argument("--scene-negatives", type=non_negative_int, default=0, metavar="N",
                        help="add N hard negatives per training sample where real frames mislead: behind the "
                        "observed surface, off the image, over missing depth, on other objects, on clutter")
    parser.add_argument("--align", type=non_negative_int, default=0, metavar="ITERS",
                        help="align every hypothesis onto the observed surface first, as the estimator "
                        "does before rating (EstimatorConfig.rating.align_iterations; the shipped weights: 3)")
    parser.add_argument("--select-by", choices=("recall", "error"), default="recall",
                        help="epoch selection on the validation images: recall of the top-1 at 0.1 d "
                             "(ties: mean error), or mean top-1 error")
    parser.add_argument("--init", type=Path, default=None, metavar="WEIGHTS",
                        help="start from these weights (fine-tuning) instead of a random initialisation")
    parser.add_argument("--lr", type=positive_float, default=3e-4, help="Adam learning rate (method.md: 3e-4)")
    parser.add_argument("--milestones", type=fraction, nargs=2, default=(0.3, 0.8), metavar=("F1", "F2"),
                        help="fractions of the epochs after which the learning rate drops x0.1 "
                             "(method.md: after 30 and 80 of 100 epochs)")
    parser.add_argument("--val-fraction", type=fraction, default=0.15)
    parser.add_argument("--threads", type=positive_int, default=2, help="torch threads (the machine is shared)")
    parser.add_argument("--loader-workers", type=non_negative_int, default=1,
                        help="1: a second thread computes the next steps' features during each step (0: inline)")
    parser.add_argument("--variant", choices=("pointnet2", "pointnet"), default="pointnet2")
    parser.add_argument("--grouping", choices=("views", "model", "exact", "mixed"), default="views",
                        help="views: per-hypothesis grouping from 42 precomputed viewing directions (the fast "
                             "rating of every hypothesis); model: one model-space grouping for all hypotheses; "
                             "exact: each hypothesis's own grouping, as the estimator re-rates its best ones; "
                             "mixed: views or exact, even odds per step")
    parser.add_argument("--drop-channels", type=int_in(0, 6), nargs="*", default=[],
                        help="ablation: zero these feature channels (0-1 uv, 2-4 HSV, 5 depth, 6 normals)")
    parser.add_argument("--color-jitter", type=fraction, nargs=4, default=(0.2, 0.2, 0.2, 0.05),
                        metavar=("B", "C", "S", "H"),
                        help="observation-only colour jitter: brightness, contrast, saturation, hue "
                             "(method.md: 0.2 0.2 0.2 0.05). At the true pose it puts colour differences "
                             "where the print agrees, which teaches the network to trust colour less")
    parser.add_argument("--no-augment", action="store_true")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    from app.studies import parallel

    parallel.add_arguments(parser)  # converting a BOP --data: registration and hypotheses, one part per worker


def run(args: argparse.Namespace) -> int:
    import torch

    from app.scoring.samples import add_axis_negatives, add_scene_negatives, load_objects, load_samples
    from app.studies.train import TrainConfig, prepare, train
    from app.studies.training_data import add_ppf_hypotheses, align_samples, generate_cache, open_data

    if args.average is not None:
        if args.data is not None or args.generate is not None:
            raise AppError("--average takes saved weights only; leave out --data / --generate")
        return _average(args)
    if (args.data is None) == (args.generate is None):
        raise AppError("give exactly one of --data DIR... or --generate N (or --average WEIGHTS...)")
    from app.studies.parallel import requested

    if args.generate is not None and requested(args):
        raise AppError("--workers / --ray-address split the conversion of a BOP --data; --generate draws its "
                       "scenes from one random stream and runs in process (render a BOP set with `synth --preset "
                       "train` and pass it as --data to use workers)")
    if not all(0.0 <= v <= 1.0 for v in args.color_jitter) or args.color_jitter[3] > 0.5:
        raise AppError("--color-jitter: brightness, contrast and saturation in [0, 1], hue in [0, 0.5]")
    if args.out.suffix != ".pt":
        raise AppError(f"--out {args.out} must end in .pt")
    torch.set_num_threads(max(1, args.threads))
    cache_root = args.cache or args.out.parent / "cache"
    t0 = time.perf_counter()
    samples, models, metas = [], {}, []
    if args.generate is not None:
        folder = cache_root / f"gen_n{args.generate}_h{args.hypotheses_per_image}_p{args.points}_s{args.seed}"
        if not (folder / "cache.json").is_file():
            generate_cache(folder, args.generate, args.seed, args.hypotheses_per_image, args.points,
                           objects_dir=args.objects, n_objects=args.n_objects, val_fraction=args.val_fraction,
                           progress=not args.quiet)
        if args.ppf > 0:
            base, folder = folder, folder.with_name(folder.name + f"_ppf{args.ppf}")
            if not (folder / "cache.json").is_file():
                add_ppf_hypotheses(base, folder, args.ppf, progress=not args.quiet)
        import json

        samples, models = load_samples(folder), load_objects(folder)
        metas.append({"cache": str(folder), **json.loads((folder / "cache.json").read_text())})
    else:
        from app.studies.parallel import pool_from_args

        with pool_from_args(args, progress=not args.quiet) as pool:
            for d in args.data:
                s, m, meta = open_data(d, cache_root, args.seed, args.hypotheses_per_image, args.points,
                                       progress=not args.quiet, real=tuple(args.real) if args.real else None,
                                       pool=pool)
                samples += s
                models.update(m)
                metas.append({"source": str(d), **meta})
    n_scene = add_scene_negatives(samples, models, args.scene_negatives, args.seed)  # before the alignment, as at test time
    n_aligned = align_samples(samples, models, args.align, progress=not args.quiet)
    n_axis = add_axis_negatives(samples, models, args.axis_negatives, args.seed)
    data_s = time.perf_counter() - t0
    prepared = prepare(samples, models)
    tr = [p for p in prepared if not p.sample.is_val]
    va = [p for p in prepared if p.sample.is_val]
    if not va:
        raise AppError("the data has no validation images; use more images or a larger --val-fraction")
    cfg = TrainConfig(epochs=args.epochs, seed=args.seed, threads=args.threads, variant=args.variant, grouping=args.grouping,
                      drop_channels=tuple(args.drop_channels), augment=not args.no_augment,
                      max_hypotheses=args.hypotheses_per_step or None, select_by=args.select_by,
                      val_without_gt_like=args.real is not None or any(m.get("real_hypotheses") for m in metas),
                      lr=args.lr, loader_workers=max(0, args.loader_workers), milestones=tuple(args.milestones),
                      init=str(args.init) if args.init else None, color_jitter=tuple(args.color_jitter))
    meta = {"data": metas, "n_train_samples": len(tr), "n_val_samples": len(va), "axis_negatives": n_axis, "scene_negatives": n_scene,
            "aligned_hypotheses": n_aligned, "align_iterations": args.align,
            "objects": sorted(models), "data_prep_s": data_s,
            "command": "python -m app train " + " ".join(_argv_of(args))}
    print(f"{len(tr)} training / {len(va)} validation samples of {len(models)} training objects "
          f"(data ready in {data_s:.0f} s)")
    t1 = time.perf_counter()
    _, log = train(tr, va, cfg, out=args.out, ckpt_dir=Path(str(args.out) + ".ckpt"), progress=not args.quiet,
                   meta=meta)
    from app.studies.train import selection_key

    best = min(log, key=lambda r: selection_key(r, cfg))
    print(f"done in {time.perf_counter() - t1:.0f} s; epoch {best['epoch']} selected: validation top-1 error "
          f"{best['val_error_m'] * 1000:.1f} mm (oracle {best['val_oracle_error_m'] * 1000:.1f} mm), "
          f"recall@0.1d {best['val_recall_0.1d']:.3f}; weights {args.out}")
    return 0


def _argv_of(args: argparse.Namespace) -> list[str]:
    out = []
    for k, v in vars(args).items():
        if v is None or v is False or v == []:
            continue
        flag = "--" + k.replace("_", "-")
        if v is True:
            out.append(flag)
        elif isinstance(v, (list, tuple)):  # nargs defaults are tuples
            out += [flag, *map(str, v)]
        else:
            out += [flag, str(v)]
    return out


def _average(args: argparse.Namespace) -> int:
    from app.scoring.weights import average_scorers, save_scorer

    if args.out.suffix != ".pt":
        raise AppError(f"--out {args.out} must end in .pt")
    t0 = time.perf_counter()
    net = average_scorers(list(args.average))
    save_scorer(net, args.out, net.meta)
    print(f"averaged {len(args.average)} scorers in {time.perf_counter() - t0:.1f} s; weights {args.out}")
    return 0
