#!/usr/bin/env python
"""Scan-to-grasp demo (work in progress: runs the stages that exist today and says which don't)."""

from __future__ import annotations

import importlib
import sys
import time

STAGES = [
    ("simulated world", "app.sim.synth"),
    ("scanning", "reconstruction.scan"),
    ("registration", "app.library.register"),
    ("hypotheses", "app.hypotheses.ppf"),
    ("scorer", "app.scoring.network"),
    ("grasping", "grasping.trials"),
    ("viewers", "app.viewers.viser_page"),
]


def main() -> int:
    import numpy as np
    import trimesh

    from app.core.types import CameraIntrinsics
    from app.geometry.raycast import TexturedRenderer
    from app.geometry.transforms import look_at, invert_T

    t0 = time.time()
    mesh = trimesh.creation.box((0.08, 0.06, 0.1))
    mesh.visual.vertex_colors = np.tile([200, 60, 40, 255], (len(mesh.vertices), 1))
    cam = CameraIntrinsics.from_fov(320, 240, 45)
    T_cam_obj = invert_T(look_at([0.3, -0.3, 0.4], [0, 0, 0]))
    rgb, depth, _, _ = TexturedRenderer(mesh).render(cam.K, cam.width, cam.height, T_cam_obj)
    print(f"rendered a 320x240 RGB-D view of a box: {(depth > 0).sum()} object pixels, "
          f"median depth {np.median(depth[depth > 0]):.3f} m ({time.time() - t0:.2f} s)")
    missing = []
    for name, module in STAGES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError:
            missing.append(name)
    if missing:
        print("not built yet: " + ", ".join(missing))
    return 0


if __name__ == "__main__":
    sys.exit(main())
