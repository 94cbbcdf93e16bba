"""The Panda in PyBullet: frame convention, a box grasped and lifted, unreachable and infeasible."""

from __future__ import annotations

import dataclasses

import numpy as np
import pybullet as p
import pytest
import trimesh

from grasping.annotate import annotate_grasps
from grasping.execute import plan_grasp, rehearse_grasp
from grasping.panda import Panda, pq_to_pose

TABLE_TOP = 0.7


def box_scene(extents, xy, yaw=0.0):
    """Table (top at 0.7 m), the Panda at its edge, one box on the table; returns ids and poses."""
    cid = p.connect(p.DIRECT)
    p.setGravity(0, 0, -9.81, physicsClientId=cid)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.6, 0.6, TABLE_TOP / 2], physicsClientId=cid)
    table = p.createMultiBody(0, col, basePosition=[0.2, 0, TABLE_TOP / 2], physicsClientId=cid)
    ext = np.asarray(extents, dtype=float)
    col = p.createCollisionShape(p.GEOM_BOX, halfExtents=list(ext / 2), physicsClientId=cid)
    box = p.createMultiBody(
        0.2,
        col,
        basePosition=[xy[0], xy[1], TABLE_TOP + ext[2] / 2],
        baseOrientation=p.getQuaternionFromEuler([0, 0, yaw]),
        physicsClientId=cid,
    )
    p.changeDynamics(box, -1, lateralFriction=1.0, physicsClientId=cid)
    T_world_base = np.eye(4)
    T_world_base[:3, 3] = [-0.5, 0.0, TABLE_TOP]
    panda = Panda(cid, T_world_base)
    for _ in range(30):
        p.stepSimulation(physicsClientId=cid)
    T_world_box = pq_to_pose(*p.getBasePositionAndOrientation(box, physicsClientId=cid))
    return cid, panda, table, box, T_world_box


@pytest.fixture(scope="module")
def box_grasps():
    return annotate_grasps(trimesh.creation.box((0.04, 0.06, 0.07)), seed=0)


def test_grasp_frame_matches_the_fingers(box_grasps):
    cid, panda, table, box, T_box = box_scene((0.04, 0.06, 0.07), (0.1, 0.0))
    try:
        down = [-(T_box @ g.T_obj_grasp)[2, 2] for g in box_grasps]
        T_target = T_box @ box_grasps[int(np.argmax(down))].T_obj_grasp  # a top-down grasp
        q, pos_err, rot_err = panda.ik(T_target)
        assert pos_err < 1e-3 and rot_err < 1.0
        panda.reset(q, opening=0.06)
        fl = np.array(p.getLinkState(panda.body, 9, computeForwardKinematics=True, physicsClientId=cid)[4])
        fr = np.array(p.getLinkState(panda.body, 10, computeForwardKinematics=True, physicsClientId=cid)[4])
        across = (fl - fr) / np.linalg.norm(fl - fr)
        assert abs(across @ T_target[:3, 0]) > 0.99  # fingers slide along the grasp's x axis
        mid = (fl + fr) / 2  # finger frames sit at the finger base, 0.0465 m behind the grasp origin
        assert np.allclose(mid + T_target[:3, 2] * 0.0466, T_target[:3, 3], atol=2e-3)
    finally:
        p.disconnect(cid)


@pytest.mark.parametrize("xy,yaw", [((0.1, 0.0), 0.3), ((0.0, 0.2), 2.0)])
def test_box_on_table_is_grasped_and_lifted(box_grasps, xy, yaw):
    cid, panda, table, box, T_box = box_scene((0.04, 0.06, 0.07), xy, yaw)
    try:
        z0 = T_box[2, 3]
        r = rehearse_grasp(panda, box, T_box, box_grasps, [table])
        assert r.outcome == "success", r
        z1 = p.getBasePositionAndOrientation(box, physicsClientId=cid)[0][2]
        assert z1 - z0 > 0.12  # lifted ~15 cm
        assert r.plan_s + r.exec_s < 5.0
    finally:
        p.disconnect(cid)


def test_object_out_of_reach_is_unreachable_not_failed(box_grasps):
    cid, panda, table, box, T_box = box_scene((0.04, 0.06, 0.07), (0.7, 0.0))  # 1.2 m from the base
    try:
        r = rehearse_grasp(panda, box, T_box, box_grasps, [table])
        assert r.outcome == "unreachable" and not r.success
        far = T_box.copy()
        far[:3, 3] = [25.0, -40.0, 3.0]  # a pose far outside the workspace: same answer, no crash
        assert rehearse_grasp(panda, box, far, box_grasps, [table]).outcome == "unreachable"
        # planning leaves the true object where it was
        assert np.allclose(
            pq_to_pose(*p.getBasePositionAndOrientation(box, physicsClientId=cid))[:3, 3], T_box[:3, 3], atol=1e-6
        )
    finally:
        p.disconnect(cid)


def test_object_without_feasible_grasp_is_reported(box_grasps):
    cid, panda, table, box, T_box = box_scene((0.04, 0.06, 0.07), (0.1, 0.0))
    try:
        r = plan_grasp(panda, box, T_box, [], [table])
        assert r.plan is None and r.outcome == "no_feasible_grasp" and "no grasp" in r.message
        # grasps that only approach from below the table top: all collide or are filtered
        below = T_box.copy()
        below[2, 3] = TABLE_TOP - 0.2
        r = plan_grasp(panda, box, below, box_grasps, [table])
        assert r.plan is None and r.outcome in ("no_feasible_grasp", "unreachable")
    finally:
        p.disconnect(cid)


def test_low_object_against_a_taller_neighbour_is_grasped_with_the_shallower_fallback():
    """A 4 cm high bar with a 7 cm wall beside it: every regular top-down grasp puts the 21 cm
    wide palm onto the wall; the shallower fallback (contacts nearer the fingertips) clears it.
    Regression for the duck-in-clutter failures (scenes 0, 5, 9 of the GT trials)."""
    from grasping.execute import PlanConfig

    ext = (0.05, 0.14, 0.04)
    grasps = annotate_grasps(trimesh.creation.box(ext), seed=0)
    for shallower, expect in ((0.0, "no_feasible_grasp"), (PlanConfig().shallower, "success")):
        cid, panda, table, bar, T_bar = box_scene(ext, (0.1, 0.0))
        try:
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.01, 0.15, 0.035], physicsClientId=cid)
            wall = p.createMultiBody(0, col, basePosition=[0.1 + 0.025 + 0.045, 0.0, TABLE_TOP + 0.035],
                                     physicsClientId=cid)
            pts = trimesh.sample.sample_surface_even(trimesh.creation.box(ext), 1500, seed=0)[0]
            pts = pts @ T_bar[:3, :3].T + T_bar[:3, 3]  # the target's shape, as the trials pass it
            r = rehearse_grasp(panda, bar, T_bar, grasps, [table, wall], PlanConfig(shallower=shallower),
                               target_points=pts)
            assert r.outcome == expect, (shallower, r)
        finally:
            p.disconnect(cid)


def test_fingers_may_nudge_a_loose_neighbour_but_not_a_fixed_one():
    """A 5 cm wide bar with a second bar 1.7 cm beside it: the open finger (1 cm clearance,
    2.1 cm thick) would press ~4 mm into the neighbour. Loose, it is nudged aside and the bar
    is lifted; declared fixed, every grasp collides."""
    from grasping.execute import PlanConfig

    ext = (0.05, 0.14, 0.06)
    grasps = annotate_grasps(trimesh.creation.box(ext), seed=0)
    for loose, expect in ((False, "no_feasible_grasp"), (True, "success")):
        cid, panda, table, bar, T_bar = box_scene(ext, (0.1, 0.0))
        try:
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.08, 0.03], physicsClientId=cid)
            nbr = p.createMultiBody(0.2, col, basePosition=[0.1 + 0.025 + 0.017 + 0.02, 0.0, TABLE_TOP + 0.03],
                                    physicsClientId=cid)
            r = rehearse_grasp(panda, bar, T_bar, grasps, [table, nbr], PlanConfig(), movable=[nbr] if loose else [])
            assert r.outcome == expect, (loose, r)
        finally:
            p.disconnect(cid)


def test_the_push_pass_runs_only_when_no_grasp_is_free_and_says_so():
    """The bar of the test above, its loose neighbour 1.7 cm away (the finger presses ~4 mm).
    Where fingers must keep clear of loose neighbours, nothing is free; the push pass
    (`push_penetration`, the demo's duck wedged against a can: seed 1, scene 0) lifts the bar and
    says so; off, or against a fixed neighbour, nothing is planned. Where a grasp is free the
    push pass changes nothing."""
    from grasping.execute import PlanConfig

    ext = (0.05, 0.14, 0.06)
    grasps = annotate_grasps(trimesh.creation.box(ext), seed=0)
    strict = PlanConfig(clutter_penetration=0.003)
    cases = ((dataclasses.replace(strict, push_penetration=0.003), True, "no_feasible_grasp"),
             (strict, False, "no_feasible_grasp"), (strict, True, "success"),
             (PlanConfig(push_penetration=0.0), True, "success"), (PlanConfig(), True, "success"))
    picked = []
    for cfg, loose, expect in cases:
        cid, panda, table, bar, T_bar = box_scene(ext, (0.1, 0.0))
        try:
            col = p.createCollisionShape(p.GEOM_BOX, halfExtents=[0.02, 0.08, 0.03], physicsClientId=cid)
            nbr = p.createMultiBody(0.2, col, basePosition=[0.1 + 0.025 + 0.017 + 0.02, 0.0, TABLE_TOP + 0.03],
                                    physicsClientId=cid)
            r = rehearse_grasp(panda, bar, T_bar, grasps, [table, nbr], cfg, movable=[nbr] if loose else [])
            assert r.outcome == expect, (cfg, loose, r)
            assert ("pushing" in r.message) == (cfg is strict and loose), r.message
            picked.append(r.grasp_index)
        finally:
            p.disconnect(cid)
    assert picked[3] == picked[4]


def test_cloud_check_lets_fingers_nudge_points_but_not_the_palm():
    """The observed-cloud pre-filter follows the PyBullet rule: fingers may press
    `clutter_penetration` into a neighbour's points, the palm keeps its margin."""
    from grasping import hand
    from grasping.execute import PlanConfig, _cloud_free

    cfg = PlanConfig()
    opening = np.array([0.06])
    T = np.eye(4)[None]
    # 4 mm inside the outer face of the +x finger, mid-height: three points (min_hits = 3)
    x_in = 0.03 + hand.FINGER_THICKNESS - 0.004
    finger_pts = np.array([[x_in, 0.0, -0.02], [x_in, 0.002, -0.021], [x_in, -0.002, -0.019]], np.float32)
    assert not _cloud_free(finger_pts, T, opening, cfg.obstacle_margin, 3)[0]
    assert _cloud_free(finger_pts, T, opening, cfg.obstacle_margin, 3, cfg.clutter_penetration)[0]
    # 9 mm inside is more than a nudge
    deep = finger_pts.copy()
    deep[:, 0] = 0.03 + hand.FINGER_THICKNESS - 0.009
    assert not _cloud_free(deep, T, opening, cfg.obstacle_margin, 3, cfg.clutter_penetration)[0]
    # the palm is never allowed into the clutter
    palm_pts = np.array([[0.09, 0.0, -0.05], [0.09, 0.01, -0.05], [0.09, -0.01, -0.05]], np.float32)
    assert not _cloud_free(palm_pts, T, opening, cfg.obstacle_margin, 3, cfg.clutter_penetration)[0]


def test_grasps_the_camera_confirms_come_first():
    """A 20 cm bar seen only at one end (the rest hidden, or not there at all as with a wrong
    pose): the planner takes a grasp whose closing region holds observed points, and without
    any observed point it still plans (those grasps are only ranked later)."""
    from grasping import hand
    from grasping.execute import plan_grasp

    ext = (0.04, 0.20, 0.04)
    grasps = annotate_grasps(trimesh.creation.box(ext), seed=0)
    cid, panda, table, bar, T_bar = box_scene(ext, (0.1, 0.0))
    try:
        free = plan_grasp(panda, bar, T_bar, grasps, [table])
        g = np.linalg.inv(T_bar) @ free.plan.T_world_grasp
        assert abs(g[1, 3]) < 0.01  # near the middle (closest to the centre of mass)
        u, v = np.meshgrid(np.linspace(-0.018, 0.018, 7), np.linspace(0.035, 0.06, 8))
        top = np.stack([u.ravel(), v.ravel(), np.full(u.size, ext[2] / 2)], 1)  # the visible end's top
        seen = top @ T_bar[:3, :3].T + T_bar[:3, 3]
        pr = plan_grasp(panda, bar, T_bar, grasps, [table], observed_target=seen)
        g = np.linalg.inv(T_bar) @ pr.plan.T_world_grasp
        assert g[1, 3] > 0.015, g[:3, 3]  # off the middle, towards the seen end
        assert hand.points_between_fingers(seen, pr.plan.T_world_grasp[None, :3, :3], pr.plan.T_world_grasp[None, :3, 3],
                                           np.array([pr.plan.opening]))[0] >= 5
        nothing = plan_grasp(panda, bar, T_bar, grasps, [table], observed_target=np.zeros((0, 3)))
        assert nothing.plan is not None
    finally:
        p.disconnect(cid)


def _surface(mesh, n=4000):
    pts, face = trimesh.sample.sample_surface_even(mesh, n, seed=0)
    return pts.astype(np.float32), mesh.face_normals[face].astype(np.float32)


def test_pad_contacts_see_the_overhang_the_annotated_contact_misses():
    """A block that widens upwards (an overhang sloping out 45 degrees above z = 3 cm): a
    top-down grasp whose axis meets the vertical faces low down has its +x pad meet the
    overhang first (its top edge: cosine < 0.8); the same grasp on a plain block meets faces
    (cosine 1, its top edges included); above the object, air (-1)."""
    from shapely.geometry import Polygon

    from grasping import hand

    def prism(profile):  # (x, z) profile extruded 6 cm along y
        m = trimesh.creation.extrude_polygon(Polygon(profile), 0.06)
        m.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
        m.apply_translation([0, 0.03, 0])
        return m

    overhang = prism([(-0.02, 0), (0.02, 0), (0.02, 0.03), (0.035, 0.045), (-0.02, 0.045)])
    block = prism([(-0.02, 0), (0.02, 0), (0.02, 0.045), (-0.02, 0.045)])
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]]).T  # x closing, approach -z (columns x, y, z)
    R = np.stack([down] * 2)
    origin = np.array([[0, 0, 0.015], [0, 0, 0.2]])
    for mesh, want in ((overhang, "slope"), (block, "faces")):
        pts, nrm = _surface(mesh)
        cos = hand.pad_contact_cosines(pts, nrm, R, origin, np.full(2, 0.08))
        assert cos[0, 1] > 0.99 and (cos[0, 0] < 0.8 if want == "slope" else cos[0, 0] > 0.99), (want, cos)
        assert np.all(cos[1] == -1.0)


def test_planner_prefers_grasps_whose_pads_meet_the_faces():
    """The ranking takes a grasp whose pads meet the box's faces before an equally good one
    whose pad footprint meets its edge; without normals the ranking is as before."""
    from grasping.execute import FALLBACK, PlanConfig, rank_grasps

    ext = (0.05, 0.06, 0.07)
    mesh = trimesh.creation.box(ext)
    grasps = annotate_grasps(mesh, seed=0)
    cid, panda, table, box, T_box = box_scene(ext, (0.1, 0.0))
    try:
        pts, nrm = _surface(mesh)
        P, N = pts @ T_box[:3, :3].T + T_box[:3, 3], nrm @ T_box[:3, :3].T
        plain = rank_grasps(panda, T_box, grasps, PlanConfig(), TABLE_TOP, P)
        aware = rank_grasps(panda, T_box, grasps, PlanConfig(), TABLE_TOP, P, target_normals=N)
        assert len(plain[0]) == len(aware[0])
        from grasping import hand

        cos = hand.pad_contact_cosines(P, N, aware[0][:, :3, :3], aware[0][:, :3, 3], hand.opening_for(aware[1]))
        bad = cos.min(axis=1) < np.cos(np.arctan(PlanConfig().pad_friction))
        assert bad.any() and not bad[0]
        assert np.all(aware[3][bad] < np.min(aware[3][~bad]) + 1e-9 - FALLBACK / 2)
    finally:
        p.disconnect(cid)

