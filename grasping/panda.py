"""The Franka Panda of pybullet_data: loading, IK, joint-space motion, gripper with force control.

Why a thin wrapper: planning (many IK calls and collision queries at trial configurations) and
execution (a few hundred simulated steps) both need the same few operations, and the URDF's
quirks live here only: arm joints 0-6, finger joints 9 and 10 (0-0.04 m each, sliding along the
hand's y axis), grasp target link 11; our grasp frame is link 11 turned +90 deg about z
(grasping.hand).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pybullet as p
from scipy.spatial.transform import Rotation

from grasping import hand

ARM_JOINTS = list(range(7))
FINGER_JOINTS = [9, 10]
FINGER_LINKS = tuple(FINGER_JOINTS)
"""The finger links (a joint and its child link share the index)."""
EE_LINK = 11
Q_HOME = np.array([0.0, -0.6, 0.0, -2.2, 0.0, 1.6, 0.785])
"""A ready pose with the hand pointing down above the workspace."""
ARM_FORCES = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])
FINGER_FRICTION = 1.5
GRIP_FORCE = 40.0
"""Newtons per finger when closing (position control capped at this force = force control)."""


def urdf_path() -> Path:
    import pybullet_data

    return Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"


def pose_to_pq(T: np.ndarray) -> tuple[list[float], list[float]]:
    """4x4 -> (position, quaternion xyzw) for PyBullet."""
    return list(map(float, T[:3, 3])), list(map(float, Rotation.from_matrix(T[:3, :3]).as_quat()))


def pq_to_pose(pos, quat) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(quat).as_matrix()
    T[:3, 3] = pos
    return T


# T_link11_grasp: our grasp frame in the URDF's grasp-target link.
T_LINK_GRASP = np.eye(4)
T_LINK_GRASP[:3, :3] = hand.R_LINK_GRASP
T_GRASP_LINK = np.linalg.inv(T_LINK_GRASP)


class Panda:
    """One Panda in a PyBullet client, base fixed at `T_world_base`."""

    def __init__(self, client: int, T_world_base: np.ndarray | None = None):
        self.client = client
        self.T_world_base = np.eye(4) if T_world_base is None else np.asarray(T_world_base, dtype=np.float64)
        pos, quat = pose_to_pq(self.T_world_base)
        self.body = p.loadURDF(
            str(urdf_path()), pos, quat, useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client
        )
        info = [p.getJointInfo(self.body, j, physicsClientId=client) for j in ARM_JOINTS]
        self.lower = np.array([i[8] for i in info])
        self.upper = np.array([i[9] for i in info])
        for j in FINGER_JOINTS:
            p.changeDynamics(
                self.body, j, lateralFriction=FINGER_FRICTION, spinningFriction=0.1, physicsClientId=client
            )
        self.reset(Q_HOME, opening=hand.MAX_OPENING)

    # --- state -------------------------------------------------------------------------------
    def reset(self, q: np.ndarray, opening: float | None = None) -> None:
        """Teleport the arm (and fingers) and hold them there with the motors."""
        for j, v in zip(ARM_JOINTS, q, strict=True):
            p.resetJointState(self.body, j, float(v), physicsClientId=self.client)
        if opening is not None:
            for j in FINGER_JOINTS:
                p.resetJointState(self.body, j, float(opening) / 2.0, physicsClientId=self.client)
            self.command_gripper(opening)
        self.command_arm(q)

    def joints(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.body, ARM_JOINTS, physicsClientId=self.client)])

    def finger_positions(self) -> np.ndarray:
        return np.array([s[0] for s in p.getJointStates(self.body, FINGER_JOINTS, physicsClientId=self.client)])

    def grasp_pose(self) -> np.ndarray:
        """T_world_grasp of the current joint state (forward kinematics)."""
        st = p.getLinkState(self.body, EE_LINK, computeForwardKinematics=True, physicsClientId=self.client)
        return pq_to_pose(st[4], st[5]) @ T_LINK_GRASP

    # --- kinematics --------------------------------------------------------------------------
    def ik(self, T_world_grasp: np.ndarray, q_seed: np.ndarray | None = None, iterations: int = 8):
        """Joint angles reaching `T_world_grasp`: (q (7,), position error m, rotation error deg).

        PyBullet's null-space IK (joint limits, rest pose = home) from `q_seed` (home by
        default) for two rounds, then plain IK re-seeded from its own answer until within 0.2 mm / 0.2 deg or `iterations`
        rounds; leaves the arm at the answer (callers reset as needed).
        """
        pos, quat = pose_to_pq(T_world_grasp @ T_GRASP_LINK)
        q = Q_HOME if q_seed is None else np.asarray(q_seed)
        rng = self.upper - self.lower
        pos_err = rot_err = np.inf
        for k in range(iterations):
            self.reset(q)
            if k < 2:  # null-space rounds pick a branch near home within the limits
                sol = p.calculateInverseKinematics(
                    self.body,
                    EE_LINK,
                    pos,
                    quat,
                    lowerLimits=list(self.lower) + [0.0, 0.0],
                    upperLimits=list(self.upper) + [0.04, 0.04],
                    jointRanges=list(rng) + [0.04, 0.04],
                    restPoses=list(Q_HOME) + [0.02, 0.02],
                    maxNumIterations=100,
                    residualThreshold=1e-6,
                    physicsClientId=self.client,
                )
            else:  # plain damped least squares from there is more accurate
                sol = p.calculateInverseKinematics(
                    self.body,
                    EE_LINK,
                    pos,
                    quat,
                    maxNumIterations=100,
                    residualThreshold=1e-7,
                    physicsClientId=self.client,
                )
            q = np.clip(np.array(sol[:7]), self.lower, self.upper)
            self.reset(q)
            T = self.grasp_pose()
            pos_err = float(np.linalg.norm(T[:3, 3] - T_world_grasp[:3, 3]))
            cos = (np.trace(T[:3, :3].T @ T_world_grasp[:3, :3]) - 1.0) / 2.0
            rot_err = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
            if pos_err < 2e-4 and rot_err < 0.2:
                break
        return q, pos_err, rot_err

    # --- collision ---------------------------------------------------------------------------
    def collides(self, bodies: list[int], margin: float = 0.0, finger_margin: float | None = None) -> bool:
        """Whether a moving robot link is within `margin` (negative: penetrating) of `bodies`;
        the fingers (links 9, 10) against `finger_margin` instead when given.

        The base (link -1) and link 0 stand on the table by design and are not checked.
        """
        fm = margin if finger_margin is None else finger_margin
        for b in bodies:
            pts = p.getClosestPoints(self.body, b, distance=max(margin, fm, 0.0) + 1e-4, physicsClientId=self.client)
            if any(c[3] > 0 and c[8] < (fm if c[3] in FINGER_LINKS else margin) for c in pts):
                return True
        return False

    # --- control -----------------------------------------------------------------------------
    def command_arm(self, q: np.ndarray) -> None:
        p.setJointMotorControlArray(
            self.body,
            ARM_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=list(map(float, q)),
            forces=list(ARM_FORCES),
            positionGains=[0.3] * 7,
            physicsClientId=self.client,
        )

    def command_gripper(self, opening: float, force: float = GRIP_FORCE) -> None:
        half = float(np.clip(opening / 2.0, 0.0, 0.04))
        p.setJointMotorControlArray(
            self.body,
            FINGER_JOINTS,
            p.POSITION_CONTROL,
            targetPositions=[half, half],
            forces=[force, force],
            positionGains=[0.2, 0.2],
            physicsClientId=self.client,
        )

    def follow(self, waypoints: np.ndarray, steps: int, on_step=None, every: int = 10) -> None:
        """Track joint waypoints (W, 7), linearly interpolated over `steps` simulation steps.

        `on_step()` is called every `every` steps (e.g. to record a trajectory)."""
        waypoints = np.asarray(waypoints)
        s = np.linspace(0.0, len(waypoints) - 1, steps)
        i0 = np.minimum(np.floor(s).astype(int), len(waypoints) - 2) if len(waypoints) > 1 else np.zeros(steps, int)
        if len(waypoints) == 1:
            path = np.repeat(waypoints, steps, axis=0)
        else:
            f = (s - i0)[:, None]
            path = waypoints[i0] * (1 - f) + waypoints[i0 + 1] * f
        for k, q in enumerate(path):
            self.command_arm(q)
            p.stepSimulation(physicsClientId=self.client)
            if on_step is not None and k % every == 0:
                on_step()
