import collections
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cliport.data.cache import EpisodeCache
from cliport.data.dataset import DemoDataset, collate_batch, make_loader
from cliport.data.demos import generate
from cliport.data.episode import EpisodeError
from cliport.data.multitask import (
    ATTR_HELD_OUT_TASKS,
    GROUPS,
    LANGUAGE_TASKS,
    MultiTaskDataset,
    attr_train_task,
    group_tasks,
)
from cliport.data.demos import dataset_dir
from cliport.data.sampler import TrainSampler, read_episode_by_seed, seeds

sys.path.insert(0, str(Path(__file__).parent))
from helpers import fake_env_factory  # noqa: E402


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    root = tmp_path_factory.mktemp("data")
    for task, n in (("task-a", 6), ("task-b", 4), ("task-c-seq", 3)):
        generate(task, "train", n, root, env_factory=fake_env_factory, progress=False)
    return root


def _ds(root, task="task-a", **kw):
    return DemoDataset(dataset_dir(root, task, "train"), **kw)


@pytest.mark.parametrize("batch_size", [1, 3, 8])
def test_batch_shapes_language(root, batch_size):
    loader = make_loader(_ds(root, augment=True, length=16), batch_size)
    batch = next(iter(loader))
    assert batch["image"].shape == (batch_size, 6, 320, 160) and batch["image"].dtype == torch.float32
    assert isinstance(batch["goal"], list) and len(batch["goal"]) == batch_size
    assert all(isinstance(g, str) and g for g in batch["goal"])
    for key in ("pick", "place"):
        assert batch[key].shape == (batch_size, 2) and batch[key].dtype == torch.long
        assert (batch[key][:, 0] < 320).all() and (batch[key][:, 1] < 160).all() and (batch[key] >= 0).all()
    for key in ("pick_theta", "place_theta"):
        assert batch[key].shape == (batch_size,) and batch[key].dtype == torch.float32
    assert (batch["pick_theta"] == 0).all()
    assert batch["image"][:, :3].max() <= 255 and (batch["image"][:, 3] == batch["image"][:, 5]).all()


def test_batch_shapes_image_goal_and_none(root):
    b = collate_batch([_ds(root, goal="image")[i] for i in range(2)])
    assert b["goal"].shape == (2, 6, 320, 160)
    b = collate_batch([_ds(root, goal="none")[i] for i in range(2)])
    assert "goal" not in b


def test_loader_workers_give_identical_batches(root):
    ds = _ds(root, augment=True, length=12, seed=3)
    ref = list(make_loader(ds, 4))
    par = list(make_loader(ds, 4, num_workers=2))
    assert len(ref) == len(par) == 3
    for a, b in zip(ref, par):
        torch.testing.assert_close(a["image"], b["image"])
        assert a["goal"] == b["goal"]
        torch.testing.assert_close(a["pick"], b["pick"])
    ds.set_epoch(1)
    other = next(iter(make_loader(ds, 4)))
    assert not torch.equal(other["image"], ref[0]["image"])
    again = _ds(root, augment=True, length=12, seed=3)
    torch.testing.assert_close(again[5]["image"], ds.__class__(ds.folder, augment=True, length=12, seed=3)[5]["image"])


def test_n_demos_exact_first_or_seeded_subset(root):
    all_ds = _ds(root)
    assert all_ds.n_episodes == 6
    first = _ds(root, n_demos=3)
    assert first.seeds == all_ds.seeds[:3]
    sub = _ds(root, n_demos=3, subset_seed=11)
    assert len(sub.seeds) == 3 and set(sub.seeds) <= set(all_ds.seeds)
    assert sub.seeds == _ds(root, n_demos=3, subset_seed=11).seeds
    with pytest.raises(EpisodeError, match="n_demos=7 but the dataset holds 6"):
        _ds(root, n_demos=7)
    # only the chosen episodes are ever sampled
    drawn = {first.sample(np.random.default_rng(i), *first.draw(np.random.default_rng(i)))["goal"] for i in range(60)}
    assert all(any(f"seed {s} " in g for s in first.seeds) for g in drawn)


def test_uniform_episode_then_uniform_action_step(root):
    ds = _ds(root)
    counts = collections.Counter()
    for i in range(6000):
        counts[ds.draw(np.random.default_rng([0, i]))] += 1
    per_ep = collections.Counter()
    for (e, t), c in counts.items():
        assert 0 <= t < ds.n_actions[e]  # never the terminal observation
        per_ep[e] += c
    for e in range(ds.n_episodes):
        assert per_ep[e] / 6000 == pytest.approx(1 / 6, abs=0.025)
        for t in range(ds.n_actions[e]):
            assert counts[(e, t)] / per_ep[e] == pytest.approx(1 / ds.n_actions[e], abs=0.06)


def test_sequential_mode_enumerates_every_step_once(root):
    ds = _ds(root, sequential=True)
    assert len(ds) == int(ds.n_actions.sum())
    goals = [ds[i]["goal"] for i in range(len(ds))]
    assert len(set(goals)) == len(goals)


def test_goal_image_next_step_for_seq_tasks(root):
    seq = _ds(root, "task-c-seq", goal="image")
    assert seq.seq
    ep = seq.episode(0)
    s = seq.sample(np.random.default_rng(0), 0, 0)
    torch.testing.assert_close(s["goal"][:3], torch.from_numpy(ep.color[1]).permute(2, 0, 1).float())
    flat = _ds(root, "task-a", goal="image")
    assert not flat.seq
    ep = flat.episode(0)
    s = flat.sample(np.random.default_rng(0), 0, 0)
    torch.testing.assert_close(s["goal"][:3], torch.from_numpy(ep.color[-1]).permute(2, 0, 1).float())


def test_multitask_uniform_over_tasks_and_same_task_episodes(root):
    tasks = ("task-a", "task-b", "task-c-seq")
    mt = MultiTaskDataset({t: _ds(root, t) for t in tasks}, with_task=True, length=100)
    counts = collections.Counter()
    episodes = collections.defaultdict(collections.Counter)
    for i in range(6000):
        k, e, t = mt.draw(np.random.default_rng([0, 0, i]))
        counts[k] += 1
        episodes[k][e] += 1
        assert 0 <= e < mt.datasets[k].n_episodes and 0 <= t < mt.datasets[k].n_actions[e]
    for k in range(3):  # uniform over tasks although they hold 6, 4 and 3 episodes
        assert counts[k] / 6000 == pytest.approx(1 / 3, abs=0.025)
        n = mt.datasets[k].n_episodes
        assert len(episodes[k]) == n  # every episode of the task, and only indices of that task
        for e in range(n):
            assert episodes[k][e] / counts[k] == pytest.approx(1 / n, abs=0.04)
    own = {t: set(_ds(root, t).seeds) for t in tasks}
    for i in range(30):  # full samples carry the drawn task's instructions
        s = mt[i]
        seed = int(s["goal"].split("seed ")[1].split()[0])
        assert seed in own[s["task"]]
        assert _instruction_task(root, s["task"], seed, s["goal"])
    weighted = MultiTaskDataset({t: _ds(root, t) for t in tasks}, weights={"task-a": 2.0, "task-b": 1.0, "task-c-seq": 1.0})
    c = collections.Counter(weighted.draw(np.random.default_rng([1, i]))[0] for i in range(4000))
    assert c[0] / 4000 == pytest.approx(0.5, abs=0.03)


def _instruction_task(root, task, seed, goal):
    ep = read_episode_by_seed(root, task, "train", seed)
    return goal in ep.instructions


def test_groups_follow_the_paper():
    assert len(group_tasks("multi-language-conditioned", "train")) == 10
    assert group_tasks("multi-language-conditioned", "val") == list(LANGUAGE_TASKS) and len(LANGUAGE_TASKS) == 18
    assert "put-block-in-bowl-seen-colors" not in group_tasks("multi-language-conditioned", "train")
    g = "multi-attr-put-block-in-bowl-unseen-colors"
    train = group_tasks(g, "train")
    assert "put-block-in-bowl-seen-colors" in train and "put-block-in-bowl-full" not in train
    assert "stack-block-pyramid-seq-full" in train and "align-rope" in train and len(train) == 10
    assert group_tasks(g, "test") == ["put-block-in-bowl-unseen-colors"]
    assert attr_train_task(g) == "put-block-in-bowl-seen-colors"
    gg = "multi-attr-packing-unseen-google-objects-seq"
    assert attr_train_task(gg) == "packing-seen-google-objects-group"
    assert not any("google-objects-seq" in t for t in group_tasks(gg, "train"))
    assert attr_train_task("multi-attr-align-rope") is None and "align-rope" not in group_tasks("multi-attr-align-rope", "train")
    assert len(group_tasks("multi-demo-conditioned", "train")) == 10
    assert len(group_tasks("multi-all", "train")) == 20
    assert all(f"multi-attr-{t}" in GROUPS for t in ATTR_HELD_OUT_TASKS)
    assert group_tasks("put-block-in-bowl-seen-colors", "train") == ["put-block-in-bowl-seen-colors"]
    with pytest.raises(KeyError, match="did you mean"):
        group_tasks("multi-languag-conditioned", "train")


def test_from_group_builds_every_task_and_attr_weight(tmp_path):
    g = "multi-attr-put-block-in-bowl-unseen-colors"
    tasks = group_tasks(g, "train")
    for t in tasks:
        generate(t, "train", 2, tmp_path, env_factory=fake_env_factory, progress=False)
    mt = MultiTaskDataset.from_group(tmp_path, g, "train", n_demos=2, augment=True,
                                     augment_per_task={"put-block-in-bowl-seen-colors": {"rotation": False}})
    assert mt.tasks == tasks and all(d.n_episodes == 2 for d in mt.datasets)
    assert mt.datasets[tasks.index("put-block-in-bowl-seen-colors")].augment.rotation is False
    assert mt.datasets[0].augment.rotation is True
    assert len({id(d.cache) for d in mt.datasets}) == 1  # one budget for all tasks
    np.testing.assert_allclose(mt.probabilities, 1 / len(tasks))
    orig = MultiTaskDataset.from_group(tmp_path, g, "train", n_demos=2, attr_train_weight=0.5)
    assert orig.probabilities[tasks.index("put-block-in-bowl-seen-colors")] == pytest.approx(0.5)
    with pytest.raises(EpisodeError, match="n_demos=3"):
        MultiTaskDataset.from_group(tmp_path, g, "train", n_demos=3)
    with pytest.raises(EpisodeError, match="manifest"):
        MultiTaskDataset.from_group(tmp_path, g, "val", n_demos=1)
    sampler = TrainSampler(g, n_demos=2, root=tmp_path, seed=0)
    b = sampler.step_batch(1, range(3))
    assert b["image"].shape == (3, 6, 320, 160)
    sampler.dataset.set_epoch(1)  # the trainer's step is the group dataset's pass
    torch.testing.assert_close(b["image"], collate_batch([sampler.dataset[j] for j in range(3)])["image"])


def test_train_sampler_is_stateless_and_matches_contract(root):
    s = TrainSampler("task-a", n_demos=4, root=root, seed=0)
    a, b = s.step_batch(5, range(4)), TrainSampler("task-a", n_demos=4, root=root, seed=0).step_batch(5, range(4))
    torch.testing.assert_close(a["image"], b["image"])
    assert a["goal"] == b["goal"] and a["pick"].shape == (4, 2)
    # One seeding rule: sample j of step 5 is the DemoDataset's sample j of pass 5, whatever the
    # dataset's own epoch is, and another step draws other samples.
    ds = _ds(root, n_demos=4, augment=True)
    ds.set_epoch(5)
    same = collate_batch([ds[j] for j in range(4)])
    torch.testing.assert_close(a["image"], same["image"])
    assert a["goal"] == same["goal"] and torch.equal(a["pick"], same["pick"]) and torch.equal(a["place"], same["place"])
    ds.set_epoch(0)
    torch.testing.assert_close(collate_batch([ds.item(5, j) for j in range(4)])["image"], a["image"])
    assert not torch.equal(s.step_batch(6, range(4))["image"], a["image"])
    assert seeds(root, "task-a", "train") == _ds(root).seeds
    with pytest.raises(FileNotFoundError):
        seeds(root, "task-z", "train")
    ep = read_episode_by_seed(root, "task-a", "train", seeds(root, "task-a", "train")[0])
    obs = ep.observation(-1)
    assert obs["color"].shape == (320, 160, 3) and obs["height"].dtype == np.float32


def test_cache_budget_respected_lru(root):
    ds = _ds(root)
    sizes = [ds.episode(i).nbytes for i in range(ds.n_episodes)]
    budget = int(sorted(sizes)[-1] + sorted(sizes)[-2] + 10)
    cache = EpisodeCache(budget)
    ds2 = _ds(root, cache=cache)
    model: list[int] = []  # expected LRU contents, oldest first
    for i in [0, 1, 2, 3, 0, 4, 5, 1, 1, 2]:
        ds2.episode(i)
        if i in model:
            model.remove(i)
        else:
            while model and sum(sizes[j] for j in model) + sizes[i] > budget:
                model.pop(0)
        model.append(i)
        assert cache.nbytes <= budget and cache.nbytes == sum(sizes[j] for j in model)
        assert [str(ds2.paths[j]) in cache for j in range(ds.n_episodes)] == [j in model for j in range(ds.n_episodes)]
    hits = cache.hits
    ds2.episode(model[-1])
    assert cache.hits == hits + 1
    tiny = EpisodeCache(10)
    _ds(root, cache=tiny).episode(0)
    assert len(tiny) == 0 and tiny.nbytes == 0
    off = _ds(root, cache_bytes=0)
    off[0]
    assert len(off.cache) == 0
    # the state a DataLoader worker receives (__getstate__) drops the contents, keeps the budget
    import copy

    clone = copy.deepcopy(cache)
    assert len(clone) == 0 and clone.max_bytes == cache.max_bytes


def test_corrupted_episode_error_when_training_loads(tmp_path):
    rep = generate("task-x", "train", 2, tmp_path, env_factory=fake_env_factory, progress=False)
    victim = rep.path / "episodes" / f"seed-{rep.seeds[0]:06d}.npz"
    original = victim.read_bytes()
    # Truncated: the size no longer matches the manifest, so opening the dataset names it.
    victim.write_bytes(original[:500])
    with pytest.raises(EpisodeError, match="truncated or replaced") as e:
        DemoDataset(rep.path, cache_bytes=0)
    assert str(victim) in str(e.value)
    # Damaged inside at the same size: loading it names the file.
    damaged = bytearray(original)
    damaged[len(damaged) // 2:len(damaged) // 2 + 64] = bytes(64)
    victim.write_bytes(bytes(damaged))
    ds = DemoDataset(rep.path, cache_bytes=0)
    with pytest.raises(EpisodeError) as e:
        ds.sample(np.random.default_rng(0), 0, 0)
    assert str(victim) in str(e.value)
    with pytest.raises(EpisodeError) as e:
        ds.check_episodes()
    assert str(victim) in str(e.value)
    (rep.path / "manifest.json").write_text("{not json")
    with pytest.raises(EpisodeError, match="manifest.json: invalid JSON"):
        DemoDataset(rep.path)
