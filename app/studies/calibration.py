"""Fit and check the pose confidence (`app.estimation.confidence`) on BOP datasets.

One pass of the estimator over a dataset's queries caches, per query, the evidence of the
chosen pose and whether it is right (MSSD < 0.1 d against the nearest ground-truth instance of
that object; a query for an absent object is never right); fitting and checking then take
seconds. Queries are the BOP targets plus objects that are not in the image: the simulator's
side file (`synth --absent N`) or, for a real dataset, every other model of the dataset.
The cache remembers the estimator's settings and the scorer it ran with and is rebuilt when
they change, so a refit after the rater changes is the one command `python -m app calibrate`.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np

from app.bop import BopDataset
from app.core.errors import AppError
from app.estimation.confidence import COLOUR_FEATURES, FEATURES, LogisticCalibration, calibration_digest
from app.estimation.config import ConfidenceConfig, EstimatorConfig, legacy_dict
from app.estimation.estimator import estimate_pose
from app.estimation.stages import CHOOSER_VERSION
from app.estimation.turns import TURNS_VERSION
from app.evaluation.metrics import mssd, symmetry_transforms
from app.hypotheses import GENERATORS_VERSION
from app.scoring.weights import DEFAULT_WEIGHTS, weights_digest
from app.sim.synth import ABSENT_TARGETS_FILE
from app.studies.bop_runner import library_name, prepare_library

FIT_FEATURES = ("margin", "colour_fit_balanced", "colour_gap")
"""The evidence the shipped fit weighs: of seven sets named before looking, the one with the
lowest leave-one-scene-out log loss on the fit sets (docs/notes/calibration.md, sixteenth
session), its colour agreement with the camera's exposure and white balance taken out since
(twenty-first session: the same log loss on the fit sets). A colourless model's evidence is
weighed by the same fit without `colour_gap`."""

RIGHT_MSSD = 0.1
"""A pose is right when its MSSD is under this share of the diameter (the issue's definition)."""


def queries(ds, split: str = "test", absent: str = "auto") -> list[tuple[int, int, int, int]]:
    """(scene_id, im_id, obj_id, inst_count) of the targets and of absent objects (inst_count 0).

    `absent`: 'side' (the simulator's side file), 'all' (every model of the dataset not in the
    image's ground truth), 'none', or 'auto' (side when the file is there, else all)."""
    out = [(t.scene_id, t.im_id, t.obj_id, t.inst_count) for t in ds.targets(split)]
    side = ds.root / ABSENT_TARGETS_FILE
    mode = ("side" if side.is_file() else "all") if absent == "auto" else absent
    if mode == "side":
        from app.bop import io as bio

        out += [(t["scene_id"], t["im_id"], t["obj_id"], 0) for t in bio.load_targets(side)]
    elif mode == "all":
        for scene_id, im_id in sorted({(s, i) for s, i, _, _ in out}):
            here = {g.obj_id for g in ds.gt(split, scene_id, im_id)}
            out += [(scene_id, im_id, o, 0) for o in ds.obj_ids if o not in here]
    elif mode != "none":
        raise AppError(f"absent must be auto, side, all or none, not {absent!r}")
    return sorted(out)


def _settings_key(method: str, config) -> str:
    """Of the method, the settings and the weights' *content*: a retrained network has the same
    size as the old one, and evidence rated by the old one must not be reused for it. Where the
    refinement keeps the candidate of highest confidence, the calibration that chose is part of
    the key too (its content: a refit changes the chosen poses)."""
    w = Path(DEFAULT_WEIGHTS)
    weights = weights_digest(w) if w.is_file() else ""
    blob = {"method": method, "config": legacy_dict(config), "weights": weights, "evidence": FEATURES,
            "generators": GENERATORS_VERSION, "turns": TURNS_VERSION}
    chooser = calibration_digest(config.confidence.calibration)
    if config.refine.by_confidence and chooser is not None:
        blob["chosen_by"] = chooser
        blob["chooser"] = CHOOSER_VERSION
    return hashlib.sha1(json.dumps(blob, sort_keys=True, default=str).encode()).hexdigest()[:16]


def collect(dataset: Path | str, cache: Path | str, library_dir: Path | str | None = None, method: str = "both+zephyr",
            split: str = "test", absent: str = "auto", config=None, limit: int | None = None,
            progress: bool = True, hypotheses_dir: Path | str | None = None,
            chosen_by: str | None = None) -> dict[str, np.ndarray]:
    """The evidence and correctness of every query of `dataset`, cached in `cache` (.npz,
    saved after each image, resumed; rebuilt when the estimator's settings changed).
    `hypotheses_dir`: keep the generators' hypotheses there too (they do not depend on the
    rater), so a refit after retraining rates them again instead of generating them again.
    `chosen_by`: the calibration the refinement chooses by (None: the shipped one), so that the
    poses are the ones the product returns; the evidence is recorded raw whatever it is."""
    from tqdm import tqdm

    config = config or EstimatorConfig(confidence=ConfidenceConfig(calibration=chosen_by))
    ds = BopDataset(dataset)
    qs = queries(ds, split, absent)
    images = sorted({(s, i) for s, i, _, _ in qs})[: limit if limit is not None else None]
    key = _settings_key(method, config)
    cache = Path(cache)
    rows = cached_rows(cache, key)
    done = {(int(r["scene_id"]), int(r["im_id"])) for r in rows}
    todo = [k for k in images if k not in done]
    if not todo:
        return _arrays(rows, key)
    lib = prepare_library(ds, sorted({o for s, i, o, _ in qs if (s, i) in set(todo)}),
                          Path(library_dir) if library_dir else ds.root / "library", config.seed, progress)
    objs: dict[int, object] = {}
    syms: dict[int, np.ndarray] = {}
    scorer = None
    if method.endswith("+zephyr"):
        from app.scoring.weights import load_scorer

        scorer = load_scorer()
    generator = None
    if hypotheses_dir is not None:
        from app.studies.hypothesis_cache import CachingGenerator

        generator = CachingGenerator(Path(hypotheses_dir))
    by_image: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for s, i, o, n in qs:
        by_image.setdefault((s, i), []).append((o, n))
    for scene_id, im_id in tqdm(todo, desc=f"calibration {Path(dataset).name}", unit="img", disable=not progress):
        frame = ds.load_frame(split, scene_id, im_id)
        gts = ds.gt(split, scene_id, im_id)
        for obj_id, inst_count in by_image[(scene_id, im_id)]:
            if obj_id not in objs:
                objs[obj_id] = lib.load(library_name(obj_id))
                syms[obj_id] = symmetry_transforms(objs[obj_id].model.symmetries)
            obj = objs[obj_id]
            est = estimate_pose(frame, obj, method, scorer=scorer, config=config, generator=generator)
            err = np.inf
            for g in gts:
                if g.obj_id == obj_id and est is not None:
                    err = min(err, mssd(est.T_cam_obj, g.T_cam_obj, obj.model.points, syms[obj_id]) / obj.model.diameter)
            ev = est.evidence if est is not None and est.evidence else {}
            rows.append({"scene_id": scene_id, "im_id": im_id, "obj_id": obj_id, "inst_count": inst_count,
                         "present": any(g.obj_id == obj_id for g in gts), "mssd_d": err,
                         "right": bool(err < RIGHT_MSSD), "has_pose": bool(ev),
                         "x": np.array([ev.get(f, np.nan) for f in FEATURES], dtype=np.float64),
                         "T": (np.asarray(est.T_cam_obj, dtype=np.float64).reshape(16) if est is not None
                               else np.full(16, np.nan))})
        _save(cache, rows, key)
    return _arrays(rows, key)


_COLUMNS = ("scene_id", "im_id", "obj_id", "inst_count", "present", "mssd_d", "right", "has_pose", "x", "T")
"""`T`: the final pose (16 numbers, row-major; NaN without one), so that evidence of a new kind can
be computed for the cached queries without estimating them again."""


def cached_rows(cache: Path, key: str) -> list[dict]:
    """The rows of `cache` when it holds every column under the settings `key`, else none (a cache
    of other settings, or of an older layout without the poses, is built again)."""
    if not cache.is_file():
        return []
    old = dict(np.load(cache, allow_pickle=False))
    if str(old.get("settings", "")) != key or not all(c in old for c in _COLUMNS):
        return []
    return [dict(zip(_COLUMNS, r, strict=True)) for r in zip(*(old[c] for c in _COLUMNS), strict=True)]


def _arrays(rows: list[dict], key: str) -> dict[str, np.ndarray]:
    out = {c: np.array([r[c] for r in rows]) for c in _COLUMNS}
    if not rows:
        out["x"] = np.zeros((0, len(FEATURES)))
        out["T"] = np.zeros((0, 16))
    out["settings"] = np.array(key)
    out["features"] = np.array(FEATURES)
    return out


def _save(path: Path, rows: list[dict], key: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp.npz")
    np.savez(tmp, **_arrays(rows, key))
    tmp.replace(path)


def merge(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {c: np.concatenate([p[c] for p in parts]) for c in _COLUMNS}


def fit_logistic(x: np.ndarray, y: np.ndarray, features=FEATURES, l2: float = 1e-2,
                 columns=FEATURES) -> LogisticCalibration:
    """L2-regularised logistic regression on standardised features (scipy L-BFGS); rows
    without a pose are left out (they get no confidence at all). `x`'s columns are `columns`."""
    from scipy.optimize import minimize

    x = np.asarray(x, dtype=np.float64)[:, [list(columns).index(f) for f in features]]
    ok = np.isfinite(x).all(axis=1)
    x, y = x[ok], y[ok].astype(np.float64)
    if len(np.unique(y)) < 2:
        raise AppError(f"calibration needs right and wrong poses; got {int(y.sum())} right of {len(y)}")
    mean, scale = x.mean(axis=0), x.std(axis=0) + 1e-9
    z = (x - mean) / scale

    def loss(p):
        w, b = p[:-1], p[-1]
        s = z @ w + b
        nll = np.mean(np.logaddexp(0.0, s) - y * s)
        g = 1.0 / (1.0 + np.exp(-s)) - y
        return nll + l2 * w @ w, np.append(z.T @ g / len(y) + 2 * l2 * w, g.mean())

    res = minimize(loss, np.zeros(z.shape[1] + 1), jac=True, method="L-BFGS-B")
    return LogisticCalibration(tuple(features), mean, scale, res.x[:-1], float(res.x[-1]))


def fit_calibration(x: np.ndarray, y: np.ndarray, groups: np.ndarray, features=FEATURES, folds: int = 5,
                    columns=FEATURES) -> LogisticCalibration:
    """`fit_logistic` on all rows, then an isotonic map (scipy) from its probability to the share
    of right poses, fitted on out-of-fold probabilities: the logistic refitted without each fifth
    of the scenes (`groups`, one id per scene) rates the scenes it has not seen, so the map
    corrects what the logistic gets wrong on new scenes, not what it memorised. Each step's
    share is shrunk towards 1/2 by one right and one wrong pseudo-count (a step of a few queries
    never says 0 or 1)."""
    from scipy.optimize import isotonic_regression

    model = fit_logistic(x, y, features, columns=columns)
    cols = [list(columns).index(f) for f in features]
    ok = np.isfinite(np.asarray(x, dtype=np.float64)[:, cols]).all(axis=1)
    x, y, groups = np.asarray(x)[ok], np.asarray(y)[ok].astype(np.float64), np.asarray(groups)[ok]
    ids = np.unique(groups)
    fold = dict(zip(ids, np.random.default_rng(0).permutation(len(ids)) % folds, strict=True))
    k = np.array([fold[g] for g in groups])
    # a fold that cannot be refitted (one class left) keeps the full fit's probabilities
    p = np.array([model.logistic(dict(zip(columns, row, strict=True))) for row in x])
    for f in range(folds):
        held = k == f
        if not held.any() or len(np.unique(y[~held])) < 2:
            continue
        m = fit_logistic(x[~held], y[~held], features, columns=columns)
        p[held] = [m.logistic(dict(zip(columns, row, strict=True))) for row in x[held]]
    order = np.argsort(p, kind="stable")
    ps, ys = p[order], y[order]
    steps = isotonic_regression(ys, increasing=True).x
    # the map's knots: every step's mean probability and its share shrunk by the pseudo-counts,
    # joined linearly (with 0 -> 0 and 1 -> 1 at the ends), strictly increasing: the map keeps
    # the logistic's ranking, so no two poses it told apart get one confidence
    edges = np.flatnonzero(np.diff(steps)) + 1
    bounds = list(zip(np.r_[0, edges], np.r_[edges, len(ys)], strict=True))
    kx = np.array([ps[a:b].mean() for a, b in bounds])
    share = np.array([(ys[a:b].sum() + 1.0) / (b - a + 2.0) for a, b in bounds])
    share = np.maximum.accumulate(share) + 1e-6 * np.arange(len(share))
    kx, keep = np.unique(kx, return_index=True)
    inner = (kx > 0.0) & (kx < 1.0)
    kx, ky = np.r_[0.0, kx[inner], 1.0], np.r_[0.0, share[keep][inner], 1.0]
    return LogisticCalibration(model.features, model.mean, model.scale, model.weights, model.bias, kx, ky)


def without_colour(features) -> tuple[str, ...]:
    """`features` less the ones a colourless model cannot give: its fallback fit's."""
    return tuple(f for f in features if f not in COLOUR_FEATURES)


def probabilities(cal: LogisticCalibration, data: dict[str, np.ndarray],
                  fallback: LogisticCalibration | None = None) -> np.ndarray:
    """Confidence of every query; `fallback` (the colourless fit) where `cal` lacks a feature;
    0 where the estimator returned no pose."""
    names = list(data.get("features", FEATURES))
    out = np.zeros(len(data["right"]))
    for k, row in enumerate(data["x"]):
        for m in (cal, fallback):
            if m is None:
                continue
            x = row[[names.index(f) for f in m.features]]
            if np.isfinite(x).all():
                out[k] = m.probability(dict(zip(m.features, x, strict=True)))
                break
    return out


def expected_calibration_error(p: np.ndarray, y: np.ndarray, bins: int = 10) -> float:
    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    return float(sum(abs(p[idx == b].mean() - y[idx == b].mean()) * (idx == b).sum()
                     for b in range(bins) if (idx == b).any()) / max(len(p), 1))


def ece_if_calibrated(p: np.ndarray, draws: int = 4000, seed: int = 0) -> dict:
    """The expected calibration error a perfectly calibrated confidence shows on a set of these
    confidences `p` (each query right with probability p), median and 95th percentile over
    `draws` such sets. Why: on a small set ECE is mostly noise (180 queries: a median of
    about 0.05), and a check should say whether its ECE is distinguishable from that."""
    p = np.asarray(p, dtype=np.float64)
    if not len(p):
        return {"median": float("nan"), "p95": float("nan")}
    rng = np.random.default_rng(seed)
    ece = [expected_calibration_error(p, (rng.random(len(p)) < p).astype(float)) for _ in range(draws)]
    return {"median": float(np.median(ece)), "p95": float(np.quantile(ece, 0.95))}


def check(p: np.ndarray, data: dict[str, np.ndarray], min_confidence: float, recall: float = 0.95) -> dict:
    """The figures the issue asks for: false accepts at the threshold that keeps `recall` of
    the right poses, and at `min_confidence`; the expected calibration error, beside what a
    perfectly calibrated confidence would show on the same set (`ece_if_calibrated`)."""
    y = data["right"].astype(bool)
    absent = ~data["present"].astype(bool)
    wrong = ~y

    def at(t):
        acc = p >= t
        return {"threshold": float(t), "recall_right": float(acc[y].mean()) if y.any() else float("nan"),
                "false_accepts_absent": float(acc[absent].mean()) if absent.any() else float("nan"),
                "false_accepts_wrong": float(acc[wrong].mean()) if wrong.any() else float("nan"),
                "accepted_wrong_share": float((acc & wrong).sum() / max(int(acc.sum()), 1))}

    t_recall = float(np.sort(p[y])[int(np.floor((1 - recall) * y.sum()))]) if y.any() else 1.0
    return {"n_queries": int(len(y)), "n_absent": int(absent.sum()), "n_right": int(y.sum()),
            "n_wrong_present": int((wrong & ~absent).sum()), "ece": expected_calibration_error(p, y.astype(float)),
            "ece_if_calibrated": ece_if_calibrated(p),
            f"at_recall_{recall:.2f}": at(t_recall), "at_min_confidence": at(min_confidence)}


def reliability_diagram(p: np.ndarray, y: np.ndarray, path: Path | str, title: str, bins: int = 10) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    edges = np.linspace(0.0, 1.0, bins + 1)
    idx = np.clip(np.digitize(p, edges[1:-1]), 0, bins - 1)
    fig, (a, b) = plt.subplots(2, 1, figsize=(4.5, 5.5), gridspec_kw={"height_ratios": [3, 1]}, sharex=True)
    xs = [p[idx == k].mean() for k in range(bins) if (idx == k).any()]
    ys = [y[idx == k].mean() for k in range(bins) if (idx == k).any()]
    a.plot([0, 1], [0, 1], "k--", lw=0.8)
    a.plot(xs, ys, "o-", color="C0")
    a.set_ylabel("share right (MSSD < 0.1 d)")
    a.set_title(f"{title}\nECE {expected_calibration_error(p, y):.3f}, n = {len(p)}", fontsize=9)
    b.hist([p[y > 0.5], p[y <= 0.5]], bins=edges, stacked=True, color=["C2", "C3"], label=["right", "wrong/absent"])
    b.set_xlabel("confidence")
    b.legend(fontsize=7)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
