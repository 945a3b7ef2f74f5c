"""End effectors: the suction cup (E.2) and the spatula (E.3), in two mounts.

``rigid``: each end effector contributes the links that hang from the UR5 flange (``tool0``)
in the robot URDF and ends in a link named ``tip`` (the IK target). The suction cup's only
colliding part is a thin cylinder at the tip; the spatula's is its blade.

``constraint`` (the original's): the robot URDF ends in a bare ``tip`` link 12 cm out of the
flange (the original's IK target, its UR5's ``tool_tip``), and the tool is separate bodies held
to ``tool0`` by fixed constraints with the original's frames and maximum forces: the suction
base (visual only, 1 cm behind the flange, 500 N, PyBullet's default) and head (8 cm out, 50 N;
its tip link's cylinder, 1 mm radius and 2.8 cm long, ends 3 mm beyond the IK target), or the
spatula (1 cm behind the flange, 500 N; its lip's bottom 5 mm beyond the IK target). The
original's bodies had 0.1 kg links with unit inertia, kept here; so the tool lags and gives way
where the constraint force runs out. The original's meshes are replaced by primitive shapes.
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

TOOL_MOUNTS = ("rigid", "constraint")
#: the constraint mount (the original's numbers): the IK target's distance from the flange, the
#: constraints' child frames (the point of the tool body held at the flange) and maximum forces
MOUNT_TIP = 0.12
SUCTION_BASE_FRAME, SUCTION_BASE_FORCE = (0.0, 0.0, 0.01), 500.0
SUCTION_HEAD_FRAME, SUCTION_HEAD_FORCE = (0.0, 0.0, -0.08), 50.0
SUCTION_HEAD_TIP = 0.029  # head frame to its tip link
SUCTION_HEAD_CYLINDER = (0.001, 0.028)  # radius, length, centred on the tip link
SPATULA_BASE_FRAME, SPATULA_BASE_FORCE = (0.0, 0.0, 0.01), 500.0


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


@A.register("ur5-tip")
def _ur5_tip():
    """The arm for the constraint mount: a bare ``tip`` link (no geometry) at the IK target."""
    tip = A.link("tip", A.inertial(0.001, (1e-6, 1e-6, 1e-6)))
    return {"ur5-tip.urdf": ur5_urdf([tip], [_fixed("tip_joint", "tool0", "tip", (0, 0, MOUNT_TIP), (PI, 0, 0))])}


def _tool_contact() -> str:
    # the original tool links' contact parameters
    return A.contact(1.0, 0.0001)[: -len("</contact>")] + '<inertia_scaling value="3"/></contact>'


_UNIT_INERTIA = (1.0, 1.0, 1.0)  # the original tool links': 0.1 kg with unit inertia


@A.register("suction-base")
def _suction_base():
    orange = (1.0, 0.3, 0.0, 1.0)
    base = A.link(
        "baseLink", _tool_contact(), A.inertial(0.1, _UNIT_INERTIA),
        A.visual(A.cylinder_geometry(0.02, 0.025), (0, 0, 0.0125), rgba=orange),
    )
    mid = A.link(
        "midLink", _tool_contact(), A.inertial(0.1, _UNIT_INERTIA),
        A.visual(A.cylinder_geometry(0.006, 0.06), (0, 0, 0.03), rgba=orange),
    )
    return {"suction-base.urdf": A.robot("suction-base", base, mid, _fixed("base_mid", "baseLink", "midLink", (0, 0, 0.025)))}


@A.register("suction-head")
def _suction_head():
    orange, blue = (1.0, 0.3, 0.0, 1.0), (0.18, 0.51, 0.77, 1.0)
    radius, length = SUCTION_HEAD_CYLINDER
    head = A.link(
        "headLink", _tool_contact(), A.inertial(0.1, _UNIT_INERTIA),
        A.visual(A.cylinder_geometry(0.008, 0.015), (0, 0, 0.0075), rgba=orange),
    )
    tip = A.link(
        "tipLink", _tool_contact(), A.inertial(0.1, _UNIT_INERTIA),
        A.visual(A.cylinder_geometry(SUCTION_TIP_RADIUS + 0.002, length), rgba=blue),
        A.collision(A.cylinder_geometry(radius, length)),
    )
    joint = _fixed("tipJoint", "headLink", "tipLink", (0, 0, SUCTION_HEAD_TIP))
    return {"suction-head.urdf": A.robot("suction-head", head, tip, joint)}


@A.register("spatula-base")
def _spatula_base():
    # the original's blade 11 cm tall along the tool axis (its centre 7.5 cm from the body frame)
    # and the 5 mm lip below it; thin along x, the push direction of the IK target's frame
    dark, light = (0.2, 0.2, 0.2, 1.0), (0.8, 0.8, 0.8, 1.0)
    blade, lip = A.box_geometry(SPATULA_BLADE), A.box_geometry(SPATULA_LIP)
    base = A.link(
        "baseLink", _tool_contact(), A.inertial(0.1, _UNIT_INERTIA),
        A.visual(A.cylinder_geometry(0.02, 0.02), (0, 0, 0.01), rgba=dark),
        A.visual(blade, (0, 0, 0.075), rgba=light), A.collision(blade, (0, 0, 0.075)),
    )
    mid = A.link(
        "midLink", _tool_contact(), A.inertial(0.1, _UNIT_INERTIA),
        A.visual(lip, (0, 0, 0.1075), rgba=light), A.collision(lip, (0, 0, 0.1075)),
    )
    return {"spatula-base.urdf": A.robot("spatula-base", base, mid, _fixed("base_mid", "baseLink", "midLink", (0, 0, 0.025)))}


def _invert(client, pos, rot):
    return client.invertTransform(pos, rot)


def attach_tool(client, robot, asset: str, child_frame, max_force: float) -> tuple[int, int]:
    """Load tool body ``asset`` where a fixed constraint between the flange (``tool0``, frame
    at its origin) and the body's point ``child_frame`` (orientations equal) puts it, create
    that constraint with ``max_force`` and return ``(body, constraint)``. The tool does not
    collide with its own arm."""
    flange = robot.links["tool0"]
    state = client.getLinkState(robot.id, flange, computeForwardKinematics=True)
    pos, rot = client.multiplyTransforms(state[0], state[1], [-float(x) for x in child_frame], (0, 0, 0, 1))
    body = client.loadURDF(A.path(asset), pos, rot)
    constraint = client.createConstraint(
        parentBodyUniqueId=robot.id, parentLinkIndex=flange, childBodyUniqueId=body, childLinkIndex=-1,
        jointType=client.JOINT_FIXED, jointAxis=(0, 0, 0), parentFramePosition=(0, 0, 0),
        childFramePosition=[float(x) for x in child_frame],
    )
    client.changeConstraint(constraint, maxForce=float(max_force))
    for link in range(-1, client.getNumJoints(body)):
        for arm_link in range(-1, client.getNumJoints(robot.id)):
            client.setCollisionFilterPair(body, robot.id, link, arm_link, 0)
    return body, constraint


def _check_mount(mount: str) -> str:
    if mount not in TOOL_MOUNTS:
        raise ValueError(f"tool_mount must be one of {TOOL_MOUNTS}, got {mount!r}")
    return mount


def robot_urdf(ee_cls, mount: str) -> str:
    """The robot asset for end effector class ``ee_cls`` in ``mount``."""
    return ee_cls.urdf if _check_mount(mount) == "rigid" else "ur5-tip"


class Suction:
    """Suction cup: the robot's tip link (``rigid`` mount) or the head body's tip link
    (``constraint`` mount) is ``(body, link)``, its contact part.

    ``activate`` attaches the object that part touches (the last contact point, as the
    original) with a fixed constraint if it is in ``rigid_ids()``; ``release`` drops it.
    """

    urdf = "ur5-suction"

    def __init__(self, client, robot, rigid_ids, mount: str = "rigid"):
        self.p = client
        self.robot = robot
        self.rigid_ids = rigid_ids  # callable -> collection of body ids that can be grasped
        self.mount = _check_mount(mount)
        self.constraint: int | None = None
        self.held: int | None = None
        self.activated = False
        self.tool_ids: tuple[int, ...] = ()
        self.tool_constraints: tuple[int, ...] = ()
        if self.mount == "rigid":
            self.body, self.link = robot.id, robot.tip
        else:
            base, c0 = attach_tool(client, robot, "suction-base", SUCTION_BASE_FRAME, SUCTION_BASE_FORCE)
            head, c1 = attach_tool(client, robot, "suction-head", SUCTION_HEAD_FRAME, SUCTION_HEAD_FORCE)
            self.tool_ids, self.tool_constraints = (base, head), (c0, c1)
            self.body, self.link = head, 0

    def _own(self, body: int) -> bool:
        return body == self.robot.id or body in self.tool_ids

    def activate(self) -> None:
        if self.activated:
            return
        points = self.p.getContactPoints(bodyA=self.body, linkIndexA=self.link)
        points = [pt for pt in points if not self._own(pt[2])]
        if points:
            obj, obj_link = points[-1][2], points[-1][4]
            if obj in self.rigid_ids() and obj_link == -1:
                tip_state = self.p.getLinkState(self.body, self.link, computeForwardKinematics=True)
                tip_pos, tip_rot = tip_state[0], tip_state[1]
                obj_pos, obj_rot = self.p.getBasePositionAndOrientation(obj)
                inv_pos, inv_rot = _invert(self.p, tip_pos, tip_rot)
                rel_pos, rel_rot = self.p.multiplyTransforms(inv_pos, inv_rot, obj_pos, obj_rot)
                self.constraint = self.p.createConstraint(
                    parentBodyUniqueId=self.body, parentLinkIndex=self.link,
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
            points = self.p.getContactPoints(bodyA=self.body, linkIndexA=self.link)
        return any(not self._own(pt[2]) for pt in points)

    def check_grasp(self) -> bool:
        return self.constraint is not None


class Spatula:
    """Spatula blade: the robot's tip link (``rigid`` mount) or a separate body held by a
    constraint (``constraint`` mount); nothing to activate."""

    urdf = "ur5-spatula"

    def __init__(self, client, robot, rigid_ids, mount: str = "rigid"):
        self.p = client
        self.robot = robot
        self.rigid_ids = rigid_ids
        self.mount = _check_mount(mount)
        self.held = None
        self.tool_ids: tuple[int, ...] = ()
        self.tool_constraints: tuple[int, ...] = ()
        if self.mount == "rigid":
            self.body, self.link = robot.id, robot.tip
        else:
            body, constraint = attach_tool(client, robot, "spatula-base", SPATULA_BASE_FRAME, SPATULA_BASE_FORCE)
            self.tool_ids, self.tool_constraints = (body,), (constraint,)
            self.body, self.link = body, None

    def activate(self) -> None:
        pass

    def release(self) -> None:
        pass

    def detect_contact(self) -> bool:
        if self.link is None:
            points = self.p.getContactPoints(bodyA=self.body)
        else:
            points = self.p.getContactPoints(bodyA=self.body, linkIndexA=self.link)
        return any(pt[2] != self.robot.id and pt[2] not in self.tool_ids for pt in points)

    def check_grasp(self) -> bool:
        return False


END_EFFECTORS = {"suction": Suction, "spatula": Spatula}
