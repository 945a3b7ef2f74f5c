"""Simulator core: assets, cameras and heightmaps, determinism, the gymnasium contract, errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pybullet")
pytest.importorskip("gymnasium")

from cliport import geometry  # noqa: E402
from cliport.envs import CliportEnv, Task, assets, cameras, heightmap, list_tasks, make, pixel_action, policy_input  # noqa: E402
from cliport.envs.task import COLORS, Goal, box_points, erode_square, split_colors  # noqa: E402


@pytest.fixture(autouse=True)
def _asset_cache(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    yield
    assets.set_cache_dir(None)


class OneBlock(Task):
    """A fixed block at a known pose and a movable block, for geometry checks."""

    max_steps = 2
    block_xy = (0.5, 0.1)
    block_yaw = 0.0

    def reset(self, env, rng):
        x, y = self.block_xy
        q = geometry.quat_from_yaw(self.block_yaw)
        self.fixed = env.add_object(assets.path("block"), ((x, y, 0.02), q), "fixed", color=COLORS["red"], size=(0.04,) * 3)
        self.loose = env.add_object(assets.path("block"), ((0.4, -0.2, 0.02), (0, 0, 0, 1)), "rigid", color=COLORS["blue"])
        target = (np.array([0.6, -0.3, 0.02]), np.array([0, 0, 0, 1.0]))
        self.add_goal([(self.loose, 0.0)], np.ones((1, 1)), [target], replace=False, rotations=True, metric="pose",
                      max_reward=1.0, lang_goal="move the blue block")


@pytest.fixture(scope="module")
def block_env(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    env = CliportEnv(OneBlock)
    yield env
    env.close()


# -- assets --------------------------------------------------------------------------------------


def test_assets_are_generated_deterministically(tmp_path):
    assets.set_cache_dir(tmp_path / "a")
    first = {name: open(assets.path(name)).read() for name in assets.names()}
    assets.set_cache_dir(tmp_path / "b")
    second = {name: open(assets.path(name)).read() for name in assets.names()}
    assert first == second
    for name in ("block", "bowl", "stacking-stand", "hanoi-stand", "hanoi-disk0", "zone", "rope-bead", "small-block",
                 "plane", "workspace", "ur5-suction", "ur5-spatula"):
        assert name in first and first[name].startswith("<?xml")
    assert assets.path("block").startswith(str(tmp_path / "b"))


def test_fill_template_checks_fields(tmp_path):
    assets.set_cache_dir(tmp_path)
    path = assets.fill_template("container", DIM=(0.1, 0.2, 0.05), HALF=(0.05, 0.1, 0.025))
    text = open(path).read()
    assert 'size="0.1 0.2 0.002"' in text and "{" not in text
    assert assets.fill_template("container", DIM=(0.1, 0.2, 0.05), HALF=(0.05, 0.1, 0.025)) == path
    assert assets.fill_template("container", DIM=(0.1, 0.3, 0.05), HALF=(0.05, 0.15, 0.025)) != path
    with pytest.raises(ValueError, match="no value for field 'HALF2'"):
        assets.fill_template("container", DIM=(0.1, 0.2, 0.05))
    with pytest.raises(ValueError, match="unknown field"):
        assets.fill_template("box", DIM=(0.1, 0.1, 0.1), COLOR=(1, 0, 0))
    with pytest.raises(KeyError, match="unknown template"):
        assets.fill_template("nope")
    with pytest.raises(KeyError, match="unknown asset"):
        assets.path("nope")


def test_registering_an_asset(tmp_path):
    assets.set_cache_dir(tmp_path)
    name = "test-pole-asset"
    if name not in assets.names():
        assets.register(name)(lambda: {"pole.urdf": assets.single_link("pole", [assets.visual(assets.cylinder_geometry(0.01, 0.1))], 0.1),
                                       "extra.obj": assets.obj_mesh([(0, 0, 0), (1, 0, 0), (0, 1, 0)], [(0, 1, 2)])})
    path = assets.path(name)
    assert path.endswith("pole.urdf")
    assert open(path.replace("pole.urdf", "extra.obj")).read().startswith("v 0 0 0")
    with pytest.raises(ValueError, match="already registered"):
        assets.register(name)(lambda: {})


# -- geometry, cameras, heightmaps ----------------------------------------------------------------


def test_pix_xyz_round_trip():
    rng = np.random.default_rng(0)
    height = rng.random((320, 160)).astype(np.float32) * 0.2
    for _ in range(200):
        pix = (int(rng.integers(320)), int(rng.integers(160)))
        xyz = geometry.pix_to_xyz(pix, height)
        assert geometry.xyz_to_pix(xyz) == pix
        assert xyz[2] == pytest.approx(float(height[pix]))


@pytest.mark.parametrize("renderer", ["egl", "tiny"])
def test_oracle_camera_pixels_are_heightmap_cells(renderer):
    cam = cameras.for_renderer(cameras.ORACLE, renderer)
    h = np.zeros(cam.image_size) + 0.05
    depth = (cam.position[2] - h).astype(np.float32)
    points = heightmap.world_points(depth, cam)
    height, values, hit = heightmap.reconstruct(points, np.arange(h.size).reshape(*h.shape, 1), geometry.TASK_BOUNDS)
    assert hit.all()
    assert np.allclose(height, 0.05, atol=1e-4)
    # one camera pixel per cell: every pixel index appears exactly once
    assert np.array_equal(np.sort(values.reshape(-1)), np.arange(h.size))
    # and the renderer's sample of each pixel falls on a cell centre, not on a cell border (to
    # within the near-orthographic camera's perspective: 0.8 % of a cell at the image border)
    frac = (points[..., :2] - geometry.TASK_BOUNDS[:2, 0]) / geometry.PIXEL_SIZE % 1.0
    assert np.allclose(frac, 0.5, atol=0.02)


def test_reconstruct_keeps_the_highest_point():
    points = np.array([[0.30, -0.40, 0.05], [0.30, -0.40, 0.10], [0.30, -0.40, 0.02], [0.9, 0.0, 0.1]])
    colors = np.array([[1, 1, 1], [2, 2, 2], [3, 3, 3], [4, 4, 4]], dtype=np.uint8)
    height, values, hit = heightmap.reconstruct(points, colors)
    u, v = int((-0.40 + 0.5) / geometry.PIXEL_SIZE), int((0.30 - 0.25) / geometry.PIXEL_SIZE)
    assert hit.sum() == 1 and hit[u, v]
    assert height[u, v] == pytest.approx(0.10)
    assert values[u, v].tolist() == [2, 2, 2]


def test_fuse_averages_valid_colors_and_takes_max_height():
    c1 = np.zeros((2, 2, 3), np.uint8)
    c2 = np.zeros((2, 2, 3), np.uint8)
    c1[0, 0] = 100
    c2[0, 0] = 201
    c2[1, 1] = 50
    h1 = np.array([[0.1, 0], [0, 0]], np.float32)
    h2 = np.array([[0.2, 0], [0, 0.3]], np.float32)
    color, height = heightmap.fuse([h1, h2], [c1, c2])
    assert color[0, 0].tolist() == [150, 150, 150] and color[1, 1].tolist() == [50, 50, 50]
    assert height[0, 0] == pytest.approx(0.2) and height[1, 1] == pytest.approx(0.3)


def test_block_appears_at_expected_pixels(block_env):
    obs, info = block_env.reset(seed=0)
    assert obs["color"].shape == (320, 160, 3) and obs["color"].dtype == np.uint8
    assert obs["height"].shape == (320, 160) and obs["height"].dtype == np.float32
    u, v = geometry.xyz_to_pix((0.5, 0.1, 0.0))
    half = int(0.02 / geometry.PIXEL_SIZE)
    inner = obs["height"][u - half + 2:u + half - 2, v - half + 2:v + half - 2]
    assert np.allclose(inner, 0.04, atol=0.002), (inner.min(), inner.max())
    ring = np.concatenate([obs["height"][u - half - 4, v - half:v + half], obs["height"][u + half + 4, v - half:v + half]])
    assert np.all(ring < 0.005)
    top = obs["color"][u - 3:u + 3, v - 3:v + 3].reshape(-1, 3).astype(float).mean(0)
    assert top[0] > top[1] + 60 and top[0] > top[2] + 60  # red
    far = obs["color"][10:20, 10:20].reshape(-1, 3).astype(float).mean(0)
    assert np.all(far < 90)  # dark workspace
    # the privileged view sees the same block, with its body id
    _, hmap, mask = block_env.get_true_image()
    fixed = block_env.task.fixed
    assert mask[u, v] == fixed and hmap[u, v] == pytest.approx(0.04, abs=0.002)
    cells = np.argwhere(mask == fixed)
    assert abs(len(cells) - (0.04 / geometry.PIXEL_SIZE) ** 2) < 40
    # a pixel action at the block's centre lands on the block's top
    act = pixel_action((u, v), (u, v), obs["height"], pick_theta=0.3, place_theta=-0.2)
    assert act["pick"][:2] == pytest.approx(geometry.pix_to_xyz((u, v), obs["height"])[:2], abs=1e-6)
    assert act["pick"][2] == pytest.approx(0.04, abs=0.002)
    assert act["pick"][3] == pytest.approx(-0.3) and act["place"][3] == pytest.approx(0.2)
    # One pixel -> pose conversion (geometry.pixel_pose) behind this and PickPlacePolicy.act:
    # yaw = -theta, not wrapped, as the original's policy.
    far = pixel_action((u, v), (u, v), obs["height"], pick_theta=0.0, place_theta=4.0)
    assert far["place"][3] == pytest.approx(-4.0)
    np.testing.assert_array_equal(far["place"], geometry.pixel_pose((u, v), obs["height"], 4.0).astype(np.float32))
    x = policy_input(obs)
    assert x.shape == (6, 320, 160) and x.dtype == np.float32
    assert np.array_equal(x[3], obs["height"]) and np.array_equal(x[5], obs["height"])
    assert np.array_equal(x[:3], obs["color"].astype(np.float32).transpose(2, 0, 1))


def test_oracle_moves_a_block(block_env):
    obs, info = block_env.reset(seed=1)
    assert info["lang_goal"] == "move the blue block"
    action = block_env.oracle_action()
    assert set(action) == {"pick", "place"} and action["pick"].dtype == np.float32
    assert action["place"][:2] == pytest.approx([0.6, -0.3], abs=0.03)  # target + pick offset
    obs, reward, terminated, truncated, info = block_env.step(action)
    assert "failure" not in info, info.get("failure")
    assert reward == pytest.approx(1.0) and terminated and info["success"]
    assert info["lang_goal"] == "task completed."
    pos = info["objects"][block_env.task.loose][0]
    assert np.hypot(pos[0] - 0.6, pos[1] + 0.3) < 0.01
    assert block_env.oracle_action() is None


def test_record_cameras_and_render(tmp_path):
    env = CliportEnv(OneBlock, record_cameras=True)
    try:
        obs, info = env.reset(seed=0)
        cams = info["cameras"]
        assert cams["names"] == ["front", "left", "right"]
        assert cams["color"].shape == (3, 480, 640, 3) and cams["color"].dtype == np.uint8
        assert cams["depth"].shape == (3, 480, 640) and cams["depth"].dtype == np.float32
        assert 0.3 < float(np.median(cams["depth"][0])) < 3.0
        # the observation is the fusion of exactly these images
        color, height = heightmap.fused_heightmap(list(zip(cams["color"], cams["depth"])), env.cameras)
        assert np.array_equal(color, obs["color"]) and np.array_equal(height, obs["height"])
        frame = env.render()
        assert frame.shape == (480, 640, 3) and frame.dtype == np.uint8
        assert info["renderer"] in ("egl", "tiny") and env.renderer == info["renderer"]
    finally:
        env.close()


def test_software_renderer_option():
    env = CliportEnv(OneBlock, renderer="tiny")
    try:
        obs, info = env.reset(seed=0)
        assert info["renderer"] == "tiny"
        u, v = geometry.xyz_to_pix((0.5, 0.1, 0.0))
        assert obs["height"][u, v] == pytest.approx(0.04, abs=0.002)
    finally:
        env.close()


# -- determinism and the gymnasium contract ---------------------------------------------------------


@pytest.fixture(scope="module")
def bowl_env(tmp_path_factory):
    assets.set_cache_dir(tmp_path_factory.getbasetemp() / "assets")
    env = make("put-block-in-bowl-seen-colors")
    yield env
    env.close()


def test_same_seed_same_scene_and_observation(bowl_env):
    obs1, info1 = bowl_env.reset(seed=7)
    obs2, info2 = bowl_env.reset(seed=7)
    assert info1["objects"] == info2["objects"]
    assert info1["lang_goal"] == info2["lang_goal"]
    assert np.array_equal(obs1["color"], obs2["color"]) and np.array_equal(obs1["height"], obs2["height"])
    obs3, info3 = bowl_env.reset(seed=8)
    assert info3["objects"] != info1["objects"]
    # a second environment in the same process gives the same scene for the same seed
    other = make("put-block-in-bowl-seen-colors")
    try:
        obs4, info4 = other.reset(seed=7)
        assert info4["objects"] == info1["objects"]
        assert np.array_equal(obs4["color"], obs1["color"])
    finally:
        other.close()


def test_info_contract(bowl_env):
    obs, info = bowl_env.reset(seed=3)
    for key in ("lang_goal", "score", "success", "renderer", "max_steps", "steps", "objects", "seed"):
        assert key in info
    assert info["score"] == 0.0 and info["steps"] == 0 and info["success"] is False
    assert info["seed"] == 3
    for pos, rot, dims in info["objects"].values():
        assert len(pos) == 3 and len(rot) == 3 + 1 and len(dims) == 3
    assert obs in bowl_env.observation_space


def test_bad_actions(bowl_env):
    bowl_env.reset(seed=0)
    with pytest.raises(ValueError, match="shape"):
        bowl_env.step({"pick": np.zeros(3), "place": np.zeros(4)})
    with pytest.raises(ValueError, match="keys 'pick' and 'place'"):
        bowl_env.step({"pick": np.zeros(4)})
    with pytest.raises(ValueError, match="dict"):
        bowl_env.step(np.zeros(8))
    with pytest.raises(ValueError, match="non-finite"):
        bowl_env.step({"pick": [0.5, 0, np.nan, 0], "place": [0.5, 0, 0, 0]})
    before = bowl_env.sim_steps
    obs, reward, terminated, truncated, info = bowl_env.step({"pick": [1.5, 0.0, 0.0, 0.0], "place": [0.5, 0.0, 0.0, 0.0]})
    assert reward == 0.0 and not terminated
    assert "outside the workspace" in info["failure"] and info["failure"].startswith("pick x")
    assert info["steps"] == 1
    assert bowl_env.sim_steps - before < 50  # no motion was attempted
    # The bound is printed as given, not rounded onto the bound itself.
    bowl_env.reset(seed=0)
    *_, info = bowl_env.step({"pick": [0.7500123, 0.0, 0.0, 0.0], "place": [0.5, 0.0, 0.0, 0.0]})
    assert "x = 0.750012 is outside the workspace [0.25, 0.75]" in info["failure"]


def test_a_policys_action_steps_the_env_as_it_is(bowl_env):
    """env.step(policy.act(obs, goal)): the Action goes in without .env_action()."""
    import cliport
    from helpers import TINY_TRANSPORTER

    obs, info = bowl_env.reset(seed=0)
    policy = cliport.create_policy("transporter", TINY_TRANSPORTER)
    action = policy.act(obs, info["lang_goal"])
    assert not isinstance(action, dict)
    after, reward, terminated, truncated, info = bowl_env.step(action)
    assert info["steps"] == 1 and set(after) == set(obs) and "failure" not in info
    with pytest.raises(ValueError, match=r"or a policy's Action\), got str"):
        bowl_env.step("pick it")


class SatisfiedPush(Task):
    """A push task whose goal holds from the start: any reward computed after a step is 1."""

    primitive = "push"
    ee = "spatula"

    def reset(self, env, rng):
        pose = (np.array([0.5, 0.1, 0.02]), np.array([0.0, 0.0, 0.0, 1.0]))
        block = env.add_object(assets.path("block"), pose, "rigid", color=COLORS["red"], size=(0.04,) * 3)
        self.add_goal([(block, 0.0)], np.ones((1, 1)), [pose], replace=False, rotations=False, metric="pose",
                      max_reward=1.0, lang_goal="leave the red block")


def test_failed_motion_ends_the_episode_with_reward_zero():
    # the original: a motion that fails (its timeout) returns reward 0 and done, whatever the
    # task's reward would be
    env = CliportEnv(SatisfiedPush, renderer="tiny")
    try:
        env.reset(seed=0)
        same = [0.5, -0.2, 0.0, 0.0]
        obs, reward, terminated, truncated, info = env.step({"pick": same, "place": same})
        assert "coincide" in info["failure"]
        assert reward == 0.0 and info["reward"] == 0.0 and terminated and not truncated
        assert not info["success"] and info["score"] == 0.0
    finally:
        env.close()


def test_truncates_at_max_steps(bowl_env):
    obs, info = bowl_env.reset(seed=0)
    outside = {"pick": [0.5, 0.0, 0.0, 0.0], "place": [0.5, 0.9, 0.0, 0.0]}
    for i in range(info["max_steps"]):
        obs, reward, terminated, truncated, info = bowl_env.step(outside)
        assert not terminated
        assert truncated == (i == info["max_steps"] - 1)


@pytest.mark.slow
def test_gymnasium_check_env(bowl_env):
    from gymnasium.utils.env_checker import check_env

    check_env(bowl_env, skip_render_check=False)


def test_two_environments_are_independent():
    a = CliportEnv(OneBlock)
    b = make("put-block-in-bowl-seen-colors")
    try:
        a.reset(seed=0)
        b.reset(seed=0)
        assert a.client._client != b.client._client
        pos_before = a.pose(a.task.loose)[0].copy()
        b.step(b.oracle_action())
        assert np.allclose(a.pose(a.task.loose)[0], pos_before)
        obs_a, _ = a.reset(seed=0)
        b.close()  # closing one environment leaves the other's rendering intact
        obs_a2, _ = a.reset(seed=0)
        assert np.array_equal(obs_a["color"], obs_a2["color"]) and obs_a2["color"].mean() > 10
    finally:
        a.close()
        b.close()


# -- task base without simulation ---------------------------------------------------------------


class _PoseEnv:
    def __init__(self, poses):
        self.poses = poses

    def pose(self, body):
        return self.poses[body]


def _pose(x, y, yaw=0.0, z=0.0):
    return np.array([x, y, z]), np.array(geometry.quat_from_yaw(yaw))


def test_pose_reward_partial_credit_and_symmetry():
    task = Task()
    targets = [_pose(0.5, 0.0), _pose(0.6, 0.0)]
    task.add_goal([(1, 0.0), (2, math.pi / 2)], np.ones((2, 2)), targets, replace=False, rotations=True,
                  metric="pose", max_reward=0.5, lang_goal="g1")
    task.add_goal([(1, 0.0)], np.ones((1, 1)), [_pose(0.3, 0.3)], replace=False, rotations=True,
                  metric="pose", max_reward=0.5, lang_goal="g2")
    env = _PoseEnv({1: _pose(0.505, 0.0), 2: _pose(0.9, 0.0)})
    delta, _ = task.reward(env)
    assert delta == pytest.approx(0.25) and task.lang_goal == "g1"
    env.poses[2] = _pose(0.6, 0.004, yaw=math.pi / 2 + 0.1)  # within 15 degrees modulo 90
    delta, _ = task.reward(env)
    assert delta == pytest.approx(0.25) and task.lang_goal == "g2" and not task.done()
    env.poses[2] = _pose(0.6, 0.0, yaw=math.pi / 4)  # 45 degrees off, but that goal is already done
    env.poses[1] = _pose(0.3, 0.3, z=0.2)  # z is ignored
    delta, _ = task.reward(env)
    assert delta == pytest.approx(0.5) and task.done() and task.lang_goal == task.completion
    assert task.score == pytest.approx(1.0)


def test_pose_reward_rotation_error_counts():
    task = Task()
    task.add_goal([(1, math.pi / 2)], np.ones((1, 1)), [_pose(0.5, 0.0)], replace=False, rotations=True,
                  metric="pose", max_reward=1.0, lang_goal="g")
    env = _PoseEnv({1: _pose(0.5, 0.0, yaw=math.pi / 4)})
    assert task.reward(env)[0] == 0.0 and not task.done()
    env.poses[1] = _pose(0.5, 0.0, yaw=math.pi - 0.2)  # 0.2 rad from a multiple of 90 degrees
    assert task.reward(env)[0] == pytest.approx(1.0) and task.done()


def test_zone_reward_counts_points():
    task = Task()
    zone = _pose(0.5, 0.0)
    pts = box_points((0.04, 0.04, 0.04))
    assert pts.shape == (3, 8)
    task.add_goal([(1, 0.0)], np.ones((1, 1)), [zone], replace=True, rotations=False, metric="zone",
                  params=({1: pts}, [(zone, (0.1, 0.1, 0))]), max_reward=1.0, lang_goal="z")
    env = _PoseEnv({1: _pose(0.5 + 0.05, 0.0)})  # half of the points inside
    delta, info = task.reward(env)
    assert delta == pytest.approx(0.5)
    env.poses[1] = _pose(0.5, 0.0)
    delta, _ = task.reward(env)
    assert delta == pytest.approx(0.5) and task.done()


def test_goal_validation():
    with pytest.raises(ValueError, match="shape"):
        Goal([(1, 0.0)], np.ones((2, 1)), [_pose(0, 0)], False, True, "pose", None, 1.0, "x")
    with pytest.raises(ValueError, match="metric"):
        Goal([(1, 0.0)], np.ones((1, 1)), [_pose(0, 0)], False, True, "iou", None, 1.0, "x")


def test_color_splits():
    assert split_colors("seen", "test") == ["blue", "red", "green", "yellow", "brown", "gray", "cyan"]
    assert split_colors("unseen", "train") == split_colors("seen", "val")
    assert split_colors("unseen", "val") == ["blue", "red", "green", "orange", "purple", "pink", "white"]
    assert split_colors("full", "train") == list(COLORS) and len(COLORS) == 11
    assert COLORS["red"] == pytest.approx((1.0, 87 / 255, 89 / 255))
    with pytest.raises(ValueError):
        split_colors("seen", "eval")
    with pytest.raises(ValueError):
        split_colors("mixed", "train")


def test_erode_square_matches_a_sliding_window():
    rng = np.random.default_rng(0)
    for k in (2, 3, 4, 7):
        m = rng.random((30, 25)) > 0.08
        got = erode_square(m, k)
        want = np.zeros_like(m)
        for i in range(m.shape[0]):
            for j in range(m.shape[1]):
                win = m[max(i - k // 2, 0):i + k - k // 2, max(j - k // 2, 0):j + k - k // 2]
                want[i, j] = win.all()
        assert np.array_equal(got, want), k


def test_task_registry_and_cli(capsys):
    ids = list_tasks()
    for base in ("put-block-in-bowl", "stack-block-pyramid-seq", "towers-of-hanoi-seq"):
        for variant in ("seen-colors", "unseen-colors", "full"):
            assert f"{base}-{variant}" in ids
    from cliport.envs.tasks import get_task

    with pytest.raises(KeyError, match="did you mean"):
        get_task("put-block-in-bowl-seen-color")
    from cliport.envs.cli import main

    assert main([]) == 0
    out = capsys.readouterr().out
    assert "towers-of-hanoi-seq-full" in out and "14" in out and "pick_place" in out
    assert main(["--json"]) == 0
    assert '"task": "put-block-in-bowl-full"' in capsys.readouterr().out


class PushBlock(Task):
    """A small block in front of the spatula, for the push primitive."""

    ee = "spatula"
    primitive = "push"
    max_steps = 2

    def reset(self, env, rng):
        self.block = env.add_object(assets.path("small-block"), ((0.5, 0.0, 0.005), (0, 0, 0, 1)), "rigid", size=(0.01,) * 3)
        self.add_goal([(self.block, 0.0)], np.ones((1, 1)), [_pose(0.6, 0.0)], replace=True, rotations=False,
                      metric="pose", max_reward=1.0, lang_goal="push the block")


@pytest.mark.parametrize("original", [False, True])
def test_push_moves_a_block_along_the_push(original):
    env = CliportEnv(PushBlock, task_options={"primitive_options": {"original_targets": original}})
    try:
        env.reset(seed=0)
        assert env.ee.check_grasp() is False
        start = env.pose(env.task.block)[0]
        obs, reward, terminated, truncated, info = env.step({"pick": [0.45, 0.0, 0.0, 0.0], "place": [0.62, 0.0, 0.0, 0.0]})
        assert "failure" not in info, info.get("failure")
        end = env.pose(env.task.block)[0]
        tip = env.robot.tip_pose()[0]
        assert tip[0] == pytest.approx(0.62 - 0.05, abs=0.003) and tip[2] == pytest.approx(0.31, abs=0.003)
        if not original:
            # a straight push moves the block forward; the push stops 5 cm short of the end
            assert end[0] - start[0] > 0.03
            assert abs(end[1] - start[1]) < 0.02
        else:
            # the original's joint-space moves arc over a 1 cm block: it may stay in place
            assert end[0] - start[0] > -0.005
    finally:
        env.close()


def test_nearest_turn_keeps_joints_continuous_within_limits():
    from cliport.envs.robot import JOINT_LIMIT, nearest_turn

    ref = np.array([0.0, 3.0, -3.0, 6.0, -6.0, 0.1])
    target = np.array([2 * math.pi, 3.0 - 2 * math.pi, -3.0 + 2 * math.pi, 6.0 - 2 * math.pi, -6.0 + 2 * math.pi, 0.1 + 3.0])
    out = nearest_turn(target, ref)
    # same angles modulo a turn, never farther than pi from the reference, always within limits
    assert np.allclose(np.cos(out), np.cos(target)) and np.allclose(np.sin(out), np.sin(target))
    assert np.all(np.abs(out - ref) <= math.pi + 1e-9) and np.all(np.abs(out) <= JOINT_LIMIT)
    assert np.allclose(out[:5], ref[:5])
    # near a limit the equivalent inside the limits wins even if it is the long way round
    edge = nearest_turn(np.array([-2 * math.pi + 0.3]), np.array([2 * math.pi - 0.1]))
    assert abs(edge[0]) <= JOINT_LIMIT and math.isclose(math.cos(edge[0]), math.cos(0.3))


def test_pushes_in_every_direction_never_spin_the_wrist():
    # an IK answer that crosses the wrist's wrap-around once sent the joint a whole turn round,
    # sweeping the blade through the pile at 100 rad/s
    env = CliportEnv(PushBlock)
    try:
        env.reset(seed=0)
        joints = []
        step = env.sim_step

        def recording_step():
            step()
            joints.append(env.robot.joint_positions())

        env.sim_step = recording_step
        pushes = [((0.444, -0.097), (0.6, 0.381))]  # a separating-piles push that used to spin the wrist
        for k in range(8):
            a = math.radians(10 + 45 * k)
            d = np.array([math.cos(a), math.sin(a)]) * 0.08
            pushes.append((tuple(np.array([0.5, 0.0]) - d), tuple(np.array([0.5, 0.0]) + d)))
        for start, end in pushes:
            joints.clear()
            _, _, _, _, info = env.step({"pick": [*start, 0.0, 0.0], "place": [*end, 0.0, 0.0]})
            assert "failure" not in info, info.get("failure")
            q = np.array(joints)
            assert np.abs(np.diff(q, axis=0)).max() < 0.05, f"push {start} -> {end} jumps a joint"
            env.reset(seed=0)
    finally:
        env.close()


def test_a_process_using_the_simulator_prints_nothing_of_its_own():
    """No pybullet build banner on import, no "Destroy EGL OpenGL window." at exit."""
    import subprocess
    import sys

    script = ("import cliport.envs as e\n"
              "env = e.make('block-insertion', renderer='auto'); env.reset(seed=0)\n"
              "other = e.make('block-insertion', renderer='auto'); other.reset(seed=1); other.close()\n"
              "print('done')\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout == "done\n" and "pybullet build time" not in out.stderr
    assert "Destroy EGL" not in out.stdout + out.stderr
