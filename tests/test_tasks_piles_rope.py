"""packing-boxes-pairs, separating-piles and align-rope: registry entries, the KD-tree split and
rope geometry, scene construction and instructions, the metrics on hand-placed objects,
determinism, and the oracle's success.

The oracle tests run ``CLIPORT_ORACLE_EPISODES`` seeded episodes per variant (default 2) and
require a total reward of at least 0.99 in 90% of them (rounded up).
"""
from __future__ import annotations

import math
import os
import re

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("gymnasium")

from cliport.envs import assets, get_task, make  # noqa: E402
from cliport.envs.task import ALL_COLORS, COLORS, EVAL_COLORS, TRAIN_COLORS, apply, invert, multiply  # noqa: E402
from cliport.envs.tasks.align_rope import DIRECTIONS, LENGTH, N_PARTS, AlignRope, bead_targets, square_corners  # noqa: E402
from cliport.envs.tasks.packing_boxes_pairs import (  # noqa: E402
    CONTAINER_XY, CONTAINER_Z, PackingBoxesPairs, color_boxes, color_phrase, split_volume,
)
from cliport.envs.tasks.separating_piles import ZONE_SIZE, SeparatingPiles  # noqa: E402

VARIANTS = ("seen-colors", "unseen-colors", "full")
ORACLE_EPISODES = int(os.environ.get("CLIPORT_ORACLE_EPISODES", "2"))


@pytest.fixture(autouse=True, scope="module")
def _asset_cache(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    yield
    assets.set_cache_dir(None)


def _mode(task_id: str) -> str:
    """Unseen variants are checked in test mode, where their colors differ from training."""
    return "test" if task_id.endswith("unseen-colors") else "train"


def _allowed_colors(task_id: str) -> tuple[str, ...]:
    if task_id.endswith("unseen-colors"):
        return EVAL_COLORS
    if task_id.endswith("full"):
        return ALL_COLORS
    return TRAIN_COLORS


def _rgb(env, body):
    # (with the EGL renderer PyBullet reports a body's URDF color here, not the one it was
    # given; the scene tests therefore use the software renderer)
    return np.array(env.client.getVisualShapeData(body)[0][7][:3])


def _color_name(env, body) -> str:
    rgb = _rgb(env, body)
    name = min(COLORS, key=lambda c: np.abs(np.array(COLORS[c]) - rgb).max())
    assert np.allclose(COLORS[name], rgb, atol=1e-4), f"body {body} has color {rgb}, not one of COLORS"
    return name


def _place(env, body, position, quat=(0.0, 0.0, 0.0, 1.0)):
    env.client.resetBasePositionAndOrientation(body, [float(x) for x in position], [float(x) for x in quat])


# ---------------------------------------------------------------------------------------------
# registry


def test_registry_entries():
    for variant, colors in zip(VARIANTS, ("seen", "unseen", "full")):
        assert get_task(f"packing-boxes-pairs-{variant}") == (PackingBoxesPairs, {"colors": colors})
        assert get_task(f"separating-piles-{variant}") == (SeparatingPiles, {"colors": colors})
    assert get_task("align-rope") == (AlignRope, {})

    packing = PackingBoxesPairs()
    assert packing.max_steps == 20 and packing.completion == "done packing blocks."
    assert packing.zone_bounds[2, 1] == pytest.approx(0.0525)
    assert packing.ee == "suction" and packing.primitive == "pick_place"

    piles = SeparatingPiles()
    assert piles.max_steps == 20 and piles.num_blocks == 50 and piles.completion == "done separating pile."
    assert piles.ee == "spatula" and piles.primitive == "push"

    rope = AlignRope()
    assert rope.max_steps == 20 and rope.pos_eps == pytest.approx(0.02) and rope.completion == "done aligning the rope."
    assert rope.primitive == "pick_place"
    assert rope.primitive_options["height"] == pytest.approx(0.02)
    assert rope.primitive_options["speed"] == pytest.approx(0.001)


# ---------------------------------------------------------------------------------------------
# KD-tree split and rope geometry (no simulation)


@pytest.mark.parametrize("seed", range(40))
def test_split_volume_partitions_the_container(seed):
    rng = np.random.default_rng(seed)
    size = (0.05 + 0.25 * rng.random(), 0.05 + 0.25 * rng.random(), 0.05)
    margin, min_dim = 0.01, 0.05
    leaves = split_volume(size, np.random.default_rng(seed + 1000), margin=margin, min_dim=min_dim)
    root = np.array([0.01, 0.01, 0.0, size[0] - 0.01, size[1] - 0.01, size[2]])
    root_extent = root[3:] - root[:3]
    eps = 1e-9
    for leaf in leaves:
        extent = leaf[3:] - leaf[:3]
        assert np.all(leaf[:3] >= root[:3] - eps) and np.all(leaf[3:] <= root[3:] + eps)
        # a leaf cannot be split any further, and a cut never leaves less than min_dim - margin/2
        assert np.all(extent <= 2 * min_dim + eps)
        assert np.all(extent >= np.minimum(root_extent, min_dim - margin / 2) - eps)
        assert extent[2] == pytest.approx(size[2])  # 5 cm is never split in height
    # leaves are disjoint and separated by at least the margin along some axis
    for i in range(len(leaves)):
        for j in range(i + 1, len(leaves)):
            a, b = leaves[i], leaves[j]
            gaps = np.maximum(a[:3] - b[3:], b[:3] - a[3:])
            assert gaps.max() >= margin - 1e-9
    # a guillotine partition: the leaves cover the root except one margin-wide slab per cut
    area = sum(float(np.prod((l[3:] - l[:3])[:2])) for l in leaves)
    root_area = float(np.prod(root_extent[:2]))
    assert root_area - (len(leaves) - 1) * margin * root_extent[:2].max() - 1e-9 <= area <= root_area + 1e-9
    # same generator seed, same split
    again = split_volume(size, np.random.default_rng(seed + 1000), margin=margin, min_dim=min_dim)
    assert len(again) == len(leaves) and all(np.array_equal(a, b) for a, b in zip(again, leaves))


def test_packing_boxes_pairs_can_name_an_absent_color_by_default():
    """The paper's benchmark (the original's coloring): in about 16 % of scenes a named color
    has no box and the agent must ignore it; ``every_named_color_present=True`` prevents it."""
    assert PackingBoxesPairs().every_named_color_present is False
    assert PackingBoxesPairs(every_named_color_present=True).every_named_color_present is True
    rng = np.random.default_rng(0)
    lo, hi = CONTAINER_XY
    missing = {False: 0, True: 0}
    n = 2000
    for _ in range(n):
        size = (lo + rng.random() * (hi - lo), lo + rng.random() * (hi - lo), CONTAINER_Z)
        leaves = split_volume(size, rng)
        relevant = ["red", "blue"][: min(2, len(leaves))]
        for forced in (False, True):
            colors = color_boxes(relevant, len(leaves), np.random.default_rng(rng.integers(2**32)), forced)
            assert set(colors) <= set(relevant) and len(colors) == len(leaves)
            missing[forced] += len(set(colors)) < len(relevant)
    assert missing[True] == 0
    assert 0.10 < missing[False] / n < 0.22, missing


def test_split_volume_edge_cases():
    rng = np.random.default_rng(0)
    (leaf,) = split_volume((0.1, 0.1, 0.05), rng)  # an 8 cm root is too small to cut
    assert np.allclose(leaf, [0.01, 0.01, 0.0, 0.09, 0.09, 0.05])
    big = split_volume((0.3, 0.3, 0.05), np.random.default_rng(3))
    assert len(big) >= 4
    with pytest.raises(ValueError, match="three positive extents"):
        split_volume((0.1, 0.1), rng)
    assert color_phrase(["red", "blue"]) == "red and blue" and color_phrase(["gray"]) == "gray"
    with pytest.raises(ValueError):
        color_phrase([])


def test_rope_targets_follow_a_square_side():
    corners = square_corners()
    assert LENGTH == pytest.approx(2 * 0.005 * 20 * math.sqrt(2))
    assert np.allclose(corners[:, 2], 0.001)
    for a, b, _ in DIRECTIONS:
        assert np.linalg.norm(corners[a] - corners[b]) == pytest.approx(LENGTH)  # every pair is a side
        targets = bead_targets(corners[a], corners[b])
        assert targets.shape == (N_PARTS, 3)
        steps = np.linalg.norm(np.diff(targets, axis=0), axis=1)
        assert np.allclose(steps, LENGTH / N_PARTS)
        assert np.allclose(targets[0], corners[a] + (corners[b] - corners[a]) / 40)
        assert np.allclose(targets[-1], corners[b] - (corners[b] - corners[a]) / 40)
    assert [d for _, _, d in DIRECTIONS] == [
        "front left tip to front right tip", "front right tip to back right corner",
        "front left tip to back left corner", "back right corner to back left corner",
    ]


# ---------------------------------------------------------------------------------------------
# scenes


PACKING_TEXT = re.compile(r"^pack all the (\w+)(?: and (\w+))? blocks into the brown box$")
PILES_TEXT = re.compile(r"^push the pile of (\w+) blocks into the (\w+) square$")
ROPE_TEXTS = {f"align the rope from {d}" for _, _, d in DIRECTIONS}


@pytest.mark.parametrize("variant", VARIANTS)
def test_packing_boxes_pairs_scene(variant):
    task_id = f"packing-boxes-pairs-{variant}"
    env = make(task_id, _mode(task_id), renderer="tiny")
    try:
        _, info = env.reset(seed=7)
        task = env.task
        goal = task.goals[0]
        m = PACKING_TEXT.match(info["lang_goal"])
        assert m, info["lang_goal"]
        relevant = [c for c in m.groups() if c]
        assert len(set(relevant)) == len(relevant) and set(relevant) <= set(_allowed_colors(task_id))
        zone_pose, zone_size = goal.params[1][0]
        assert 0.05 <= zone_size[0] <= 0.3 and 0.05 <= zone_size[1] <= 0.3 and zone_size[2] == pytest.approx(0.05)
        assert goal.metric == "zone" and not goal.replace and goal.rotations
        assert np.array_equal(goal.matches, np.eye(len(goal.objs)))
        boxes = [b for b, _ in goal.objs]
        assert len(relevant) == min(2, len(boxes))
        # boxes only in named colors; as the original, a named color may have none
        assert {_color_name(env, b) for b in boxes} <= set(relevant)
        distractors = [b for b in env.obj_ids["rigid"] if b not in boxes]
        assert len(distractors) <= 4
        assert all(_color_name(env, b) in _allowed_colors(task_id) and _color_name(env, b) not in relevant
                   for b in distractors)
        # every target slot lies inside the container, and the slots together fill it
        world_to_zone = invert(zone_pose)
        area = 0.0
        for b, target in zip(boxes, goal.targets):
            size = np.array(env.object_sizes[b])
            local = multiply(world_to_zone, target)
            assert np.all(np.abs(local[0][:2]) + size[:2] / 2 <= np.array(zone_size[:2]) / 2 - 0.009)
            area += size[0] * size[1]
        inner = (zone_size[0] - 0.02) * (zone_size[1] - 0.02)
        assert inner - (len(boxes) - 1) * 0.01 * 0.28 <= area <= inner + 1e-9
        # the zone metric: nothing packed at the start, full credit with every box in its slot,
        # partial credit with a box stacked above the tight 0.0525 m bound
        assert task.step_reward(env, goal) == pytest.approx(0.0)
        for b, target in zip(boxes, goal.targets):
            _place(env, b, target[0], target[1])
        assert task.step_reward(env, goal) == pytest.approx(1.0)
        _place(env, boxes[0], goal.targets[0][0] + np.array([0, 0, 0.05]), goal.targets[0][1])
        partial = task.step_reward(env, goal)
        assert 0.0 < partial < 1.0
    finally:
        env.close()


@pytest.mark.parametrize("variant", VARIANTS)
def test_separating_piles_scene(variant):
    task_id = f"separating-piles-{variant}"
    env = make(task_id, _mode(task_id), renderer="tiny")
    try:
        _, info = env.reset(seed=3)
        task = env.task
        goal = task.goals[0]
        m = PILES_TEXT.match(info["lang_goal"])
        assert m, info["lang_goal"]
        block_color, square_color = m.groups()
        zones = env.obj_ids["fixed"]
        assert len(zones) == 2
        zone_colors = [_color_name(env, z) for z in zones]
        assert len({block_color, *zone_colors}) == 3 and {block_color, *zone_colors} <= set(_allowed_colors(task_id))
        target_pose, size = goal.params[1][0]
        assert tuple(size) == ZONE_SIZE and len(goal.params[1]) == 1
        zone_poses = [env.pose(z) for z in zones]
        assert np.linalg.norm(zone_poses[0][0] - zone_poses[1][0]) >= 0.2
        k = int(np.argmin([np.linalg.norm(p[0] - target_pose[0]) for p in zone_poses]))
        assert np.allclose(zone_poses[k][0], target_pose[0]) and zone_colors[k] == square_color
        blocks = [b for b, _ in goal.objs]
        assert len(blocks) == 50 and set(blocks) == set(env.obj_ids["rigid"])
        assert all(_color_name(env, b) == block_color for b in blocks)
        assert goal.replace and not goal.rotations and goal.metric == "zone" and goal.matches.shape == (50, 1)
        assert all(goal.params[0][b].shape == (3, 1) for b in blocks)  # one sample point per block
        for b in blocks:  # the pile starts in its 20 cm square
            x, y, _ = env.pose(b)[0]
            assert 0.37 <= x <= 0.63 and -0.13 <= y <= 0.13
        # the metric is the fraction of blocks in the target zone; the other zone counts nothing
        other = zone_poses[1 - k]
        for i, b in enumerate(blocks):
            offset = np.array([0.05 * (i % 5) / 4 - 0.025, 0.05 * (i // 5) / 9 - 0.025, 0.005])
            _place(env, b, apply(target_pose, offset) if i < 20 else apply(other, offset))
        assert task.step_reward(env, goal) == pytest.approx(20 / 50)
        # the oracle pushes the outside block farthest from the zone centre toward the centre
        outside = task.blocks_outside(env, goal)
        assert sorted(outside) == list(range(20, 50))
        far = max(outside, key=lambda i: np.linalg.norm(env.pose(blocks[i])[0][:2] - target_pose[0][:2]))
        env.step_simulation(1)  # (re-renders the oracle's view)
        pick, place = task.oracle(env, np.random.default_rng(0))
        assert np.allclose(place[0][:2], target_pose[0][:2])
        assert np.linalg.norm(pick[0][:2] - env.pose(blocks[far])[0][:2]) < 0.012
    finally:
        env.close()


def test_align_rope_scene():
    env = make("align-rope", renderer="tiny")
    try:
        _, info = env.reset(seed=5)
        task = env.task
        goal = task.goals[0]
        assert info["lang_goal"] in ROPE_TEXTS
        beads = [b for b, _ in goal.objs]
        assert len(beads) == N_PARTS and beads == env.obj_ids["rigid"]
        assert env.client.getNumConstraints() == N_PARTS - 1
        red = np.array(COLORS["red"])
        colors = [_rgb(env, b) for b in beads]
        assert all(np.allclose(c, red) for c in colors[1:-1]) and not any(np.allclose(c, red) for c in (colors[0], colors[-1]))
        # the rope fell and came to rest on the table, its links intact
        heights = [env.pose(b)[0][2] for b in beads]
        assert max(heights) < 0.05
        gaps = [np.linalg.norm(env.pose(a)[0] - env.pose(b)[0]) for a, b in zip(beads, beads[1:])]
        assert max(gaps) < 0.02
        # targets: a side of the square, either direction accepted
        targets = np.array([t[0] for t in goal.targets])
        assert np.allclose(np.linalg.norm(np.diff(targets, axis=0), axis=1), LENGTH / N_PARTS)
        assert np.array_equal(goal.matches, np.clip(np.eye(N_PARTS) + np.eye(N_PARTS)[::-1], 0, 1))
        assert goal.metric == "pose" and not goal.replace and not goal.rotations
        assert task.step_reward(env, goal) < 1.0
        for b, t in zip(beads, targets):
            _place(env, b, t + [0, 0, 0.005])
        assert task.step_reward(env, goal) == pytest.approx(1.0)
        for b, t in zip(beads, targets[::-1]):
            _place(env, b, t + [0, 0, 0.005])
        assert task.step_reward(env, goal) == pytest.approx(1.0)
        for b, t in zip(beads[:10], targets[::-1][:10]):  # 2.5 cm off: outside pos_eps
            _place(env, b, t + [0.025, 0, 0.005])
        assert task.step_reward(env, goal) == pytest.approx(0.5)
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------
# target outlines as the cameras see them (zones, the rope square)


def _rotation(quat) -> np.ndarray:
    x, y, z, w = (float(v) for v in quat)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def _visual_boxes(env, body):
    """[(centre, rotation, size)] in the world of every visual box of ``body`` (its pose and the
    sizes in its URDF: what the outline should cover)."""
    pos, rot = env.pose(body)
    r = _rotation(rot)
    return [(pos + r @ np.asarray(s[5]), r @ _rotation(s[6]), np.asarray(s[3])) for s in env.client.getVisualShapeData(body)]


def _top_points(boxes, step=0.001):
    pts = []
    for centre, r, size in boxes:
        u = np.arange(-size[0] / 2 + step / 2, size[0] / 2, step)
        v = np.arange(-size[1] / 2 + step / 2, size[1] / 2, step)
        uu, vv = np.meshgrid(u, v)
        local = np.stack([uu.ravel(), vv.ravel(), np.full(uu.size, size[2] / 2)])
        pts.append((centre[:, None] + r @ local).T)
    return np.concatenate(pts)


def _camera_pixels(cam, pts):
    """Distinct (row, column) pixels of ``cam`` onto which the world points project."""
    p = (pts - np.asarray(cam.position)) @ cam.rotation_matrix()
    fx, fy, cx, cy = cam.intrinsics
    col = np.round(fx * p[:, 0] / p[:, 2] + cx - 0.5).astype(int)
    row = np.round(fy * p[:, 1] / p[:, 2] + cy - 0.5).astype(int)
    h, w = cam.image_size
    ok = (p[:, 2] > 0) & (row >= 0) & (row < h) & (col >= 0) & (col < w)
    return np.unique(np.stack([row[ok], col[ok]], 1), axis=0)


def _heightmap_cells(boxes, shape=(320, 160)):
    """Heightmap cells (rows along y, columns along x) whose centre lies inside a box's footprint."""
    from cliport.geometry import BOUNDS, PIXEL_SIZE

    r, c = np.meshgrid(np.arange(shape[0]), np.arange(shape[1]), indexing="ij")
    x = BOUNDS[0, 0] + (c + 0.5) * PIXEL_SIZE
    y = BOUNDS[1, 0] + (r + 0.5) * PIXEL_SIZE
    inside = np.zeros(shape, dtype=bool)
    for centre, rot, size in boxes:
        d = np.stack([x - centre[0], y - centre[1]], -1)
        inside |= (np.abs(d @ rot[:2, 0]) < size[0] / 2) & (np.abs(d @ rot[:2, 1]) < size[1] / 2)
    return inside


def _outline_coverage(env, obs, body, rgb):
    """Share of the outline's expected pixels that show it: per camera (segmentation), in the
    oracle view (mask) and in the fused color map (cells nearer the outline's color than the
    table's); the expected pixels come from the body's pose and visual box sizes."""
    boxes = _visual_boxes(env, body)
    pts = _top_points(boxes)
    out = {}
    for image, cam in zip(env.render_cameras(), env.cameras):
        px = _camera_pixels(cam, pts)
        assert len(px) > 200, f"{cam.name}: the outline projects onto only {len(px)} pixels"
        out[cam.name] = float(np.mean(image["segmentation"][px[:, 0], px[:, 1]] == body))
    cells = _heightmap_cells(boxes)
    _, _, mask = env.get_true_image()
    out["oracle"] = float(np.mean(mask[cells] == body))
    cmap = obs["color"].astype(np.float64)
    table = np.median(cmap.reshape(-1, 3), axis=0)
    seen = cmap[cells]
    near = np.linalg.norm(seen - 255 * np.asarray(rgb[:3]), axis=1) < np.linalg.norm(seen - table, axis=1)
    out["fused"] = float(near.mean())
    return out


def _plate_top(env) -> float:
    """Height of the table plate's top face as the oracle view measures it."""
    _, height, mask = env.get_true_image()
    return float(np.median(height[mask == env.workspace_id]))


@pytest.mark.parametrize("task_id", ["separating-piles-seen-colors", "align-rope"])
def test_target_outlines_are_seen_by_every_camera(task_id):
    """The outlines lie on the table plate and every camera, the oracle view and the fused color
    map show them as solid lines (the original: 640-1272 pixels per camera)."""
    env = make(task_id, "val", renderer="tiny")
    try:
        for seed in (1, 3):
            obs, _ = env.reset(seed=seed)
            outlines = env.obj_ids["fixed"]
            assert len(outlines) == (2 if task_id.startswith("separating") else 1)
            for body in outlines:
                top = max(c[2] + abs(r[2, 2]) * s[2] / 2 for c, r, s in _visual_boxes(env, body))
                assert top >= _plate_top(env) + 0.00025, f"the outline's top ({top}) is not above the table plate"
                rgb = env.object_colors.get(body, assets.PURE_GREEN)
                cover = _outline_coverage(env, obs, body, rgb)
                for name in ("front", "left", "right", "oracle"):
                    assert cover[name] >= 0.5, f"seed {seed} body {body}: {cover}"
                assert cover["fused"] >= 0.8, f"seed {seed} body {body}: {cover}"
    finally:
        env.close()


def test_outline_geometry_is_the_originals():
    """Zone mesh: 0.12 m outer side, 6 mm lines (scored over 0.15 m); rope square: three 1 cm
    sides of pure green, 1 mm tall, sides at y = -h and x = +-h, open side +y."""
    env = make("separating-piles-seen-colors", "val", renderer="tiny")
    try:
        env.reset(seed=1)
        zone = env.obj_ids["fixed"][0]
        boxes = [(np.asarray(s[5]), np.asarray(s[3])) for s in env.client.getVisualShapeData(zone)]
        assert len(boxes) == 4
        lo = np.min([p[:2] - d[:2] / 2 for p, d in boxes], axis=0)
        hi = np.max([p[:2] + d[:2] / 2 for p, d in boxes], axis=0)
        assert np.allclose(hi - lo, 0.12) and np.allclose(sorted(min(d[:2]) for _, d in boxes), 0.006)
        assert all(p[2] - d[2] / 2 == pytest.approx(0.0) and d[2] == pytest.approx(0.001) for p, d in boxes)
        assert env.task.goals[0].params[1][0][1][:2] == pytest.approx((0.15, 0.15))
    finally:
        env.close()
    env = make("align-rope", "val", renderer="tiny")
    try:
        env.reset(seed=1)
        square, = env.obj_ids["fixed"]
        shapes = env.client.getVisualShapeData(square)
        h = LENGTH / 2 - 0.005
        sides = sorted((tuple(np.round(s[5], 6)), tuple(np.round(s[3], 6))) for s in shapes)
        assert sides == sorted([
            ((0.0, round(-h, 6), 0.0), (round(LENGTH, 6), 0.01, 0.001)),
            ((round(h, 6), 0.0, 0.0), (0.01, round(LENGTH, 6), 0.001)),
            ((round(-h, 6), 0.0, 0.0), (0.01, round(LENGTH, 6), 0.001)),
        ])
        assert all(np.allclose(s[7], (0, 1, 0, 1)) for s in shapes)
    finally:
        env.close()


@pytest.mark.parametrize("seed", [1, 2])
def test_rope_square_open_side_between_the_tips(seed):
    """In the observation, the square's closed side runs between corners c2 and c3 (the "back"
    corners of the instructions) and the gap between the tips c0 and c1 is open."""
    from cliport.geometry import BOUNDS, PIXEL_SIZE

    env = make("align-rope", "val", renderer="tiny")
    try:
        obs, _ = env.reset(seed=seed)
        square, = env.obj_ids["fixed"]
        pose = env.pose(square)
        corners = apply(pose, square_corners().T).T
        cmap = obs["color"].astype(np.int32)

        def green_share(a, b):
            pts = a[None] + np.linspace(0.1, 0.9, 30)[:, None] * (b - a)[None]
            cols = ((pts[:, 0] - BOUNDS[0, 0]) / PIXEL_SIZE).astype(int)
            rows = ((pts[:, 1] - BOUNDS[1, 0]) / PIXEL_SIZE).astype(int)
            c = cmap[rows, cols]
            return float(np.mean((c[:, 1] > 150) & (c[:, 0] < 60) & (c[:, 2] < 60)))

        # the side lines are drawn 5 mm inside the corners: sample along them
        inset = apply(pose, (square_corners(LENGTH - 0.01)).T).T
        assert green_share(inset[2], inset[3]) > 0.8  # back side, closed
        assert green_share(inset[0], inset[2]) > 0.8 and green_share(inset[1], inset[3]) > 0.8
        assert green_share(inset[0], inset[1]) < 0.2  # front: open between the tips
        assert np.allclose(corners[:, 2], pose[0][2] + 0.001)
    finally:
        env.close()


def _lowered_to_push_height(env):
    """Move the spatula over empty table, then down to the push height; the tip's z there."""
    from cliport.envs.primitives import Push

    robot = env.robot
    yaw = math.pi / 3
    rot = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
    res = robot.movep((np.array([0.35, 0.35, 0.3]), rot), speed=0.01, step=env.sim_step, max_steps=4000)
    assert res.ok
    res = robot.move_line((np.array([0.35, 0.35, 0.3]), rot), (np.array([0.35, 0.35, Push().z]), rot),
                          step_length=0.004, ik_every=2, step=env.sim_step, max_steps=4000)
    assert res.ok, res.reason
    return env.client.getLinkState(robot.id, robot.tip)[0][2]


def _tool_boxes_world(env):
    """(centre, size) in world coordinates of every collision box of the tool body."""
    c, ee = env.client, env.ee
    boxes = []
    for link in range(-1, c.getNumJoints(ee.body)):
        frame = c.getBasePositionAndOrientation(ee.body) if link == -1 else c.getLinkState(ee.body, link)[:2]
        for shape in c.getCollisionShapeData(ee.body, link):
            centre, orn = c.multiplyTransforms(frame[0], frame[1], shape[5], shape[6])
            axes = np.asarray(c.getMatrixFromQuaternion(orn)).reshape(3, 3)  # columns: the box's axes
            # the box's extent along the world axes (the tool is upright: each box axis is a world axis)
            boxes.append((np.asarray(centre), np.abs(axes) @ np.asarray(shape[3])))
    return boxes


def test_rigid_spatula_scrapes_the_table():
    """tool_mount='rigid': blade 5 cm across the push, 11 cm tall, 5 mm lip whose bottom is 1 cm
    below the IK target, so at the push height (5 mm) the lip presses on the table."""
    env = make("separating-piles-seen-colors", renderer="tiny", tool_mount="rigid")
    try:
        env.reset(seed=0)
        robot = env.robot
        shapes = env.client.getCollisionShapeData(robot.id, robot.tip)
        boxes = [(np.asarray(s[5]), np.asarray(s[3])) for s in shapes]
        assert len(boxes) == 2
        # the tip frame's z points up toward the flange, x along the push
        bottom = min(p[2] - d[2] / 2 for p, d in boxes)
        top = max(p[2] + d[2] / 2 for p, d in boxes)
        assert bottom == pytest.approx(-0.01) and top - bottom == pytest.approx(0.115)
        assert all(d[0] == pytest.approx(0.005) and d[1] == pytest.approx(0.05) for _, d in boxes)
        tip_z = _lowered_to_push_height(env)
        contacts = env.client.getContactPoints(bodyA=robot.id, bodyB=env.plane_id, linkIndexA=robot.tip)
        assert contacts, "the spatula does not touch the table at the push height"
        assert tip_z + bottom <= 0.0  # the lip's bottom at or below the table top: no gap under it
    finally:
        env.close()


def test_constraint_spatula_is_the_originals_and_no_block_passes_under_it():
    """The default mount (the original's): the spatula body held 1 cm behind the flange, its blade
    5 mm thick along the push, 5 cm across and 11 cm tall, the 5 mm lip's bottom 5 mm beyond the IK
    target; lowered to the push height, the gap under the lip is less than half a pile block."""
    from cliport.envs.tasks.separating_piles import BLOCK_SIZE

    env = make("separating-piles-seen-colors", renderer="tiny")
    try:
        env.reset(seed=0)
        assert env.physics["tool_mount"] == "constraint" and env.ee.tool_ids == (env.ee.body,)
        boxes = _tool_boxes_world(env)
        tip_state = env.client.getLinkState(env.robot.id, env.robot.tip)
        tip = np.asarray(tip_state[0])
        push = np.asarray(env.client.getMatrixFromQuaternion(tip_state[1])).reshape(3, 3)[:, 0]
        across = np.cross([0.0, 0.0, 1.0], push)
        # 5 mm thick along the push (the tip's x), 5 cm across it, 11 cm blade and 5 mm lip tall
        assert sorted(round(float(d[2]), 4) for _, d in boxes) == [0.005, 0.11]
        for _, d in boxes:
            assert float(np.abs(push) @ d) == pytest.approx(0.005, abs=2e-4)
            assert float(np.abs(across) @ d) == pytest.approx(0.05, abs=2e-4)
        # the tool hangs straight down: box centres below the tip's x, y
        assert all(np.linalg.norm(c[:2] - tip[:2]) < 2e-3 for c, _ in boxes)
        bottom = min(c[2] - d[2] / 2 for c, d in boxes)
        top = max(c[2] + d[2] / 2 for c, d in boxes)
        assert bottom - tip[2] == pytest.approx(-0.005, abs=1e-3) and top - bottom == pytest.approx(0.115, abs=1e-4)
        tip_z = _lowered_to_push_height(env)
        bottom = min(c[2] - d[2] / 2 for c, d in _tool_boxes_world(env))
        assert bottom == pytest.approx(tip_z - 0.005, abs=1e-3)
        assert bottom < min(BLOCK_SIZE) / 2, f"a {min(BLOCK_SIZE)} m block passes under the lip ({bottom:.4f} m)"
    finally:
        env.close()


@pytest.mark.parametrize("task_id", ["packing-boxes-pairs-seen-colors", "separating-piles-full", "align-rope"])
def test_same_seed_same_scene(task_id):
    env = make(task_id)
    try:
        def scene(seed):
            obs, info = env.reset(seed=seed)
            return obs, info["lang_goal"], info["objects"]

        obs0, text0, objects0 = scene(11)
        _, _, objects1 = scene(12)
        obs2, text2, objects2 = scene(11)
        assert text0 == text2
        assert objects0 == objects2
        # the scene is compared through object poses and the heightmap: with the EGL renderer
        # the color image of an environment's very first frame can differ slightly
        assert np.array_equal(obs0["height"], obs2["height"])
        assert objects0 != objects1
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------
# the oracle


ORACLE_TASKS = [f"packing-boxes-pairs-{v}" for v in VARIANTS] + [f"separating-piles-{v}" for v in VARIANTS] + ["align-rope"]


@pytest.mark.slow
@pytest.mark.parametrize("task_id", ORACLE_TASKS)
def test_oracle_solves_the_task(task_id):
    env = make(task_id, _mode(task_id))
    results = []
    try:
        for seed in range(ORACLE_EPISODES):
            _, info = env.reset(seed=seed)
            for _ in range(info["max_steps"]):
                action = env.oracle_action()
                assert action is not None, f"{task_id} seed {seed}: the oracle gave up"
                _, _, terminated, truncated, info = env.step(action)
                if terminated or truncated:
                    break
            results.append((seed, round(info["score"], 3)))
            if info["score"] >= 0.99:
                assert info["lang_goal"] == env.task.completion
    finally:
        env.close()
    successes = sum(score >= 0.99 for _, score in results)
    assert successes >= math.ceil(0.9 * ORACLE_EPISODES), f"{task_id}: (seed, total reward) = {results}"
