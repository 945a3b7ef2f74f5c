"""Motion primitives executed for one action: pick-and-place with a suction cup (E.4) and
pushing with a spatula (E.5). Every limit counts simulation steps.

A primitive is called as ``primitive(env, pose0, pose1) -> MotionResult`` with world poses
``(position, quaternion xyzw)``; ``env`` provides ``robot``, ``ee``, ``sim_step`` and
``contact_hold`` (whether a descent stopped by contact commands the arm's current joint angles,
or, as the original, leaves the motors on the descent's next target until the next motion).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from .robot import MotionResult

FLOOR_Z = -0.01  # descents never go below this (the plane is at -0.001)


def offset(pose, dz: float):
    """``pose`` moved by ``dz`` along its own z axis."""
    pos, rot = np.asarray(pose[0], dtype=np.float64), np.asarray(pose[1], dtype=np.float64)
    x, y, z, w = rot
    axis = np.array([2 * (x * z + y * w), 2 * (y * z - x * w), 1 - 2 * (x * x + y * y)])
    return pos + dz * axis, rot


def _down_to_floor(pose):
    """Pose below ``pose`` along its own -z, at world height FLOOR_Z (or 0.5 m away if tilted)."""
    pos = np.asarray(pose[0], dtype=np.float64)
    axis = offset(pose, 1.0)[0] - pos
    dz = (pos[2] - FLOOR_Z) / axis[2] if axis[2] > 0.2 else 0.5
    return offset(pose, -dz)


@dataclass
class PickPlace:
    """Suction pick-and-place.

    ``height``: lift after the pick and approach height above the place pose (0.32; the rope
    tasks use 0.02). ``speed``: joint speed (radians per step) of the lift / place-approach
    motions, as the original (0.01; the rope tasks use 0.001); straight moves advance
    ``0.3 * speed`` metres per step. ``approach`` (0.32) is the pre-pick and post-place offset.
    Descents go fast to ``margin`` above the target and then ``descent_step`` metres per step
    until the tip (or the held object) touches something.
    """

    height: float = 0.32
    speed: float = 0.01
    approach: float = 0.32
    transit_speed: float = 0.01
    margin: float = 0.03
    fast_step: float = 0.004
    descent_step: float = 0.0005
    retreat_clearance: float = 0.02
    max_steps: int = 6000

    def _held_extent(self, env) -> float:
        """How far the held object reaches below the tip (0 when nothing is held)."""
        held = getattr(env.ee, "held", None)
        if held is None:
            return 0.0
        low = env.client.getAABB(held)[0][2]
        return max(0.0, float(env.robot.tip_pose()[0][2]) - float(low))

    def _descend(self, env, start, target) -> MotionResult:
        """Fast to ``margin`` above ``target``, then slowly down until contact.

        The fast part ends ``margin`` above the target *for the held object's bottom*: a
        learned policy's place height is the heightmap's at the place pixel, which is the floor
        of a hole or kit slot (below the rim the held object meets first), so a margin measured
        from the tip would run the object into the rim at the fast step. The original descends
        the whole way at its slow step, so only the speed of the approach differs.
        """
        robot, ee = env.robot, env.ee
        contact = ee.detect_contact
        hold = bool(env.contact_hold)
        total = 0
        near = offset(target, self.margin + self._held_extent(env))
        if start[0][2] - near[0][2] > 1e-4:
            res = robot.move_line(start, near, step_length=self.fast_step, ik_every=2, stop=contact,
                                  step=env.sim_step, max_steps=self.max_steps, hold=hold)
            total += res.steps
            if not res.ok:
                return res
            if res.stopped:
                return res
            start = near
        res = robot.move_line(start, _down_to_floor(start), step_length=self.descent_step, ik_every=2, stop=contact,
                              step=env.sim_step, max_steps=self.max_steps, hold=hold)
        res.steps += total
        if res.ok and not res.stopped:
            return MotionResult(False, "descended to the floor without touching anything", res.steps)
        return res

    def __call__(self, env, pose0, pose1) -> MotionResult:
        robot, ee = env.robot, env.ee
        lift_step = 0.3 * self.speed
        prepick = offset(pose0, self.approach)
        postpick = offset(pose0, self.height)
        res = robot.movep(prepick, speed=self.transit_speed, step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"moving above the pick pose: {res.reason}")
        res = self._descend(env, prepick, pose0)
        if not res.ok:
            return MotionResult(False, f"descending to the pick pose: {res.reason}")
        ee.activate()
        here = robot.tip_pose()
        res = robot.move_line((here[0], pose0[1]), postpick, step_length=lift_step, speed=self.speed,
                              step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"lifting after the pick: {res.reason}")
        if not ee.check_grasp():
            ee.release()
            res = robot.movep(prepick, speed=self.transit_speed, step=env.sim_step, max_steps=self.max_steps)
            return MotionResult(res.ok, "" if res.ok else f"returning after a missed grasp: {res.reason}")
        preplace = offset(pose1, self.height)
        res = robot.movep(preplace, speed=self.speed, step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"moving above the place pose: {res.reason}")
        res = self._descend(env, preplace, pose1)
        if not res.ok:
            ee.release()
            return MotionResult(False, f"descending to the place pose: {res.reason}")
        ee.release()
        # leave slowly for the first centimetres so the released object is not disturbed
        here = robot.tip_pose()
        clear = (here[0] + offset((np.zeros(3), pose1[1]), self.retreat_clearance)[0], pose1[1])
        res = robot.move_line((here[0], pose1[1]), clear, step_length=self.descent_step * 2, speed=self.speed,
                              step=env.sim_step, max_steps=self.max_steps)
        if res.ok:
            res = robot.move_line(clear, offset(pose1, self.approach), step_length=3 * lift_step,
                                  speed=self.transit_speed, step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"moving away after the place: {res.reason}")
        return MotionResult(True)


@dataclass
class Push:
    """Spatula push from ``pose0`` to ``pose1`` (positions; orientations are ignored).

    The start is moved back 2 cm and the end 5 cm along the push direction, the tip runs at
    ``z`` (0.005) with its x axis along the push, approached from and left at ``over_z``
    (0.31). Unlike the original, whose loop sent every step the same target, the push advances
    ``push_step`` metres per simulation step along the whole segment. ``original_targets=True``
    reproduces the original: floor(length / 1 cm) joint moves toward the same point
    ``start + d * n * 1 cm`` at joint speed 0.003, then one to the end.
    """

    z: float = 0.005
    over_z: float = 0.31
    push_step: float = 0.001
    transit_speed: float = 0.01
    max_steps: int = 6000
    original_targets: bool = False

    def __call__(self, env, pose0, pose1) -> MotionResult:
        robot = env.robot
        p0 = np.array([pose0[0][0], pose0[0][1], self.z], dtype=np.float64)
        p1 = np.array([pose1[0][0], pose1[0][1], self.z], dtype=np.float64)
        d = p1 - p0
        length = float(np.linalg.norm(d))
        if length < 1e-6:
            return MotionResult(False, "push start and end coincide")
        d /= length
        p0 = p0 - 0.02 * d
        p1 = p1 - 0.05 * d
        yaw = math.atan2(d[1], d[0])
        rot = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
        over0 = (np.array([p0[0], p0[1], self.over_z]), rot)
        over1 = (np.array([p1[0], p1[1], self.over_z]), rot)
        res = robot.movep(over0, speed=self.transit_speed, step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"moving above the push start: {res.reason}")
        res = robot.move_line(over0, (p0, rot), step_length=0.004, ik_every=2, step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"lowering to the push start: {res.reason}")
        if self.original_targets:
            n = int(np.floor(np.linalg.norm(p1 - p0) / 0.01))
            for _ in range(n):
                res = robot.movep((p0 + d * n * 0.01, rot), speed=0.003, step=env.sim_step, max_steps=self.max_steps)
                if not res.ok:
                    return MotionResult(False, f"pushing: {res.reason}")
            res = robot.movep((p1, rot), speed=0.003, step=env.sim_step, max_steps=self.max_steps)
        else:
            res = robot.move_line((p0, rot), (p1, rot), step_length=self.push_step, ik_every=2, speed=0.003,
                                  step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"pushing: {res.reason}")
        res = robot.move_line((p1, rot), over1, step_length=0.004, ik_every=2, step=env.sim_step, max_steps=self.max_steps)
        if not res.ok:
            return MotionResult(False, f"lifting after the push: {res.reason}")
        return MotionResult(True)


PRIMITIVES = {"pick_place": PickPlace, "push": Push}
