"""The simulator's physics options: the contact hold and the tool mount (rigid links of the robot
or the original's separate bodies held by fixed constraints), and their recording with datasets."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pybullet
import pytest
from pybullet_utils import bullet_client

from cliport import envs
from cliport.envs import assets, grippers
from cliport.envs.primitives import PickPlace, offset
from cliport.envs.robot import UR5


@pytest.fixture
def client():
    c = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
    c.setGravity(0, 0, -9.8)
    c.setTimeStep(1.0 / 240)
    c.loadURDF(assets.path("plane"), [0, 0, -0.001], useFixedBase=True)
    yield c
    c.disconnect()


@pytest.mark.parametrize("hold", [True, False])
def test_hold_decides_what_the_motors_are_commanded_after_contact(client, hold):
    robot = UR5(client, assets.path("ur5-suction"))
    ee = grippers.Suction(client, robot, lambda: [])
    down = (np.array([0.5, 0.0, 0.05]), np.array([0.0, 0.0, 0.0, 1.0]))
    assert robot.movep(down, max_steps=3000).ok
    sent = []
    drive = robot.drive
    robot.drive = lambda joints: (sent.append(np.array(joints, dtype=np.float64)), drive(joints))
    res = robot.move_line(down, offset(down, -0.06), step_length=0.0005, ik_every=2, stop=ee.detect_contact,
                          hold=hold)
    assert res.ok and res.stopped
    line_target = sent[-2] if hold else sent[-1]  # with the hold, the last command is the hold's
    assert np.abs(line_target - robot.joint_positions()).max() > 1e-6  # the arm had not reached it
    if hold:
        np.testing.assert_array_equal(robot.command, sent[-1])
        np.testing.assert_allclose(robot.command, robot.joint_positions(), atol=1e-12)
    else:
        # the original pressed on: the motors keep the descent's last target, not the angles
        # the contact stopped the arm at
        np.testing.assert_array_equal(robot.command, line_target)


def test_the_hold_leaves_the_oracle_trajectory_unchanged():
    """After a stopped descent the next motion commands its first target before the next physics
    step, so within the pick-and-place primitive the hold changes no simulated state."""
    out = {}
    for hold in (True, False):
        env = envs.make("place-red-in-green", "train", renderer="tiny", contact_hold=hold)
        try:
            env.reset(seed=3)
            _, _, _, _, info = env.step(env.oracle_action())
            out[hold] = (info["sim_steps"], info["objects"], env.robot.joint_positions())
        finally:
            env.close()
    assert out[True][0] == out[False][0]
    assert out[True][1] == out[False][1]
    np.testing.assert_array_equal(out[True][2], out[False][2])


def test_options_are_checked():
    with pytest.raises(ValueError, match="tool_mount"):
        envs.make("block-insertion", renderer="tiny", tool_mount="glued")
    with pytest.raises(TypeError, match="contact_hold"):
        envs.make("block-insertion", renderer="tiny", contact_hold="yes")


def test_the_defaults_are_the_originals_physics_except_where_a_task_needs_other():
    from cliport.envs.environment import ORIGINAL_PHYSICS

    assert ORIGINAL_PHYSICS == {"contact_hold": False, "tool_mount": "constraint"}
    for task, want in [("block-insertion", ORIGINAL_PHYSICS), ("separating-piles-seen-colors", ORIGINAL_PHYSICS),
                       ("align-rope", {"contact_hold": False, "tool_mount": "rigid"}),
                       ("manipulating-rope", {"contact_hold": False, "tool_mount": "rigid"})]:
        env = envs.make(task, renderer="tiny")
        try:
            assert env.physics == want, task
        finally:
            env.close()
    env = envs.make("align-rope", renderer="tiny", tool_mount="constraint", contact_hold=True)
    try:  # an explicit option wins over the task's
        assert env.physics == {"contact_hold": True, "tool_mount": "constraint"}
    finally:
        env.close()


def test_constraint_mount_suction_is_separate_bodies_held_as_the_original(client):
    robot = UR5(client, assets.path("ur5-tip"))
    ee = grippers.Suction(client, robot, lambda: [], mount="constraint")
    base, head = ee.tool_ids
    assert robot.id not in ee.tool_ids and ee.body == head and ee.link == 0
    flange = robot.links["tool0"]
    forces = {}
    for body, constraint in zip(ee.tool_ids, ee.tool_constraints):
        info = client.getConstraintInfo(constraint)
        assert (info[0], info[1], info[2], info[3], info[4]) == (robot.id, flange, body, -1, client.JOINT_FIXED)
        forces[body] = info[10]
    assert forces == {base: 500.0, head: 50.0}
    # the head's tip cylinder ends 3 mm beyond the IK target, along the tool axis
    tip_pos, tip_rot = robot.tip_pose()
    head_tip = np.array(client.getLinkState(head, 0, computeForwardKinematics=True)[4])
    np.testing.assert_allclose(head_tip + [0, 0, -0.014], tip_pos + [0, 0, -0.003], atol=2e-3)
    # it follows the arm
    target = (np.array([0.45, 0.15, 0.2]), np.array([0.0, 0.0, 0.0, 1.0]))
    assert robot.movep(target, max_steps=3000).ok
    for _ in range(100):
        client.stepSimulation()
    head_tip = np.array(client.getLinkState(head, 0, computeForwardKinematics=True)[4])
    np.testing.assert_allclose(head_tip, target[0] + [0, 0, 0.011], atol=3e-3)


def test_constraint_mount_spatula_is_a_separate_body(client):
    robot = UR5(client, assets.path("ur5-tip"))
    ee = grippers.Spatula(client, robot, lambda: [], mount="constraint")
    (body,), (constraint,) = ee.tool_ids, ee.tool_constraints
    info = client.getConstraintInfo(constraint)
    assert info[2] == body and info[4] == client.JOINT_FIXED and info[10] == 500.0
    # the lip's bottom is 5 mm beyond the IK target
    low = client.getAABB(body, 0)[0][2]
    assert low == pytest.approx(robot.tip_pose()[0][2] - 0.005, abs=2e-3)


def test_constraint_mount_suction_grasps_and_releases():
    env = envs.make("block-insertion", "train", renderer="tiny", tool_mount="constraint")
    try:
        env.reset(seed=0)
        block = env.obj_ids["rigid"][0]
        assert env.ee.body in env.ee.tool_ids and env.robot.id not in env.ee.tool_ids
        pos, _ = env.pose(block)
        top = (np.array([pos[0], pos[1], pos[2] + 0.02]), np.array([0.0, 0.0, 0.0, 1.0]))
        prim = PickPlace()
        assert env.robot.movep(offset(top, 0.2), step=env.sim_step, max_steps=3000).ok
        assert prim._descend(env, offset(top, 0.2), top).stopped
        env.ee.activate()
        assert env.ee.check_grasp() and env.ee.held == block
        here = env.robot.tip_pose()
        assert env.robot.move_line(here, offset((here[0], top[1]), 0.1), step_length=0.003, step=env.sim_step).ok
        assert env.pose(block)[0][2] > pos[2] + 0.08
        env.ee.release()
        assert not env.ee.check_grasp()
        env.step_simulation(240)
        assert env.pose(block)[0][2] < pos[2] + 0.01
    finally:
        env.close()


@pytest.mark.parametrize("task", ["block-insertion", "put-block-in-bowl-seen-colors"])
def test_the_oracle_solves_an_episode_with_the_default_physics(task):
    env = envs.make(task, "train", renderer="tiny")
    try:
        _, info = env.reset(seed=0)
        assert info["physics"] == {"contact_hold": env.contact_hold, "tool_mount": env.tool_mount}
        for _ in range(info["max_steps"]):
            _, _, terminated, truncated, info = env.step(env.oracle_action())
            if terminated or truncated:
                break
        assert info["success"], info.get("failure")
    finally:
        env.close()


def test_physics_is_recorded_with_the_dataset_and_a_mismatch_warns(tmp_path):
    from cliport.data import demos
    from cliport.evaluate import dataset_physics, dataset_renderer

    task = "block-insertion"
    trained = {"contact_hold": True, "tool_mount": "rigid"}
    demos.generate(task, "train", 1, tmp_path, env_options={"renderer": "tiny", **trained}, progress=False)
    manifest = json.loads((tmp_path / f"{task}-train" / "manifest.json").read_text())
    assert manifest["physics"] == trained
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert dataset_physics(tmp_path, task, "val") == trained  # the policy's physics, no warning
    other = {"contact_hold": False, "tool_mount": "rigid"}
    demos.generate(task, "val", 1, tmp_path, env_options={"renderer": "tiny", **other}, progress=False)
    assert json.loads((tmp_path / f"{task}-val" / "manifest.json").read_text())["physics"] == other
    with pytest.warns(UserWarning, match="trained on physics"):
        assert dataset_physics(tmp_path, task, "val") == trained
    # a policy scored on another task's scenes (Table 1: trained on seen colours, tested on
    # unseen) takes its own training data's physics and renderer, not the scored task's
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert dataset_physics(tmp_path, "put-block-in-bowl-unseen-colors", "val", train_task=task) == trained
        assert dataset_renderer(tmp_path, "put-block-in-bowl-unseen-colors", "val", train_task=task) == "tiny"
        # where the training data is not here, the scenes' own record decides, quietly
        assert dataset_physics(tmp_path, task, "val", train_task="packing-boxes") == other
    # a training manifest without the record (written before it existed) warns too
    path = tmp_path / f"{task}-train" / "manifest.json"
    del manifest["physics"]
    path.write_text(json.dumps(manifest))
    with pytest.warns(UserWarning, match="records no physics"):
        assert dataset_physics(tmp_path, task, "val") == {}
