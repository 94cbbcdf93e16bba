"""Every object of one frame in one call: the frame's work done once, the objects on both cores.

A robot asks for every known object in a frame. The `Scene` holds what all objects share
(back-projection, normals, the PPF scene cloud and its plane, the observation tables, the
support plane), each built once by the first object that needs it; the per-object stages
(voting, clustering, rating, ICP) then run on `threads` Python threads. numpy, scipy, torch and
Open3D release the GIL inside their kernels, so two threads use both cores; torch runs one
intra-op thread meanwhile, so the two threads do not fight over the cores; an object's own
stages split only onto a core left idle (`app.core.cores`). Every object's pose
is the one its own `estimate_pose` gives (tests/test_scene.py): the threads only
change when the work is done.
"""

from __future__ import annotations

from typing import Callable, Sequence, TypeVar

from app.core.cores import spread
from app.core.types import PoseEstimate, RGBDFrame
from app.estimation.config import DEFAULT_METHOD, EstimatorConfig
from app.estimation.estimator import Estimator
from app.estimation.stages import Generator
from app.geometry.scene import Scene
from app.scoring.threads import single_threaded_ops

T = TypeVar("T")
R = TypeVar("R")


def for_each_object(items: Sequence[T], work: Callable[[T], R], threads: int, cost: Callable[[T], float] | None = None
                    ) -> list[R]:
    """[work(x) for x in items] in order, on up to `threads` threads (torch single-threaded
    meanwhile; `app.core.cores.spread`), the items of highest `cost` first (a long one last
    would run alone). An exception in one item is raised here, after the running ones finish."""
    if min(int(threads), len(items)) <= 1:
        return spread(items, work, 1)
    order = None if cost is None else sorted(range(len(items)), key=lambda i: -cost(items[i]))
    with single_threaded_ops():
        return spread(items, work, threads, order)


def object_cost(obj) -> float:
    """A library object's expected share of a frame's time: PPF's pairs, most of it, grow as
    1 / diameter^2 (the scene is sampled at a step relative to the diameter)."""
    diameter = getattr(getattr(obj, "model", None), "diameter", None)
    return 0.0 if diameter is None else 1.0 / max(float(diameter), 1e-3) ** 2


def estimate_scene(frame: RGBDFrame | Scene, objects: Sequence, method: str = DEFAULT_METHOD, scorer=None,
                   config: EstimatorConfig | None = None, generator: Generator | None = None,
                   threads: int | None = None, gt_T_cam_obj: dict | None = None) -> dict[str, PoseEstimate | None]:
    """Every object of `objects` (library objects) in one frame: name -> its estimate (None: no
    hypothesis at all; an estimate that is not `found`: not here). `threads`: objects estimated
    at once (default `config.threads`); `gt_T_cam_obj`: name -> ground truth (the oracle)."""
    est = Estimator(method, config, scorer, generator)
    scene = Scene.of(frame)
    scene.check_depth()
    n = est.config.threads if threads is None else threads
    gt = gt_T_cam_obj or {}
    return dict(zip((o.name for o in objects),
                    for_each_object(list(objects), lambda o: est(scene, o, gt.get(o.name)), n, object_cost),
                    strict=True))
