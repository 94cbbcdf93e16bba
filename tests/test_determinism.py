"""A pose does not depend on the run or on the machine's thread count.

Open3D's threaded ICP and RANSAC plane gave last-bit differences from call to call (17 distinct
ICP poses in 20 calls) and a different plane per thread count; `app.geometry.threads` runs them
on one thread.
"""

import numpy as np
import open3d as o3d
from _objects import box_on_plane

from app.hypotheses.icp import refine_pose
from app.hypotheses.plane import find_plane


def test_icp_gives_the_same_bits_every_call():
    frame, model, T = box_on_plane()
    T0 = T.copy()
    T0[:3, 3] += 0.003
    poses = {refine_pose(frame, model, T0).T_cam_obj.tobytes() for _ in range(30)}
    assert len(poses) == 1


def test_the_plane_is_the_same_whatever_the_thread_limit_outside():
    rng = np.random.default_rng(0)
    table = np.c_[rng.uniform(-1, 1, (20000, 2)), rng.normal(0, 0.003, 20000)]
    pts = np.r_[table, rng.uniform(-1, 1, (8000, 3))]
    before = o3d.utility.get_max_threads()
    planes = []
    try:
        for n in (1, 2):
            o3d.utility.set_max_threads(n)
            planes.append(find_plane(pts, 0.01, 7).tobytes())
            assert o3d.utility.get_max_threads() == n  # the limit outside is given back
    finally:
        o3d.utility.set_max_threads(before)
    assert len(set(planes)) == 1
