"""The three block tasks: scene contents, instructions, and the oracle's success rate.

The oracle tests run ``CLIPORT_ORACLE_EPISODES`` seeded episodes per variant (3 by default;
set it to 10 for the full check, which requires at least 9 of 10 to reach total reward 0.99).
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")

from cliport.envs import EVAL_COLORS, TRAIN_COLORS, assets, make  # noqa: E402
from cliport.envs.task import COLORS  # noqa: E402
from cliport.envs.tasks.towers_of_hanoi_seq import hanoi_moves  # noqa: E402

VARIANTS = ("seen-colors", "unseen-colors", "full")
TASKS = ("put-block-in-bowl", "stack-block-pyramid-seq", "towers-of-hanoi-seq")
N_EPISODES = int(os.environ.get("CLIPORT_ORACLE_EPISODES", "3"))


@pytest.fixture(autouse=True, scope="module")
def _asset_cache(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    yield
    assets.set_cache_dir(None)


def _color_name(env, body):
    rgba = env.object_colors[body]
    return min(COLORS, key=lambda c: sum((a - b) ** 2 for a, b in zip(COLORS[c], rgba[:3])))


def run_oracle(env, seed):
    obs, info = env.reset(seed=seed)
    for _ in range(info["max_steps"]):
        action = env.oracle_action()
        if action is None:
            break
        obs, reward, terminated, truncated, info = env.step(action)
        if terminated or truncated:
            break
    return info


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
@pytest.mark.parametrize("variant", VARIANTS)
def test_oracle_solves_the_task(task, variant):
    mode = "test" if variant == "unseen-colors" else "train"
    env = make(f"{task}-{variant}", mode=mode)
    try:
        scores, failures = [], []
        for i in range(N_EPISODES):
            info = run_oracle(env, seed=10_000 + 2 * i + 1 if mode == "test" else 2 * i)
            scores.append(info["score"])
            if "failure" in info:
                failures.append(info["failure"])
        successes = sum(s > 0.99 for s in scores)
        print(f"oracle {task}-{variant} ({mode}): {successes}/{N_EPISODES} episodes with total reward > 0.99; "
              f"scores {[round(s, 3) for s in scores]}; failures {failures}")
        needed = N_EPISODES - max(1, N_EPISODES // 10) if N_EPISODES > 1 else 1
        assert successes >= needed, (scores, failures)
    finally:
        env.close()


def test_put_block_in_bowl_scene():
    env = make("put-block-in-bowl-unseen-colors", mode="val")
    try:
        for seed in (1, 3):
            obs, info = env.reset(seed=seed)
            goal = env.task.goals[0]
            n_blocks, n_bowls = len(goal.objs), len(goal.targets)
            assert 1 <= n_blocks <= n_bowls <= 3
            assert info["max_steps"] == n_blocks + 1
            assert env.task.pos_eps == 0.05 and goal.metric == "pose" and not goal.replace and goal.rotations
            assert np.array_equal(goal.matches, np.ones((n_blocks, n_bowls)))
            block_color = _color_name(env, goal.objs[0][0])
            bowl_color = _color_name(env, env.obj_ids["fixed"][0])
            assert block_color in EVAL_COLORS and bowl_color in EVAL_COLORS and block_color != bowl_color
            assert info["lang_goal"] == f"put the {block_color} blocks in a {bowl_color} bowl"
            assert len(env.obj_ids["fixed"]) == n_bowls
            distractors = [b for b in env.obj_ids["rigid"] if b not in [o for o, _ in goal.objs]]
            assert len(distractors) == 6
            others = [c for c in COLORS if c not in (block_color, bowl_color)]
            assert [_color_name(env, b) for b in distractors] == others[:6]
            # nothing starts inside a target bowl
            assert env.task.step_reward(env, goal) == 0.0
    finally:
        env.close()


def test_stack_block_pyramid_scene():
    env = make("stack-block-pyramid-seq-seen-colors", mode="test")
    try:
        obs, info = env.reset(seed=5)
        goals = env.task.goals
        assert len(goals) == 6 and info["max_steps"] == 12
        assert all(g.max_reward == pytest.approx(1 / 6) and g.objs[0][1] == pytest.approx(math.pi / 2) for g in goals)
        colors = [_color_name(env, g.objs[0][0]) for g in goals]
        assert len(set(colors)) == 6 and set(colors) <= set(TRAIN_COLORS)
        c = colors
        assert [g.lang_goal for g in goals] == [
            f"put the {c[0]} block on the lightest brown block",
            f"put the {c[1]} block on the middle brown block",
            f"put the {c[2]} block on the darkest brown block",
            f"put the {c[3]} block on the {c[0]} and {c[1]} blocks",
            f"put the {c[4]} block on the {c[1]} and {c[2]} blocks",
            f"put the {c[5]} block on the {c[3]} and {c[4]} blocks",
        ]
        base = env.obj_ids["fixed"][0]
        base_pos, base_rot = env.pose(base)
        # targets: bottom row 5 cm apart along the stand's y axis, rows 5 cm higher each
        t = [g.targets[0][0] for g in goals]
        assert np.linalg.norm(t[0] - t[1]) == pytest.approx(0.05, abs=1e-6)
        assert t[5][2] - t[0][2] == pytest.approx(0.10, abs=1e-6)
        assert abs(float(np.dot(goals[0].targets[0][1], base_rot))) == pytest.approx(1.0)  # q and -q are the same
    finally:
        env.close()


def test_towers_of_hanoi_scene():
    assert hanoi_moves(3) == [(0, 0, 2), (1, 0, 1), (0, 2, 1), (2, 0, 2), (0, 1, 0), (1, 1, 2), (0, 0, 2)]
    env = make("towers-of-hanoi-seq-full", mode="train")
    try:
        obs, info = env.reset(seed=2)
        goals = env.task.goals
        assert len(goals) == 7 and info["max_steps"] == 14
        disks = env.obj_ids["rigid"]
        assert len(disks) == 3
        names = [_color_name(env, d) for d in disks]
        rods = ("lighter brown side", "middle of the stand", "darker brown side")
        for g, (disk, _, rod) in zip(goals, hanoi_moves(3)):
            assert g.objs[0][0] == disks[disk]
            assert g.lang_goal == f"move the {names[disk]} ring to the {rods[rod]}"
        # the disks start stacked on the first rod, smallest on top
        z = [env.pose(d)[0][2] for d in disks]
        assert z[0] > z[1] > z[2]
        start = goals[4].targets[0][0]  # move 5 goes back to rod 0
        for d in disks:
            assert np.linalg.norm(env.pose(d)[0][:2] - start[:2]) < 0.005
        assert env.task.completion == "solved towers of hanoi."
    finally:
        env.close()


def test_unseen_colors_use_train_colors_in_train_mode():
    env = make("towers-of-hanoi-seq-unseen-colors", mode="train")
    try:
        seen = set()
        for seed in range(4):
            env.reset(seed=seed)
            seen |= {_color_name(env, d) for d in env.obj_ids["rigid"]}
        assert seen <= set(TRAIN_COLORS)
    finally:
        env.close()


#: The original's Hanoi disk collision shapes, measured by ray casts from the axis in the disk's
#: mid-plane: the hole wall at 12.9-13.9 mm, the outer boundary at 31 / 36 / 41 mm.
ORIGINAL_HANOI_HOLE_MM = (12.9, 13.9)
ORIGINAL_HANOI_OUTER_MM = (31.0, 36.0, 41.0)


def test_hanoi_disks_collide_like_the_originals_within_a_millimetre():
    """A ray-cast probe (360 directions) of each disk's collision shape: the hole wall and the
    outer boundary are within 1 mm of the original's at every angle, so a disk on its rod sits
    off its axis by what the original allows (at most 8.9 mm, inside the 1 cm tolerance)."""
    import math

    import pybullet
    from pybullet_utils import bullet_client

    from cliport.envs import assets

    client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
    try:
        angles = np.linspace(0, 2 * np.pi, 360, endpoint=False)
        axis = [(0.0, 0.0, 0.5)] * len(angles)
        far = [(0.1 * math.cos(a), 0.1 * math.sin(a), 0.5) for a in angles]
        for i, outer_mm in enumerate(ORIGINAL_HANOI_OUTER_MM):
            disk = client.loadURDF(assets.path(f"hanoi-disk{i}"), [0, 0, 0.5], useFixedBase=True)
            hole = np.array([h[2] * 100.0 for h in client.rayTestBatch(axis, far)])  # mm from the axis
            outer = np.array([(1.0 - h[2]) * 100.0 for h in client.rayTestBatch(far, axis)])
            assert hole.min() >= ORIGINAL_HANOI_HOLE_MM[0] - 1 and hole.max() <= ORIGINAL_HANOI_HOLE_MM[1] + 1, \
                (i, hole.min(), hole.max())
            assert np.abs(outer - outer_mm).max() <= 1.0, (i, outer.min(), outer.max())
            rod_mm = 1000 * assets.HANOI_ROD_RADIUS
            assert hole.max() - rod_mm <= 8.9 + 1.0  # the largest offset a disk on its rod can take
            client.removeBody(disk)
    finally:
        client.disconnect()


def test_bowl_and_hanoi_disks_are_the_originals():
    """The bowl's walls sit 2.7 cm off its origin like the original mesh's (centre (-2.55, 0.9) cm),
    5.7 cm in radius and 3.6 cm tall (its profile seen from above is the original's:
    ``test_original_scenes.py::test_our_bowls_have_the_originals_profile``); Hanoi disks 3.0 / 3.5 / 4.0 cm outer
    radius, 1.5 cm hole, 1 cm thick, 0.1 kg each, as drawn (their collision shapes are the
    original's too: the test above)."""
    from cliport.envs import assets

    env = make("towers-of-hanoi-seq-seen-colors", mode="train")
    try:
        env.reset(seed=0)
        c = env.client
        bowl = c.loadURDF(assets.path("bowl"), [0.5, 0.0, 0.0], useFixedBase=True)
        lo, hi = (np.array(v) for v in c.getAABB(bowl))
        assert np.allclose((lo[:2] + hi[:2]) / 2, (0.5 - 0.0255, 0.009), atol=0.001)
        assert np.allclose((hi[:2] - lo[:2]) / 2, 0.057, atol=0.001)
        assert hi[2] - max(lo[2], 0.0) == pytest.approx(0.036, abs=0.002)
        for i, outer in enumerate((0.030, 0.035, 0.040)):
            disk = c.loadURDF(assets.path(f"hanoi-disk{i}"), [0.5, 0.3, 0.1])
            assert c.getDynamicsInfo(disk, -1)[0] == pytest.approx(0.1)
            shapes = c.getVisualShapeData(disk)
            radii = [np.hypot(*s[5][:2]) for s in shapes]
            widths = [s[3][0] for s in shapes]
            assert np.allclose(np.array(radii) - np.array(widths) / 2, 0.015)  # the hole
            assert np.allclose(np.array(radii) + np.array(widths) / 2, outer)
            assert np.allclose([s[3][2] for s in shapes], 0.010)
    finally:
        env.close()
