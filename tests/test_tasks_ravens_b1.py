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
from cliport.envs.task import COLORS, apply, invert, yaw_pose  # noqa: E402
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


# ---------------------------------------------------------------------------------------------
# align-box-corner


def _box_corners(pose, size):
    half = np.array([size[0] / 2, size[1] / 2])
    local = np.array([[sx * half[0], sy * half[1], 0.0] for sx in (-1, 1) for sy in (-1, 1)]).T
    return apply(pose, local)


def test_align_box_corner_targets_fill_the_marker():
    """Each of the four targets puts a box corner exactly on the marker's inner corner, with the
    whole box on the marker's side of it."""
    from cliport.envs.tasks.align_box_corner import corner_targets

    rng = np.random.default_rng(0)
    for _ in range(20):
        size = (rng.uniform(0.05, 0.15), rng.uniform(0.05, 0.15), 0.03)
        marker = yaw_pose((rng.uniform(0.3, 0.7), rng.uniform(-0.4, 0.4), 0.0), rng.uniform(0, 2 * math.pi))
        targets = corner_targets(marker, size)
        assert len(targets) == 4
        yaws = set()
        for target in targets:
            local = apply(invert(marker), _box_corners(target, size))
            assert np.min(np.linalg.norm(local[:2] - np.array([[size[0] / 2], [size[1] / 2]]), axis=0)) < 1e-9
            assert np.all(local[0] <= size[0] / 2 + 1e-9) and np.all(local[1] <= size[1] / 2 + 1e-9)
            yaws.add(round(math.degrees(yaw_from_quat(target[1]) - yaw_from_quat(marker[1])) % 360) % 360)
        assert yaws == {0, 90, 180, 270}
    # the marker's two strips meet just outside that corner
    path = assets_ravens.corner(0.1, 0.06)
    text = open(path).read()
    assert 'xyz="0.0275 0.0325 0"' in text and 'xyz="0.0525 0.0075 0"' in text


def test_align_box_corner_scene_reward_and_visibility():
    from cliport.envs.tasks.align_box_corner import AlignBoxCorner

    assert get_task("align-box-corner") == (AlignBoxCorner, {})
    env = make("align-box-corner", mode="train")
    try:
        for seed in range(0, 20, 2):  # a clearly oblong box
            obs, info = env.reset(seed=seed)
            size = env.task.box_size
            if abs(size[0] - size[1]) > 0.03:
                break
        assert info["max_steps"] == 3 and info["lang_goal"] == "align the brown box with the green corner"
        assert env.task.completion == "done with alignment"
        assert 0.05 <= size[0] <= 0.15 and 0.05 <= size[1] <= 0.15 and 0.01 <= size[2] <= 0.06
        (goal,) = env.task.goals
        (box, symmetry), = goal.objs
        assert symmetry == pytest.approx(2 * math.pi) and len(goal.targets) == 4 and goal.metric == "pose"
        assert np.array_equal(goal.matches, np.ones((1, 4)))
        shade = np.array(env.object_colors[box][:3]) / (np.array((156, 117, 95)) / 255)
        assert np.allclose(shade, shade[0], atol=1e-6) and 0.5 <= shade[0] < 1.5
        assert env.task.step_reward(env, goal) == 0.0

        # the green corner is visible where its pose and the box size put it
        marker = env.task.corner_pose
        sx, sy = size[:2]
        strips = rects([((0.055, 0.005), (sx / 2 - 0.0225, sy / 2 + 0.0025)),
                        ((0.005, 0.055), (sx / 2 + 0.0025, sy / 2 - 0.0225))])
        share, cells = footprint_share(obs, marker, strips, (0, 255, 0), chroma=True)
        assert cells > 40 and share > 0.6, (share, cells)
        away = (np.asarray(marker[0]) + [0.0, 0.2 if marker[0][1] < 0 else -0.2, 0.0], marker[1])
        assert footprint_share(obs, away, strips, (0, 255, 0), chroma=True)[0] < 0.2

        lift = np.array([0.0, 0.0, size[2] / 2])
        for target in goal.targets:
            place(env, box, (np.asarray(target[0]) + lift, target[1]))
            assert env.task.step_reward(env, goal) == pytest.approx(1.0)
        # a quarter turn about the box's own centre leaves the corner
        t0 = goal.targets[0]
        place(env, box, yaw_pose(np.asarray(t0[0]) + lift, yaw_from_quat(t0[1]) + math.pi / 2))
        assert env.task.step_reward(env, goal) == 0.0
    finally:
        env.close()


@pytest.mark.slow
def test_align_box_corner_oracle():
    check_oracle("align-box-corner", "val")


# ---------------------------------------------------------------------------------------------
# palletizing-boxes


def test_palletizing_stack_layout():
    from cliport.envs.tasks.palletizing_boxes import STACK_SIZE, ZONE_SIZE, stack_layout

    layout = stack_layout()
    assert len(layout) == 18
    layers = {}
    for size, pos in layout:
        layers.setdefault(round(pos[2], 6), []).append((size, pos))
        assert abs(pos[0]) + size[0] / 2 <= STACK_SIZE[0] / 2 + 1e-9 <= ZONE_SIZE[0] / 2
        assert abs(pos[1]) + size[1] / 2 <= STACK_SIZE[1] / 2 + 1e-9 <= ZONE_SIZE[1] / 2
    assert len(layers) == 3 and all(len(v) == 6 for v in layers.values())
    long_axes = [int(np.argmax(v[0][0][:2])) for _, v in sorted(layers.items())]
    assert long_axes == [1, 0, 1]  # each layer turned a quarter from the one below
    assert layout[0][0] == pytest.approx(((0.19 - 0.02) / 3, (0.19 - 0.01) / 2, (0.19 - 0.02) / 3))


def test_palletizing_scene_spawn_and_reward():
    from cliport.envs.tasks.palletizing_boxes import PalletizingBoxes, SPAWN_POSITION, ZONE_POSITION

    assert get_task("palletizing-boxes") == (PalletizingBoxes, {})
    env = make("palletizing-boxes", mode="val")
    try:
        obs, info = env.reset(seed=1)
        task = env.task
        assert info["max_steps"] == 30 and info["lang_goal"] == "stack all the boxes on the pallet"
        assert task.completion == "done stacking boxes."
        (goal,) = task.goals
        boxes = [b for b, _ in goal.objs]
        assert len(boxes) == 18 and goal.metric == "zone" and not goal.replace
        assert np.array_equal(goal.matches, np.eye(18))
        # one box handed out in the spawn half of the table, the others parked off it
        ys = np.array([env.pose(b)[0][1] for b in boxes])
        spawned = [b for b, y in zip(boxes, ys) if -0.5 <= y <= 0.0]
        assert len(spawned) == 1 and np.sum(ys < -0.5) == 17 and len(task.to_spawn) == 17
        assert np.linalg.norm(env.pose(spawned[0])[0][:2] - np.array(SPAWN_POSITION[:2])) < 0.02
        # targets: inside the pallet's footprint
        for t in goal.targets:
            assert abs(t[0][0] - ZONE_POSITION[0]) < 0.1 and abs(t[0][1] - ZONE_POSITION[1]) < 0.1
        assert task.step_reward(env, goal) == 0.0

        # the pallet is visible: its top boards' footprint has the pallet's colour
        top = rects([((s[0], s[1]), c[:2]) for s, c in assets_ravens.pallet_boxes() if c[2] > 0.01], margin=-PIXEL_SIZE)
        share, cells = footprint_share(obs, task.zone_pose, top, np.array(assets_ravens.PALLET_WOOD[:3]) * 255)
        assert cells > 2000 and share > 0.9, (share, cells)

        # moving the handed-out box onto the pallet scores 1/18 and hands out the next box
        first = spawned[0]
        index = boxes.index(first)
        place(env, first, goal.targets[index])
        reward, _ = task.reward(env)
        assert reward == pytest.approx(1 / 18) and len(task.to_spawn) == 16
        ys = np.array([env.pose(b)[0][1] for b in boxes])
        assert np.sum((ys >= -0.5) & (ys <= 0.0)) == 1 and env.pose(first)[0][1] > 0.0

        # every box at its target: full reward; boxes left over when the hand-out list is empty
        # end the episode (the original's "toppled" rule)
        for b, t in zip(boxes, goal.targets):
            place(env, b, t)
        assert task.step_reward(env, goal) == pytest.approx(1.0)
        place(env, boxes[0], (np.array([0.5, -0.3, 0.05]), np.array([0, 0, 0, 1.0])))
        assert task.step_reward(env, goal) == pytest.approx(17 / 18)
        task.to_spawn = []
        task.spawn_box(env)
        assert task.goals == [] and task.done()
    finally:
        env.close()


@pytest.mark.slow
def test_palletizing_oracle():
    check_oracle("palletizing-boxes", "train", seeds=[0])


# ---------------------------------------------------------------------------------------------
# sweeping-piles


def test_sweeping_piles_scene_reward_and_visibility():
    from cliport.envs.tasks.separating_piles import SeparatingPiles
    from cliport.envs.tasks.sweeping_piles import ZONE_SIZE, SweepingPiles

    assert get_task("sweeping-piles") == (SweepingPiles, {})
    env = make("sweeping-piles", mode="test")
    try:
        obs, info = env.reset(seed=10_001)
        task = env.task
        assert isinstance(task, SeparatingPiles) and task.ee == "spatula" and task.primitive == "push"
        assert info["max_steps"] == 20 and info["lang_goal"] == "push the pile of blocks into the green square"
        assert task.completion == "done sweeping."
        (goal,) = task.goals
        assert len(goal.objs) == 50 and goal.metric == "zone" and goal.replace and not goal.rotations
        object_points, zones = goal.params
        ((zone_pose, zone_size),) = zones
        assert zone_size == ZONE_SIZE == (0.12, 0.12, 0.0)
        assert all(object_points[b].shape == (3, 1) for b, _ in goal.objs)
        (zone,) = env.obj_ids["fixed"]
        assert np.allclose(env.pose(zone)[0][:2], zone_pose[0][:2])
        blocks = [b for b, _ in goal.objs]
        assert all(np.allclose(env.object_colors[b][:3], COLORS["red"]) for b in blocks)

        # the zone outline is visible
        side, width = assets.ZONE_OUTLINE_SIDE, assets.ZONE_LINE_WIDTH
        h = side / 2 - width / 2
        lines = rects([((side, width), (0, h)), ((side, width), (0, -h)), ((width, side), (h, 0)), ((width, side), (-h, 0))],
                      margin=0.0)
        share, cells = footprint_share(obs, zone_pose, lines, (0, 255, 0), chroma=True)
        assert cells > 200 and share > 0.7, (share, cells)

        # the score is the fraction of blocks inside the zone
        inside_before = 50 - len(task.blocks_outside(env, goal))
        outside = task.blocks_outside(env, goal)
        for k, i in enumerate(outside[:10]):
            offset = np.array([-0.04 + 0.02 * (k % 5), -0.02 + 0.04 * (k // 5), 0.005])
            place(env, blocks[i], (np.asarray(zone_pose[0]) + offset, (0, 0, 0, 1.0)))
        assert task.step_reward(env, goal) == pytest.approx((inside_before + 10) / 50)
    finally:
        env.close()


@pytest.mark.slow
def test_sweeping_piles_oracle():
    check_oracle("sweeping-piles", "train", seeds=[0])
