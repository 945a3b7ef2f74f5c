"""Evaluation on stored scenes: exact replay by seed, checkpoint selection, determinism."""
from __future__ import annotations

import json
import shutil
from types import SimpleNamespace

import pytest

from cliport import checkpoint as ckpt
from cliport import evaluate as ev
from helpers import TASK, e2e_data, e2e_run


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return e2e_run(tmp_path_factory.getbasetemp())


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return e2e_data(tmp_path_factory.getbasetemp())


def test_best_is_the_highest_score_and_ties_go_to_the_earliest_step():
    assert ev.select_best({1000: 10.0, 2000: 30.0, 3000: 20.0}) == (2000, 30.0)
    assert ev.select_best({5000: 40.0, 1000: 40.0, 3000: 40.0}) == (1000, 40.0)
    with pytest.raises(ValueError):
        ev.select_best({})


class _Oracle:
    """A policy-shaped wrapper around the env's scripted expert."""

    goal_kind = "language"

    def __init__(self, env):
        self.env = env

    def act(self, obs, goal):
        assert isinstance(goal, str) and goal
        assert isinstance(obs, dict) and {"color", "height"} <= obs.keys()  # the env's observation as it is
        action = self.env.oracle_action()
        return SimpleNamespace(env_action=lambda: action)


@pytest.mark.slow
def test_stored_scenes_replay_exactly(data_root):
    """The expert replayed on the stored val seeds succeeds in as many steps as the stored demo,
    which it can only do if reset(seed) rebuilds the stored scene."""
    from cliport import data, envs

    env = envs.make(TASK, mode="val")
    try:
        for seed in ev.split_seeds(data_root, TASK, "val", 2):
            stored = data.read_episode_by_seed(data_root, TASK, "val", seed)
            res = ev.run_episode(_Oracle(env), env, seed, "language")
            assert res.success and res.score == pytest.approx(100.0, abs=1e-6)
            assert res.steps == stored.n_actions
            assert res.instruction == stored.instructions[0]
            assert res.failure_reasons == []
    finally:
        env.close()


@pytest.mark.slow
def test_validate_all_then_test_the_best(run, data_root):
    val = ev.evaluate(run, TASK, "val", 2, "all", progress=False)
    assert val["seeds"] == ev.split_seeds(data_root, TASK, "val", 2)
    assert set(val["scores"]) == {"1", "2"}
    scores = {int(k): v for k, v in val["scores"].items()}
    assert (val["best"]["step"], val["best"]["score"]) == ev.select_best(scores)
    for step in (1, 2):
        rec = json.loads(ev.result_path(run, TASK, "val", step).read_text())
        assert rec["checkpoint"] == f"step-{step:07d}" and rec["n_episodes"] == 2
        assert rec["mean_score"] == pytest.approx(sum(e["score"] for e in rec["episodes"]) / 2)
        for e in rec["episodes"]:
            assert 0.0 <= e["score"] <= 100.0
            assert 1 <= e["steps"] <= e["max_steps"]
            assert e["success"] or e["failure_reasons"]
            assert isinstance(e["instruction"], str)

    test = ev.evaluate(run, TASK, "test", 2, progress=False)  # default on test: the best val checkpoint
    assert test["selected"]["step"] == val["best"]["step"]
    assert test["seeds"] == ev.split_seeds(data_root, TASK, "test", 2)
    assert ev.summary_path(run, TASK, "test").is_file()
    assert set(test["scores"]) == {str(val["best"]["step"])}

    # Phase results are reused, not recomputed: the files are left untouched.
    mtime = ev.result_path(run, TASK, "val", 1).stat().st_mtime_ns
    ev.evaluate(run, TASK, "val", 2, "all", progress=False)
    assert ev.result_path(run, TASK, "val", 1).stat().st_mtime_ns == mtime


@pytest.mark.slow
def test_same_checkpoint_twice_gives_identical_scores(run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("eval"))
    first = ev.evaluate(copy, TASK, "val", 2, 2, progress=False)
    a = json.loads(ev.result_path(copy, TASK, "val", 2).read_text())
    second = ev.evaluate(copy, TASK, "val", 2, 2, progress=False, rescore=True, workers=2)
    b = json.loads(ev.result_path(copy, TASK, "val", 2).read_text())
    assert a["episodes"] == b["episodes"]
    assert first["scores"] == second["scores"]


@pytest.mark.slow
def test_eval_errors_name_the_problem(run, tmp_path, capsys):
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("eval"))
    with pytest.raises(FileNotFoundError, match="val/summary.json.*--checkpoint all"):
        ev.evaluate(copy, TASK, "test", 2, "best", progress=False)
    with pytest.raises(ValueError, match="has 2 stored episodes, 50 were requested"):
        ev.evaluate(copy, TASK, "val", 50, "last", progress=False)
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint at step 7"):
        ev.evaluate(copy, TASK, "val", 1, 7, progress=False)
    weights = copy / "checkpoints" / "step-0000001" / "weights.safetensors"
    weights.write_bytes(weights.read_bytes()[:-8])
    rc = ev.main(["--run", str(copy), "--task", TASK, "--split", "val", "--episodes", "1",
                  "--checkpoint", "1", "--no-progress"])
    assert rc == 1
    assert "step-0000001/weights.safetensors" in capsys.readouterr().err
    # A run folder that is not there is named as such (it said "no data_dir recorded").
    rc = ev.main(["--run", str(tmp_path / "runs" / "nope"), "--task", TASK, "--no-progress"])
    assert rc == 1 and "runs/nope: no such run folder" in capsys.readouterr().err


@pytest.mark.slow
def test_eval_needs_only_the_weights(run, tmp_path):
    """Evaluation reads the spec and the weights; a checkpoint without its optimizer files (all
    but the newest, by default, or deleted by hand) is scored like any other."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("eval"))
    folder = copy / "checkpoints" / "step-0000002"
    for name in ("optimizer.safetensors", "optimizer.json", "state.json"):
        (folder / name).unlink(missing_ok=True)
    out = ev.evaluate(copy, TASK, "val", 1, 2, progress=False)
    assert set(out["scores"]) == {"2"}


@pytest.mark.slow
def test_a_policy_is_scored_with_its_own_training_data_physics(run, tmp_path, monkeypatch):
    """A policy scored on another task's scenes (Table 1 trains on seen colours and tests on
    unseen ones) is simulated with the physics and renderer of the data it learned from: the
    run's recorded task, not the scored task's train split (which need not exist)."""
    copy = tmp_path / "run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("eval"))
    info = json.loads((copy / "run.json").read_text())
    info["task"] = "put-block-in-bowl-seen-colors"
    (copy / "run.json").write_text(json.dumps(info))
    asked = []
    real = ev.dataset_physics

    def spy(data_dir, task, split, train_task=None):
        asked.append((task, split, train_task))
        return real(data_dir, task, split, train_task)

    monkeypatch.setattr(ev, "dataset_physics", spy)
    ev.evaluate(copy, TASK, "val", 1, 2, progress=False)
    assert asked == [(TASK, "val", "put-block-in-bowl-seen-colors")]
