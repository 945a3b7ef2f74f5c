"""Learning works end to end: train on one demonstration, then solve that demonstration's scene
in the simulator.

An overfitting check of the whole loop: oracle action -> labels (pixels, relative place
rotation) -> losses -> gradient steps -> act -> pixel and rotation -> world action -> the
environment's step and reward. block-insertion needs the place rotation right (the L fits one
way only, within 15 degrees), so a flipped rotation sign, a wrong rotation index or a mirrored
pixel convention makes the scene fail, which the last assertions check directly.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

pytestmark = pytest.mark.slow

TASK = "block-insertion"
#: Speed switches (see README "Speed") and the summed loss (Ravens' reduction; with the mean the
#: gradients are ~1e-8 and Adam's epsilon slows the first hundreds of steps, bench/README.md).
OVERRIDES = ["place.query_rotation=features", "pick.pad_to_square=false",
             "pick.loss_reduction=sum", "place.loss_reduction=sum"]
STEPS = 80


class _FlippedRotation:
    """A trained policy whose place rotation is applied with the opposite sign."""

    def __init__(self, policy):
        self.policy = policy
        self.goal_kind = policy.goal_kind

    def act(self, observation, goal=None):
        action = self.policy.act(observation, goal)
        action.place_pose = action.place_pose.copy()
        action.place_pose[3] = -action.place_pose[3]
        return action


def test_one_demo_is_learned_and_its_scene_solved(tmp_path, monkeypatch):
    import torch

    import cliport
    from cliport import checkpoint as ckpt
    from cliport import data, envs
    from cliport import evaluate as ev
    from cliport.train import train

    torch.set_num_threads(1)
    monkeypatch.delenv("CLIPORT_RENDERER", raising=False)  # the default renderer, end to end
    root = tmp_path / "data"
    data.generate(TASK, "train", 1, root, workers=1, progress=False)
    assert data.load_manifest(data.dataset_dir(root, TASK, "train"))["renderer"] == "tiny"
    (seed,) = data.seeds(root, TASK, "train")
    episode = data.read_episode_by_seed(root, TASK, "train", seed)
    label_rotation = float(episode.place_theta[0] - episode.pick_theta[0])
    assert abs(np.remainder(label_rotation + np.pi, 2 * np.pi) - np.pi) > np.deg2rad(30), \
        "the demo needs a real rotation for this check to mean anything"

    # No augmentation: the test is whether the loop can learn what it is shown, quickly.
    sampler = data.TrainSampler(TASK, n_demos=1, root=root, goal="none", augment=False)
    run = tmp_path / "run"
    train("transporter", TASK, 1, STEPS, run, overrides=OVERRIDES, data_dir=root, save_steps=[0, STEPS],
          sampler=sampler, progress=False, resume_every=None)
    losses = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert losses[-1]["place"] < 0.5 * losses[0]["place"]
    assert losses[-1]["pick"] < 0.5 * losses[0]["pick"]

    summary = ev.evaluate(run, TASK, "train", 1, "all", data_dir=root, progress=False)
    assert summary["scores"] == {"0": 0.0, str(STEPS): 100.0}, summary["scores"]

    # The trained policy predicts the demo's pixels and rotation ...
    policy = cliport.load(ckpt.resolve(run, STEPS)[0][1])
    action = policy.act(envs.policy_input(episode.observation(0)))
    assert np.abs(np.subtract(action.pick, episode.pick_pix[0])).max() <= 2
    assert np.abs(np.subtract(action.place, episode.place_pix[0])).max() <= 2
    step = 2 * np.pi / policy.place.n_rotations
    assert abs(np.remainder(action.place_theta - label_rotation + np.pi, 2 * np.pi) - np.pi) <= step / 2 + 1e-6

    # ... and with the rotation applied the other way round the block does not go in.
    env = envs.make(TASK, mode="train")
    try:
        flipped = ev.run_episode(_FlippedRotation(policy), env, seed, "none")
    finally:
        env.close()
    assert not flipped.success


def test_step_zero_is_the_untrained_policy_and_changes_no_draw(tmp_path):
    """A checkpoint at step 0 holds the initial weights; asking for it changes no loss."""
    import torch
    from safetensors.torch import load_file
    from helpers import TASK as BOWL, TINY_TRANSPORTER, e2e_data

    import cliport
    from cliport import checkpoint as ckpt
    from cliport.train import build_policy, train

    root = e2e_data(tmp_path.parent)
    kw = dict(overrides=TINY_TRANSPORTER, data_dir=root, seed=5, progress=False, resume_every=None)
    plain = train("transporter", BOWL, 2, 2, tmp_path / "plain", save_steps=[2], **kw)
    with_zero = train("transporter", BOWL, 2, 2, tmp_path / "zero", save_steps=[0, 2], **kw)
    assert [s for s, _ in ckpt.list_checkpoints(tmp_path / "zero")] == [0, 2]
    assert [r["total"] for r in with_zero.losses] == [r["total"] for r in plain.losses]
    initial = build_policy(cliport.load_spec("transporter", TINY_TRANSPORTER), 5).state_dict()
    saved = load_file(str(ckpt.resolve(tmp_path / "zero", 0)[0][1] / "weights.safetensors"))
    assert saved.keys() <= initial.keys() and saved
    assert all(torch.equal(saved[k], initial[k]) for k in saved)


def test_learning_curve_scores_every_checkpoint_and_draws_it(tmp_path):
    from helpers import TASK as BOWL, TINY_TRANSPORTER, e2e_data

    from cliport.learning import learning_curve, read_curve

    root = e2e_data(tmp_path.parent)
    records = learning_curve("transporter", BOWL, 2, 2, tmp_path / "curve", save_steps=[1], episodes=1,
                             overrides=TINY_TRANSPORTER, data_dir=root, progress=False)
    assert [r["step"] for r in records] == [0, 1, 2]
    assert all(0.0 <= r["score"] <= 100.0 and r["episodes"] == 1 and r["split"] == "val" for r in records)
    assert records[0]["loss"] is None and records[2]["loss"]["total"] > 0
    # Each point carries its 95 % interval: one episode says almost nothing.
    for r in records:
        low, high = r["ci95"]
        assert low <= r["score"] <= high and high - low > 50
    assert read_curve(tmp_path / "curve" / "curve.jsonl") == records
    png = (tmp_path / "curve" / "curve.png").read_bytes()
    assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 5000
    # Called again, nothing is trained or scored again.
    again = learning_curve("transporter", BOWL, 2, 2, tmp_path / "curve", save_steps=[1], episodes=1,
                           overrides=TINY_TRANSPORTER, data_dir=root, progress=False)
    assert again == records


@pytest.mark.parametrize("seed", [0, 2, 3])
def test_the_oracle_action_as_a_policy_sees_it_still_solves_block_insertion(seed):
    """The label a policy learns, converted back the way ``act`` converts its output (pixel
    centre, the heightmap's z at the pixel, the rotation rounded to one of 36), solves the scene
    as the oracle's exact pose does. (The place height is then the floor of the L-shaped hole,
    below the rim the held block meets first.)"""
    import math

    from cliport import envs, geometry

    env = envs.make(TASK, mode="train")
    try:
        obs, _ = env.reset(seed=seed)
        exact = env.oracle_action()
        pick_pix = geometry.xyz_to_pix(exact["pick"][:3])
        place_pix = geometry.xyz_to_pix(exact["place"][:3])
        step = 2 * math.pi / 36
        t0 = -float(exact["pick"][3])
        t1 = round((-float(exact["place"][3]) - t0) / step) * step  # the label's rotation bin
        action = envs.pixel_action(pick_pix, place_pix, obs["height"], t0, t0 + t1)
        assert abs(action["place"][2] - exact["place"][2]) > 0.02  # the hole's floor, not the block's height
        _, reward, *_ = env.step(action)
    finally:
        env.close()
    assert reward == pytest.approx(1.0)
