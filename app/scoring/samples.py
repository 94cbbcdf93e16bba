"""Scorer training samples: what one is, on disk, and the hypotheses and errors it carries.

One sample is one (image, object) pair with H hypotheses (one ground-truth-like, then perturbed
ground truth from near to far, plus the estimator's own when asked for), their ADD / ADD-S
errors in metres (`app.geometry.pose_error.adds_or_add_torch`), and a fixed seeded subset of P
model points. Samples are cached as small .npz files of the raw RGB-D arrays (not the features),
so every epoch can redo the augmentations.
Where samples come from (rendered scenes, BOP datasets) is `app.studies.training_data`.
"""

from __future__ import annotations

import io
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.core.errors import AppError
from app.core.io import atomic_write_bytes
from app.core.types import ObjectModel, Symmetries
from app.geometry.pose_error import adds_or_add_torch


def _axis_angle(axis: np.ndarray, ang: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.from_rotvec(axis * ang[:, None]).as_matrix()


def perturbed_poses(T_gt: np.ndarray, n: int, diameter: float, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) poses around T_gt: index 0 ground-truth-like (0.5 deg, 1 mm), then a spread.

    Rotation angles: a third small (|N(0, 5 deg)|), a third medium (|N(0, 30 deg)|), a third
    uniform up to 180 deg, about random axes through the object origin; translations
    N(0, s) per axis with s log-uniform in [2 mm, 0.3 x diameter + 1 cm].
    """
    ax = rng.normal(size=(n, 3))
    ax /= np.linalg.norm(ax, axis=1, keepdims=True)
    kind = rng.integers(0, 3, n)
    ang = np.where(
        kind == 0,
        np.abs(rng.normal(0, np.deg2rad(5), n)),
        np.where(kind == 1, np.abs(rng.normal(0, np.deg2rad(30), n)), rng.uniform(0, np.pi, n)),
    )
    s = np.exp(rng.uniform(np.log(0.002), np.log(0.3 * diameter + 0.01), n))
    dt = rng.normal(size=(n, 3)) * s[:, None]
    ang[0] = np.deg2rad(0.5)
    dt[0] = rng.normal(size=3) * 0.001 / np.sqrt(3)
    T = np.repeat(T_gt[None], n, axis=0).copy()
    T[:, :3, :3] = T_gt[:3, :3] @ _axis_angle(ax, ang)
    T[:, :3, 3] += dt
    return T


def axis_rotations(T_gt: np.ndarray, model: ObjectModel, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 4, 4) hard negatives: the ground truth turned about one of the model's principal axes
    through its centroid (half by 90/180/270 deg, half by 15-345 deg), plus 2 deg / 2 mm of noise.

    Why: on a can, box or bottle such a pose fits depth and normals as well as the truth, and
    only the print tells them apart; random perturbations almost never produce one, so the
    scorer learns little colour discrimination from them. On the benchmarks' labelled cans and
    boxes the chosen poses were exactly these turns (high AR_VSD, low AR_MSSD; scorer.md).
    Objects that are really symmetric get ~0 error from ADD-S, as they should.
    """
    pts = model.points.astype(np.float64)
    c = pts.mean(axis=0)
    _, vecs = np.linalg.eigh(np.cov((pts - c).T))
    axes = vecs.T[rng.integers(0, 3, n)]
    discrete = rng.uniform(size=n) < 0.5
    ang = np.where(discrete, np.deg2rad(90.0) * rng.integers(1, 4, n), rng.uniform(np.deg2rad(15), np.deg2rad(345), n))
    R = _axis_angle(axes, ang)
    noise_ax = rng.normal(size=(n, 3))
    noise_ax /= np.linalg.norm(noise_ax, axis=1, keepdims=True)
    R = R @ _axis_angle(noise_ax, np.abs(rng.normal(0, np.deg2rad(2), n)))
    T_obj = np.repeat(np.eye(4)[None], n, axis=0)
    T_obj[:, :3, :3] = R
    T_obj[:, :3, 3] = c - R @ c + rng.normal(size=(n, 3)) * 0.002 / np.sqrt(3)
    return np.asarray(T_gt)[None] @ T_obj


def add_axis_negatives(samples: list[Sample], models: dict[str, ObjectModel], n: int, seed: int) -> int:
    """Append `n` `axis_rotations` (and their errors) to every *training* sample, in place;
    validation samples keep the hypotheses the estimator would give. Returns the count added."""
    rng = np.random.default_rng([seed, 4242])
    added = 0
    for s in samples:
        if s.is_val or n <= 0:
            continue
        m = models[s.obj]
        T = axis_rotations(s.T_gt, m, n, rng)
        s.T_hyps = np.concatenate([s.T_hyps, T.astype(s.T_hyps.dtype)])
        s.errors = np.concatenate([s.errors, adds_or_add_torch(m, T, s.T_gt).astype(s.errors.dtype)])
        added += n
    return added


SCENE_NEGATIVE_KINDS = ("behind", "off_image", "hole", "other", "clutter")
"""The poses a real frame offers that a render of a clean table rarely does (issue 20): the
object pushed behind the observed surface (every point reads as occluded), off the image
(points clamped to the border), over missing depth, on another object, on background clutter."""


def _random_rotations(n: int, rng: np.random.Generator) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    return Rotation.random(n, random_state=int(rng.integers(2**31))).as_matrix()


def scene_negatives(T_gt: np.ndarray, model: ObjectModel, depth: np.ndarray, K: np.ndarray, n: int,
                    rng: np.random.Generator, others: np.ndarray | None = None) -> np.ndarray:
    """(n, 4, 4) hard negatives placed where a real frame misleads a scorer, the kinds of
    `SCENE_NEGATIVE_KINDS` in turn. Each keeps the object's size on screen about right (same
    depth range as the truth), so only *what lies under it* tells it from a right pose.
    `others`: (k, 3) centres of the image's other objects, in the camera frame."""
    h, w = depth.shape
    centre = (np.asarray(T_gt)[:3, :3] @ model.points.mean(axis=0)) + np.asarray(T_gt)[:3, 3]
    z0 = max(float(centre[2]), 0.1)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    d = float(model.diameter)
    holes = np.flatnonzero(depth.ravel() <= 0)
    valid = np.flatnonzero(depth.ravel() > 0)
    R = _random_rotations(n, rng)
    R[::2] = np.asarray(T_gt)[:3, :3]  # half keep the true rotation: the place alone is wrong
    c = np.empty((n, 3))

    def ray(u, v, z):
        return np.array([(u - cx) / fx * z, (v - cy) / fy * z, z])

    for i in range(n):
        kind = SCENE_NEGATIVE_KINDS[i % len(SCENE_NEGATIVE_KINDS)]
        if kind == "hole" and len(holes) == 0:
            kind = "behind"
        if kind == "other" and (others is None or len(others) == 0):
            kind = "clutter"
        if kind == "clutter" and len(valid) == 0:
            kind = "behind"
        if kind == "behind":  # past the surface seen along its ray: all of it hidden
            u, v = fx * centre[0] / z0 + cx, fy * centre[1] / z0 + cy
            seen = depth[int(v), int(u)] if 0 <= u < w and 0 <= v < h else 0.0
            z = max(z0, float(seen)) + d / 2 + rng.uniform(0.05, 2.0) * d
            c[i] = centre * z / z0
        elif kind == "off_image":
            side = rng.integers(4)
            out = rng.uniform(-0.15, 0.05)
            u = (out if side == 0 else 1 - out) * w if side < 2 else rng.uniform(0, w)
            v = (out if side == 2 else 1 - out) * h if side >= 2 else rng.uniform(0, h)
            c[i] = ray(u, v, z0 * rng.uniform(0.8, 1.25))
        elif kind == "hole":
            k = holes[rng.integers(len(holes))]
            c[i] = ray(k % w, k // w, z0 * rng.uniform(0.8, 1.25))
        elif kind == "other":
            c[i] = others[rng.integers(len(others))] + rng.normal(size=3) * 0.1 * d
        else:
            k = valid[rng.integers(len(valid))]
            p = ray(k % w, k // w, float(depth.ravel()[k]))
            c[i] = p + p / np.linalg.norm(p) * d / 3
    T = np.repeat(np.eye(4)[None], n, axis=0)
    T[:, :3, :3] = R
    T[:, :3, 3] = c - R @ model.points.mean(axis=0)
    return T


def add_scene_negatives(samples: list[Sample], models: dict[str, ObjectModel], n: int, seed: int) -> int:
    """Append `n` `scene_negatives` (and their errors) to every *training* sample, in place,
    with the other objects of the same image as the "other" places. Returns the count added."""
    if n <= 0:
        return 0
    rng = np.random.default_rng([seed, 2020])
    centres: dict[tuple, list[tuple[str, np.ndarray]]] = {}

    def image_of(s: Sample) -> tuple:  # image keys repeat across datasets; the depth tells them apart
        return s.image_key, hash(np.ascontiguousarray(s.depth[::16, ::16]).tobytes())

    for s in samples:
        m = models[s.obj]
        centres.setdefault(image_of(s), []).append((s.obj, s.T_gt[:3, :3] @ m.points.mean(axis=0) + s.T_gt[:3, 3]))
    added = 0
    for s in samples:
        if s.is_val:
            continue
        m = models[s.obj]
        others = np.array([c for o, c in centres[image_of(s)] if o != s.obj]).reshape(-1, 3)
        T = scene_negatives(s.T_gt, m, s.depth, s.K, n, rng, others)
        s.T_hyps = np.concatenate([s.T_hyps, T.astype(s.T_hyps.dtype)])
        s.errors = np.concatenate([s.errors, adds_or_add_torch(m, T, s.T_gt).astype(s.errors.dtype)])
        added += n
    return added


@dataclass
class Sample:
    """One (image, object) training sample as cached on disk."""

    rgb: np.ndarray
    depth: np.ndarray
    K: np.ndarray
    T_hyps: np.ndarray
    errors: np.ndarray
    T_gt: np.ndarray
    obj: str
    point_idx: np.ndarray
    image_key: str
    is_val: bool


def save_object(name: str, m: ObjectModel, folder: Path) -> None:
    buf = io.BytesIO()
    np.savez(
        buf,
        points=m.points,
        normals=m.normals,
        colors=m.colors,
        diameter=m.diameter,
        sym_discrete=m.symmetries.discrete,
        sym_axes=m.symmetries.continuous_axes,
        sym_offsets=m.symmetries.continuous_offsets,
        has_color=m.has_color,
    )
    atomic_write_bytes(folder / "objects" / f"{name}.npz", buf.getvalue())


def load_objects(folder: Path) -> dict[str, ObjectModel]:
    out = {}
    for p in sorted((folder / "objects").glob("*.npz")):
        z = np.load(p)
        out[p.stem] = ObjectModel(
            p.stem,
            z["points"],
            z["normals"],
            z["colors"],
            float(z["diameter"]),
            symmetries=Symmetries(z["sym_discrete"], z["sym_axes"], z["sym_offsets"]),
            has_color=bool(z["has_color"]),
        )
    return out


def save_sample(s: Sample, folder: Path, index: int) -> None:
    buf = io.BytesIO()
    np.savez_compressed(
        buf,
        rgb=s.rgb,
        depth=s.depth,
        K=s.K,
        T_hyps=s.T_hyps,
        errors=s.errors,
        T_gt=s.T_gt,
        obj=s.obj,
        point_idx=s.point_idx,
        image_key=s.image_key,
        is_val=s.is_val,
    )
    atomic_write_bytes(folder / "samples" / f"{index:06d}.npz", buf.getvalue())


def load_samples(folder: Path) -> list[Sample]:
    out = []
    for p in sorted((folder / "samples").glob("*.npz")):
        z = np.load(p)
        out.append(
            Sample(
                z["rgb"],
                z["depth"],
                z["K"],
                z["T_hyps"],
                z["errors"],
                z["T_gt"],
                str(z["obj"]),
                z["point_idx"],
                str(z["image_key"]),
                bool(z["is_val"]),
            )
        )
    return out


def cache_folders(path: Path) -> list[Path]:
    """The folders holding a sample cache's samples: the cache itself, or the parts that
    `build_bop_cache` wrote over several workers."""
    path = Path(path)
    if (path / "parts.json").is_file():
        return [path / p for p in json.loads((path / "parts.json").read_text())["parts"]]
    if (path / "cache.json").is_file():
        return [path]
    raise AppError(f"{path} is not a sample cache (no cache.json); give the cache folders `train` wrote")
