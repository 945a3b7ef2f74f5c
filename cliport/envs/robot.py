"""The UR5 arm: a URDF written from the public UR5 kinematic parameters, inverse kinematics and
joint / Cartesian motions whose limits count simulation steps.

Kinematics (standard UR5 DH): d1 0.089159, a2 0.425, a3 0.39225, d4 0.10915, d5 0.09465,
d6 0.0823, laid out like the common ``ur_description`` URDF (shoulder offset 0.13585, elbow
offset -0.1197, so d4 = 0.13585 - 0.1197 + 0.093). Links are plain cylinders.

The end effector (suction cup or spatula, see ``grippers.py``) is part of the same URDF, ending
in a ``tip`` link whose frame is the IK target: with the tool pointing straight down the tip
frame has the world's orientation (so a pick pose with identity rotation means "tool down").
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from . import assets as A

PI = math.pi
#: home joint angles (E.1)
HOME_JOINTS = np.array([-1.0, -0.5, 0.5, -0.5, -0.5, 0.0]) * PI
#: every UR5 joint turns in [-2 pi, 2 pi]
JOINT_LIMIT = 2 * PI


def nearest_turn(target: np.ndarray, reference: np.ndarray) -> np.ndarray:
    """Per joint, the angle ``target + 2 pi k`` nearest ``reference`` within the joint limits.

    IK answers are defined modulo a full turn; without this a wrist answer that crosses the
    wrap-around sends the joint spinning a whole turn (a spatula blade swept through a pile at
    100 rad/s flings the blocks out of the workspace).
    """
    out = reference + (np.asarray(target, dtype=np.float64) - reference + PI) % (2 * PI) - PI
    out = np.where(out > JOINT_LIMIT, out - 2 * PI, out)
    return np.where(out < -JOINT_LIMIT, out + 2 * PI, out)

# (name, parent xyz, parent rpy, axis, link cylinder (radius, length, xyz, rpy), mass)
_UR5 = [
    ("shoulder_pan_joint", (0, 0, 0.089159), (0, 0, 0), (0, 0, 1), (0.06, 0.15, (0, 0, 0), (0, 0, 0)), 3.7),
    ("shoulder_lift_joint", (0, 0.13585, 0), (0, PI / 2, 0), (0, 1, 0), (0.055, 0.425, (0, 0, 0.2125), (0, 0, 0)), 8.393),
    ("elbow_joint", (0, -0.1197, 0.425), (0, 0, 0), (0, 1, 0), (0.045, 0.39225, (0, 0, 0.196125), (0, 0, 0)), 2.275),
    ("wrist_1_joint", (0, 0, 0.39225), (0, PI / 2, 0), (0, 1, 0), (0.04, 0.12, (0, 0.093, 0), (PI / 2, 0, 0)), 1.219),
    ("wrist_2_joint", (0, 0.093, 0), (0, 0, 0), (0, 0, 1), (0.04, 0.12, (0, 0, 0.09465), (0, 0, 0)), 1.219),
    ("wrist_3_joint", (0, 0, 0.09465), (0, 0, 0), (0, 1, 0), (0.04, 0.0823, (0, 0.04115, 0), (PI / 2, 0, 0)), 0.1879),
]
ARM_JOINTS = [j[0] for j in _UR5]
ARM_GREY = (0.72, 0.72, 0.74, 1.0)
ARM_BLUE = (0.28, 0.45, 0.62, 1.0)


def _cyl_inertia(mass, r, length):
    side = mass * (3 * r * r + length * length) / 12
    return (side, side, 0.5 * mass * r * r)


def ur5_urdf(tool_links: list[str], tool_joints: list[str]) -> str:
    """UR5 URDF text; ``tool_links``/``tool_joints`` (URDF snippets) hang from link ``tool0``,
    whose z axis points out of the flange."""
    base = A.link(
        "base_link",
        A.inertial(4.0, (0.0061, 0.0061, 0.0056)),
        A.visual(A.cylinder_geometry(0.075, 0.09), (0, 0, 0.045), rgba=ARM_BLUE),
        A.collision(A.cylinder_geometry(0.075, 0.09), (0, 0, 0.045)),
    )
    # The root is turned half a turn about z relative to ``base_link`` (the usual UR "base" vs
    # "base_link" convention), which puts the home pose above the workspace at +x.
    root = A.link("base", A.inertial(0.0, (0, 0, 0)))
    links = [root, base]
    joints = [
        '<joint name="base_fixed_joint" type="fixed"><parent link="base"/><child link="base_link"/>'
        f'<origin xyz="0 0 0" rpy="0 0 {A._f(PI)}"/></joint>'
    ]
    parent = "base_link"
    names = ["shoulder_link", "upper_arm_link", "forearm_link", "wrist_1_link", "wrist_2_link", "wrist_3_link"]
    for (jname, xyz, rpy, axis, (r, length, cxyz, crpy), mass), lname in zip(_UR5, names):
        geom = A.cylinder_geometry(r, length)
        links.append(
            A.link(
                lname,
                A.inertial(mass, _cyl_inertia(mass, r, length)),
                A.visual(geom, cxyz, crpy, rgba=ARM_GREY if lname != "wrist_3_link" else ARM_BLUE),
                A.collision(geom, cxyz, crpy),
            )
        )
        joints.append(
            f'<joint name="{jname}" type="revolute"><parent link="{parent}"/><child link="{lname}"/>'
            f'<origin xyz="{A.vec(xyz)}" rpy="{A.vec(rpy)}"/><axis xyz="{A.vec(axis)}"/>'
            f'<limit lower="-6.2832" upper="6.2832" effort="150" velocity="3.15"/>'
            f'<dynamics damping="0" friction="0"/></joint>'
        )
        parent = lname
    links.append(A.link("tool0", A.inertial(0.001, (1e-6, 1e-6, 1e-6))))
    joints.append(
        '<joint name="tool0_fixed_joint" type="fixed"><parent link="wrist_3_link"/><child link="tool0"/>'
        f'<origin xyz="0 0.0823 0" rpy="{A.vec((-PI / 2, 0, 0))}"/></joint>'
    )
    return A.robot("ur5", *(links + tool_links), *(joints + tool_joints))


@dataclass
class MotionResult:
    ok: bool
    reason: str = ""
    steps: int = 0
    stopped: bool = False  # ended early because the stop condition held

    def __bool__(self) -> bool:
        return self.ok


class UR5:
    """A UR5 body in one PyBullet client, with step-counted motions.

    ``speed`` is the largest joint-space step per simulation step (radians, norm over joints),
    as in the original ``movej``; ``tolerance`` the joint error (radians) at which a motion is
    complete. Every motion gives up after ``max_steps`` simulation steps.
    """

    def __init__(self, client, urdf_path: str, *, max_force: float = 500.0):
        self.p = client
        self.id = client.loadURDF(urdf_path, [0, 0, 0], [0, 0, 0, 1], useFixedBase=True)
        self.joints: list[int] = []
        self.links: dict[str, int] = {}
        for j in range(client.getNumJoints(self.id)):
            info = client.getJointInfo(self.id, j)
            self.links[info[12].decode()] = j
            if info[2] == client.JOINT_REVOLUTE:
                self.joints.append(j)
        if len(self.joints) != 6:
            raise ValueError(f"{urdf_path}: expected 6 revolute joints, found {len(self.joints)}")
        self.tip = self.links["tip"]
        self.max_force = max_force
        #: the joint targets last sent to the position motors (what the arm is driven toward)
        self.command: np.ndarray = HOME_JOINTS.copy()
        self.reset_home()

    # -- state -----------------------------------------------------------------------------

    def reset_home(self) -> None:
        for j, q in zip(self.joints, HOME_JOINTS):
            self.p.resetJointState(self.id, j, float(q))
        self.drive(HOME_JOINTS)

    def drive(self, joints) -> None:
        """Command the position motors toward ``joints`` (kept in ``command``)."""
        self.command = np.array(joints, dtype=np.float64)
        self.p.setJointMotorControlArray(
            self.id, self.joints, self.p.POSITION_CONTROL, targetPositions=list(self.command),
            forces=[self.max_force] * 6, positionGains=[1.0] * 6,
        )

    def joint_positions(self) -> np.ndarray:
        return np.array([s[0] for s in self.p.getJointStates(self.id, self.joints)])

    def tip_pose(self):
        s = self.p.getLinkState(self.id, self.tip, computeForwardKinematics=True)
        return np.array(s[4]), np.array(s[5])

    # -- kinematics --------------------------------------------------------------------------

    def solve_ik(self, pose, seed=None) -> np.ndarray:
        """Joint angles putting the tip at ``pose = (position, quaternion xyzw)``.

        Damped least squares seeded at the home configuration (so the answer does not depend on
        the arm's current state and always lies on the home branch: shoulder left, elbow up,
        wrist down), refined once; each joint is then wrapped to within pi of its home angle.
        With ``seed`` (a nearby solution, e.g. the previous waypoint's) one pass from it, wrapped
        to within pi of the seed, so that a path of waypoints never jumps a full turn.
        """
        pos = [float(x) for x in pose[0]]
        rot = [float(x) for x in pose[1]]
        joints = list(HOME_JOINTS) if seed is None else [float(q) for q in seed]
        for _ in range(2 if seed is None else 1):
            joints = self.p.calculateInverseKinematics(
                self.id, self.tip, targetPosition=pos, targetOrientation=rot, currentPositions=joints,
                maxNumIterations=100, residualThreshold=1e-6,
            )[:6]
        reference = HOME_JOINTS if seed is None else np.asarray(seed, dtype=np.float64)
        return nearest_turn(np.array(joints, dtype=np.float64), reference)

    # -- motions -----------------------------------------------------------------------------

    def movej(self, target, *, speed: float = 0.01, tolerance: float = 2e-3, max_steps: int = 2000,
              stop=None, step=None, hold: bool = False) -> MotionResult:
        """Move the joints toward ``target`` by at most ``speed`` (norm) per simulation step.

        ``stop()`` is checked after every step; a true value ends the motion early (``stopped``).
        There the motors keep their last command, the motion's next target (the original pressed
        on so), unless ``hold``: then they are commanded the current joint angles (``hold()``).
        ``step()`` advances the simulation one step (the environment's, so it can count steps).
        """
        step = step or self.p.stepSimulation
        target = nearest_turn(target, self.joint_positions())  # never the long way round
        for n in range(1, max_steps + 1):
            current = self.joint_positions()
            diff = target - current
            dist = float(np.linalg.norm(diff))
            if np.all(np.abs(diff) < tolerance):
                return MotionResult(True, steps=n - 1)
            self.drive(target if dist <= speed else current + diff * (speed / dist))
            step()
            if stop is not None and stop():
                if hold:
                    self.hold()
                return MotionResult(True, steps=n, stopped=True)
        return MotionResult(False, f"joint motion did not converge within {max_steps} simulation steps", max_steps)

    def hold(self) -> None:
        """Command the current joint angles, so the arm stops where it is (for example on
        contact, instead of pressing on toward a target below the surface)."""
        self.drive(self.joint_positions())

    def movep(self, pose, **kwargs) -> MotionResult:
        """IK to ``pose`` then ``movej``."""
        return self.movej(self.solve_ik(pose), **kwargs)

    def move_line(self, start, end, *, step_length: float = 0.002, ik_every: int = 1, speed: float = 0.01,
                  stop=None, step=None, max_steps: int = 4000, hold: bool = False) -> MotionResult:
        """Move the tip along the straight segment ``start -> end`` (poses; the orientation of
        ``end`` is kept) at ``step_length`` metres per simulation step, solving IK for the moving
        target every ``ik_every`` steps, then settle on ``end`` with ``movej``. ``stop`` and
        ``hold`` as in ``movej``."""
        step = step or self.p.stepSimulation
        p0, p1 = np.asarray(start[0], dtype=np.float64), np.asarray(end[0], dtype=np.float64)
        n = int(math.ceil(np.linalg.norm(p1 - p0) / max(step_length, 1e-6)))
        if n > max_steps:
            return MotionResult(False, f"straight motion of {n} steps exceeds the limit of {max_steps}", 0)
        command = None
        for k in range(1, n + 1):
            if command is None or k % ik_every == 0 or k == n:
                seed = self.joint_positions() if command is None else command  # continue from where the arm is
                command = self.solve_ik((p0 + (p1 - p0) * (k / n), end[1]), seed=seed)
            self.drive(command)
            step()
            if stop is not None and stop():
                if hold:
                    self.hold()
                return MotionResult(True, steps=k, stopped=True)
        res = self.movej(self.solve_ik(end), speed=speed, max_steps=max(1, max_steps - n), stop=stop, step=step,
                         hold=hold)
        res.steps += n
        return res
