"""gymnasium registration of every task variant: check_env, TimeLimit, RecordVideo."""
from __future__ import annotations

import warnings

import numpy as np
import pytest

gymnasium = pytest.importorskip("gymnasium")
pytest.importorskip("pybullet")

import cliport.gym as cgym  # noqa: E402  (registers the ids)
from cliport.envs import list_tasks  # noqa: E402

TASK = "put-block-in-bowl-seen-colors"


def test_every_task_variant_is_registered():
    ids = cgym.register_all()
    assert ids == [f"cliport/{t}-v0" for t in list_tasks()]
    for name in ids:
        spec = gymnasium.spec(name)
        assert spec.kwargs["task"] == name[len("cliport/"):-len("-v0")]
    assert "cliport/put-block-in-bowl-seen-colors-v0" in gymnasium.registry
    assert cgym.register_all() == ids  # idempotent


def test_make_by_module_path_registers_on_demand():
    env = gymnasium.make(f"cliport.gym:cliport/{TASK}-v0", mode="test", renderer="tiny")
    try:
        assert env.unwrapped.mode == "test" and env.unwrapped.task_id == TASK
    finally:
        env.close()


@pytest.mark.slow
def test_check_env_is_clean():
    from gymnasium.utils.env_checker import check_env

    env = gymnasium.make(f"cliport/{TASK}-v0", renderer="tiny")
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            check_env(env.unwrapped, skip_render_check=False)
        messages = [str(w.message) for w in caught if "gymnasium" in (w.filename or "") or "env_checker" in str(w.category)]
        assert not messages, messages
    finally:
        env.close()


@pytest.mark.slow
def test_instruction_in_observation_time_limit_and_video(tmp_path):
    from gymnasium.wrappers import RecordVideo

    env = gymnasium.make(f"cliport/{TASK}-v0", mode="val", renderer="tiny", max_episode_steps=2)
    env = RecordVideo(env, str(tmp_path / "videos"), episode_trigger=lambda i: True, disable_logger=True)
    obs, info = env.reset(seed=1)
    assert obs["instruction"] == info["lang_goal"] and obs["instruction"].startswith("put the")
    assert env.observation_space.contains(obs)
    obs2, _ = env.reset(seed=1)
    assert obs2["instruction"] == obs["instruction"] and np.array_equal(obs2["color"], obs["color"])
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        action = env.unwrapped.oracle_action()
        # A deliberately useless action (place where it picked) so the episode cannot succeed.
        action["place"] = action["pick"].copy()
        obs, reward, terminated, truncated, info = env.step(action)
        steps += 1
    assert steps == 2 and truncated and not terminated  # TimeLimit, not the task's own limit (4)
    env.close()
    videos = sorted((tmp_path / "videos").glob("*.mp4"))
    assert videos and videos[0].stat().st_size > 1000


def test_instruction_wrapper_on_a_plain_env():
    from cliport.envs import make

    env = cgym.InstructionObservation(make(TASK, mode="train", renderer="tiny"))
    try:
        obs, info = env.reset(seed=0)
        assert obs["instruction"] == info["lang_goal"]
        assert env.observation_space["instruction"].contains(obs["instruction"])
    finally:
        env.close()
    with pytest.raises(TypeError, match="CliportEnv"):
        cgym.InstructionObservation(gymnasium.make("CartPole-v1"))


def test_scaled_actions_round_trip():
    from cliport.envs.environment import ACTION_HIGH, ACTION_LOW

    world = {"pick": ACTION_LOW.copy(), "place": ((ACTION_LOW + ACTION_HIGH) / 2).astype(np.float32)}
    scaled = cgym.CliportGymEnv.from_world(world)
    np.testing.assert_allclose(scaled["pick"], -1.0, atol=1e-6)
    np.testing.assert_allclose(scaled["place"], 0.0, atol=1e-6)
    back = cgym.CliportGymEnv.to_world(scaled)
    for k in world:
        np.testing.assert_allclose(back[k], world[k], atol=1e-6)
