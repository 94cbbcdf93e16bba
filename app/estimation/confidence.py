"""How far to trust a pose: a calibrated probability that it is right, and whether it is there.

The rater's score ranks the hypotheses of one object in one image; across images and objects it
has no absolute meaning (a wrong pose of an absent object can outscore a right one elsewhere).
What tells a right pose from a wrong one is the evidence around the chosen, refined pose: how
much of the model the observation explains there (visible support), how much of it floats in
observed free space, its score, how far it stands out from the best hypothesis elsewhere in the
image and how many hypotheses agree on its place. A logistic model of a few such features, fitted
on held-out simulated scenes where half of the queries are objects that are not in the image
(`app.studies.calibration`, `python -m app calibrate`), turns them into P(MSSD < 0.1 d).

The fitted model lives beside the scorer's weights (CALIBRATION_PATH), one entry per rater, so a
refit after the rater changes is one command; where there is no entry for a rater the estimate
carries no confidence and counts as found.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch

from app.core.errors import AppError
from app.core.types import PoseHypotheses
from app.estimation.config import NEIGHBOUR_RADIUS
from app.estimation.turns import colour_disagreement_of
from app.scoring.features import CHANNELS, free_space_from_features, point_differences_full
from app.scoring.handcrafted import scores_from_features
from app.scoring.visibility import visible_support

CALIBRATION_PATH = Path(__file__).resolve().parents[2] / "assets" / "scorer" / "calibration.json"


FEATURES = ("support", "free_space", "score", "refined_score", "margin", "agreement", "log_hypotheses",
            "colour_fit", "colour_gap", "colour_fit_balanced")
"""Evidence of one chosen pose; `pose_evidence` computes them, the calibration weighs them."""

NO_COLOUR_GAP = 1.0
"""`colour_gap` where no point of the pose lies on agreeing depth: beyond what absent objects'
poses show (docs/notes/calibration.md), since nothing there confirms the object."""

COLOUR_FEATURES = ("colour_gap",)
"""Evidence that a model without colours cannot give (NaN in its evidence)."""

NO_COLOUR = "/no_colour"
"""Suffix of a rater's calibration entry fitted without `COLOUR_FEATURES`: the one a colourless
model's evidence is weighed by."""


def centres(model_points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """(M, 3) the model's centroid under each of the (M, 4, 4) poses: where an instance is,
    whatever its rotation, so that hypotheses of one instance fall together."""
    c = np.asarray(model_points, dtype=np.float64).mean(axis=0)
    return np.einsum("mij,j->mi", T[:, :3, :3], c) + T[:, :3, 3]


def pose_evidence(obs, obj, T: np.ndarray, hyps, ratings: np.ndarray, chosen: int, rater: str,
                  scorer=None) -> dict[str, float]:
    """The FEATURES of the final pose `T` of `obj`, chosen as hypothesis `chosen` of `hyps`
    rated `ratings` (-inf: pruned). `obs`: the frame's `prepare_observation`."""
    return pose_evidences(obs, obj, np.asarray(T, dtype=np.float64)[None], hyps, ratings, np.array([chosen]), rater,
                          scorer)[0]


def pose_evidences(obs, obj, T: np.ndarray, hyps, ratings: np.ndarray, chosen: np.ndarray, rater: str,
                   scorer=None) -> list[dict[str, float]]:
    """`pose_evidence` of each pose `T[j]` (k, 4, 4) as if hypothesis `chosen[j]` were kept: one
    projection and one network call for all of them."""
    T = np.asarray(T, dtype=np.float64)
    k = len(T)
    some = PoseHypotheses(T, np.zeros(k), np.zeros(k, dtype=np.int8))
    pd = point_differences_full(obs, obj.model, some, need_mask=True)
    support = visible_support(pd.features, pd.valid)
    free = free_space_from_features(pd.features, pd.valid).numpy()
    colour_fit = np.asarray(scores_from_features(pd.features, pd.valid, obj.model))
    if rater == "zephyr" and scorer is not None:
        refined = scorer.score(pd.features, model_points=obj.model.points, poses=some.T_cam_obj).cpu().numpy()
    else:
        refined = colour_fit
    finite = np.isfinite(ratings)
    c = centres(obj.model.points, hyps.T_cam_obj)
    has_colour = getattr(obj.model, "has_color", True)
    out = []
    for j in range(k):
        i = int(chosen[j])
        score = float(ratings[i]) if finite[i] else float(refined[j])
        near = np.linalg.norm(c - c[i], axis=1) < NEIGHBOUR_RADIUS * obj.model.diameter
        far = finite & ~near
        margin = score - float(ratings[far].max()) if far.any() else 10.0
        f_j, v_j = pd.features[j : j + 1], pd.valid[j : j + 1]
        out.append({
            "support": float(support[j]),
            "free_space": float(free[j]),
            "score": score,
            "refined_score": float(refined[j]),
            "margin": float(np.clip(margin, -10.0, 10.0)),
            "agreement": float((near & finite).sum() / max(int(finite.sum()), 1)),
            "log_hypotheses": float(np.log1p(finite.sum())),
            "colour_fit": float(colour_fit[j]),
            "colour_gap": colour_gap(f_j, v_j) if has_colour else float("nan"),
            "colour_fit_balanced": balanced_colour_fit(f_j, v_j, obj.model),
        })
    return out


def balanced_colour_fit(features, valid, model, depth_tol: float = 0.01, cos_min: float = 0.8) -> float:
    """The hand-written score of one pose (`scores_from_features`) once the median saturation and
    brightness differences over its inliers are taken out. A camera's exposure and white balance,
    and a model's colours captured under other light, move every point's saturation and brightness
    alike; on real frames that took right poses' colour agreement to nothing, which no simulated
    scene showed (docs/notes/calibration.md, twenty-first session). Hue stays: it is what tells one
    print from another.
    `features` (1, N, 7), `valid` (1, N), as `point_differences_full` gives them."""
    S, V, D, C = (CHANNELS.index(c) for c in ("S_diff", "V_diff", "D_diff", "norm_cos"))
    f = features.clone()
    inlier = valid[0] & (f[0, :, D].abs() < depth_tol) & (f[0, :, C] > cos_min)
    if bool(inlier.any()):
        for c in (S, V):
            f[0, :, c] -= torch.median(f[0, inlier, c])
    return float(np.asarray(scores_from_features(f, valid, model, depth_tol=depth_tol, cos_min=cos_min))[0])


def colour_gap(features, valid, depth_tol: float = 0.01) -> float:
    """The final pose's raw hue and saturation disagreement (`colour_disagreement_of`): an absent
    object's best pose lies on some other surface, which seldom has its colours."""
    gap = float(colour_disagreement_of(features.numpy(), valid.numpy(), depth_tol)[0])
    return gap if np.isfinite(gap) else NO_COLOUR_GAP


@dataclass(frozen=True)
class LogisticCalibration:
    """P(right) = sigmoid(w . (x - mean) / scale + b) over `features`, then, where fitted, a
    monotone map of that probability (`iso_x` -> `iso_y`, linear between knots).

    Why the map: on a 1019-query check set the logistic alone was too low between 0.2 and 0.9
    and too high below 0.25 (docs/notes/calibration.md, seventeenth session); a monotone map
    keeps the ranking (so every threshold's recall / false-accept trade-off) and bends the
    values to the shares the fit data showed."""

    features: tuple[str, ...]
    mean: np.ndarray
    scale: np.ndarray
    weights: np.ndarray
    bias: float
    iso_x: np.ndarray | None = None
    iso_y: np.ndarray | None = None

    def logistic(self, evidence: dict[str, float]) -> float:
        x = np.array([float(evidence[f]) for f in self.features])
        z = float(((x - self.mean) / self.scale) @ self.weights + self.bias)
        return float(1.0 / (1.0 + np.exp(-np.clip(z, -50.0, 50.0))))

    def probability(self, evidence: dict[str, float]) -> float:
        p = self.logistic(evidence)
        return p if self.iso_x is None else float(np.interp(p, self.iso_x, self.iso_y))

    @classmethod
    def from_json(cls, d: dict) -> "LogisticCalibration":
        iso = d.get("isotonic")
        return cls(tuple(d["features"]), np.asarray(d["mean"], float), np.asarray(d["scale"], float),
                   np.asarray(d["weights"], float), float(d["bias"]),
                   None if iso is None else np.asarray(iso["x"], float), None if iso is None else np.asarray(iso["y"], float))

    def to_json(self) -> dict:
        out = {"features": list(self.features), "mean": self.mean.tolist(), "scale": self.scale.tolist(),
               "weights": self.weights.tolist(), "bias": self.bias}
        if self.iso_x is not None:
            out["isotonic"] = {"x": self.iso_x.tolist(), "y": self.iso_y.tolist()}
        return out


@lru_cache(maxsize=8)
def _load(path: str, mtime: float) -> dict:
    try:
        raw = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise AppError(f"cannot read the calibration {path}: {e}; refit it with `python -m app calibrate`") from e
    return {r: LogisticCalibration.from_json(d) for r, d in raw.get("raters", {}).items()}


def calibration_digest(setting: str | None) -> str | None:
    """sha1 (16 hex) of the calibration file `ConfidenceConfig.calibration` names (None: the
    shipped one; "": none), None where there is no such file: what keys results that the
    calibration chooses (the refinement's choice by confidence)."""
    path = CALIBRATION_PATH if setting is None else Path(setting) if setting else None
    if path is None or not path.is_file():
        return None
    return hashlib.sha1(path.read_bytes()).hexdigest()[:16]


def load_calibration(rater: str, path: Path | str | None = None) -> LogisticCalibration | None:
    """The fitted model for `rater`, None where the file or the rater's entry is missing."""
    p = Path(path) if path is not None else CALIBRATION_PATH
    if not p.is_file():
        if path is not None:
            raise AppError(f"no calibration file {p}; fit one with `python -m app calibrate`")
        return None
    return _load(str(p), p.stat().st_mtime).get(rater)


def calibration_for(evidence: dict[str, float], rater: str, path: Path | str | None = None) -> LogisticCalibration | None:
    """The rater's fit, or its colourless twin (`NO_COLOUR`) where the evidence lacks a feature
    the fit weighs (a model without colours)."""
    cal = load_calibration(rater, path)
    if cal is not None and not all(np.isfinite(float(evidence.get(f, np.nan))) for f in cal.features):
        cal = load_calibration(rater + NO_COLOUR, path)
    return cal


def confidence_of(evidence: dict[str, float] | None, rater: str, path: Path | str | None = None) -> float | None:
    """`path` "" switches the confidence off (the calibration's own pass needs only evidence)."""
    if not evidence or path == "":
        return None
    cal = calibration_for(evidence, rater, path)
    return None if cal is None else cal.probability(evidence)
