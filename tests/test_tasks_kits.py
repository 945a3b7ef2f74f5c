"""Kitting shapes, object catalogs and the kit / shape / object packing tasks."""
from __future__ import annotations

import collections
import math

import numpy as np
import pytest

from cliport.envs import kitting, objects

# ---------------------------------------------------------------------------------------------
# Shapes


def _occupancy(index, angle=0.0, n=241, extent=15.0):
    """Boolean raster of the shape rotated by ``angle`` on an n x n grid over [-extent, extent]^2."""
    xs = np.linspace(-extent, extent, n)
    gx, gy = np.meshgrid(xs, xs)
    c, s = math.cos(-angle), math.sin(-angle)  # sample the unrotated shape at R^-1 p
    px, py = c * gx - s * gy, s * gx + c * gy
    occ = np.zeros(gx.shape, bool)
    for poly in kitting.shape_pieces(index):
        inside = np.ones(gx.shape, bool)
        for a, b in zip(poly, np.roll(poly, -1, axis=0)):
            inside &= (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0]) >= -1e-9
        occ |= inside
    return occ


def _iou(a, b):
    return (a & b).sum() / max(1, (a | b).sum())


def test_shape_table_matches_the_original():
    assert kitting.N_SHAPES == 20
    assert kitting.SHAPE_NAMES[0] == "letter R shape" and kitting.SHAPE_NAMES[19] == "letter M shape"
    assert kitting.SHAPE_NAMES[11] == "circle" and kitting.SHAPE_NAMES[16] == "ring"
    assert kitting.TRAIN_SHAPES == tuple(range(14)) and kitting.TEST_SHAPES == tuple(range(14, 20))
    tau = 2 * math.pi
    expected = [tau, tau, tau / 3, math.pi / 2, math.pi / 2, tau, math.pi, tau / 5, math.pi, math.pi / 2,
                tau / 5, 0, tau, tau, tau, tau, 0, tau / 6, tau, tau]
    assert np.allclose(kitting.SHAPE_SYMMETRY, expected)
    assert kitting.shape_index("heart") == 18 and kitting.shape_index(3) == 3
    with pytest.raises(ValueError, match="unknown kitting shape"):
        kitting.shape_index("letter Q shape")


@pytest.mark.parametrize("index", range(20))
def test_shape_partition_and_mesh_are_sound(index):
    pieces = kitting.shape_pieces(index)
    # pieces are convex, counter-clockwise, and do not overlap
    for p in pieces:
        n = len(p)
        for k in range(n):
            a, b, c = p[k], p[(k + 1) % n], p[(k + 2) % n]
            assert (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]) >= -1e-9
    xs = np.linspace(-15, 15, 301)
    gx, gy = np.meshgrid(xs, xs)
    count = np.zeros(gx.shape, int)
    for p in pieces:
        inside = np.ones(gx.shape, bool)
        for a, b in zip(p, np.roll(p, -1, axis=0)):
            inside &= (b[0] - a[0]) * (gy - a[1]) - (b[1] - a[1]) * (gx - a[0]) > 1e-6
        count += inside
    assert count.max() == 1
    # the visual mesh is closed and consistently oriented: every directed edge has its reverse
    verts, faces, normals = kitting.shape_mesh(index)
    edges = collections.Counter()
    for a, b, c in faces:
        for e in ((a, b), (b, c), (c, a)):
            edges[e] += 1
    assert all(n == 1 and edges[(e[1], e[0])] == 1 for e, n in edges.items())
    # its volume is area x height (outward normals)
    vol = sum(np.dot(verts[a], np.cross(verts[b], verts[c])) for a, b, c in faces) / 6
    assert vol == pytest.approx(kitting.shape_area(index) * kitting.MESH_HEIGHT_UNITS, rel=1e-6)
    # output is deterministic
    assert kitting.shape_obj_text(index) == kitting.shape_obj_text(index)
    assert kitting.collision_obj_text(index).count("\no hull_") == len(pieces)


@pytest.mark.parametrize("index", range(20))
def test_shapes_fit_the_kit_holes(index):
    # 3-6.6 cm objects: any yaw fits its hole without reaching a neighbour or the board's edge
    radius = kitting.shape_footprint_radius(index) * kitting.MESH_UNIT_XY
    assert 0.015 <= radius <= 0.042
    extent = np.ptp(np.concatenate(kitting.shape_pieces(index)), axis=0) * kitting.MESH_UNIT_XY
    assert extent.max() <= 0.066 and extent.min() >= 0.03
    holes = np.array(kitting.KIT_HOLES)[:, :2]
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(holes) for b in holes[i + 1:]]
    assert 2 * radius < min(gaps)
    half = np.array(kitting.KIT_SIZE[:2]) / 2
    assert np.all(np.abs(holes) + radius <= half)


@pytest.mark.parametrize("index", range(20))
def test_shape_symmetry_is_what_the_table_says(index):
    sym = kitting.SHAPE_SYMMETRY[index]
    base = _occupancy(index)
    if sym == 0:  # circle, ring: any rotation maps the shape onto itself
        for angle in (0.3, 1.0, 2.5):
            assert _iou(base, _occupancy(index, angle)) > 0.97
        return
    if sym < 2 * math.pi:
        assert _iou(base, _occupancy(index, sym)) > 0.98
    # rotating by anything that is not a multiple of the symmetry (beyond 15 degrees) changes it
    for deg in range(20, 341, 20):
        angle = math.radians(deg)
        folded = angle % sym
        if min(folded, sym - folded) > math.radians(15):
            assert _iou(base, _occupancy(index, angle)) < 0.93, (index, deg)


def test_concave_shapes_collide_as_themselves_not_their_hull(tmp_path):
    p = pytest.importorskip("pybullet")
    from cliport.envs import assets

    assets.set_cache_dir(tmp_path)
    try:
        cid = p.connect(p.DIRECT)
        s = kitting.MESH_UNIT_XY
        # (shape, point inside its convex hull but outside the shape, point on the shape), mesh units
        cases = [(15, (2, 0), (-5, 0)), (16, (0, 0), (8, 0)), (13, (0, 6), (-6, 6)), (1, (0, -8), (-6, -9)),
                 (12, (0, 0), (-8, 0)), (19, (0, 8), (-7, 0)), (18, (0, 8), (0, 0))]
        for index, hole, solid in cases:
            body = p.loadURDF(kitting.shape_urdf(index), [0, 0, 0], physicsClientId=cid)
            for (x, y), want in ((hole, False), (solid, True)):
                hit = p.rayTest([x * s, y * s, 0.1], [x * s, y * s, -0.01], physicsClientId=cid)[0]
                assert (hit[0] == body) is want, (kitting.SHAPE_NAMES[index], (x, y))
            p.removeBody(body, physicsClientId=cid)
        p.disconnect(cid)
    finally:
        assets.set_cache_dir(None)


# ---------------------------------------------------------------------------------------------
# Object catalogs


def test_google_object_split_is_exact():
    names = objects.GOOGLE_OBJECT_NAMES
    train, held_out = objects.GOOGLE_UNSEEN_TRAIN, objects.GOOGLE_UNSEEN_EVAL
    assert len(names) == len(set(names)) == 56
    assert len(train) == len(set(train)) == 37 and len(held_out) == len(set(held_out)) == 19
    assert not set(train) & set(held_out) and set(train) | set(held_out) == set(names)
    assert {"hammer", "red cup", "yoshi figure", "toy train", "porcelain spoon"} <= set(held_out)
    assert {"alarm clock", "frypan", "toy school bus", "c clamp", "tablet"} <= set(train)
    for mode in ("train", "val", "test"):
        assert objects.object_names("google", "seen", mode) == names
    assert objects.object_names("google", "unseen", "train") == train
    assert objects.object_names("google", "unseen", "val") == held_out == objects.object_names("google", "unseen", "test")


def test_builtin_object_split_is_disjoint_and_complete():
    names = objects.BUILTIN_OBJECT_NAMES
    train, held_out = objects.BUILTIN_UNSEEN_TRAIN, objects.BUILTIN_UNSEEN_EVAL
    assert len(names) == len(set(names)) >= 16
    assert not set(train) & set(held_out) and set(train) | set(held_out) == set(names)
    assert len(held_out) >= 5 and len(train) >= 10
    # real named objects from pybullet_data are on both sides of the split
    pd = {n for n in names if objects.builtin_object(n).source == "pybullet_data"}
    assert pd & set(train) and pd & set(held_out)


def test_google_folder_errors_say_what_to_provide(tmp_path, monkeypatch):
    monkeypatch.delenv(objects.GOOGLE_OBJECTS_ENV, raising=False)
    with pytest.raises(objects.ObjectsFolderMissing, match="CLIPORT_GOOGLE_OBJECTS") as e:
        objects.google_objects_folder()
    assert "meshes_fixed/<name_with_underscores>.obj" in str(e.value)
    with pytest.raises(objects.ObjectsFolderMissing, match="no 'meshes_fixed'"):
        objects.google_objects_folder(tmp_path)
    (tmp_path / "google" / "meshes_fixed").mkdir(parents=True)
    monkeypatch.setenv(objects.GOOGLE_OBJECTS_ENV, str(tmp_path))
    assert objects.google_objects_folder() == tmp_path / "google"
    with pytest.raises(objects.ObjectsFolderMissing, match="hammer.obj"):
        objects.google_object_files("hammer")


def test_builtin_objects_load_recentred_and_normalised(tmp_path):
    p = pytest.importorskip("pybullet")
    from cliport.envs import assets

    assets.set_cache_dir(tmp_path)
    try:
        cid = p.connect(p.DIRECT)
        for name in objects.BUILTIN_OBJECT_NAMES:
            body = p.loadURDF(objects.builtin_object_urdf(name), [0.5, 0, 0.3], globalScaling=0.6, physicsClientId=cid)
            lo, hi = (np.array(v) for v in p.getAABB(body, physicsClientId=cid))
            size = hi - lo
            # largest extent is 0.6 * REFERENCE_EXTENT (collision margins add a few mm)
            assert size.max() == pytest.approx(0.6 * objects.REFERENCE_EXTENT, abs=0.012), name
            assert np.allclose((lo + hi) / 2, [0.5, 0, 0.3], atol=0.006), name
            p.removeBody(body, physicsClientId=cid)
        p.disconnect(cid)
    finally:
        assets.set_cache_dir(None)


# ---------------------------------------------------------------------------------------------
# Task logic without the simulator


def test_spatial_words_follow_the_original_rule():
    from cliport.envs.tasks.assembling_kits_seq import spatial_words

    # two of shape 3 along x: smaller x is "top ", larger x "bottom "; unique shapes get ""
    pos = [(0.40, 0.0), (0.50, 0.01), (0.45, 0.2), (0.3, -0.3), (0.6, 0.3)]
    assert spatial_words(pos, [3, 3, 5, 6, 7]) == ["top ", "bottom ", "", "", ""]
    # two side by side in y: left / right
    assert spatial_words([(0.5, -0.05), (0.51, 0.05)], [1, 1]) == ["left ", "right "]
    # three in a row along y: the one in between is "middle "
    words = spatial_words([(0.5, -0.1), (0.5, 0.0), (0.5, 0.1)], [2, 2, 2])
    assert words == ["left ", "middle ", "right "]


def test_kd_leaves_tile_the_container():
    from cliport.envs.tasks.packing_objects import kd_leaves

    rng = np.random.default_rng(3)
    for _ in range(20):
        size = (rng.uniform(0.2, 0.35), rng.uniform(0.2, 0.35), 0.05)
        leaves = kd_leaves(size, rng)
        assert len(leaves) >= 2
        ext = leaves[:, 3:] - leaves[:, :3]
        assert np.all(ext[:, :2] >= 0.08 - 0.005 - 1e-9) and np.all(ext[:, :2] <= 0.16 + 1e-9)
        assert np.all(leaves[:, :2] >= 0.01 - 1e-9) and np.all(leaves[:, 3] <= size[0] - 0.01 + 1e-9)
        # disjoint (margins between neighbours)
        for i in range(len(leaves)):
            for j in range(i + 1, len(leaves)):
                a, b = leaves[i], leaves[j]
                overlap = np.minimum(a[3:5], b[3:5]) - np.maximum(a[:2], b[:2])
                assert (overlap <= 1e-9).any()
    a = kd_leaves((0.3, 0.3, 0.05), np.random.default_rng(7))
    b = kd_leaves((0.3, 0.3, 0.05), np.random.default_rng(7))
    assert np.array_equal(a, b)


# ---------------------------------------------------------------------------------------------
# Simulated tasks

KIT_TASKS = ["assembling-kits-seq-seen-colors", "assembling-kits-seq-unseen-colors", "assembling-kits-seq-full"]
BUILTIN_TASKS = ["packing-seen-builtin-objects-seq", "packing-seen-builtin-objects-group",
                 "packing-unseen-builtin-objects-seq", "packing-unseen-builtin-objects-group"]
GOOGLE_TASKS = ["packing-seen-google-objects-seq", "packing-seen-google-objects-group",
                "packing-unseen-google-objects-seq", "packing-unseen-google-objects-group"]
#: (task, mode) pairs of the oracle test: evaluation splits where they differ from training
ORACLE_CASES = [("assembling-kits-seq-seen-colors", "test"), ("assembling-kits-seq-unseen-colors", "test"),
                ("assembling-kits-seq-full", "train"), ("packing-shapes", "test"),
                ("packing-seen-builtin-objects-seq", "train"), ("packing-seen-builtin-objects-group", "train"),
                ("packing-unseen-builtin-objects-seq", "test"), ("packing-unseen-builtin-objects-group", "test")]


@pytest.fixture(scope="module")
def asset_cache(tmp_path_factory):
    from cliport.envs import assets

    assets.set_cache_dir(tmp_path_factory.mktemp("assets"))
    yield
    assets.set_cache_dir(None)


def _make(task, mode="train", **task_options):
    pytest.importorskip("pybullet")
    from cliport.envs import make

    return make(task, mode, task_options=task_options or None)


def _episode(env, seed):
    obs, info = env.reset(seed=seed)
    total, goals = 0.0, [info["lang_goal"]]
    for _ in range(info["max_steps"]):
        act = env.oracle_action()
        if act is None:
            break
        obs, reward, terminated, truncated, info = env.step(act)
        total += reward
        goals.append(info["lang_goal"])
        if terminated or truncated:
            break
    return total, goals


def test_all_variants_are_registered():
    from cliport.envs import list_tasks

    ids = set(list_tasks())
    assert set(KIT_TASKS + BUILTIN_TASKS + GOOGLE_TASKS + ["packing-shapes"]) <= ids
    # The paper's name for packing-shapes is the same task.
    from cliport.envs import get_task

    assert "packing-unseen-shapes" in ids
    assert get_task("packing-unseen-shapes") == get_task("packing-shapes")


@pytest.mark.slow
@pytest.mark.parametrize("task,mode", ORACLE_CASES)
def test_oracle_solves_the_task(task, mode, asset_cache):
    """The oracle reaches total reward >= 0.99 on >= 90% of seeded episodes (2 per variant by
    default; set CLIPORT_ORACLE_EPISODES=10 for the full check)."""
    import os

    n = int(os.environ.get("CLIPORT_ORACLE_EPISODES", "2"))
    env = _make(task, mode)
    try:
        results = [_episode(env, seed)[0] for seed in range(n)]
    finally:
        env.close()
    solved = sum(r >= 0.99 for r in results)
    assert solved >= math.ceil(0.9 * n), (task, mode, [round(r, 3) for r in results])


@pytest.mark.slow
@pytest.mark.parametrize("task", ["assembling-kits-seq-unseen-colors", "packing-unseen-builtin-objects-group"])
def test_seeded_determinism(task, asset_cache):
    env_a, env_b = _make(task, "val"), _make(task, "val")
    try:
        obs_a, info_a = env_a.reset(seed=11)
        obs_b, info_b = env_b.reset(seed=11)
        assert info_a["lang_goal"] == info_b["lang_goal"]
        assert info_a["objects"] == info_b["objects"]
        assert np.array_equal(obs_a["color"], obs_b["color"]) and np.array_equal(obs_a["height"], obs_b["height"])
        act_a, act_b = env_a.oracle_action(), env_b.oracle_action()
        assert all(np.array_equal(act_a[k], act_b[k]) for k in ("pick", "place"))
        out_a, out_b = env_a.step(act_a), env_b.step(act_b)
        assert out_a[1] == out_b[1] and out_a[4]["objects"] == out_b[4]["objects"]
        # another seed gives another scene
        _, info_c = env_a.reset(seed=12)
        assert info_c["objects"] != info_a["objects"]
    finally:
        env_a.close()
        env_b.close()


@pytest.mark.slow
def test_kit_instructions_match_the_template(asset_cache):
    import re

    from cliport.envs import split_colors

    shape_re = "|".join(re.escape(n) for n in kitting.SHAPE_NAMES)
    pattern = re.compile(rf"^put the (\w+) ({shape_re}) in the ((?:top|bottom|left|right|middle) )?\2 hole$")
    cases = [("assembling-kits-seq-unseen-colors", "test", kitting.TEST_SHAPES, split_colors("unseen", "test")),
             ("assembling-kits-seq-seen-colors", "val", kitting.TEST_SHAPES, split_colors("seen", "val")),
             ("assembling-kits-seq-full", "train", kitting.ALL_SHAPES, split_colors("full", "train"))]
    for task, mode, pool, colors in cases:
        env = _make(task, mode)
        try:
            for seed in (1, 2):
                env.reset(seed=seed)
                goals = env.task.goals
                assert len(goals) == 5 and env.task.max_steps == 5
                assert sum(g.max_reward for g in goals) == pytest.approx(1.0)
                shapes = []
                for g in goals:
                    m = pattern.match(g.lang_goal)
                    assert m, g.lang_goal
                    assert m.group(1) in colors
                    shapes.append(kitting.SHAPE_NAMES.index(m.group(2)))
                    assert g.metric == "pose" and g.rotations and len(g.objs) == 1
                    assert g.objs[0][1] == kitting.SHAPE_SYMMETRY[shapes[-1]]
                assert set(shapes) <= set(pool)
                # five distinct colors, and a location word exactly when the shape repeats
                assert len({pattern.match(g.lang_goal).group(1) for g in goals}) == 5
                for g, s in zip(goals, shapes):
                    assert (pattern.match(g.lang_goal).group(3) is not None) == (shapes.count(s) > 1)
                if any(shapes.count(s) > 1 for s in shapes):
                    described = {(s, pattern.match(g.lang_goal).group(3)) for g, s in zip(goals, shapes)}
                    assert len(described) == 5  # the words tell repeated shapes apart
        finally:
            env.close()


@pytest.mark.slow
def test_packing_instructions_match_the_templates(asset_cache):
    shapes = _make("packing-shapes", "test")
    try:
        for seed in (0, 1):
            shapes.reset(seed=seed)
            (goal,) = shapes.task.goals
            name = goal.lang_goal[len("pack the "):-len(" in the brown box")]
            assert goal.lang_goal == f"pack the {name} in the brown box"
            assert kitting.shape_index(name) in kitting.TEST_SHAPES
            assert goal.metric == "zone" and shapes.task.max_steps == 1
    finally:
        shapes.close()
    for task, mode in (("packing-unseen-builtin-objects-seq", "test"), ("packing-unseen-builtin-objects-group", "train")):
        env = _make(task, mode)
        allowed = objects.object_names("builtin", "unseen", mode)
        try:
            env.reset(seed=5)
            goals = env.task.goals
            if task.endswith("seq"):
                assert 1 <= len(goals) and env.task.max_steps == len(goals) + 1
                assert sum(g.max_reward for g in goals) == pytest.approx(1.0)
                for g in goals:
                    assert g.lang_goal.startswith("pack the ") and g.lang_goal.endswith(" in the brown box")
                    assert g.lang_goal[9:-17] in allowed and g.metric == "zone"
            else:
                (g,) = goals
                name = g.lang_goal[len("pack all the "):-len(" objects in the brown box")]
                assert g.lang_goal == f"pack all the {name} objects in the brown box" and name in allowed
                assert len(g.objs) >= 2 and env.task.max_steps == len(g.objs) + 1
        finally:
            env.close()


@pytest.mark.slow
def test_pose_metric_recognises_a_shape_in_its_hole_with_its_symmetry(asset_cache):
    from cliport.geometry import quat_from_yaw, yaw_from_quat

    env = _make("assembling-kits-seq-full", "train")
    try:
        seen_kinds = set()
        for seed in (0, 3, 4):
            env.reset(seed=seed)
            for goal in list(env.task.goals):
                (body, sym), target = goal.objs[0], goal.targets[0]
                pos, yaw = np.asarray(target[0]), yaw_from_quat(target[1])

                def reward_at(dyaw, dxy=(0.0, 0.0), pos=pos, body=body, yaw=yaw, goal=goal):
                    p = pos + np.array([dxy[0], dxy[1], 0.0])
                    env.client.resetBasePositionAndOrientation(body, p.tolist(), quat_from_yaw(yaw + dyaw))
                    return env.task.step_reward(env, goal)

                assert reward_at(0.0) == pytest.approx(goal.max_reward)
                assert reward_at(math.radians(10)) == pytest.approx(goal.max_reward)
                assert reward_at(0.0, (0.012, 0.0)) == 0.0
                if sym == 0:
                    seen_kinds.add("round")
                    assert reward_at(1.234) == pytest.approx(goal.max_reward)
                elif sym < 2 * math.pi - 1e-9:
                    seen_kinds.add("symmetric")
                    assert reward_at(sym) == pytest.approx(goal.max_reward)
                    assert reward_at(sym / 2) == 0.0
                else:
                    seen_kinds.add("asymmetric")
                    for deg in (20, 90, 180, 270):
                        assert reward_at(math.radians(deg)) == 0.0
                    assert reward_at(2 * math.pi) == pytest.approx(goal.max_reward)
        assert {"symmetric", "asymmetric"} <= seen_kinds
    finally:
        env.close()


@pytest.mark.parametrize("task", GOOGLE_TASKS)
def test_google_variants_without_the_folder_fail_clearly(task, asset_cache, monkeypatch, tmp_path):
    monkeypatch.delenv(objects.GOOGLE_OBJECTS_ENV, raising=False)
    env = _make(task, "train")
    try:
        with pytest.raises(objects.ObjectsFolderMissing) as e:
            env.reset(seed=0)
        msg = str(e.value)
        assert "CLIPORT_GOOGLE_OBJECTS" in msg and "objects_dir" in msg and "meshes_fixed" in msg
        assert "builtin-objects" in msg
    finally:
        env.close()
    env = _make(task, "train", objects_dir=str(tmp_path))
    try:
        with pytest.raises(objects.ObjectsFolderMissing, match="no 'meshes_fixed'"):
            env.reset(seed=0)
    finally:
        env.close()


def _fake_google_folder(root):
    """Every Google name as a small box mesh with a texture, in the documented layout."""
    imageio = pytest.importorskip("imageio")
    (root / "meshes_fixed").mkdir(parents=True)
    (root / "textures").mkdir()
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[::2] = 200
    h = 0.01  # meshes about 2 cm across; scaled by 5 x the leaf side as the original
    verts = [(x, y, z) for x in (-h, h) for y in (-h, h) for z in (-h / 2, h / 2)]
    # Faces counter-clockwise seen from outside (outward normals), as in real scanned meshes.
    # Both renderers cull back faces: an inside-out box shows only the inside of its bottom
    # face, which lies on the ground under the workspace plate, so the oracle's view never
    # contains the object.
    faces = [(1, 2, 4, 3), (5, 7, 8, 6), (1, 5, 6, 2), (3, 4, 8, 7), (1, 3, 7, 5), (2, 6, 8, 4)]
    v = np.array(verts)
    volume = sum(np.dot(v[f[0] - 1], np.cross(v[f[k] - 1], v[f[k + 1] - 1])) for f in faces for k in (1, 2)) / 6
    assert volume == pytest.approx((2 * h) ** 2 * h)  # positive: outward normals
    text = "".join(f"v {x} {y} {z}\n" for x, y, z in verts) + "".join("f " + " ".join(map(str, f)) + "\n" for f in faces)
    for name in objects.GOOGLE_OBJECT_NAMES:
        stem = name.replace(" ", "_")
        (root / "meshes_fixed" / f"{stem}.obj").write_text(text)
        imageio.imwrite(root / "textures" / f"{stem}.png", tex)


@pytest.mark.slow
def test_google_variants_load_from_a_user_folder(asset_cache, monkeypatch, tmp_path):
    _fake_google_folder(tmp_path / "google")
    monkeypatch.setenv(objects.GOOGLE_OBJECTS_ENV, str(tmp_path))  # the parent of google/ works too
    # Loading from the folder is what is tested, with the default drop (the original's, nearly
    # upside down); the oracle packs the stand-ins, which it sees in its view.
    env = _make("packing-unseen-google-objects-group", "test")
    try:
        obs, info = env.reset(seed=2)
        (goal,) = env.task.goals
        name = goal.lang_goal[len("pack all the "):-len(" objects in the brown box")]
        assert name in objects.GOOGLE_UNSEEN_EVAL and len(goal.objs) >= 2
        _, _, mask = env.get_true_image()
        assert all((mask == body).any() for body, _ in goal.objs)  # the oracle sees what it packs
        total, _ = _episode(env, seed=2)
        assert total >= 0.99
    finally:
        env.close()
    (tmp_path / "google" / "textures" / "hammer.png").unlink()
    env = _make("packing-seen-google-objects-seq", "train", objects_dir=str(tmp_path / "google"))
    try:
        with pytest.raises(objects.ObjectsFolderMissing, match="hammer.png"):
            for seed in range(40):  # until a scene draws the hammer
                env.reset(seed=seed)
    finally:
        env.close()


# ---------------------------------------------------------------------------------------------
# the paper's benchmark is the default


def test_packing_unseen_shapes_scores_zero_or_one_by_default(asset_cache):
    """The original sampled one point per shape (its origin), so a step scores 0 or 1 as in the
    paper's table; ``zone_points="mesh"`` is the partial-credit option."""
    from cliport.envs.task import apply

    for options, partial in (({}, False), ({"zone_points": "mesh"}, True)):
        env = _make("packing-unseen-shapes", "test", **options)
        try:
            env.reset(seed=3)
            (goal,) = env.task.goals
            points, ((zone_pose, zone_size),) = goal.params
            (body, _), = goal.objs
            assert (points[body].shape[1] == 1) != partial
            # the shape's origin just inside the box's edge, most of the shape outside
            edge = np.array([zone_size[0] / 2 - 0.004, 0.0, 0.01])
            pos = apply(zone_pose, edge[:, None])[:, 0]
            env.client.resetBasePositionAndOrientation(body, pos.tolist(), list(zone_pose[1]))
            score = env.task.step_reward(env, goal)
            if partial:
                assert 0.0 < score < 1.0
            else:
                assert score == pytest.approx(1.0)
        finally:
            env.close()


def test_google_objects_drop_as_the_original():
    """Google objects fall nearly upside down (the original's quaternion product), the built-in
    stand-ins slightly tilted; both are named options."""
    from cliport.envs.tasks import make_task
    from cliport.envs.tasks.packing_objects import TILT, _wfirst_product
    from cliport.geometry import quat_multiply

    def tilt_from_up(q):  # angle between the body's z axis and the world's
        x, y, z, w = q
        return math.degrees(math.acos(np.clip(1 - 2 * (x * x + y * y), -1, 1)))

    for split in ("seen", "unseen"):
        for kind in ("seq", "group"):
            assert make_task(f"packing-{split}-google-objects-{kind}").tilt == "original"
            assert make_task(f"packing-{split}-builtin-objects-{kind}").tilt == "slight"
    assert make_task("packing-seen-google-objects-seq", tilt="slight").tilt == "slight"
    yaw = (0.0, 0.0, math.sin(0.3), math.cos(0.3))
    assert tilt_from_up(_wfirst_product(yaw, TILT)) > 150
    assert tilt_from_up(quat_multiply(yaw, TILT)) == pytest.approx(20.0, abs=0.1)
