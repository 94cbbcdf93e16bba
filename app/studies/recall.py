"""Oracle recall of the hypothesis generators: does the set hold a pose with MSSD < 0.1 x diameter?

    python -m app.studies.recall --preset ycbv-like --min-targets 100 --out ycbv.json
    python -m app.studies.recall --dataset DATA/lmo_like --out lmo.json

For each target (a GT instance with >= 10 % visible surface) it reports, per generator (our PPF
top-100, SIFT up to 1000, both, OpenCV's PPF top-100 at equal sampling): oracle recall, top-1
recall by the generator's own score, and the per-image time. `--preset` renders clutter scenes of
the simulator's test catalogue with Open3D ray casting (`app.studies.hypothesis_scenes.render_clutter`:
textured objects for ycbv-like, plain / low-texture ones for lmo-like); `--dataset` reads a BOP
folder (e.g. from `python -m app synth`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.bop.dataset import BopDataset
from app.core.io import atomic_write_json
from app.core.types import ObjectModel, RGBDFrame, Symmetries, replace
from app.estimation.config import PPFConfig
from app.evaluation.metrics import symmetry_transforms
from app.hypotheses._scene import scene_cloud
from app.hypotheses.ppf import ppf_hypotheses
from app.hypotheses.ppf_model import build_ppf_model
from app.hypotheses.sift import build_sift_model, sift_hypotheses
from app.library.mesh import load_mesh
from app.library.symmetries import symmetries_from_bop
from app.sim.catalog import list_objects, materialize
from app.studies.hypothesis_scenes import object_model_from_mesh, render_clutter
from app.studies.opencv_ppf import opencv_ppf_hypotheses, train_opencv_ppf


def mssd_batch(
    T_est: np.ndarray, T_gt: np.ndarray, pts: np.ndarray, syms: np.ndarray, diameter: float, thr: float
) -> np.ndarray:
    """MSSD (metres) of each (M, 4, 4) hypothesis; inf where it is surely above `thr` x diameter.

    Exact BOP MSSD (min over symmetries of the max point distance) for the hypotheses whose
    model centre lies within 1.5 x the threshold of the ground truth's (the MSSD is at least the
    centre distance for symmetries that keep the centre), vectorised in chunks.
    """
    out = np.full(len(T_est), np.inf)
    if len(T_est) == 0:
        return out
    c = pts.mean(0)
    c_est = T_est[:, :3, :3] @ c + T_est[:, :3, 3]
    c_gt = T_gt[:3, :3] @ c + T_gt[:3, 3]
    cand = np.nonzero(np.linalg.norm(c_est - c_gt, axis=1) < 1.5 * thr * diameter + 1e-9)[0]
    G = T_gt @ syms  # (S, 4, 4)
    p_gt = np.einsum("sij,nj->sni", G[:, :3, :3], pts) + G[:, None, :3, 3]  # (S, N, 3)
    for s in range(0, len(cand), 16):
        idx = cand[s : s + 16]
        p_est = np.einsum("mij,nj->mni", T_est[idx, :3, :3], pts) + T_est[idx, None, :3, 3]
        d = np.sqrt(((p_est[:, None] - p_gt[None]) ** 2).sum(-1)).max(-1)  # (m, S)
        out[idx] = d.min(1)
    return out


@dataclass
class EvalObject:
    key: int | str
    model: ObjectModel
    mesh: object
    vertices: np.ndarray
    """(<=500, 3) model vertices for MSSD."""
    syms: np.ndarray
    ppf: object = None
    sift: object = None
    ocv: object = None


def _prepare_object(
    key, mesh, name: str, symmetries: Symmetries, use_sift: bool, use_opencv: bool, seed: int, timings: dict
):
    """Model points, PPF / SIFT / OpenCV models of one object (timed into `timings`)."""
    model = replace(object_model_from_mesh(mesh, name=name, seed=seed), symmetries=symmetries)
    v = np.asarray(mesh.vertices, dtype=np.float64)
    if len(v) > 500:
        v = v[np.random.default_rng(seed).choice(len(v), 500, replace=False)]
    ob = EvalObject(key, model, mesh, v, symmetry_transforms(symmetries))
    t = time.perf_counter()
    ob.ppf = build_ppf_model(model)
    timings.setdefault("ppf_build_s", []).append(time.perf_counter() - t)
    if use_sift:
        t = time.perf_counter()
        ob.sift = build_sift_model(mesh, model)
        timings.setdefault("sift_build_s", []).append(time.perf_counter() - t)
    if use_opencv:
        ob.ocv, dt = train_opencv_ppf(model)
        timings.setdefault("opencv_train_s", []).append(dt)
    return ob


def _preset_frames(preset: str, min_targets: int, seed: int, use_sift: bool, opencv_objects: int, timings: dict):
    """Objects and an iterator of (frame, [(object, T_gt)]) for the built-in clutter scenes."""
    textured = preset == "ycbv-like"
    specs = [s for s in list_objects("test", textured=textured) if s.source == "procedural"]
    objs = []
    ocv_idx = (
        set(np.linspace(0, len(specs) - 1, opencv_objects).round().astype(int).tolist()) if opencv_objects else set()
    )
    for i, s in enumerate(specs):
        mesh = load_mesh(materialize(s))
        use_ocv = i in ocv_idx  # spread over the kinds (the list is grouped by kind)
        objs.append(
            _prepare_object(
                s.name, mesh, s.name, symmetries_from_bop(s.symmetries or {}), use_sift, use_ocv, seed, timings
            )
        )

    def frames():
        n, i = 0, 0
        while n < min_targets:
            frame, targets = render_clutter([o.mesh for o in objs], seed=seed * 1000 + i, n_objects=5)
            i += 1
            tg = [(objs[t.index], t.T_cam_obj) for t in targets if t.visible_fraction >= 0.1]
            n += len(tg)
            yield frame, tg

    return objs, frames()


def _dataset_frames(
    root: Path, split: str, min_targets: int, seed: int, use_sift: bool, opencv_objects: int, timings: dict
):
    ds = BopDataset(root)
    cache: dict = {}

    def obj(oid):
        if oid not in cache:
            use_ocv = len(cache) < opencv_objects
            cache[oid] = _prepare_object(
                oid, ds.load_model_mesh(oid), f"obj_{oid:06d}", ds.symmetries(oid), use_sift, use_ocv, seed, timings
            )
        return cache[oid]

    def frames():
        n = 0
        seen = set()
        for t in ds.targets(split):
            if n >= min_targets:
                break
            if (t.scene_id, t.im_id) in seen:
                continue
            seen.add((t.scene_id, t.im_id))
            frame = ds.load_frame(split, t.scene_id, t.im_id)
            tg = [
                (obj(g.obj_id), g.T_cam_obj)
                for g in ds.gt(split, t.scene_id, t.im_id)
                if g.visib_fract is None or g.visib_fract >= 0.1
            ]
            n += len(tg)
            yield frame, tg

    return cache, frames()


def evaluate(frames, use_sift: bool, use_opencv: bool, thr: float = 0.1, ppf=None) -> dict:
    """Run the generators on every target of `frames` (`ppf`: a `PPFConfig`, default its defaults);
    summary + per-target rows."""
    from tqdm import tqdm

    ppf = ppf or PPFConfig()
    rows = []
    bar = tqdm(desc="targets", unit="target", file=sys.stderr)
    for frame, targets in frames:
        frame: RGBDFrame
        t = time.perf_counter()
        scene = scene_cloud(frame, stride=ppf.depth_stride, one_sided=ppf.one_sided_normals)
        scene_s = time.perf_counter() - t
        for ob, T_gt in targets:
            row = {"object": ob.key, "scene_s": scene_s}
            d = ob.model.diameter
            t = time.perf_counter()
            h_ppf = ppf_hypotheses(frame, ob.ppf, ob.model, top_k=ppf.top_k, scene=scene, **ppf.settings())
            row["ppf_s"] = time.perf_counter() - t
            e_ppf = mssd_batch(h_ppf.T_cam_obj, T_gt, ob.vertices, ob.syms, d, thr)
            row["ppf_oracle"] = bool((e_ppf < thr * d).any())
            row["ppf_top1"] = bool(len(e_ppf) and e_ppf[0] < thr * d)
            row["ppf_rank"] = int(np.argmax(e_ppf < thr * d)) if row["ppf_oracle"] else -1
            if use_sift and ob.sift is not None:
                t = time.perf_counter()
                h_sift = sift_hypotheses(frame, ob.sift, max_hypotheses=1000)
                row["sift_s"] = time.perf_counter() - t
                e_sift = mssd_batch(h_sift.T_cam_obj, T_gt, ob.vertices, ob.syms, d, thr)
                row["sift_oracle"] = bool((e_sift < thr * d).any())
                row["sift_n"] = len(h_sift)
                row["both_oracle"] = row["ppf_oracle"] or row["sift_oracle"]
            if use_opencv and ob.ocv is not None:
                t = time.perf_counter()
                h_ocv = opencv_ppf_hypotheses(frame, ob.ocv, ob.model, top_k=100, scene=scene)
                row["opencv_s"] = time.perf_counter() - t
                e_ocv = mssd_batch(h_ocv.T_cam_obj, T_gt, ob.vertices, ob.syms, d, thr)
                row["opencv_oracle"] = bool((e_ocv < thr * d).any())
                row["opencv_top1"] = bool(len(e_ocv) and e_ocv[0] < thr * d)
            rows.append(row)
            bar.update(1)
    bar.close()
    return summarise(rows)


def summarise(rows: list[dict]) -> dict:
    out: dict = {"n_targets": len(rows)}
    for k in ("ppf_oracle", "ppf_top1", "sift_oracle", "both_oracle", "opencv_oracle", "opencv_top1"):
        vals = [r[k] for r in rows if k in r]
        if vals:
            out[k.replace("_oracle", "_oracle_recall").replace("_top1", "_top1_recall")] = float(np.mean(vals))
    for k in ("ppf_s", "sift_s", "opencv_s", "scene_s"):
        vals = [r[k] for r in rows if k in r]
        if vals:
            out[f"median_{k}"] = float(np.median(vals))
    sub = [r for r in rows if "opencv_oracle" in r]
    if sub:  # paired comparison on the targets where OpenCV ran
        out["opencv_subset"] = {
            "n_targets": len(sub),
            "ours_ppf_oracle_recall": float(np.mean([r["ppf_oracle"] for r in sub])),
            "ours_ppf_top1_recall": float(np.mean([r["ppf_top1"] for r in sub])),
            "opencv_oracle_recall": float(np.mean([r["opencv_oracle"] for r in sub])),
            "opencv_top1_recall": float(np.mean([r["opencv_top1"] for r in sub])),
            "ours_median_s": float(np.median([r["ppf_s"] for r in sub])),
            "opencv_median_s": float(np.median([r["opencv_s"] for r in sub])),
        }
    ranks = [r["ppf_rank"] for r in rows if r["ppf_rank"] >= 0]
    if ranks:
        out["ppf_median_rank_of_first_correct"] = float(np.median(ranks))
    out["rows"] = rows
    return out


def ppf_config(text: str):
    """`--ppf` JSON -> `PPFConfig`; an unknown or mistyped field is a one-line error."""
    try:
        return PPFConfig(**json.loads(text))
    except (ValueError, TypeError) as e:  # not JSON, not an object, or a field PPFConfig lacks
        raise SystemExit(f"error: --ppf {text!r}: {e}") from None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m app.studies.recall", description=__doc__.splitlines()[0])
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--preset", choices=("ycbv-like", "lmo-like"))
    src.add_argument("--dataset", type=Path, help="a BOP dataset folder")
    p.add_argument("--split", default="test")
    p.add_argument("--min-targets", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-sift", action="store_true")
    p.add_argument(
        "--opencv-objects",
        type=int,
        default=3,
        help="train OpenCV's PPF for the first N objects only (its training takes minutes per object)",
    )
    p.add_argument("--ppf", default="{}", help="PPFConfig fields as JSON, e.g. '{\"normal_cos\": 0.0}'")
    p.add_argument("--out", type=Path, default=None)
    a = p.parse_args(argv)
    timings: dict = {}
    use_sift = not a.no_sift and (a.dataset is not None or a.preset == "ycbv-like")
    if a.preset:
        _, frames = _preset_frames(a.preset, a.min_targets, a.seed, use_sift, a.opencv_objects, timings)
    else:
        _, frames = _dataset_frames(a.dataset, a.split, a.min_targets, a.seed, use_sift, a.opencv_objects, timings)
    ppf = ppf_config(a.ppf)
    res = evaluate(frames, use_sift, a.opencv_objects > 0, ppf=ppf)
    res["ppf_settings"] = ppf.overrides()
    res["source"] = a.preset or str(a.dataset)
    res["model_build_median_s"] = {k: float(np.median(v)) for k, v in timings.items()}
    rows = res.pop("rows")
    print(json.dumps(res, indent=2))
    if a.out:
        atomic_write_json(a.out, {**res, "rows": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
