"""Demo-conditioned Ravens tasks: block-insertion, place-red-in-green, align-box-corner,
palletizing-boxes, sweeping-piles. Registry entries and settings, scene contents, the reward
on hand-placed objects, the targets' visibility in the fused colour heightmap, and the oracle.

The oracle tests run ``CLIPORT_ORACLE_EPISODES`` seeded episodes per task (default 2; 10 for
the full check, which requires 9 of 10 to reach total reward 0.99).
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("gymnasium")

from cliport.envs import assets, assets_ravens, get_task, make  # noqa: E402
from cliport.envs.task import COLORS, apply, invert, multiply, yaw_pose  # noqa: E402
from cliport.geometry import PIXEL_SIZE, TASK_BOUNDS, yaw_from_quat  # noqa: E402

ORACLE_EPISODES = int(os.environ.get("CLIPORT_ORACLE_EPISODES", "2"))


@pytest.fixture(autouse=True, scope="module")
def _asset_cache(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    yield
    assets.set_cache_dir(None)


def run_oracle(env, seed):
    obs, info = env.reset(seed=seed)
    failures = []
    for _ in range(info["max_steps"]):
        action = env.oracle_action()
        if action is None:
            break
        obs, reward, terminated, truncated, info = env.step(action)
        if "failure" in info:
            failures.append(info["failure"])
        if terminated or truncated:
            break
    return info, failures


def check_oracle(task_id, mode="train", seeds=None):
    env = make(task_id, mode=mode)
    try:
        first = {"train": 0, "val": 1, "test": 10_001}[mode]
        seeds = seeds or [first + 2 * i for i in range(ORACLE_EPISODES)]
        scores, failures = [], []
        for seed in seeds:
            info, fails = run_oracle(env, seed)
            scores.append(info["score"])
            failures += fails
        successes = sum(s > 0.99 for s in scores)
        print(f"oracle {task_id} ({mode}): {successes}/{len(seeds)}; scores {[round(s, 3) for s in scores]}; {failures}")
        needed = len(seeds) - len(seeds) // 10
        assert successes >= needed, (scores, failures)
    finally:
        env.close()


def place(env, body, pose):
    env.client.resetBasePositionAndOrientation(body, [float(x) for x in pose[0]], [float(x) for x in pose[1]])


def rects(parts, margin=PIXEL_SIZE / 2):
    """Footprint test of rectangles ``[(size_xy, centre_xy)]`` (object frame), each grown by
    ``margin`` (half a cell by default, so that lines thinner than a cell still cover cells)."""

    def inside(x, y):
        hit = np.zeros(x.shape, dtype=bool)
        for (sx, sy), (cx, cy) in parts:
            hit |= (np.abs(x - cx) <= sx / 2 + margin) & (np.abs(y - cy) <= sy / 2 + margin)
        return hit

    return inside


def disc(radius, centre=(0.0, 0.0)):
    return lambda x, y: (x - centre[0]) ** 2 + (y - centre[1]) ** 2 <= radius * radius


def footprint_share(obs, pose, inside, rgb, chroma=False):
    """Share of the heightmap cells of a footprint (``inside(x, y)`` in the frame of ``pose``,
    tested at the cell centres) whose fused colour is nearer ``rgb`` (0..255) than the table's
    (the median colour of the whole map); with ``chroma`` nearer in direction (hue and
    saturation, whatever the shading), for colored targets on the gray table. Also returns how
    many cells the footprint has."""
    rows, cols = obs["color"].shape[:2]
    u, v = np.mgrid[0:rows, 0:cols]
    world = np.stack([
        TASK_BOUNDS[0, 0] + (v.ravel() + 0.5) * PIXEL_SIZE,
        TASK_BOUNDS[1, 0] + (u.ravel() + 0.5) * PIXEL_SIZE,
        np.zeros(u.size),
    ])
    local = apply(invert(pose), world)
    hit = inside(local[0], local[1])
    all_colors = obs["color"].reshape(-1, 3).astype(np.float64)
    table = np.median(all_colors, axis=0)
    color = all_colors[hit]
    rgb = np.asarray(rgb, dtype=np.float64)
    if chroma:
        unit = color / (np.linalg.norm(color, axis=1, keepdims=True) + 1e-9)
        near = unit @ (rgb / np.linalg.norm(rgb)) > unit @ (table / np.linalg.norm(table))
    else:
        near = np.linalg.norm(color - rgb, axis=1) < np.linalg.norm(color - table, axis=1)
    return float(near.mean()) if near.size else 0.0, int(hit.sum())


# ---------------------------------------------------------------------------------------------
# block-insertion


def test_block_insertion_settings_and_scene():
    from cliport.envs.tasks.block_insertion import BlockInsertion

    assert get_task("block-insertion") == (BlockInsertion, {})
    env = make("block-insertion", mode="val")
    try:
        obs, info = env.reset(seed=1)
        task = env.task
        assert info["max_steps"] == 3 and task.pos_eps == 0.01 and task.rot_eps == pytest.approx(math.radians(15))
        assert info["lang_goal"] == "put the L shape block in the L shape hole"
        assert task.completion == "done with insertion."
        (goal,) = task.goals
        (block, symmetry), = goal.objs
        (fixture,) = env.obj_ids["fixed"]
        assert env.obj_ids["rigid"] == [block] and symmetry == pytest.approx(2 * math.pi)
        assert goal.metric == "pose" and goal.rotations and not goal.replace and goal.max_reward == 1.0
        target = goal.targets[0]
        assert np.allclose(env.pose(fixture)[0], target[0], atol=1e-6)
        assert target[0][2] == pytest.approx(0.02)
        assert task.step_reward(env, goal) == 0.0
    finally:
        env.close()


def test_block_insertion_reward_needs_the_one_fitting_rotation():
    env = make("block-insertion", mode="train", renderer="tiny")
    try:
        env.reset(seed=4)
        goal = env.task.goals[0]
        block = goal.objs[0][0]
        target = goal.targets[0]
        yaw = yaw_from_quat(target[1])
        place(env, block, target)
        assert env.task.step_reward(env, goal) == pytest.approx(1.0)
        for turn in (math.pi / 2, math.pi, 3 * math.pi / 2):  # the L has no rotational symmetry
            place(env, block, yaw_pose(target[0], yaw + turn))
            assert env.task.step_reward(env, goal) == 0.0
        place(env, block, yaw_pose(target[0], yaw + math.radians(10)))
        assert env.task.step_reward(env, goal) == pytest.approx(1.0)
        place(env, block, (np.asarray(target[0]) + [0.015, 0.0, 0.0], target[1]))
        assert env.task.step_reward(env, goal) == 0.0
        # a completed goal pops and ends the episode
        place(env, block, target)
        reward, _ = env.task.reward(env)
        assert reward == pytest.approx(1.0) and env.task.done() and env.task.lang_goal == "done with insertion."
    finally:
        env.close()


def test_block_insertion_ell_fits_the_fixture_hole():
    """With the ell at the fixture's pose, no wall overlaps it and every wall is within 1 cm."""
    ell = [((s[0], s[1]), c[:2]) for s, c in assets_ravens.ELL_BOXES]
    walls = [((s[0], s[1]), c[:2]) for s, c in assets_ravens.FIXTURE_WALLS]

    def overlap(a, b):
        (sa, ca), (sb, cb) = a, b
        return all(abs(ca[k] - cb[k]) < (sa[k] + sb[k]) / 2 for k in range(2))

    assert not any(overlap(e, w) for e in ell for w in walls)
    grown = [((s[0] + 0.02 + 0.002, s[1] + 0.02 + 0.002), c) for s, c in ell]
    assert all(any(overlap(g, w) for g in grown) for w in walls)


def test_block_insertion_fixture_is_visible():
    env = make("block-insertion", mode="test")
    try:
        for seed in (10_001, 10_003):
            obs, _ = env.reset(seed=seed)
            fixture = env.obj_ids["fixed"][0]
            walls = rects([((s[0], s[1]), c[:2]) for s, c in assets_ravens.FIXTURE_WALLS])
            share, cells = footprint_share(obs, env.pose(fixture), walls, np.array(assets_ravens.GRAY[:3]) * 255)
            assert cells > 50 and share > 0.6, (seed, share, cells)
            # the same outline 5 cm away is not there
            off = (env.pose(fixture)[0] + [0.05, 0.05, 0.0], env.pose(fixture)[1])
            assert footprint_share(obs, off, walls, np.array(assets_ravens.GRAY[:3]) * 255)[0] < 0.4
            block = env.obj_ids["rigid"][0]
            ell = rects([((s[0], s[1]), c[:2]) for s, c in assets_ravens.ELL_BOXES], margin=-PIXEL_SIZE)
            share, cells = footprint_share(obs, env.pose(block), ell, np.array(assets_ravens.RED[:3]) * 255)
            assert share > 0.9, (seed, share, cells)
    finally:
        env.close()


@pytest.mark.slow
def test_block_insertion_oracle():
    check_oracle("block-insertion", "train")


# ---------------------------------------------------------------------------------------------
# place-red-in-green


def _color_name(env, body):
    rgba = env.object_colors[body]
    return min(COLORS, key=lambda c: sum((a - b) ** 2 for a, b in zip(COLORS[c], rgba[:3])))


def test_place_red_in_green_scene():
    from cliport.envs.tasks.place_red_in_green import PlaceRedInGreen

    assert get_task("place-red-in-green") == (PlaceRedInGreen, {})
    for mode, seeds in (("train", (0, 4)), ("test", (10_001,))):
        env = make("place-red-in-green", mode=mode)
        try:
            for seed in seeds:
                obs, info = env.reset(seed=seed)
                (goal,) = env.task.goals
                n_blocks, n_bowls = len(goal.objs), len(goal.targets)
                assert 1 <= n_blocks <= n_bowls <= 3
                assert info["max_steps"] == 10 and env.task.pos_eps == 0.05
                assert info["lang_goal"] == "put the red blocks in a green bowl"
                assert goal.metric == "pose" and not goal.replace and goal.rotations
                assert np.array_equal(goal.matches, np.ones((n_blocks, n_bowls)))
                bowls = env.obj_ids["fixed"]
                assert len(bowls) == n_bowls and all(_color_name(env, b) == "green" for b in bowls)
                blocks = [b for b, _ in goal.objs]
                assert all(_color_name(env, b) == "red" for b in blocks)
                # six rigid distractors: blocks never red, bowls never green, colors in COLORS order
                distractors = [b for b in env.obj_ids["rigid"] if b not in blocks]
                assert len(distractors) == 6
                for k, body in enumerate(distractors):
                    is_block = env.object_sizes[body] == (0.04, 0.04, 0.04)
                    allowed = [c for c in COLORS if c != ("red" if is_block else "green")]
                    assert _color_name(env, body) == allowed[k % len(allowed)]
                assert env.task.step_reward(env, goal) == 0.0
                # the green bowls are visible in the fused colour map
                centre = getattr(assets, "BOWL_OFFSET", (0.0, 0.0))
                radius = assets.BOWL_RADIUS - PIXEL_SIZE
                for target in goal.targets:
                    share, cells = footprint_share(obs, target, disc(radius, centre), np.array(COLORS["green"]) * 255, chroma=True)
                    assert cells > 800 and share > 0.9, (seed, share)
        finally:
            env.close()


def test_place_red_in_green_reward_counts_blocks_in_any_green_bowl():
    env = make("place-red-in-green", mode="train", renderer="tiny")
    try:
        for seed in range(0, 40, 2):  # a scene with two red blocks and more than one bowl
            env.reset(seed=seed)
            goal = env.task.goals[0]
            if len(goal.objs) == 2 and len(goal.targets) >= 2:
                break
        else:
            pytest.fail("no scene with two red blocks in 20 seeds")
        (a, _), (b, _) = goal.objs
        bowl0, bowl1 = goal.targets[:2]
        lift = np.array([0.0, 0.0, 0.03])
        place(env, a, (bowl0[0] + lift + [0.04, 0.0, 0.0], bowl0[1]))  # 4 cm off centre still counts
        assert env.task.step_reward(env, goal) == pytest.approx(0.5)
        place(env, b, (bowl1[0] + lift, (0.0, 0.0, 0.38, 0.92)))  # any rotation
        assert env.task.step_reward(env, goal) == pytest.approx(1.0)
        place(env, b, (bowl1[0] + lift + [0.0, 0.06, 0.0], bowl1[1]))  # 6 cm off: outside
        assert env.task.step_reward(env, goal) == pytest.approx(0.5)
    finally:
        env.close()


@pytest.mark.slow
def test_place_red_in_green_oracle():
    check_oracle("place-red-in-green", "val")
