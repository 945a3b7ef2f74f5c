"""The demo-conditioned Ravens tasks towers-of-hanoi, stack-block-pyramid, assembling-kits,
packing-boxes and manipulating-rope: registration, scenes, reward semantics, the targets'
visibility in the fused observation, the oracle, and the multi-demo-conditioned group.

The oracle test runs ``CLIPORT_ORACLE_EPISODES`` seeded episodes per task (1 by default; set
it to 10 for the full check, which requires at least 9 of 10 to reach total reward 0.99).
"""
from __future__ import annotations

import math
import os

import numpy as np
import pytest

pytest.importorskip("pybullet")

from cliport.data.multitask import DEMO_CONDITIONED_TASKS, group_tasks  # noqa: E402
from cliport.envs import assets, kitting, list_tasks, make  # noqa: E402
from cliport.envs.task import COLORS, apply, invert, yaw_pose  # noqa: E402
from cliport.envs.tasks.align_rope import LENGTH, square_corners  # noqa: E402
from cliport.envs.tasks.stack_block_pyramid_seq import BASE_SIZE as STAND_SIZE  # noqa: E402
from cliport.envs.tasks.towers_of_hanoi_seq import ROD_POSITIONS, hanoi_moves  # noqa: E402
from cliport.geometry import BOUNDS, IMAGE_SHAPE, PIXEL_SIZE, yaw_from_quat  # noqa: E402

TASKS = ("towers-of-hanoi", "stack-block-pyramid", "assembling-kits", "packing-boxes", "manipulating-rope")
#: the ten tasks of the paper's appendix table "Performance on Demo-Conditioned Tasks"
PAPER_TASKS = ("block-insertion", "place-red-in-green", "towers-of-hanoi", "align-box-corner", "stack-block-pyramid",
               "palletizing-boxes", "assembling-kits", "packing-boxes", "manipulating-rope", "sweeping-piles")
N_EPISODES = int(os.environ.get("CLIPORT_ORACLE_EPISODES", "1"))
IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


@pytest.fixture(autouse=True, scope="module")
def _asset_cache(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    yield
    assets.set_cache_dir(None)


@pytest.fixture(scope="module")
def envs():
    """One environment per task, built on first use and closed at the end of the module."""
    made = {}

    def get(task, mode="train"):
        if (task, mode) not in made:
            made[task, mode] = make(task, mode)
        return made[task, mode]

    yield get
    for env in made.values():
        env.close()


def _color_name(env, body):
    rgba = env.object_colors[body]
    return min(COLORS, key=lambda c: sum((a - b) ** 2 for a, b in zip(COLORS[c], rgba[:3])))


def _teleport(env, body, position, quat=IDENTITY):
    env.client.resetBasePositionAndOrientation(body, [float(x) for x in position], [float(q) for q in quat])


# ---------------------------------------------------------------------------------------------
# visibility: pixels of the fused observation inside a target's footprint (from its pose and size)

_V, _U = np.meshgrid(np.arange(IMAGE_SHAPE[1]), np.arange(IMAGE_SHAPE[0]))
_PIX_X = BOUNDS[0, 0] + (_V + 0.5) * PIXEL_SIZE
_PIX_Y = BOUNDS[1, 0] + (_U + 0.5) * PIXEL_SIZE


def _local_xy(pose):
    """Pixel centres in the frame of ``pose`` (only its position and yaw): two [320, 160] arrays."""
    pos, yaw = np.asarray(pose[0], dtype=np.float64), yaw_from_quat(pose[1])
    dx, dy = _PIX_X - pos[0], _PIX_Y - pos[1]
    c, s = math.cos(yaw), math.sin(yaw)
    return c * dx + s * dy, -s * dx + c * dy


def rect_footprint(pose, sx, sy, inset=PIXEL_SIZE):
    """Pixels whose centre lies inside the ``sx`` x ``sy`` rectangle at ``pose``, shrunk by
    ``inset`` on every side (so that a pixel straddling the edge is not counted)."""
    lx, ly = _local_xy(pose)
    return (np.abs(lx) < sx / 2 - inset) & (np.abs(ly) < sy / 2 - inset)


def disk_footprint(position, radius):
    return (_PIX_X - position[0]) ** 2 + (_PIX_Y - position[1]) ** 2 < radius ** 2


def polygon_footprint(pose, pieces, inset=PIXEL_SIZE):
    """Pixels inside any convex piece (``[n, 2]`` counter-clockwise, metres, in the pose's
    frame) by at least ``inset`` from every edge."""
    lx, ly = _local_xy(pose)
    out = np.zeros(lx.shape, dtype=bool)
    for poly in pieces:
        inside = np.ones(lx.shape, dtype=bool)
        for a, b in zip(poly, np.roll(poly, -1, axis=0)):
            edge = b - a
            normal = np.array([edge[1], -edge[0]]) / np.linalg.norm(edge)  # outward for ccw
            inside &= (lx - a[0]) * normal[0] + (ly - a[1]) * normal[1] < -inset
        out |= inside
    return out


def near_color(color_img, rgb, ratio=(0.6, 1.05), chroma_tol=0.04):
    """Pixels showing the color ``rgb`` (0..1) under the renderer's shading: the same
    chromaticity (each channel over the channel sum, within ``chroma_tol``) and a brightness of
    ``ratio`` times the reference's (the lights scale colors by about 0.66 to 1). The window
    tells apart the three browns of the stands (brightness 3:2:1, one chromaticity)."""
    ref = np.asarray(rgb[:3], dtype=np.float64) * 255.0
    img = color_img.astype(np.float64)
    total = img.sum(axis=-1)
    chroma = img / np.maximum(total, 1.0)[..., None]
    close = np.abs(chroma - ref / ref.sum()).max(axis=-1) < chroma_tol
    bright = total / ref.sum()
    return close & (bright > ratio[0]) & (bright < ratio[1])


def share(mask, ok, min_pixels):
    n = int(mask.sum())
    assert n >= min_pixels, f"footprint has only {n} pixels"
    return float(ok[mask].mean())


# ---------------------------------------------------------------------------------------------
# registration, scenes and rewards


def test_tasks_are_registered_with_the_original_settings():
    registered = set(list_tasks())
    assert set(TASKS) <= registered
    expected = {  # max_steps, pos_eps, instruction, completion
        "towers-of-hanoi": (14, 0.01, "solve towers of hanoi", "solved towers of hanoi."),
        "stack-block-pyramid": (12, 0.01, "make the {row} row with {blocks}", "done stacking block pyramid."),
        "assembling-kits": (10, 0.01, "put all the blocks inside the holes they fit in", "done assembling blocks."),
        "packing-boxes": (20, 0.01, "pack all the boxes inside the brown box", "done packing boxes."),
        "manipulating-rope": (20, 0.02, "manipulate the rope to complete the square", "done manipulating the rope."),
    }
    from cliport.envs.tasks import make_task

    for task, (max_steps, pos_eps, instruction, completion) in expected.items():
        for mode in ("train", "val", "test"):
            t = make_task(task, mode)
            assert (t.max_steps, t.pos_eps, t.instruction, t.completion) == (max_steps, pos_eps, instruction, completion)
            assert t.rot_eps == pytest.approx(math.radians(15)) and t.ee == "suction" and t.primitive == "pick_place"
    assert make_task("packing-boxes").zone_bounds[2, 1] == pytest.approx(0.08)
    rope = make_task("manipulating-rope")
    assert rope.primitive_options["height"] == 0.02 and rope.primitive_options["speed"] == 0.001


def test_multi_demo_conditioned_group_is_the_ten_ravens_tasks():
    for split in ("train", "val", "test"):
        assert sorted(group_tasks("multi-demo-conditioned", split)) == sorted(PAPER_TASKS)
        everything = group_tasks("multi-all", split)
        assert everything[:10] == list(DEMO_CONDITIONED_TASKS)
        assert len(everything) == len(set(everything)) == 10 + len(group_tasks("multi-language-conditioned", split))
    missing = sorted(set(PAPER_TASKS) - set(list_tasks()))
    assert not missing, f"demo-conditioned tasks not registered: {missing}"


def test_the_demo_conditioned_table_uses_registered_tasks():
    from pathlib import Path

    from cliport import ablate

    path = Path(__file__).resolve().parents[1] / "ablations" / "demo_conditioned.yaml"
    registered = set(list_tasks())
    for scale in (None, "small"):
        table = ablate.load_table(path, scale)
        assert set(table.tasks) <= registered, sorted(set(table.tasks) - registered)
        for row in table.rows:
            if row.train_task:
                assert set(group_tasks(row.train_task, "train")) <= registered
    assert sorted(ablate.load_table(path).tasks) == sorted(PAPER_TASKS)


def test_towers_of_hanoi_scene_and_rewards(envs):
    env = envs("towers-of-hanoi")
    obs, info = env.reset(seed=4)
    task, goals = env.task, env.task.goals
    disks = env.obj_ids["rigid"]
    assert info["lang_goal"] == "solve towers of hanoi" and info["max_steps"] == 14
    assert [_color_name(env, d) for d in disks] == ["red", "yellow", "green"]
    assert len(goals) == 7 and all(g.lang_goal == "solve towers of hanoi" for g in goals)
    base_pose = env.pose(env.obj_ids["fixed"][0])
    rods = [apply(base_pose, np.array(p, dtype=np.float64)) for p in ROD_POSITIONS]
    for g, (disk, _, rod) in zip(goals, hanoi_moves(3)):
        assert g.objs == [(disks[disk], 0.0)] and g.max_reward == pytest.approx(1 / 7)
        assert np.allclose(g.targets[0][0], rods[rod])
    # nothing is done at the start; the first move (smallest disk to the far rod) earns 1/7
    assert task.step_reward(env, goals[0]) == 0.0
    _teleport(env, disks[1], rods[2] + [0, 0, 0.02])  # the wrong disk on the first goal's rod
    assert task.reward(env)[0] == 0.0
    _teleport(env, disks[0], rods[2] + [0, 0, 0.02], yaw_pose((0, 0, 0), 2.0)[1])  # rotation is ignored
    delta, _ = task.reward(env)
    assert delta == pytest.approx(1 / 7) and len(task.goals) == 6 and task.lang_goal == "solve towers of hanoi"
    assert not task.done()


def test_stack_block_pyramid_scene_and_rewards(envs):
    env = envs("stack-block-pyramid")
    obs, info = env.reset(seed=6)
    task, goals = env.task, env.task.goals
    assert info["max_steps"] == 12
    assert [g.lang_goal for g in goals] == [
        "make the bottom row with the green, blue and purple blocks",
        "make the middle row with the yellow and orange blocks",
        "make the top row with the red block",
    ]
    assert [g.max_reward for g in goals] == pytest.approx([1 / 2, 1 / 3, 1 / 6])
    colors = [[_color_name(env, b) for b, _ in g.objs] for g in goals]
    assert colors == [["purple", "blue", "green"], ["yellow", "orange"], ["red"]]
    assert [g.matches.tolist() for g in goals] == [np.ones((n, n), int).tolist() for n in (3, 2, 1)]
    assert all(sym == pytest.approx(math.pi / 2) for g in goals for _, sym in g.objs)
    base_pose = env.pose(env.obj_ids["fixed"][0])
    bottom = [t[0] for t in goals[0].targets]
    assert np.allclose(bottom[1], apply(base_pose, np.array([0.0, 0.0, 0.03]))) and bottom[0][2] == pytest.approx(bottom[1][2])
    # the bottom row in any order: 1/6 per block, then the middle row's instruction
    blocks = [b for b, _ in goals[0].objs]
    quat = goals[0].targets[0][1]
    for body, k in zip(blocks, (2, 0, 1)):
        _teleport(env, body, bottom[k], quat)
        delta, _ = task.reward(env)
        assert delta == pytest.approx(1 / 6)
    assert task.lang_goal == "make the middle row with the yellow and orange blocks"
    # a middle block at its target but turned 45 degrees does not count; turned 90 it does
    yellow = goals[0].objs[0][0]
    middle = goals[0].targets[0]
    turned = lambda deg: yaw_pose((0, 0, 0), yaw_from_quat(middle[1]) + math.radians(deg))[1]  # noqa: E731
    _teleport(env, yellow, middle[0], turned(45))
    assert task.reward(env)[0] == 0.0
    _teleport(env, yellow, middle[0], turned(90))
    assert task.reward(env)[0] == pytest.approx(1 / 6)


@pytest.mark.slow
def test_assembling_kits_scene_rewards_and_shape_splits(envs):
    seen = {"train": set(), "val": set()}
    for mode in ("train", "val"):
        env = envs("assembling-kits", mode)
        for seed in (0, 2, 4) if mode == "train" else (1, 3):
            obs, info = env.reset(seed=seed)
            (goal,) = env.task.goals
            assert info["lang_goal"] == "put all the blocks inside the holes they fit in" and info["max_steps"] == 10
            assert len(goal.objs) == len(goal.targets) == 5 and goal.max_reward == 1.0
            assert [_color_name(env, b) for b, _ in goal.objs] == ["purple", "blue", "green", "yellow", "red"]
            assert len(env.obj_ids["fixed"]) == 6  # the kit and five hole markers
            assert [sym for _, sym in goal.objs] == [kitting.SHAPE_SYMMETRY[s] for s in env.task.shapes]
            seen[mode] |= set(env.task.shapes)
    assert seen["train"] <= set(kitting.TRAIN_SHAPES) and seen["val"] <= set(kitting.TEST_SHAPES)

    env = envs("assembling-kits")
    env.reset(seed=8)
    task = env.task
    (goal,) = task.goals
    shapes = np.asarray(task.shapes)
    assert np.array_equal(goal.matches, (shapes[:, None] == shapes[None, :]).astype(int))
    assert [sym for _, sym in goal.objs] == [kitting.SHAPE_SYMMETRY[s] for s in shapes]
    assert task.step_reward(env, goal) == 0.0
    # object 0 into its hole (turned by its symmetry): 1/5; object 1 into a hole of another shape: nothing more
    body0, sym0 = goal.objs[0]
    hole = goal.targets[0]
    turn = sym0 if 0 < sym0 < 2 * math.pi else 0.0
    _teleport(env, body0, hole[0] + [0, 0, 0.01], yaw_pose((0, 0, 0), yaw_from_quat(hole[1]) + turn)[1])
    other = next((j for j in range(5) if shapes[j] != shapes[1]), None)
    if other is not None and other != 0:
        _teleport(env, goal.objs[1][0], goal.targets[other][0] + [0, 0, 0.01], goal.targets[other][1])
    assert task.reward(env)[0] == pytest.approx(1 / 5)


def test_packing_boxes_scene_and_rewards(envs):
    env = envs("packing-boxes")
    obs, info = env.reset(seed=10)
    task = env.task
    (goal,) = task.goals
    assert info["lang_goal"] == "pack all the boxes inside the brown box" and info["max_steps"] == 20
    assert goal.metric == "zone" and goal.max_reward == 1.0 and np.array_equal(goal.matches, np.eye(len(goal.objs)))
    container = env.obj_ids["fixed"][0]
    zone_pose, zone_size = goal.params[1][0]
    assert 0.05 <= zone_size[0] <= 0.3 and 0.05 <= zone_size[1] <= 0.3 and zone_size[2] == 0.05
    assert np.allclose(env.pose(container)[0], zone_pose[0])
    boxes = [b for b, _ in goal.objs]
    assert set(boxes) == set(env.obj_ids["rigid"])  # no distractors
    assert all(_color_name(env, b) != "brown" for b in boxes)
    # the boxes fill the container: their volume is that of the container less the margins
    volume = sum(float(np.prod(env.object_sizes[b])) for b in boxes)
    assert volume < zone_size[0] * zone_size[1] * zone_size[2]
    assert task.step_reward(env, goal) == 0.0
    for (body, _), target in zip(goal.objs, goal.targets):
        _teleport(env, body, target[0], target[1])
    assert task.step_reward(env, goal) == pytest.approx(1.0)
    # a box held above the 0.08 m bound counts only with its points below it
    body = boxes[0]
    _teleport(env, body, goal.targets[0][0] + [0, 0, 0.2], goal.targets[0][1])
    points = goal.params[0][body].shape[1]
    total = sum(goal.params[0][b].shape[1] for b in boxes)
    assert task.step_reward(env, goal) == pytest.approx(1.0 - points / total)


def test_manipulating_rope_scene_and_rewards(envs):
    env = envs("manipulating-rope")
    obs, info = env.reset(seed=12)
    task = env.task
    (goal,) = task.goals
    assert info["lang_goal"] == "manipulate the rope to complete the square" and info["max_steps"] == 20
    assert len(goal.objs) == 20 and not goal.rotations and goal.metric == "pose"
    square_pose = env.pose(env.obj_ids["fixed"][0])
    corners = apply(square_pose, square_corners().T).T
    # the targets run along the open (+y) side of the square, from corner (+h, +h) to (-h, +h)
    local = apply(invert(square_pose), np.array([t[0] for t in goal.targets]).T).T
    assert np.allclose(local[:, 1], LENGTH / 2) and local[0, 0] > 0 > local[-1, 0]
    assert np.allclose(goal.targets[0][0], corners[0] + (corners[1] - corners[0]) / 40)
    beads = [b for b, _ in goal.objs]
    # either direction completes the square
    for order in (beads, beads[::-1]):
        for body, target in zip(order, goal.targets):
            _teleport(env, body, target[0])
        assert task.step_reward(env, goal) == pytest.approx(1.0)
    # the rope along the drawn side opposite the open one earns nothing
    for i, body in enumerate(beads):
        _teleport(env, body, corners[2] + (i + 0.5) * (corners[3] - corners[2]) / 20)
    assert task.step_reward(env, goal) == 0.0


# ---------------------------------------------------------------------------------------------
# visibility of the targets in the first observation


@pytest.mark.slow
def test_targets_are_visible_in_the_fused_observation(envs):
    shares = {}
    # hanoi: the rods poke up above the plates (and through the disks' holes on the first rod)
    env = envs("towers-of-hanoi")
    obs, _ = env.reset(seed=0)
    base_pose = env.pose(env.obj_ids["fixed"][0])
    for k, p in enumerate(ROD_POSITIONS):
        rod = apply(base_pose, np.array(p, dtype=np.float64))
        top = rod[2] + assets.HANOI_ROD_LENGTH / 2
        mask = disk_footprint(rod, assets.HANOI_ROD_RADIUS - 0.5 * PIXEL_SIZE)
        shares[f"hanoi rod {k}"] = share(mask, np.abs(obs["height"] - top) < 0.01, 3)
        plate = rect_footprint((apply(base_pose, np.array([0.0, p[1], 0.0])), base_pose[1]), 0.12, 0.12, inset=0.02)
        plate &= ~disk_footprint(rod, 0.045)  # the disks and the rod
        color = (assets.LIGHT_BROWN, assets.BROWN, assets.DARK_BROWN)[k]
        shares[f"hanoi plate {k}"] = share(plate, near_color(obs["color"], color), 40)

    # pyramid: the three plates of the stand, each its own brown
    env = envs("stack-block-pyramid")
    obs, _ = env.reset(seed=0)
    base_pose = env.pose(env.obj_ids["fixed"][0])
    for k, (y, color) in enumerate(((-0.05, assets.LIGHT_BROWN), (0.0, assets.BROWN), (0.05, assets.DARK_BROWN))):
        plate = rect_footprint((apply(base_pose, np.array([0.0, y, 0.0])), base_pose[1]), STAND_SIZE[0], 0.05)
        shares[f"pyramid plate {k}"] = share(plate, near_color(obs["color"], color), 100)

    # kit: the dark hole markers, each the shape's outline at the hole's pose
    env = envs("assembling-kits")
    obs, _ = env.reset(seed=0)
    (goal,) = env.task.goals
    dark = near_color(obs["color"], kitting.HOLE_COLOR)
    for k, (target, shape) in enumerate(zip(goal.targets, env.task.shapes)):
        pieces = [p * kitting.MESH_UNIT_XY for p in kitting.shape_pieces(shape)]
        shares[f"kit hole {k}"] = share(polygon_footprint(target, pieces), dark, 20)

    # container: its bottom plate, brown, inside the walls
    env = envs("packing-boxes")
    obs, _ = env.reset(seed=0)
    (goal,) = env.task.goals
    zone_pose, zone_size = goal.params[1][0]
    inside = rect_footprint(zone_pose, zone_size[0], zone_size[1], inset=0.006)
    shares["container"] = share(inside, near_color(obs["color"], assets.BROWN), 100)

    # rope square: its three green sides (the open side, +y, is where the rope goes)
    env = envs("manipulating-rope")
    obs, _ = env.reset(seed=0)
    square_pose = env.pose(env.obj_ids["fixed"][0])
    green = near_color(obs["color"], assets.PURE_GREEN)
    h = LENGTH / 2 - 0.005
    rope = np.zeros(IMAGE_SHAPE, dtype=bool)
    for body, _ in env.task.goals[0].objs:  # beads lying on a side hide it
        rope |= disk_footprint(env.pose(body)[0], 0.012)
    for name, (dx, dy, sx, sy) in {"-y": (0, -h, LENGTH, 0.01), "+x": (h, 0, 0.01, LENGTH), "-x": (-h, 0, 0.01, LENGTH)}.items():
        side = rect_footprint(multiply_pose(square_pose, (dx, dy)), sx, sy, inset=0.0) & ~rope
        side &= rect_footprint(multiply_pose(square_pose, (dx, dy)), max(sx - 0.004, 0.004), max(sy - 0.004, 0.004), inset=0.0)
        shares[f"square side {name}"] = share(side, green, 20)
    open_side = rect_footprint(multiply_pose(square_pose, (0, h)), LENGTH - 0.03, 0.01, inset=0.0) & ~rope
    shares["square open side (no green)"] = 1.0 - share(open_side, green, 20)

    low = {k: round(v, 3) for k, v in shares.items() if v < 0.8}
    assert not low, f"targets not visible (share of the footprint): {low}; all: {shares}"


def multiply_pose(pose, offset_xy):
    """The pose of a point at ``offset_xy`` in ``pose``'s frame (same orientation)."""
    return apply(pose, np.array([offset_xy[0], offset_xy[1], 0.0])), pose[1]


# ---------------------------------------------------------------------------------------------
# oracle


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
def test_oracle_solves_the_task(task, envs):
    mode = "val"
    env = envs(task, mode)
    scores, failures = [], []
    for i in range(N_EPISODES):
        info = run_oracle(env, seed=2 * i + 1)
        scores.append(info["score"])
        if "failure" in info:
            failures.append(info["failure"])
    successes = sum(s > 0.99 for s in scores)
    print(f"oracle {task} ({mode}): {successes}/{N_EPISODES} with total reward > 0.99; scores {scores}; failures {failures}")
    needed = N_EPISODES - max(1, N_EPISODES // 10) if N_EPISODES > 1 else 1
    assert successes >= needed, (scores, failures)
