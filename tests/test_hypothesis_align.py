"""Batched projective alignment of hypotheses (app.hypotheses.align)."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from app.core.types import CameraIntrinsics
from app.geometry.depth import normals_from_depth
from app.geometry.raycast import MeshRaycaster
from app.geometry.transforms import make_T
from app.hypotheses.align import align_hypotheses


def _scene():
    """An L-shaped block (no symmetry) seen from 0.5 m, its depth and normals, and model points."""
    mesh = trimesh.util.concatenate([trimesh.creation.box((0.08, 0.03, 0.05)),
                                     trimesh.creation.box((0.03, 0.06, 0.05)).apply_translation([0.025, 0.045, 0.0])])
    cam = CameraIntrinsics.from_fov(320, 240, 45)
    T_gt = make_T(Rotation.from_euler("xyz", [30, -20, 15], degrees=True).as_matrix(), [0.01, -0.02, 0.5])
    depth = MeshRaycaster.from_trimesh(mesh).render_depth(cam.K, 320, 240, T_gt)
    pts, face = trimesh.sample.sample_surface_even(mesh, 800, seed=0)
    return depth, cam.K, normals_from_depth(depth, cam.K, step=5), pts, mesh.face_normals[face], T_gt


def test_perturbed_hypotheses_move_onto_the_surface_and_wrong_ones_stay_away():
    depth, K, nrm, pts, pn, T_gt = _scene()
    rng = np.random.default_rng(0)
    n = 40
    T = np.repeat(T_gt[None], n, axis=0)
    dR = Rotation.from_rotvec(rng.normal(size=(n, 3)) * np.deg2rad(3)).as_matrix()
    T[:, :3, :3] = T_gt[:3, :3] @ dR
    T[:, :3, 3] += rng.normal(size=(n, 3)) * 0.004
    add = lambda Ts: np.linalg.norm(  # noqa: E731
        np.einsum("mij,nj->mni", Ts[:, :3, :3], pts) + Ts[:, None, :3, 3] - (pts @ T_gt[:3, :3].T + T_gt[:3, 3]), axis=-1
    ).mean(1)
    before = add(T)
    after = add(align_hypotheses(depth, K, nrm, pts, pn, T))
    assert np.median(after) < 0.4 * np.median(before), (np.median(before), np.median(after))
    assert (after < before).mean() > 0.9
    # a pose 10 cm beside the object has nothing to pair with and stays where it is
    far = T_gt.copy()
    far[0, 3] += 0.10
    assert np.allclose(align_hypotheses(depth, K, nrm, pts, pn, far[None])[0], far)
    # no iterations: unchanged; no hypotheses: empty
    assert np.allclose(align_hypotheses(depth, K, nrm, pts, pn, T, iterations=0), T)
    assert align_hypotheses(depth, K, nrm, pts, pn, np.zeros((0, 4, 4))).shape == (0, 4, 4)


def test_training_samples_are_aligned_and_their_errors_recomputed():
    from app.core.types import ObjectModel
    from app.geometry.pose_error import adds_or_add_torch as pose_errors
    from app.scoring.samples import Sample
    from app.studies.training_data import align_samples

    depth, K, _, pts, pn, T_gt = _scene()
    m = ObjectModel("L", pts.astype(np.float32), pn.astype(np.float32), np.full_like(pts, 0.5, dtype=np.float32), 0.1)
    rng = np.random.default_rng(1)
    T = np.repeat(T_gt[None], 10, axis=0)
    T[:, :3, 3] += rng.normal(size=(10, 3)) * 0.004
    s = Sample(np.zeros((*depth.shape, 3), np.uint8), depth, K, T, pose_errors(m, T, T_gt).astype(np.float32), T_gt, "L",
               np.arange(len(pts)), "k", False)
    before = s.errors.copy()
    assert align_samples([s], {"L": m}, 3) == 10
    assert np.median(s.errors) < 0.5 * np.median(before)
    assert np.allclose(s.errors, pose_errors(m, s.T_hyps, T_gt), atol=1e-6)


def test_a_step_the_pairs_leave_free_is_not_taken(monkeypatch):
    """A thin cylinder (a marker) laid on a noisy table at 1.2 m: its pairs constrain almost
    nothing, and the unguarded solve sent poses metres away (the real frames' hypotheses went
    behind the camera). Guarded, no model point moves farther than two pairing distances per
    iteration."""
    import app.hypotheses.align as align

    rng = np.random.default_rng(0)
    w, h = 160, 120
    K = CameraIntrinsics.from_fov(w, h, 60.0).K
    vv = np.mgrid[0:h, 0:w][0]
    depth = (1.2 + 0.4 * (vv - h / 2) / h + rng.normal(0, 0.004, (h, w))).astype(np.float32)
    normals = normals_from_depth(depth, K, step=5)
    a, z = rng.uniform(0, 2 * np.pi, 400), rng.uniform(-0.06, 0.06, 400)
    pts = np.column_stack([0.008 * np.cos(a), 0.008 * np.sin(a), z])
    pn = np.column_stack([np.cos(a), np.sin(a), np.zeros_like(a)])
    T = np.tile(np.eye(4), (300, 1, 1))
    T[:, :3, :3] = Rotation.random(300, random_state=1).as_matrix()
    uv = rng.uniform([20, 20], [w - 20, h - 20], (300, 2))
    zc = 1.2 + 0.4 * (uv[:, 1] - h / 2) / h - 0.005
    T[:, :3, 3] = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0] * zc, (uv[:, 1] - K[1, 2]) / K[1, 1] * zc, zc])

    def farthest_move(T1):
        d = np.einsum("mij,nj->mni", T1[:, :3, :3] - T[:, :3, :3], pts) + (T1[:, :3, 3] - T[:, :3, 3])[:, None]
        return np.linalg.norm(d, axis=2).max(1)

    bound = align.MAX_STEP_PAIRINGS * sum(align.TOLERANCES)
    assert farthest_move(align_hypotheses(depth, K, normals, pts, pn, T, 3)).max() <= bound + 1e-9
    monkeypatch.setattr(align, "MAX_STEP_PAIRINGS", np.inf)
    assert (farthest_move(align_hypotheses(depth, K, normals, pts, pn, T, 3)) > 1.0).sum() > 100
