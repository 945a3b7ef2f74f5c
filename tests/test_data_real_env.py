"""Demo generation against the real simulator (cliport.envs)."""
import numpy as np
import pytest
import torch

pytest.importorskip("pybullet")

from cliport import train  # noqa: E402  (before any simulator: see the torch._dynamo note in train.py)
from cliport.data.dataset import DemoDataset, make_loader  # noqa: E402
from cliport.data.demos import generate  # noqa: E402
from cliport.data.episode import read_episode  # noqa: E402
from cliport.data.manifest import load_manifest, verify_dataset  # noqa: E402
from cliport.geometry import pix_to_xyz  # noqa: E402

TASK = "put-block-in-bowl-seen-colors"


@pytest.mark.slow
def test_real_env_demos_fields_and_training_batch(tmp_path):
    from cliport import envs

    rep = generate(TASK, "train", 2, tmp_path, progress=False)
    assert rep.n_episodes == 2 and all(s % 2 == 0 for s in rep.seeds)
    m = load_manifest(rep.path)
    assert m["renderer"] in ("egl", "tiny")
    assert [c["name"] for c in m["camera_config"]] == ["front", "left", "right"]
    assert verify_dataset(rep.path).ok
    ep = read_episode(rep.path / m["episodes"][0]["file"])
    assert ep.meta["renderer"] == m["renderer"] and ep.total_reward >= 0.99
    assert ep.instructions[0].startswith("put the ") and ep.instructions[0].endswith(" bowl")
    assert ep.instructions[-1] == "done placing blocks in bowls."
    info0 = ep.infos[0]
    assert info0["seed"] == ep.seed and info0["max_steps"] >= ep.n_actions and info0["objects"]
    for t in range(ep.n_actions):
        # the pick pixel is on a block: its stored height matches the oracle's pick z
        u, v = ep.pick_pix[t]
        x, y, z = pix_to_xyz((u, v), ep.height_m(t))
        assert abs(x - ep.pick_pose[t, 0]) < 0.0016 and abs(y - ep.pick_pose[t, 1]) < 0.0016
        assert ep.height_m(t)[u, v] > 0.02
        assert abs(z - ep.pick_pose[t, 2]) < 0.005
    # the stored scene is the one the env rebuilds from the seed (evaluation replays seeds)
    env = envs.make(TASK, "train", renderer=m["renderer"])
    try:
        obs, info = env.reset(seed=ep.seed)
        np.testing.assert_array_equal(obs["color"], ep.color[0])
        assert np.abs(obs["height"] - ep.height_m(0)).max() <= 0.5e-4 + 1e-6
        assert info["lang_goal"] == ep.instructions[0]
    finally:
        env.close()
    per_step = m["episodes"][0]["bytes"] / ep.n_steps
    assert per_step < 300_000
    # The batch the trainer draws (its sampler, step 1, a global batch of 4), and the same samples
    # through a DataLoader over the DemoDataset at pass 1: one seeding rule, one path.
    batch = train.open_training_data(TASK, 2, tmp_path, seed=0, goal="language").step_batch(1, train.sample_indices(4))
    assert batch["image"].shape == (4, 6, 320, 160) and len(batch["goal"]) == 4
    assert all(g.startswith("put the ") for g in batch["goal"])
    ds = DemoDataset(rep.path, n_demos=2, augment=True, length=4)
    ds.set_epoch(1)
    loaded = next(iter(make_loader(ds, 4)))
    assert torch.equal(loaded["image"], batch["image"]) and loaded["goal"] == batch["goal"]
    assert torch.equal(loaded["pick"], batch["pick"]) and torch.equal(loaded["place"], batch["place"])
