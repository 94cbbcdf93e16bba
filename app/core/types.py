"""Plain data that crosses stage boundaries.

Conventions (see docs/conventions in README): metres and radians; OpenCV camera frame (x right,
y down, z forward); poses are 4x4 float64 named for what they map (`T_cam_obj` maps object
coordinates into the camera frame); RGB uint8 HxWx3; depth float32 metres HxW, 0 = missing.
Shapes are checked once in `__post_init__` so a bad array fails where it is made.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from app.core.errors import AppError

# Hypothesis sources, stored as small ints so they batch into arrays.
SOURCE_PPF = 0
SOURCE_SIFT = 1
SOURCE_OTHER = 2
SOURCE_NAMES = {SOURCE_PPF: "ppf", SOURCE_SIFT: "sift", SOURCE_OTHER: "other"}


def _check_shape(name: str, arr: np.ndarray, shape: tuple) -> None:
    """`shape` uses None for a free dimension."""
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        raise ValueError(f"{name} must have shape {shape} (None = any), got {arr.shape}")


@dataclass(frozen=True)
class CameraIntrinsics:
    """Pinhole intrinsics of an undistorted image."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @property
    def K(self) -> np.ndarray:
        """3x3 intrinsic matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @classmethod
    def from_K(cls, K: np.ndarray, width: int, height: int) -> "CameraIntrinsics":
        K = np.asarray(K, dtype=np.float64).reshape(3, 3)
        return cls(float(K[0, 0]), float(K[1, 1]), float(K[0, 2]), float(K[1, 2]), int(width), int(height))

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float) -> "CameraIntrinsics":
        """Square pixels, principal point at the centre, vertical field of view in degrees."""
        f = 0.5 * height / np.tan(np.deg2rad(fov_y_deg) / 2.0)
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0, int(width), int(height))

    def scaled(self, factor: float) -> "CameraIntrinsics":
        """Intrinsics of the image resized by `factor` (pixel-centre convention)."""
        return CameraIntrinsics(
            self.fx * factor,
            self.fy * factor,
            (self.cx + 0.5) * factor - 0.5,
            (self.cy + 0.5) * factor - 0.5,
            int(round(self.width * factor)),
            int(round(self.height * factor)),
        )


@dataclass(frozen=True)
class RGBDFrame:
    """One registered RGB-D observation."""

    rgb: np.ndarray
    """(H, W, 3) uint8."""
    depth: np.ndarray
    """(H, W) float32 metres, 0 where missing."""
    camera: CameraIntrinsics
    scene_id: int = 0
    im_id: int = 0

    def __post_init__(self) -> None:
        _check_shape("rgb", self.rgb, (self.camera.height, self.camera.width, 3))
        _check_shape("depth", self.depth, (self.camera.height, self.camera.width))
        if self.rgb.dtype != np.uint8:
            raise ValueError(f"rgb must be uint8, got {self.rgb.dtype}")
        if self.depth.dtype != np.float32:
            raise ValueError(f"depth must be float32 metres, got {self.depth.dtype}")

    @property
    def K(self) -> np.ndarray:
        return self.camera.K

    def check_depth(self) -> None:
        """Raise a user error when the depth is empty or clearly not in metres."""
        valid = self.depth[self.depth > 0]
        if valid.size == 0:
            raise AppError(
                f"scene {self.scene_id} image {self.im_id}: the depth image has no valid pixels; "
                "check the depth file and its depth_scale"
            )
        med = float(np.median(valid))
        if not 0.05 < med < 20.0:
            raise AppError(
                f"scene {self.scene_id} image {self.im_id}: median depth {med:.3g} m is implausible; "
                "depth must be metres (BOP: depth x depth_scale = mm), check depth_scale"
            )


@dataclass(frozen=True)
class Symmetries:
    """Object symmetries as a finite set of 4x4 transforms in the object frame (identity first).

    Continuous symmetries are discretised (BOP toolkit: max 0.01 rad steps) by the metrics, which
    keep the raw BOP description too.
    """

    discrete: np.ndarray = field(default_factory=lambda: np.zeros((0, 4, 4)))
    """(D, 4, 4) BOP `symmetries_discrete`, metres."""
    continuous_axes: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(C, 3) axes of BOP `symmetries_continuous`."""
    continuous_offsets: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(C, 3) offsets (metres) of BOP `symmetries_continuous`."""

    def __post_init__(self) -> None:
        _check_shape("discrete", self.discrete, (None, 4, 4))
        _check_shape("continuous_axes", self.continuous_axes, (None, 3))
        _check_shape("continuous_offsets", self.continuous_offsets, (None, 3))

    @property
    def is_symmetric(self) -> bool:
        return len(self.discrete) > 0 or len(self.continuous_axes) > 0


@dataclass(frozen=True)
class Grasp:
    """One grasp in the object frame (Franka hand: approach along +z, fingers along +-x)."""

    T_obj_grasp: np.ndarray
    """(4, 4) gripper pose in the object frame, metres."""
    width: float
    """Opening width in metres."""
    quality: float
    """In [0, 1], higher is better."""

    def __post_init__(self) -> None:
        _check_shape("T_obj_grasp", self.T_obj_grasp, (4, 4))


@dataclass(frozen=True)
class ObjectModel:
    """What the estimator knows of one registered object.

    Stage-specific extras (PPF table, SIFT features, grasps) live in the object library folder
    and are loaded by the stage that needs them; they are not bundled here.
    """

    name: str
    points: np.ndarray
    """(N, 3) float32 sampled surface points, object frame, metres."""
    normals: np.ndarray
    """(N, 3) float32 unit outward normals."""
    colors: np.ndarray
    """(N, 3) float32 RGB in [0, 1] (zeros when the mesh has no colour)."""
    diameter: float
    """Largest distance between two mesh vertices, metres."""
    symmetries: Symmetries = field(default_factory=Symmetries)
    mesh_path: str = ""
    """Path of the source mesh (metres, object frame) used for rendering and metrics."""
    has_color: bool = True

    def __post_init__(self) -> None:
        n = self.points.shape[0]
        _check_shape("points", self.points, (n, 3))
        _check_shape("normals", self.normals, (n, 3))
        _check_shape("colors", self.colors, (n, 3))
        if not self.diameter > 0:
            raise ValueError(f"diameter must be positive, got {self.diameter}")


@dataclass(frozen=True)
class PoseHypotheses:
    """A batch of candidate poses of one object in one image."""

    T_cam_obj: np.ndarray
    """(M, 4, 4) float64."""
    scores: np.ndarray
    """(M,) float64 score from the generator (votes / match quality); higher is better."""
    source: np.ndarray
    """(M,) int8, SOURCE_PPF / SOURCE_SIFT / SOURCE_OTHER."""

    def __post_init__(self) -> None:
        m = self.T_cam_obj.shape[0]
        _check_shape("T_cam_obj", self.T_cam_obj, (m, 4, 4))
        _check_shape("scores", self.scores, (m,))
        _check_shape("source", self.source, (m,))

    def __len__(self) -> int:
        return int(self.T_cam_obj.shape[0])

    @classmethod
    def empty(cls) -> "PoseHypotheses":
        return cls(np.zeros((0, 4, 4)), np.zeros(0), np.zeros(0, dtype=np.int8))

    @classmethod
    def concatenate(cls, parts: list["PoseHypotheses"]) -> "PoseHypotheses":
        parts = [p for p in parts if len(p)]
        if not parts:
            return cls.empty()
        return cls(
            np.concatenate([p.T_cam_obj for p in parts]),
            np.concatenate([p.scores for p in parts]),
            np.concatenate([p.source for p in parts]).astype(np.int8),
        )

    def subset(self, idx: np.ndarray) -> "PoseHypotheses":
        return PoseHypotheses(self.T_cam_obj[idx], self.scores[idx], self.source[idx])


@dataclass(frozen=True)
class PoseEstimate:
    """The estimator's answer for one object in one image."""

    obj_name: str
    T_cam_obj: np.ndarray
    """(4, 4) refined pose."""
    score: float
    """Score of the chosen hypothesis (scorer units; higher is better)."""
    hypotheses: PoseHypotheses
    """All rated hypotheses (before refinement)."""
    hypothesis_scores: np.ndarray
    """(M,) the rating of each hypothesis by the scorer."""
    chosen_index: int
    timings_s: dict[str, float] = field(default_factory=dict)
    """Stage name -> seconds (e.g. ppf, sift, features, scoring, icp)."""
    confidence: float | None = None
    """Calibrated probability that the pose is right (MSSD < 0.1 d; `app.estimation.confidence`);
    None where the rater has no calibration."""
    found: bool = True
    """confidence >= the estimator's min_confidence (True where there is no confidence): False
    says "not here", and no one should act on the pose."""
    evidence: dict[str, float] = field(default_factory=dict)
    """The calibration's inputs for this pose (`app.estimation.confidence.FEATURES`)."""

    def __post_init__(self) -> None:
        _check_shape("T_cam_obj", self.T_cam_obj, (4, 4))
        _check_shape("hypothesis_scores", self.hypothesis_scores, (len(self.hypotheses),))


def replace(obj, **changes):
    """`dataclasses.replace`, re-exported so callers need one import."""
    return dataclasses.replace(obj, **changes)
