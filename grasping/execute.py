"""Plan and execute one grasp of a posed object with the Panda, in the scene the camera saw.

Why it is split into plan and execute: planning sees only what the robot would know (the
estimated object pose, the table and the other objects as obstacles); execution runs the physics
with the object where it really is, so a pose error shows up as a missed or dropped grasp.
During planning the target body is moved to its *estimated* pose and put back afterwards, so
collision checks never use its true pose.

Outcomes: 'success' (object between both fingers and lifted off the table after the shake),
'dropped' (lifted at first, lost during lift or shake), 'missed' (never lifted), 'unreachable'
(no grasp has an IK solution: reported apart from failed grasps), 'no_feasible_grasp' (reachable
grasps all collide with the table or other objects, or the object has no grasps).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass, field

import numpy as np
import pybullet as p

from app.core.types import Grasp
from grasping import hand
from grasping.annotate import grasps_to_arrays
from grasping.panda import Q_HOME, Panda, pose_to_pq, pq_to_pose

OUTCOMES = ("success", "dropped", "missed", "unreachable", "no_feasible_grasp")

# Rotating a grasp by 180 deg about its approach axis swaps the fingers: the same grasp for a
# symmetric hand, but a different wrist angle, so both are tried.
_FLIP = np.diag([-1.0, -1.0, 1.0, 1.0])
FALLBACK = 100.0
"""Ranking offset of the shallower grasps: tried only after every regular one (contacts near
the fingertips hold less; a mug grasped that way slipped)."""


@dataclass(frozen=True)
class PlanConfig:
    pregrasp_offset: float = 0.10
    """Distance of the pre-grasp behind the grasp along -z of the gripper, metres."""
    max_ik_pos_err: float = 0.005
    max_ik_rot_err_deg: float = 3.0
    max_candidates: int = 60
    """IK + collision checks are run on at most this many best-ranked grasps."""
    top_down_weight: float = 0.6
    """Ranking bonus for approaching from above (cosine of approach and world -z)."""
    max_reach: float = 0.86
    """Grasps farther than this from the shoulder are not even tried (the Panda reaches 0.855 m)."""
    obstacle_margin: float = 0.003
    deeper: float = 0.01
    """Each grasp is also tried this much deeper along its approach (contacts nearer the palm)."""
    shallower: float = 0.015
    """... and, when no regular grasp is free, this much shallower (contacts nearer the
    fingertips): lifts the 21 cm wide palm over a taller neighbour that a low object (a duck
    on its side) sits against."""
    target_penetration: float = -0.002
    """At the grasp pose the open fingers may touch the (estimated) target by this much."""
    min_observed_between: int = 5
    """With the observed target points (`rank_grasps`), a grasp whose closing region holds fewer
    of them is tried only after those that hold enough: the camera must see something where the
    fingers will close. A mug turned about its axis puts its handle where there is none; the
    grasp on that handle closed on air (2 of the 4 mug failures of seed 1 had 0 observed points
    between the fingers)."""
    min_target_between: int = 5
    """With the target's points (`rank_grasps`), a grasp variant whose closing region holds
    fewer of them closes on air: the shallower variant of a grasp annotated 5 mm below a
    bar's top edge puts the finger pads above the bar."""
    pad_friction: float = 0.5
    """With the target's normals (`rank_grasps`), a grasp variant where either closing pad first
    meets the surface outside the friction cone of this coefficient (the annotation's own, 26.6
    degrees) is tried only after the others: the pad, not the annotated contact, decides where
    the hand pushes (`grasping.hand.pad_contact_cosines`)."""
    clutter_penetration: float = -0.006
    """On the approach and at the grasp the fingers may press this far into a *movable*
    neighbour (it gets nudged aside, as fingers do in real clutter); the palm, the arm and the
    table keep `obstacle_margin`."""
    push_penetration: float = -0.015
    """When no grasp is free with `clutter_penetration`, planning runs once more letting the
    fingers press this far into movable neighbours: a duck wedged against a can has every
    grasp's outer finger 1-3 cm inside the can, and a finger pushes a loose can aside. Grasps
    that were free before are never displaced by this (the second pass runs only without one);
    0 or above `clutter_penetration` turns it off."""


@dataclass(frozen=True)
class ExecConfig:
    move_steps: int = 180
    approach_steps: int = 120
    close_steps: int = 90
    lift_steps: int = 150
    shake_steps: int = 150
    hold_steps: int = 60
    lift_height: float = 0.15
    shake_angle: float = 0.35
    """Wrist (joint 6) swing amplitude during the shake, radians."""
    success_lift: float = 0.08
    """The object must end at least this much higher than it started."""


@dataclass
class Plan:
    grasp_index: int
    T_world_grasp: np.ndarray
    q_pre: np.ndarray
    q_grasp: np.ndarray
    q_approach: np.ndarray
    """(W, 7) joint waypoints from pre-grasp to grasp."""
    opening: float
    score: float
    finger_penetration: float = 0.0
    """How far the plan lets the fingers press into movable neighbours (`PlanConfig`)."""


@dataclass
class PlanResult:
    plan: Plan | None
    outcome: str | None
    """None when a plan was found, else 'unreachable' / 'no_feasible_grasp'."""
    n_grasps: int = 0
    n_tried: int = 0
    n_reachable: int = 0
    n_collision_free: int = 0
    rejected: dict = field(default_factory=dict)
    """Why candidates were dropped: 'ik', '<pregrasp|approach|grasp>_scene', 'pregrasp_target', 'grasp_target'."""
    message: str = ""


@dataclass
class TrialResult:
    outcome: str
    lifted_m: float = 0.0
    plan_s: float = 0.0
    exec_s: float = 0.0
    grasp_index: int = -1
    n_grasps: int = 0
    n_reachable: int = 0
    n_collision_free: int = 0
    message: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def success(self) -> bool:
        return self.outcome == "success"


def grasps_in_frame(T_frame_obj: np.ndarray, grasps: list[Grasp]) -> np.ndarray:
    """(G, 4, 4) grasp poses in the frame that `T_frame_obj` maps into."""
    T, _, _ = grasps_to_arrays(grasps)
    return np.asarray(T_frame_obj, dtype=np.float64)[None] @ T


def _body_pose(client: int, body: int) -> np.ndarray:
    """PyBullet's base (link) frame of `body` in the world."""
    pos, quat = p.getBasePositionAndOrientation(body, physicsClientId=client)
    return pq_to_pose(pos, quat)


def _set_body_pose(client: int, body: int, T: np.ndarray) -> None:
    pos, quat = pose_to_pq(T)
    p.resetBasePositionAndOrientation(body, pos, quat, physicsClientId=client)
    p.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=client)


def _cloud_free(points: np.ndarray, T: np.ndarray, opening: np.ndarray, margin: float, min_hits: int = 1,
                finger_margin: float | None = None) -> np.ndarray:
    """(C,) True where the open hand at poses T (C,4,4) holds none of `points` (N,3), chunked."""
    free = np.ones(len(T), dtype=bool)
    if len(points) == 0 or len(T) == 0:
        return free
    chunk = max(1, 2_000_000 // len(points))
    for s in range(0, len(T), chunk):
        sl = slice(s, s + chunk)
        free[sl] = ~hand.hand_collides(points, T[sl, :3, :3], T[sl, :3, 3], opening[sl], margin, min_hits, finger_margin)
    return free


def rank_grasps(
    panda: Panda,
    T_world_obj: np.ndarray,
    grasps: list[Grasp],
    cfg: PlanConfig,
    table_z: float | None = None,
    target_points: np.ndarray | None = None,
    obstacle_points: np.ndarray | None = None,
    observed_target: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
):
    """Vectorised pre-filter and ranking, best first.

    Returns (poses (C,4,4) world, widths, grasp index, score, number that pass all but the reach test).
    Drops grasps from below, beyond the arm's reach, (with `table_z`) with any corner of the
    open hand below the table top, (with `target_points`, world frame) whose open hand at the
    grasp overlaps the object believed there or whose closing region misses it, and (with
    `obstacle_points`, e.g. the observed depth cloud without table and target) whose hand meets
    them at the pre-grasp, half-way or at the grasp. With `observed_target` (the observed points
    of the target, world frame), grasps with fewer than `cfg.min_observed_between` of them
    between the fingers rank after the rest; with `target_normals` (those of `target_points`),
    so do grasps whose pads first meet the surface outside `cfg.pad_friction`'s cone.
    """
    T0 = grasps_in_frame(T_world_obj, grasps)
    _, widths, quality = grasps_to_arrays(grasps)
    # Variants with the same contacts: turned about the closing axis to approach as steeply
    # from above as possible (the annotation cannot know which way is up), 180 deg flips, a
    # deeper and a shallower one. The hand's collisions of each are checked later in PyBullet.
    x, y, z = T0[:, :3, 0], T0[:, :3, 1], T0[:, :3, 2]
    phi = np.arctan2(-y[:, 2], -z[:, 2])
    z_td = np.cos(phi)[:, None] * z + np.sin(phi)[:, None] * y
    T_td = T0.copy()
    T_td[:, :3, 2] = z_td
    T_td[:, :3, 1] = np.cross(z_td, x)
    T = np.concatenate([T0, T_td])
    T = np.concatenate([T, T @ _FLIP])
    shifted = []
    for d in (0.0, cfg.deeper, -cfg.shallower):
        Ts = T.copy()
        Ts[:, :3, 3] += T[:, :3, 2] * d
        shifted.append(Ts)
    T = np.concatenate(shifted)
    n_var = len(T) // len(grasps)
    idx = np.tile(np.arange(len(grasps)), n_var)
    deep = np.repeat([0.0, 1.0, 0.0], n_var // 3 * len(grasps))
    shallow = np.repeat([False, False, True], n_var // 3 * len(grasps))
    widths, quality = widths[idx], quality[idx]
    approach = T[:, :3, 2]
    down = -approach[:, 2]
    shoulder = panda.T_world_base[:3, 3] + panda.T_world_base[:3, 2] * 0.333
    pre = T[:, :3, 3] - approach * cfg.pregrasp_offset
    reach = np.maximum(np.linalg.norm(T[:, :3, 3] - shoulder, axis=1), np.linalg.norm(pre - shoulder, axis=1))
    # prefer the wrist orientation nearest the home pose's (hand x along the base's -y at home)
    T_home = panda.T_world_base @ _home_grasp_in_base(panda)
    wrist = np.einsum("ij,ij->i", T[:, :3, 0], np.broadcast_to(T_home[:3, 0], T[:, :3, 0].shape))
    score = quality + cfg.top_down_weight * down + 0.05 * wrist + 0.05 * deep - FALLBACK * shallow
    ok = down > -0.2
    if table_z is not None:
        corners = hand.hand_corners(hand.opening_for(widths))  # (C, 24, 3) grasp frame
        z_world = np.einsum("cj,ckj->ck", T[:, 2, :3], corners) + T[:, 2, 3][:, None]
        ok &= z_world.min(axis=1) > table_z + cfg.obstacle_margin
    opening = hand.opening_for(widths)
    if target_points is not None:
        sel = np.flatnonzero(ok)
        tp = np.asarray(target_points, np.float32)
        ok[sel] = _cloud_free(tp, T[sel], opening[sel], 0.001)
        sel = np.flatnonzero(ok)
        ok[sel] = hand.points_between_fingers(tp, T[sel, :3, :3], T[sel, :3, 3], opening[sel]) >= cfg.min_target_between
        if target_normals is not None:
            sel = np.flatnonzero(ok)
            cos = hand.pad_contact_cosines(tp, target_normals, T[sel, :3, :3], T[sel, :3, 3], opening[sel])
            score[sel[cos.min(axis=1) < np.cos(np.arctan(cfg.pad_friction))]] -= FALLBACK
    if obstacle_points is not None and len(obstacle_points):
        # As in PyBullet below: the fingers may nudge the clutter on the approach and at the
        # grasp (the cloud cannot tell a loose neighbour from a fixed one, the table is gone
        # from it), the palm and wrist never; at the pre-grasp nothing may touch.
        for back, fingers in ((0.0, cfg.clutter_penetration), (0.5, cfg.clutter_penetration), (1.0, None)):
            sel = np.flatnonzero(ok)
            Tb = T[sel].copy()
            Tb[:, :3, 3] -= Tb[:, :3, 2] * cfg.pregrasp_offset * back
            ok[sel] = _cloud_free(np.asarray(obstacle_points, np.float32), Tb, opening[sel], cfg.obstacle_margin, 3,
                                  fingers)
    if observed_target is not None:
        sel = np.flatnonzero(ok)
        seen = hand.points_between_fingers(observed_target, T[sel, :3, :3], T[sel, :3, 3], opening[sel])
        score[sel[seen < cfg.min_observed_between]] -= 2 * FALLBACK  # after the shallower variants
    n_geometric = int(ok.sum())
    ok &= reach < cfg.max_reach
    order = np.flatnonzero(ok)[np.argsort(-score[ok], kind="stable")]
    return T[order], widths[order], idx[order], score[order], n_geometric


_HOME_CACHE: dict[str, np.ndarray] = {}


def _home_grasp_in_base(panda: Panda) -> np.ndarray:
    """T_base_grasp at the home pose: the same for every Panda, so computed once."""
    if "T" not in _HOME_CACHE:
        q = panda.joints()
        panda.reset(Q_HOME)
        _HOME_CACHE["T"] = np.linalg.inv(panda.T_world_base) @ panda.grasp_pose()
        panda.reset(q)
    return _HOME_CACHE["T"]


def plan_grasp(
    panda: Panda,
    target_body: int,
    T_world_obj_est: np.ndarray,
    grasps: list[Grasp],
    obstacles: list[int],
    cfg: PlanConfig = PlanConfig(),
    T_obj_body: np.ndarray | None = None,
    table_z: float | None = None,
    target_points: np.ndarray | None = None,
    obstacle_points: np.ndarray | None = None,
    movable: tuple[int, ...] | list[int] = (),
    observed_target: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
) -> PlanResult:
    """Best reachable, collision-free grasp for the object believed at `T_world_obj_est`.

    `obstacles` are the bodies the hand must not touch (table, other objects; not the target);
    those also in `movable` (loose objects) may be pressed by the fingers by
    `cfg.clutter_penetration`, and by `cfg.push_penetration` where no grasp is free otherwise
    (the result's message says so).
    `T_obj_body`: PyBullet's link frame of the target in its mesh (object) frame, where they
    differ (app.sim puts the link at the centre of mass); identity by default. `table_z`: the
    table top height, for a quick vectorised rejection of grasps that would put the hand into it;
    `target_points` / `target_normals` / `obstacle_points` / `observed_target` (world frame): see
    `rank_grasps`.
    """
    def once(c: PlanConfig) -> PlanResult:
        return _plan_once(panda, target_body, T_world_obj_est, grasps, obstacles, c, T_obj_body, table_z,
                          target_points, obstacle_points, movable, observed_target, target_normals)

    result = once(cfg)
    push = cfg.push_penetration
    if result.plan is not None or result.outcome != "no_feasible_grasp" or not movable or push >= cfg.clutter_penetration:
        return result
    pushed = once(dataclasses.replace(cfg, clutter_penetration=push))
    if pushed.plan is None:
        return result
    pushed.message = (f"no grasp was free with the fingers {-cfg.clutter_penetration * 1000:.0f} mm into a "
                      f"neighbour; planned with them pushing one by up to {-push * 1000:.0f} mm")
    return pushed


def _plan_once(panda, target_body, T_world_obj_est, grasps, obstacles, cfg, T_obj_body, table_z, target_points,
               obstacle_points, movable, observed_target, target_normals) -> PlanResult:
    """One planning pass at `cfg`'s margins; `plan_grasp` says what the arguments are."""
    client = panda.client
    loose = set(movable)
    movable = [b for b in obstacles if b in loose]
    fixed = [b for b in obstacles if b not in loose]
    if not grasps:
        return PlanResult(None, "no_feasible_grasp", message="the object has no grasp annotations")
    T_c, widths, gidx, score, n_geometric = rank_grasps(
        panda, T_world_obj_est, grasps, cfg, table_z, target_points, obstacle_points, observed_target, target_normals
    )
    if len(T_c) == 0:
        outcome = "unreachable" if n_geometric else "no_feasible_grasp"
        msg = (
            "every grasp is out of the arm's reach"
            if n_geometric
            else "every grasp approaches from below or puts the hand into the table, the object or the clutter"
        )
        return PlanResult(None, outcome, n_grasps=len(grasps), message=msg)

    T_true = _body_pose(client, target_body)
    q_saved = panda.joints()
    fingers_saved = panda.finger_positions()
    T_obj_body = np.eye(4) if T_obj_body is None else np.asarray(T_obj_body)
    _set_body_pose(client, target_body, np.asarray(T_world_obj_est) @ T_obj_body)
    n_tried = n_reach = n_free = 0
    reasons: dict[str, int] = {}
    result = None
    try:
        n_regular = int((score > -FALLBACK / 2).sum())
        order = list(range(min(cfg.max_candidates, n_regular)))
        order += list(range(n_regular, min(n_regular + cfg.max_candidates, len(T_c))))
        for k in order:
            n_tried += 1
            Tg = T_c[k]
            opening = float(hand.opening_for(widths[k]))
            q_g, e_p, e_r = panda.ik(Tg)
            if e_p > cfg.max_ik_pos_err or e_r > cfg.max_ik_rot_err_deg:
                reasons["ik"] = reasons.get("ik", 0) + 1
                continue
            T_pre = Tg.copy()
            T_pre[:3, 3] -= Tg[:3, 2] * cfg.pregrasp_offset
            q_p, e_p2, e_r2 = panda.ik(T_pre, q_seed=q_g)
            if e_p2 > cfg.max_ik_pos_err or e_r2 > cfg.max_ik_rot_err_deg:
                reasons["ik"] = reasons.get("ik", 0) + 1
                continue
            n_reach += 1
            # collision checks: the hand open at the pre-grasp, midway and at the grasp
            T_mid = Tg.copy()
            T_mid[:3, 3] -= Tg[:3, 2] * cfg.pregrasp_offset / 2
            q_m, e_pm, _ = panda.ik(T_mid, q_seed=q_g)
            bad = None
            for q, where in ((q_p, "pregrasp"), (q_m, "approach"), (q_g, "grasp")):
                panda.reset(q, opening=opening)
                fingers = None if where == "pregrasp" else cfg.clutter_penetration
                if panda.collides(fixed, cfg.obstacle_margin) or panda.collides(movable, cfg.obstacle_margin, fingers):
                    bad = f"{where}_scene"
                    break
                if where == "pregrasp" and panda.collides([target_body], cfg.obstacle_margin):
                    bad = "pregrasp_target"
                    break
            if bad is None:
                panda.reset(q_g, opening=opening)
                if panda.collides([target_body], cfg.target_penetration):
                    bad = "grasp_target"
            if bad is not None:
                reasons[bad] = reasons.get(bad, 0) + 1
                continue
            n_free += 1
            result = Plan(int(gidx[k]), Tg, q_p, q_g, np.stack([q_p, q_m, q_g]), opening, float(score[k]),
                          cfg.clutter_penetration)
            break
    finally:
        _set_body_pose(client, target_body, T_true)
        panda.reset(q_saved)
        for j, v in zip((9, 10), fingers_saved, strict=True):
            p.resetJointState(panda.body, j, float(v), physicsClientId=client)

    common = dict(n_grasps=len(grasps), n_tried=n_tried, n_reachable=n_reach, n_collision_free=n_free, rejected=reasons)
    if result is not None:
        return PlanResult(result, None, **common)
    if n_reach == 0:
        return PlanResult(
            None, "unreachable", message=f"none of the {n_tried} best grasps has an IK solution", **common
        )
    why = ", ".join(f"{k} {v}" for k, v in sorted(reasons.items()) if k != "ik")
    return PlanResult(None, "no_feasible_grasp", message=f"{n_reach} reachable grasps all collide ({why})", **common)


def _contacts(client: int, a: int, b: int, link: int) -> bool:
    return len(p.getContactPoints(a, b, linkIndexA=link, physicsClientId=client)) > 0


def execute_plan(
    panda: Panda, target_body: int, plan: Plan, cfg: ExecConfig = ExecConfig(), trace: dict | None = None
) -> tuple[str, float]:
    """Run the physics: home -> pre-grasp -> approach -> close -> lift -> shake -> hold.

    Returns (outcome, height gained by the object in metres). When `trace` is a dict it receives
    'ee' (T, 3) and 'object' (T, 3) world positions every 10 steps.
    """
    client = panda.client
    ee, obj = [], []

    def record():
        ee.append(panda.grasp_pose()[:3, 3])
        obj.append(_body_pose(client, target_body)[:3, 3])

    rec = record if trace is not None else None
    z0 = _body_pose(client, target_body)[2, 3]
    T_lift = plan.T_world_grasp.copy()
    T_lift[2, 3] += cfg.lift_height
    T_half = plan.T_world_grasp.copy()
    T_half[2, 3] += cfg.lift_height / 2
    q_half, _, _ = panda.ik(T_half, q_seed=plan.q_grasp)
    q_lift, _, _ = panda.ik(T_lift, q_seed=q_half)
    panda.reset(Q_HOME, opening=plan.opening)
    panda.command_gripper(plan.opening)
    panda.follow(np.stack([Q_HOME, plan.q_pre]), cfg.move_steps, rec)
    panda.follow(plan.q_approach, cfg.approach_steps, rec)
    panda.command_gripper(0.0)
    panda.follow(plan.q_grasp[None], cfg.close_steps, rec)
    # lift straight up in the world
    q_now = panda.joints()
    panda.follow(np.stack([q_now, q_half, q_lift]), cfg.lift_steps, rec)
    lifted_before_shake = _body_pose(client, target_body)[2, 3] - z0
    shake = np.stack([q_lift] * 5)
    shake[1, 6] += cfg.shake_angle
    shake[2, 6] -= cfg.shake_angle
    shake[3, 6] += cfg.shake_angle
    shake[[1, 3], 0] += 0.1
    shake[2, 0] -= 0.1
    panda.follow(shake, cfg.shake_steps, rec)
    panda.follow(q_lift[None], cfg.hold_steps, rec)
    lifted = _body_pose(client, target_body)[2, 3] - z0
    if trace is not None:
        trace["ee"], trace["object"] = np.array(ee), np.array(obj)
    held = _contacts(client, panda.body, target_body, 9) and _contacts(client, panda.body, target_body, 10)
    if lifted >= cfg.success_lift and held:
        return "success", float(lifted)
    if lifted_before_shake >= cfg.success_lift:
        return "dropped", float(lifted)
    return "missed", float(lifted)


def rehearse_grasp(
    panda: Panda,
    target_body: int,
    T_world_obj_est: np.ndarray,
    grasps: list[Grasp],
    obstacles: list[int],
    plan_cfg: PlanConfig = PlanConfig(),
    exec_cfg: ExecConfig = ExecConfig(),
    T_obj_body: np.ndarray | None = None,
    trace: dict | None = None,
    table_z: float | None = None,
    target_points: np.ndarray | None = None,
    obstacle_points: np.ndarray | None = None,
    movable: tuple[int, ...] | list[int] = (),
    observed_target: np.ndarray | None = None,
    target_normals: np.ndarray | None = None,
) -> TrialResult:
    """Plan from the estimated pose, then execute on the real scene (`movable`: see `plan_grasp`).

    `trace` (a dict) receives the chosen grasp ('T_world_grasp', 'width'), the candidates
    ranked in the world ('candidates') and the trajectories of `execute_plan`."""
    t0 = time.perf_counter()
    pr = plan_grasp(
        panda,
        target_body,
        T_world_obj_est,
        grasps,
        obstacles,
        plan_cfg,
        T_obj_body,
        table_z,
        target_points,
        obstacle_points,
        movable,
        observed_target,
        target_normals,
    )
    t1 = time.perf_counter()
    common = dict(n_grasps=pr.n_grasps, n_reachable=pr.n_reachable, n_collision_free=pr.n_collision_free)
    if pr.plan is None:
        return TrialResult(pr.outcome, plan_s=t1 - t0, message=pr.message, **common)
    if trace is not None:
        trace["T_world_grasp"], trace["width"] = pr.plan.T_world_grasp, pr.plan.opening
        trace["candidates"] = grasps_in_frame(T_world_obj_est, grasps[:50])
    outcome, lifted = execute_plan(panda, target_body, pr.plan, exec_cfg, trace)
    t2 = time.perf_counter()
    return TrialResult(outcome, lifted, t1 - t0, t2 - t1, pr.plan.grasp_index, message=pr.message, **common)
