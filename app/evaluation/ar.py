"""BOP 2019 average recall (AR) of a results CSV against a BOP dataset.

The same protocol as the BOP toolkit's `eval_bop19_pose.py` (with `eval_calc_errors.py`,
`eval_calc_scores.py`, `pose_matching.py`, `score.py`), in one pass and without temporary
files:

- Targets: `test_targets_bop19.json` (or GT instances with visib_fract >= 0.1). Per target
  (image, object, inst_count): the inst_count highest-scoring estimates (n_top = -1) are
  evaluated against every GT instance of that object in the image; the valid GT instances are
  the inst_count most visible ones (visib_gt_min = -1, the toolkit's default).
- Errors: VSD (delta 15 mm, taus 0.05..0.5, step cost, "bop19" visibility; 1 when the projected
  bounding spheres do not overlap), MSSD (inf when the bounding spheres do not overlap),
  MSPD, with symmetries discretised at 0.01.
- Matching: per (image, object) and per threshold (and tau), estimates in decreasing score
  order each take the unmatched valid GT with the lowest error below the threshold.
- Recall = matched / valid GT over the whole dataset; AR_VSD over the 10 x 10 (tau, threshold)
  pairs, AR_MSSD over 0.05:0.05:0.5 x diameter, AR_MSPD over 5:5:50 px x 640 / width;
  AR = their mean. Per-object recalls the same way on each object's targets.

The greedy matching is vectorised over all thresholds at once (one loop over the few
estimates of a target), so the 120 threshold settings cost about as much as one.
"""

from __future__ import annotations

import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from app.bop import BopDataset, ResultRow, layout
from app.bop import io as bop_io
from app.bop.io import load_image
from app.bop.results_csv import load_results_with_lines
from app.core.errors import AppError
from app.core.validate import check_intrinsics
from app.evaluation import metrics

VSD_THRESHOLDS = list(np.arange(0.05, 0.51, 0.05))
MSSD_THRESHOLDS = list(np.arange(0.05, 0.51, 0.05))
MSPD_THRESHOLDS = list(np.arange(5, 51, 5))


@dataclass(frozen=True)
class EvalConfig:
    delta: float = metrics.VSD_DELTA
    """VSD visibility tolerance, metres."""
    taus: tuple = tuple(metrics.VSD_TAUS)
    vsd_thresholds: tuple = tuple(VSD_THRESHOLDS)
    mssd_thresholds: tuple = tuple(MSSD_THRESHOLDS)
    """Fractions of the object diameter."""
    mspd_thresholds: tuple = tuple(MSPD_THRESHOLDS)
    """Pixels at a 640-pixel-wide image."""
    max_sym_disc_step: float = metrics.MAX_SYM_DISC_STEP
    errors: tuple = ("vsd", "mssd", "mspd")


@dataclass
class _ObjectData:
    """What the metrics need of one object model (lazily built per object)."""

    diameter: float
    pts: np.ndarray
    syms: np.ndarray
    mesh: object
    _renderer: object = None

    @property
    def renderer(self):
        if self._renderer is None:
            from app.geometry.depth_render import DepthRenderer

            self._renderer = DepthRenderer.from_trimesh(self.mesh)
        return self._renderer


@dataclass
class TargetErrors:
    """Errors of one target's evaluated estimates against the object's GT instances."""

    scene_id: int
    im_id: int
    obj_id: int
    valid: np.ndarray
    """(G,) bool: which GT instances count as targets."""
    vsd: np.ndarray
    """(E, G, T) VSD per tau."""
    mssd: np.ndarray
    """(E, G) normalised by the diameter."""
    mspd: np.ndarray
    """(E, G) pixels x 640 / width."""
    scores: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(E,) estimate scores, decreasing."""


def eval_dataset(root: Path | str) -> BopDataset:
    """The dataset view used for evaluation: `models_eval/` where present (as the toolkit)."""
    root = Path(root)
    if (root / "models_eval" / layout.MODELS_INFO).is_file():
        return BopDataset(root, models_dir="models_eval")
    ds = BopDataset(root)
    ds.models_info  # noqa: B018 - fail early with the reader's clear message
    return ds


def check_rows(ds: BopDataset, split: str, rows: list[tuple[int, ResultRow]], where: str) -> dict[tuple[int, int], float]:
    """Reject rows naming images or objects the dataset lacks, or times differing within an
    image; returns (scene_id, im_id) -> time."""
    known_scenes = set(ds.scene_ids(split))
    obj_ids = set(ds.obj_ids)
    times: dict[tuple[int, int], float] = {}
    for lineno, r in rows:
        if r.scene_id not in known_scenes:
            raise AppError(f"{where}, line {lineno}: scene {r.scene_id} is not in {ds.root}/{split}")
        if r.im_id not in ds.scene_camera(split, r.scene_id):
            raise AppError(
                f"{where}, line {lineno}: image {r.im_id} of scene {r.scene_id} is not in the dataset "
                f"({ds.scene_dir(split, r.scene_id)}/scene_camera.json)"
            )
        if r.obj_id not in obj_ids:
            raise AppError(f"{where}, line {lineno}: object {r.obj_id} is not in {ds.root}/{ds.models_dir}/models_info.json")
        key = (r.scene_id, r.im_id)
        if key in times and abs(times[key] - r.time) > 0.001:
            raise AppError(
                f"{where}, line {lineno}: time {r.time} differs from {times[key]} on an earlier row of "
                f"scene {r.scene_id} image {r.im_id}; BOP wants one time per image on all its rows"
            )
        times.setdefault(key, r.time)
    return times


def _object_data(ds: BopDataset, obj_id: int, cfg: EvalConfig, cache: dict) -> _ObjectData:
    if obj_id not in cache:
        mesh = ds.load_model_mesh(obj_id)
        cache[obj_id] = _ObjectData(
            diameter=ds.diameter(obj_id),
            pts=np.asarray(mesh.vertices, dtype=np.float64),
            syms=metrics.symmetry_transforms(ds.symmetries(obj_id), cfg.max_sym_disc_step),
            mesh=mesh,
        )
    return cache[obj_id]


def _valid_mask(visib: list[float | None], inst_count: int) -> np.ndarray:
    """The inst_count most visible instances (stable for ties), as the toolkit's visib_gt_min=-1."""
    v = np.array([1.0 if x is None else x for x in visib], dtype=np.float64)
    order = np.argsort(-v, kind="stable")
    mask = np.zeros(len(v), dtype=bool)
    mask[order[:inst_count]] = True
    return mask


def target_errors(
    T_est: np.ndarray,
    T_gt: np.ndarray,
    valid: np.ndarray,
    obj: _ObjectData,
    K: np.ndarray,
    width: int,
    height: int,
    depth_test: np.ndarray | None,
    cfg: EvalConfig,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(E, G, T) VSD, (E, G) MSSD / diameter, (E, G) MSPD x 640 / width for one target.

    Errors against invalid GT instances are left at their worst (they can never be matched).
    """
    E, G = len(T_est), len(T_gt)
    vsd = np.ones((E, G, len(cfg.taus)))
    mssd = np.full((E, G), np.inf)
    mspd = np.full((E, G), np.inf)
    if E == 0 or not valid.any():
        return vsd, mssd, mspd
    radius = 0.5 * obj.diameter
    dist_test = None
    dist_gt: dict[int, np.ndarray] = {}
    dist_est: dict[int, np.ndarray] = {}
    for g in np.flatnonzero(valid):
        for e in range(E):
            if "mssd" in cfg.errors and np.linalg.norm(T_est[e][:3, 3] - T_gt[g][:3, 3]) < obj.diameter:
                mssd[e, g] = metrics.mssd(T_est[e], T_gt[g], obj.pts, obj.syms) / obj.diameter
            if "mspd" in cfg.errors:
                mspd[e, g] = metrics.mspd(T_est[e], T_gt[g], K, obj.pts, obj.syms) * (640.0 / width)
            if "vsd" in cfg.errors and metrics.overlapping_sphere_projections(radius, T_est[e][:3, 3], T_gt[g][:3, 3]):
                if dist_test is None:
                    dist_test = metrics.depth_to_distance(depth_test, K)
                if g not in dist_gt:
                    dist_gt[g] = metrics.depth_to_distance(obj.renderer.render_depth(K, width, height, T_gt[g]), K)
                if e not in dist_est:
                    dist_est[e] = metrics.depth_to_distance(obj.renderer.render_depth(K, width, height, T_est[e]), K)
                vsd[e, g] = metrics.vsd_from_distances(
                    dist_est[e], dist_gt[g], dist_test, cfg.delta, cfg.taus, obj.diameter, True, "step"
                )
    return vsd, mssd, mspd


def greedy_match(errors: np.ndarray, valid: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Greedy matching of `pose_matching.match_poses`, for many thresholds at once.

    errors: (E, G, C) with estimates already in decreasing score order; valid: (G,);
    thresholds: (C,). Each estimate in turn takes the valid, still unmatched GT with the lowest
    error if that error is below the threshold (strictly; ties go to the lower GT index).
    Returns (E, C) int: the matched GT index or -1.
    """
    E, G, C = errors.shape
    matched_gt = np.zeros((G, C), dtype=bool)
    out = np.full((E, C), -1, dtype=np.int64)
    cols = np.arange(C)
    for e in range(E):
        err = np.where(valid[:, None] & ~matched_gt, errors[e], np.inf)  # (G, C)
        best = np.argmin(err, axis=0) if G else np.zeros(C, dtype=np.int64)
        ok = err[best, cols] < thresholds if G else np.zeros(C, dtype=bool)
        out[e, ok] = best[ok]
        matched_gt[best[ok], cols[ok]] = True
    return out


def compute_errors(
    ds: BopDataset,
    split: str,
    rows: list[ResultRow],
    cfg: EvalConfig = EvalConfig(),
    progress: bool = True,
) -> list[TargetErrors]:
    """Errors of the evaluated estimates for every target of the split."""
    from tqdm import tqdm

    targets = ds.targets(split)
    by_image: dict[tuple[int, int], dict[int, int]] = defaultdict(dict)
    for t in targets:
        by_image[(t.scene_id, t.im_id)][t.obj_id] = t.inst_count
    ests: dict[tuple[int, int, int], list[ResultRow]] = defaultdict(list)
    for r in rows:
        ests[(r.scene_id, r.im_id, r.obj_id)].append(r)

    cache: dict[int, _ObjectData] = {}
    out: list[TargetErrors] = []
    for (scene_id, im_id), im_targets in tqdm(sorted(by_image.items()), desc="evaluate", unit="img", disable=not progress):
        gts = ds.gt(split, scene_id, im_id)
        cam = ds.scene_camera(split, scene_id).get(im_id)
        depth = None
        for obj_id, inst_count in sorted(im_targets.items()):
            obj_gts = [g for g in gts if g.obj_id == obj_id]
            valid = _valid_mask([g.visib_fract for g in obj_gts], inst_count)
            obj_ests = ests.get((scene_id, im_id, obj_id), [])
            order = np.argsort(-np.array([r.score for r in obj_ests], dtype=np.float64), kind="stable")[:inst_count]
            sel = [obj_ests[i] for i in order]
            E, G = len(sel), len(obj_gts)
            if E and G:
                if cam is None:
                    raise AppError(f"scene {scene_id} image {im_id} has ground truth but no camera in scene_camera.json")
                if depth is None and "vsd" in cfg.errors:
                    depth = bop_io.load_depth(ds.scene_dir(split, scene_id) / layout.DEPTH_FILE.format(im_id=im_id), cam["depth_scale"])
                h, w = depth.shape if depth is not None else _image_size(ds, split, scene_id, im_id)
                check_intrinsics(cam["K"], w, h, f"{ds.scene_dir(split, scene_id) / layout.SCENE_CAMERA}, image {im_id}")
                obj = _object_data(ds, obj_id, cfg, cache)
                vsd, mssd, mspd = target_errors(
                    np.stack([r.T_cam_obj for r in sel]), np.stack([g.T_cam_obj for g in obj_gts]), valid, obj,
                    cam["K"], w, h, depth, cfg,
                )
            else:
                vsd, mssd, mspd = np.ones((E, G, len(cfg.taus))), np.full((E, G), np.inf), np.full((E, G), np.inf)
            out.append(TargetErrors(scene_id, im_id, obj_id, valid, vsd, mssd, mspd, np.array([r.score for r in sel])))
    return out


def _image_size(ds: BopDataset, split: str, scene_id: int, im_id: int) -> tuple[int, int]:
    return load_image(ds.rgb_path(split, scene_id, im_id)).shape[:2]


def recalls(errs: list[TargetErrors], cfg: EvalConfig = EvalConfig()) -> dict:
    """Recalls over the whole dataset and per object, for every threshold setting.

    Returns {"n_targets", "vsd": (T, C) recalls per (tau, threshold), "mssd": (C,), "mspd": (C,),
    "per_object": {obj_id: same keys}}.
    """
    vsd_th = np.asarray(cfg.vsd_thresholds)
    mssd_th = np.asarray(cfg.mssd_thresholds)
    mspd_th = np.asarray(cfg.mspd_thresholds)
    nT = len(cfg.taus)

    def zeros() -> dict:
        return {"vsd": np.zeros((nT, len(vsd_th))), "mssd": np.zeros(len(mssd_th)), "mspd": np.zeros(len(mspd_th))}

    tp: dict[int, dict] = defaultdict(zeros)
    n_tgt: dict[int, int] = defaultdict(int)
    for te in errs:
        n_tgt[te.obj_id] += int(te.valid.sum())
        acc = tp[te.obj_id]
        E, G = te.mssd.shape
        if E == 0 or G == 0:
            continue
        # VSD: C = taus x thresholds, error of tau t compared with every threshold.
        v = np.repeat(te.vsd[:, :, :, None], len(vsd_th), axis=3).reshape(E, G, -1)
        m = greedy_match(v, te.valid, np.tile(vsd_th, nT))
        acc["vsd"] += (m >= 0).sum(0).reshape(nT, len(vsd_th))
        acc["mssd"] += (greedy_match(np.repeat(te.mssd[:, :, None], len(mssd_th), 2), te.valid, mssd_th) >= 0).sum(0)
        acc["mspd"] += (greedy_match(np.repeat(te.mspd[:, :, None], len(mspd_th), 2), te.valid, mspd_th) >= 0).sum(0)

    def _rec(tps: np.ndarray, n: int) -> np.ndarray:
        return tps / float(n) if n > 0 else np.zeros_like(tps)

    total = sum(n_tgt.values())
    agg = zeros()
    for o in n_tgt:
        for k in agg:
            agg[k] = agg[k] + tp[o][k]
    out = {"n_targets": total, **{k: _rec(agg[k], total) for k in agg}, "per_object": {}}
    for o in sorted(n_tgt):
        out["per_object"][o] = {"n_targets": n_tgt[o], **{k: _rec(tp[o][k], n_tgt[o]) for k in ("vsd", "mssd", "mspd")}}
    return out


def _ar(rec: dict) -> dict:
    a_vsd, a_mssd, a_mspd = float(np.mean(rec["vsd"])), float(np.mean(rec["mssd"])), float(np.mean(rec["mspd"]))
    return {"AR": (a_vsd + a_mssd + a_mspd) / 3.0, "AR_VSD": a_vsd, "AR_MSSD": a_mssd, "AR_MSPD": a_mspd}


def evaluate(
    dataset: Path | str | BopDataset,
    results: Path | str | list[ResultRow],
    split: str = "test",
    cfg: EvalConfig = EvalConfig(),
    progress: bool = True,
) -> dict:
    """The AR report of a results CSV (path or rows) as a JSON-ready dict.

    Top level: AR, AR_VSD, AR_MSSD, AR_MSPD, per_object {obj_id: {AR..., n_targets}},
    time_per_image (mean over images of the per-image time, -1 if unknown), plus counts and
    the recall at every threshold.
    """
    t0 = time.perf_counter()
    ds = dataset if isinstance(dataset, BopDataset) else eval_dataset(dataset)
    if isinstance(results, (str, Path)):
        where = str(results)
        numbered = load_results_with_lines(Path(results))
    else:
        where = "results"
        numbered = [(i + 2, r) for i, r in enumerate(results)]  # line 1 is the header
    times = check_rows(ds, split, numbered, where)
    rows = [r for _, r in numbered]
    errs = compute_errors(ds, split, rows, cfg, progress)
    rec = recalls(errs, cfg)
    tvals = list(times.values())
    time_per_image = float(np.mean(tvals)) if tvals and min(tvals) >= 0 else -1.0
    report = {
        **_ar(rec),
        "per_object": {
            str(o): {**_ar(r), "n_targets": r["n_targets"]} for o, r in rec["per_object"].items()
        },
        "time_per_image": time_per_image,
        "n_targets": rec["n_targets"],
        "n_images": len({(e.scene_id, e.im_id) for e in errs}),
        "n_estimates": len(rows),
        "n_evaluated": int(sum(e.mssd.shape[0] for e in errs)),
        "recall_vsd": rec["vsd"].tolist(),
        "recall_mssd": rec["mssd"].tolist(),
        "recall_mspd": rec["mspd"].tolist(),
        "dataset": str(ds.root),
        "split": split,
        "results": where,
        "eval_seconds": time.perf_counter() - t0,
    }
    return report


def report_markdown(report: dict, title: str = "BOP 2019 evaluation") -> str:
    """The report as a short markdown page (summary line + per-object table)."""
    lines = [
        f"# {title}",
        "",
        f"Results `{report['results']}` on `{report['dataset']}` ({report['split']}): "
        f"{report['n_targets']} targets in {report['n_images']} images, {report['n_estimates']} estimates.",
        "",
        "| | AR | AR_VSD | AR_MSSD | AR_MSPD | targets |",
        "|---|---|---|---|---|---|",
        f"| all | {report['AR']:.3f} | {report['AR_VSD']:.3f} | {report['AR_MSSD']:.3f} | {report['AR_MSPD']:.3f} | {report['n_targets']} |",
    ]
    for o, r in report["per_object"].items():
        lines.append(f"| obj {o} | {r['AR']:.3f} | {r['AR_VSD']:.3f} | {r['AR_MSSD']:.3f} | {r['AR_MSPD']:.3f} | {r['n_targets']} |")
    t = report["time_per_image"]
    lines += ["", f"Time per image: {t:.3f} s" if t >= 0 else "Time per image: not given in the results", ""]
    return "\n".join(lines)
