"""A pose does not depend on the run or on the machine's thread count.

Open3D's threaded ICP and RANSAC plane gave last-bit differences from call to call (17 distinct
ICP poses in 20 calls) and a different plane per thread count; `app.geometry.threads` runs them
on one thread. The objects of a frame run on threads (`estimate_scene`): no result may depend
on which thread ran first, nor on torch's thread count.
"""

from concurrent.futures import ThreadPoolExecutor

import numpy as np
import open3d as o3d
from _objects import box_on_plane
from scipy.spatial.transform import Rotation

from app.hypotheses.icp import refine_pose
from app.hypotheses.plane import find_plane
from reconstruction.align import PartialScanAligner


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


def test_planes_fitted_on_several_threads_at_once_are_the_ones_fitted_alone():
    # the objects of a frame run on threads (estimate_scene); Open3D's random stream is global,
    # so a seed set by one thread was consumed by another's RANSAC (a different plane)
    rng = np.random.default_rng(1)
    table = np.c_[rng.uniform(-1, 1, (6000, 2)), rng.normal(0, 0.003, 6000)]
    pts = np.r_[table, rng.uniform(-1, 1, (3000, 3))]
    seeds = list(range(8)) * 3
    alone = {s: find_plane(pts, 0.01, s).tobytes() for s in set(seeds)}
    with ThreadPoolExecutor(8) as ex:
        together = list(ex.map(lambda s: find_plane(pts, 0.01, s).tobytes(), seeds))
    assert [alone[s] for s in seeds] == together


def _two_partial_surfaces():
    """Two overlapping halves of a noisy ellipsoid, the second turned and moved."""
    rng = np.random.default_rng(2)
    d = rng.normal(size=(6000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = d * [0.03, 0.02, 0.05]
    nrm = d / np.array([0.03, 0.02, 0.05]) ** 2
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    pts = pts + rng.normal(0, 3e-4, pts.shape)
    a, b = pts[:, 0] > -0.01, pts[:, 0] < 0.01
    R = Rotation.from_euler("xyz", [20, 150, -40], degrees=True).as_matrix()
    return pts[b] @ R.T + 0.01, nrm[b] @ R.T, pts[a], nrm[a]


def test_a_scans_pass_alignment_is_the_same_beside_other_alignments():
    # Open3D's feature RANSAC, threaded and seeded through its global stream, gave the demo's
    # second pass another alignment (another scanned duck) on a loaded machine
    aligner = PartialScanAligner(*_two_partial_surfaces())
    seeds = list(range(4)) * 3
    alone = {s: aligner.ransac(s).T.tobytes() for s in set(seeds)}
    with ThreadPoolExecutor(4) as ex:
        together = list(ex.map(lambda s: aligner.ransac(s).T.tobytes(), seeds))
    assert [alone[s] for s in seeds] == together


def test_fast_scores_do_not_depend_on_the_torch_thread_count():
    # estimate_scene runs torch on one thread per object; the fast path split its hypotheses
    # into as many parts as threads, and a part's shape changed the scores' last bits
    import torch

    from app.scoring.weights import load_scorer

    net = load_scorer()
    rng = np.random.default_rng(0)
    pts = rng.normal(size=(500, 3)).astype(np.float32)
    x = torch.as_tensor(rng.normal(size=(300, 500, net.in_channels)).astype(np.float32))
    poses = np.tile(np.eye(4), (300, 1, 1))
    poses[:, :3, :3] = Rotation.random(300, random_state=0).as_matrix()
    before = torch.get_num_threads()
    try:
        scores = []
        for n in (1, 2, 3):
            torch.set_num_threads(n)
            scores.append(net.score(x, model_points=pts, poses=poses).numpy().tobytes())
    finally:
        torch.set_num_threads(before)
    assert len(set(scores)) == 1
