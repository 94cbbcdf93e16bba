"""The per-frame scene: one RGB-D frame and what the stages derive from it, each computed once.

Generators, raters and refiners of every object in a frame look at the same depth image: the
same back-projected points, normal images, support plane and observation tables. A `Scene`
holds the frame and memoises each derived array under the parameters it was made with, so a
stage that asks for the same thing again (another stage, another object, the top-k re-rating)
gets the very same array, and a stage that asks with other parameters gets its own: sharing
never changes a number. It reads like the frame (`rgb`, `depth`, `K`, `camera`, ids,
`check_depth`), so any stage that takes a frame takes a scene.

The objects of a frame may be estimated on several threads at once
(`app.estimation.scene_estimate`): each derived part is built under its own lock, so it is
built once, by the first thread that asks, while the others wait for it.
"""

from __future__ import annotations

import threading
from typing import Callable, Hashable, TypeVar

import numpy as np

from app.core.types import CameraIntrinsics, RGBDFrame
from app.geometry.depth import depth_to_points, normals_from_depth

T = TypeVar("T")


class Scene:
    """An RGB-D frame with its derived data memoised (see the module docstring)."""

    def __init__(self, frame: RGBDFrame):
        if isinstance(frame, Scene):
            raise TypeError("Scene.of(scene) returns the scene itself; Scene(scene) is a mistake")
        self.frame = frame
        self._memo: dict[Hashable, object] = {}
        self._locks: dict[Hashable, threading.Lock] = {}
        self._guard = threading.Lock()

    @classmethod
    def of(cls, frame: RGBDFrame | Scene) -> Scene:
        """The scene of `frame` (a scene is its own)."""
        return frame if isinstance(frame, Scene) else cls(frame)

    # the frame's own fields
    @property
    def rgb(self) -> np.ndarray:
        return self.frame.rgb

    @property
    def depth(self) -> np.ndarray:
        return self.frame.depth

    @property
    def camera(self) -> CameraIntrinsics:
        return self.frame.camera

    @property
    def K(self) -> np.ndarray:
        return self.frame.K

    @property
    def scene_id(self) -> int:
        return self.frame.scene_id

    @property
    def im_id(self) -> int:
        return self.frame.im_id

    def check_depth(self) -> None:
        self.memo("checked", lambda: self.frame.check_depth() or True)

    # derived data
    def memo(self, key: Hashable, build: Callable[[], T]) -> T:
        """`build()` the first time `key` is asked for, the same object after. A stage keys its
        own tables by its name and every parameter they depend on. Thread-safe: one build per key
        (a build may ask for other keys, never for its own)."""
        if key in self._memo:
            return self._memo[key]  # type: ignore[return-value]
        with self._guard:
            lock = self._locks.setdefault(key, threading.Lock())
        with lock:
            if key not in self._memo:
                self._memo[key] = build()
        return self._memo[key]  # type: ignore[return-value]

    def normals(self, step: int, one_sided: bool = False) -> np.ndarray:
        """(H, W, 3) float32 camera-facing normals (`normals_from_depth` at `step` pixels)."""
        key = ("normals", step) if not one_sided else ("normals", step, "one_sided")
        return self.memo(key, lambda: _frozen(normals_from_depth(self.depth, self.K, step=step, one_sided=one_sided)))

    def points(self, stride: int) -> tuple[np.ndarray, np.ndarray]:
        """(points (N, 3) float32, pixels (N, 2) [u, v]) of every `stride`-th valid pixel."""
        return self.memo(("points", stride), lambda: _frozen(*depth_to_points(self.depth, self.K, stride=stride)))


def _frozen(*arrays: np.ndarray):
    """The arrays made read-only: a shared array written by one stage would change another's input."""
    for a in arrays:
        a.setflags(write=False)
    return arrays[0] if len(arrays) == 1 else arrays
