"""End effectors: the suction cup (E.2) and the spatula (E.3).

Each end effector contributes the links that hang from the UR5 flange (``tool0``) in the robot
URDF and ends in a link named ``tip`` (the IK target). The suction cup's only colliding part is
a thin cylinder at the tip; the spatula's is its blade.
"""
from __future__ import annotations

import math

from . import assets as A
from .robot import ur5_urdf

PI = math.pi
SUCTION_LENGTH = 0.10  # flange to the suction tip
SUCTION_TIP_RADIUS = 0.003
SPATULA_LENGTH = 0.12  # flange to the tip (the IK target)
#: the original's spatula: a blade 5 mm thick along the push, 5 cm wide across it and 11 cm
#: tall, ending in a 5 mm lip of the same section whose bottom is 1 cm below the IK target, so
#: that at the push height (5 mm) it scrapes the table
SPATULA_BLADE = (0.005, 0.05, 0.11)  # thickness (push direction), width, height
SPATULA_LIP = (0.005, 0.05, 0.005)
SPATULA_BOTTOM = -0.01  # the lip's bottom face, along the tip frame's z (up toward the flange)
#: the blade's contact stiffness (N/m) and damping (N s/m). The original's spatula was a separate
#: body held to the arm by a constraint, which gave way when the lip met the table; our tool is
#: part of the arm, so the blade's contacts are made this soft instead: pressed 4 mm into the
#: table at the push height it pushes back with about 8 N, and the arm still reaches its targets
SPATULA_CONTACT = (2000.0, 40.0)


def _fixed(name, parent, child, xyz=(0, 0, 0), rpy=(0, 0, 0)) -> str:
    return (
        f'<joint name="{name}" type="fixed"><parent link="{parent}"/><child link="{child}"/>'
        f'<origin xyz="{A.vec(xyz)}" rpy="{A.vec(rpy)}"/></joint>'
    )


def _suction_links():
    grey, dark = (0.55, 0.55, 0.58, 1.0), (0.15, 0.15, 0.15, 1.0)
    body = A.link(
        "suction_body",
        A.inertial(0.05, (2e-5, 2e-5, 1e-5)),
        A.visual(A.cylinder_geometry(0.02, 0.04), (0, 0, 0.02), rgba=grey),
        A.visual(A.cylinder_geometry(0.006, SUCTION_LENGTH - 0.04), (0, 0, 0.04 + (SUCTION_LENGTH - 0.04) / 2), rgba=dark),
    )
    # tip frame: origin at the end of the cup, z pointing back toward the flange
    tip = A.link(
        "tip",
        A.inertial(0.01, (1e-6, 1e-6, 1e-6)),
        A.visual(A.cylinder_geometry(SUCTION_TIP_RADIUS + 0.002, 0.01), (0, 0, 0.005), rgba=dark),
        A.collision(A.cylinder_geometry(SUCTION_TIP_RADIUS, 0.01), (0, 0, 0.005)),
        A.contact(1.0),
    )
    joints = [
        _fixed("suction_body_joint", "tool0", "suction_body"),
        _fixed("suction_tip_joint", "suction_body", "tip", (0, 0, SUCTION_LENGTH), (PI, 0, 0)),
    ]
    return [body, tip], joints


def _spatula_links():
    grey, light = (0.55, 0.55, 0.58, 1.0), (0.8, 0.8, 0.8, 1.0)
    lip_z = SPATULA_BOTTOM + SPATULA_LIP[2] / 2
    blade_z = SPATULA_BOTTOM + SPATULA_LIP[2] + SPATULA_BLADE[2] / 2
    blade_top = SPATULA_BOTTOM + SPATULA_LIP[2] + SPATULA_BLADE[2]
    shaft = SPATULA_LENGTH - blade_top
    body = A.link(
        "spatula_body",
        A.inertial(0.05, (2e-5, 2e-5, 1e-5)),
        A.visual(A.cylinder_geometry(0.008, shaft), (0, 0, shaft / 2), rgba=grey),
    )
    blade, lip = A.box_geometry(SPATULA_BLADE), A.box_geometry(SPATULA_LIP)
    tip = A.link(
        "tip",
        A.inertial(0.02, (1e-5, 1e-5, 1e-5)),
        A.visual(blade, (0, 0, blade_z), rgba=light),
        A.collision(blade, (0, 0, blade_z)),
        A.visual(lip, (0, 0, lip_z), rgba=light),
        A.collision(lip, (0, 0, lip_z)),
        A.contact(0.5)[: -len("</contact>")]
        + f'<stiffness value="{A._f(SPATULA_CONTACT[0])}"/><damping value="{A._f(SPATULA_CONTACT[1])}"/></contact>',
    )
    joints = [
        _fixed("spatula_body_joint", "tool0", "spatula_body"),
        _fixed("spatula_tip_joint", "spatula_body", "tip", (0, 0, SPATULA_LENGTH), (PI, 0, 0)),
    ]
    return [body, tip], joints


@A.register("ur5-suction")
def _ur5_suction():
    links, joints = _suction_links()
    return {"ur5-suction.urdf": ur5_urdf(links, joints)}


@A.register("ur5-spatula")
def _ur5_spatula():
    links, joints = _spatula_links()
    return {"ur5-spatula.urdf": ur5_urdf(links, joints)}


def _invert(client, pos, rot):
    return client.invertTransform(pos, rot)


class Suction:
    """Suction cup at the robot's tip link.

    ``activate`` attaches the object the tip touches (the last contact point, as the original)
    with a fixed constraint if it is in ``rigid_ids()``; ``release`` drops it.
    """

    urdf = "ur5-suction"

    def __init__(self, client, robot, rigid_ids):
        self.p = client
        self.robot = robot
        self.rigid_ids = rigid_ids  # callable -> collection of body ids that can be grasped
        self.constraint: int | None = None
        self.held: int | None = None
        self.activated = False

    def activate(self) -> None:
        if self.activated:
            return
        points = self.p.getContactPoints(bodyA=self.robot.id, linkIndexA=self.robot.tip)
        points = [pt for pt in points if pt[2] != self.robot.id]
        if points:
            obj, obj_link = points[-1][2], points[-1][4]
            if obj in self.rigid_ids() and obj_link == -1:
                tip_state = self.p.getLinkState(self.robot.id, self.robot.tip, computeForwardKinematics=True)
                tip_pos, tip_rot = tip_state[0], tip_state[1]
                obj_pos, obj_rot = self.p.getBasePositionAndOrientation(obj)
                inv_pos, inv_rot = _invert(self.p, tip_pos, tip_rot)
                rel_pos, rel_rot = self.p.multiplyTransforms(inv_pos, inv_rot, obj_pos, obj_rot)
                self.constraint = self.p.createConstraint(
                    parentBodyUniqueId=self.robot.id, parentLinkIndex=self.robot.tip,
                    childBodyUniqueId=obj, childLinkIndex=-1, jointType=self.p.JOINT_FIXED,
                    jointAxis=(0, 0, 0), parentFramePosition=rel_pos, parentFrameOrientation=rel_rot,
                    childFramePosition=(0, 0, 0), childFrameOrientation=(0, 0, 0, 1),
                )
                self.held = obj
            self.activated = True

    def release(self) -> None:
        if self.constraint is not None:
            try:
                self.p.removeConstraint(self.constraint)
            except Exception:  # the body may have been removed with the constraint
                pass
        self.constraint = None
        self.held = None
        self.activated = False

    def detect_contact(self) -> bool:
        if self.held is not None:
            points = self.p.getContactPoints(bodyA=self.held)
        else:
            points = self.p.getContactPoints(bodyA=self.robot.id, linkIndexA=self.robot.tip)
        return any(pt[2] != self.robot.id for pt in points)

    def check_grasp(self) -> bool:
        return self.constraint is not None


class Spatula:
    """Spatula blade at the robot's tip link; nothing to activate."""

    urdf = "ur5-spatula"

    def __init__(self, client, robot, rigid_ids):
        self.p = client
        self.robot = robot
        self.rigid_ids = rigid_ids
        self.held = None

    def activate(self) -> None:
        pass

    def release(self) -> None:
        pass

    def detect_contact(self) -> bool:
        points = self.p.getContactPoints(bodyA=self.robot.id, linkIndexA=self.robot.tip)
        return any(pt[2] != self.robot.id for pt in points)

    def check_grasp(self) -> bool:
        return False


END_EFFECTORS = {"suction": Suction, "spatula": Spatula}
