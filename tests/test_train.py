"""Training end to end on CPU at tiny scale: real presets, real simulator, real demos.

The shared dataset and trained run (``e2e_data``, ``e2e_run``) come from helpers.py.
"""
from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from cliport import checkpoint as ckpt
from cliport import train as tr
from helpers import TASK, TINY_CLIPORT, TINY_TRANSPORTER, e2e_data, e2e_run


@pytest.fixture(scope="module")
def data_root(tmp_path_factory):
    return e2e_data(tmp_path_factory.getbasetemp())


def _weights(folder: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(folder / "weights.safetensors"))


# ----------------------------------------------------------------------------- fast units


def test_save_steps_are_the_papers_truncated_plus_the_last():
    assert tr.save_steps_for(2500) == [1000, 2000, 2500]
    assert tr.save_steps_for(201000)[-3:] == [160000, 200000, 201000]
    assert tr.save_steps_for(7000) == [1000, 2000, 3000, 4000, 5000, 7000]
    assert tr.save_steps_for(10, [3, 5, 50]) == [3, 5, 10]
    assert tr.save_steps_for(5, []) == [5]


def test_one_config_object_is_the_command_lines_options_and_checks_itself():
    from dataclasses import fields

    from cliport.train_args import build_parser

    parser = build_parser()
    # every setting but the interruption switch is an option of `cliport train`, under its own name
    assert {f.name for f in fields(tr.TrainConfig)} - {a.dest for a in parser._actions} == {"stop_after"}
    base = ["--preset", "transporter", "--task", TASK, "--demos", "2", "--steps", "5", "--out", "runs/x"]
    config = tr.TrainConfig.from_args(parser.parse_args(
        base + ["--set", "place.n_rotations=12", "--data", "d", "--no-progress", "--amp", "none", "--resume-every", "0",
                "--no-memory-check"]))
    assert (config.overrides, config.data_dir, config.progress, config.amp, config.resume_every, config.memory_check) \
        == (["place.n_rotations=12"], Path("d"), False, None, None, False)
    assert config.adam_impl == "fused" and config.checkpoint_steps == [5] and config.lr == tr.LR == 1e-4
    assert tr.TrainConfig.from_args(parser.parse_args(base + ["--lr", "5e-4"])).run_record({}, world=1)["lr"] == 5e-4
    assert tr.TrainConfig.from_args(parser.parse_args(base)).data_dir == Path("runs/data")  # the run's parent's data/
    record = config.run_record({"type": "x"}, world=2)
    assert (record["batch_size"], record["n_demos"], record["world_size"]) == (2, 2, 2)
    for bad, match in (({"steps": 0}, "steps must be at least 1"), ({"batch_size": 0}, "batch size"),
                       ({"amp": "fp8"}, "amp: expected bf16, fp16 or none"), ({"keep_optimizer": "some"}, "keep_optimizer"),
                       ({"adam_impl": "sgd"}, "adam_impl"), ({"activation_checkpointing": "all"}, "activation_checkpointing"),
                       ({"lr": 0}, "lr: expected a positive"), ({"lr": float("nan")}, "lr: expected a positive")):
        with pytest.raises(ValueError, match=match):
            tr.TrainConfig(**{"preset": "transporter", "task": TASK, "demos": 1, "steps": 5, "out": "runs/x", **bad})
    with pytest.raises(TypeError, match="belong in the TrainConfig"):
        tr.train(config, steps=3)
    with pytest.raises(SystemExit):
        parser.parse_args(base + ["--set", "no-equals-sign"])


def test_ranks_split_the_global_batch_of_one_process():
    one = list(tr.sample_indices(4))
    two = list(tr.sample_indices(4, rank=0, world=2)) + list(tr.sample_indices(4, rank=1, world=2))
    assert one == two == [0, 1, 2, 3]
    assert list(tr.sample_indices(6, rank=2, world=3)) == [4, 5]


def test_optimizer_state_round_trips_through_safetensors_and_json():
    model = torch.nn.Linear(3, 2)
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    model(torch.ones(1, 3)).sum().backward()
    opt.step()
    tensors, meta = tr.ckpt.optimizer_to_files(opt)
    json.dumps(meta)  # plain JSON
    restored = ckpt.optimizer_from_files(json.loads(json.dumps(meta)), tensors, "x")
    opt2 = torch.optim.Adam(torch.nn.Linear(3, 2).parameters(), lr=1e-4)
    opt2.load_state_dict(restored)
    for a, b in zip(opt.state.values(), opt2.state.values()):
        assert torch.equal(a["exp_avg"], b["exp_avg"]) and torch.equal(a["exp_avg_sq"], b["exp_avg_sq"])


def test_bad_arguments_are_refused(tmp_path):
    with pytest.raises(ValueError, match="steps"):
        tr.train("transporter", TASK, 1, 0, tmp_path / "r", data_dir=tmp_path)
    with pytest.raises(SystemExit):
        tr.main(["--preset", "transporter", "--task", TASK, "--demos", "1", "--steps", "1",
                 "--out", str(tmp_path / "r"), "--amp", "fp8"])


# ----------------------------------------------------------------------------- end to end


@pytest.mark.slow
def test_resume_continues_exactly(tmp_path, data_root):
    """Losses and weights after resuming equal those of an uninterrupted run."""
    kw = dict(overrides=TINY_TRANSPORTER, data_dir=data_root, seed=3, save_steps=[2], progress=False)
    full = tr.train("transporter", TASK, 2, 3, tmp_path / "full", **kw)
    # Interrupted after step 1: only the rolling resume checkpoint exists (never evaluated).
    first = tr.train("transporter", TASK, 2, 3, tmp_path / "cut", stop_after=1, **kw)
    assert ckpt.list_checkpoints(tmp_path / "cut") == []
    assert (tmp_path / "cut" / "resume" / "step-0000001" / "manifest.json").is_file()
    second = tr.train("transporter", TASK, 2, 3, tmp_path / "cut", **kw)
    assert second.resumed_from == 1
    assert [s for s, _ in ckpt.list_checkpoints(tmp_path / "cut")] == [2, 3]
    assert [r["step"] for r in first.losses + second.losses] == [1, 2, 3]
    assert [r["total"] for r in first.losses + second.losses] == [r["total"] for r in full.losses]
    assert all(np.isfinite(r["total"]) and r["total"] > 0 for r in full.losses)
    a = _weights(tmp_path / "full" / "checkpoints" / "step-0000003")
    b = _weights(tmp_path / "cut" / "checkpoints" / "step-0000003")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)

    # What a checkpoint holds, and where `last` points.
    folder = tmp_path / "cut" / "checkpoints" / "step-0000003"
    names = {p.name for p in folder.iterdir()}
    assert {"weights.safetensors", "spec.json", "optimizer.safetensors", "optimizer.json",
            "state.json", "manifest.json"} <= names
    assert (tmp_path / "cut" / "checkpoints" / "last").read_text().strip() == "step-0000003"
    state = json.loads((folder / "state.json").read_text())
    assert state["step"] == 3 and state["rng"]["torch"]
    spec = json.loads((folder / "spec.json").read_text())["spec"]
    assert spec["place"]["n_rotations"] == 4
    # metrics.jsonl has each step once, TensorBoard wrote event files.
    lines = [json.loads(l) for l in (tmp_path / "cut" / "metrics.jsonl").read_text().splitlines()]
    assert [l["step"] for l in lines] == [1, 2, 3]
    assert [l["total"] for l in lines] == [r["total"] for r in full.losses]
    assert list((tmp_path / "cut" / "tensorboard").glob("events.out.tfevents.*"))
    # A finished run is not trained again.
    again = tr.train("transporter", TASK, 2, 3, tmp_path / "cut", **kw)
    assert again.losses == [] and again.resumed_from == 3


@pytest.mark.slow
def test_channels_last_trains_like_the_default_layout_and_resumes(tmp_path, data_root):
    """Channels-last weights change only the memory layout: the same losses to float tolerance,
    checkpoints that load in the default layout, and a resume that continues in channels-last."""
    kw = dict(overrides=TINY_TRANSPORTER, data_dir=data_root, seed=4, save_steps=[1], progress=False)
    plain = tr.train("transporter", TASK, 2, 2, tmp_path / "plain", **kw)
    tr.train("transporter", TASK, 2, 2, tmp_path / "cl", stop_after=1, channels_last=True, **kw)
    resumed = tr.train("transporter", TASK, 2, 2, tmp_path / "cl", channels_last=True, **kw)
    assert resumed.resumed_from == 1
    lines = (tmp_path / "cl" / "metrics.jsonl").read_text().splitlines()
    got = [json.loads(line)["total"] for line in lines]
    want = [r["total"] for r in plain.losses]
    np.testing.assert_allclose(got, want, rtol=1e-4)
    assert json.loads((tmp_path / "cl" / "run.json").read_text())["channels_last"] is True
    a = _weights(tmp_path / "plain" / "checkpoints" / "step-0000002")
    b = _weights(tmp_path / "cl" / "checkpoints" / "step-0000002")
    assert a.keys() == b.keys() and all(b[k].is_contiguous() for k in b)
    assert max(float((a[k] - b[k]).abs().max()) for k in a) < 1e-4


@pytest.mark.slow
def test_a_run_folder_refuses_other_settings(tmp_path, data_root):
    run = tmp_path / "r"
    tr.train("transporter", TASK, 1, 1, run, overrides=TINY_TRANSPORTER, data_dir=data_root, progress=False)
    with pytest.raises(ValueError, match="run.json.*seed"):
        tr.train("transporter", TASK, 1, 2, run, overrides=TINY_TRANSPORTER, data_dir=data_root, seed=5,
                 progress=False)
    with pytest.raises(ValueError, match=r"run.json.*\(lr\)"):  # another learning rate is another run
        tr.train("transporter", TASK, 1, 2, run, overrides=TINY_TRANSPORTER, data_dir=data_root, lr=1e-3,
                 progress=False)
    record = json.loads((run / "run.json").read_text())
    record.pop("lr")  # a run recorded before the option existed resumes at the paper's rate
    (run / "run.json").write_text(json.dumps(record))
    result = tr.train("transporter", TASK, 1, 2, run, overrides=TINY_TRANSPORTER, data_dir=data_root, progress=False)
    assert result.resumed_from == 1 and json.loads((run / "run.json").read_text())["lr"] == 1e-4


@pytest.mark.slow
def test_corrupted_checkpoint_names_the_file(tmp_path, tmp_path_factory):
    run = e2e_run(tmp_path_factory.getbasetemp())
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    folder = copy / "checkpoints" / "step-0000002"
    ckpt.verify(folder)
    weights = folder / "weights.safetensors"
    original = weights.read_bytes()
    raw = bytearray(original)
    raw[len(raw) // 2] ^= 0xFF
    weights.write_bytes(bytes(raw))
    with pytest.raises(ckpt.CheckpointError, match="weights.safetensors"):
        ckpt.verify(folder)
    with pytest.raises(ckpt.CheckpointError, match="weights.safetensors"):
        tr.train("transporter", TASK, 2, 3, copy, overrides=TINY_TRANSPORTER, save_steps=[1, 2], progress=False,
                 data_dir=e2e_data(tmp_path_factory.getbasetemp()))
    # A truncated file and a missing manifest are named too.
    opt = folder / "optimizer.safetensors"
    opt.write_bytes(opt.read_bytes()[:10])
    weights.write_bytes(original)
    with pytest.raises(ckpt.CheckpointError, match="optimizer.safetensors"):
        ckpt.verify(folder)
    (folder / "manifest.json").unlink()
    with pytest.raises(ckpt.CheckpointError, match="manifest.json"):
        ckpt.verify(folder)


@pytest.mark.slow
def test_interrupted_save_never_looks_like_a_checkpoint(tmp_path, tmp_path_factory):
    run = e2e_run(tmp_path_factory.getbasetemp())
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    half = copy / "checkpoints" / ".tmp-step-0000009-123"
    half.mkdir()
    (half / "weights.safetensors").write_bytes(b"partial")
    assert [s for s, _ in ckpt.list_checkpoints(copy)] == [1, 2]
    (step, _), = ckpt.resolve(copy, "last")
    assert step == 2
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint at step 9"):
        ckpt.resolve(copy, 9)


@pytest.mark.slow
def test_language_policy_trains_and_reloads(tmp_path, data_root):
    """CLIPort (random-init CLIP, language batches) trains a step; the checkpoint reloads to the
    same weights and predictions."""
    import cliport
    from cliport import data, envs

    run = tmp_path / "clip"
    res = tr.train("cliport", TASK, 1, 1, run, overrides=TINY_CLIPORT, data_dir=data_root, progress=False)
    assert len(res.losses) == 1 and np.isfinite(res.losses[0]["total"])
    folder = run / "checkpoints" / "step-0000001"
    policy = cliport.load(folder)
    saved = _weights(folder)
    state = policy.state_dict()
    assert all(torch.equal(state[k], saved[k]) for k in saved)
    ep = data.read_episode_by_seed(data_root, TASK, "val", data.seeds(data_root, TASK, "val")[0])
    obs = envs.policy_input(ep.observation(0))
    a1 = policy.act(obs, ep.instructions[0])
    a2 = cliport.load(folder).act(obs, ep.instructions[0])
    assert a1.pick == a2.pick and a1.place == a2.place


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_gloo_processes_equal_one_with_the_doubled_batch(tmp_path, data_root):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    args = ["train", "--preset", "transporter", "--task", TASK, "--demos", "2", "--steps", "2",
            "--set", TINY_TRANSPORTER[0], "--data", str(data_root), "--seed", "1", "--save-steps", "2",
            "--no-progress"]
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_addr", "127.0.0.1",
           "--master_port", str(_free_port()), "-m", "cliport", *args, "--batch-size", "1",
           "--out", str(tmp_path / "ddp")]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=1800)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    single = tr.train("transporter", TASK, 2, 2, tmp_path / "one", batch_size=2, overrides=TINY_TRANSPORTER,
                      data_dir=data_root, seed=1, save_steps=[2], progress=False)
    ddp = [json.loads(l) for l in (tmp_path / "ddp" / "metrics.jsonl").read_text().splitlines()]
    assert [l["step"] for l in ddp] == [1, 2]
    run = json.loads((tmp_path / "ddp" / "run.json").read_text())
    assert run["world_size"] == 2 and run["batch_size"] == 2
    for d, s in zip(ddp, single.losses):
        for k in ("pick", "place", "total"):
            assert d[k] == pytest.approx(s[k], rel=1e-4, abs=1e-7)
    a = _weights(tmp_path / "ddp" / "checkpoints" / "step-0000002")
    b = _weights(tmp_path / "one" / "checkpoints" / "step-0000002")
    # Adam normalises the update, so float noise in tiny gradients can move a weight by up to lr.
    worst = max((a[k] - b[k]).abs().max().item() for k in a)
    assert worst <= 2.5 * tr.LR


# ----------------------------------------------------------------------------- first-run errors


def test_memory_check_refuses_what_cannot_fit():
    params = [torch.nn.Parameter(torch.zeros(1000, 1000))]  # 4 MB of weights: 12 MB more to train
    with pytest.raises(MemoryError, match=r"1 M trainable parameters need 0\.0 GiB more.*--no-memory-check"):
        tr.check_memory(params, available=8 * 2**20)
    tr.check_memory(params, available=16 * 2**20)
    assert tr.available_memory() is None or tr.available_memory() > 0


def test_cli_errors_are_one_line_and_write_nothing(tmp_path, capsys, monkeypatch):
    base = ["--preset", "transporter", "--demos", "1", "--steps", "1", "--data", str(tmp_path / "data"),
            "--no-progress", "--set", "place.n_rotations=4"]
    run = tmp_path / "run"
    # A misspelled task: caught before any weight is built, with the close matches.
    assert tr.main(base + ["--task", "put-block-in-bowl-seen-color", "--out", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("cliport train: error: --task: unknown task")
    assert "did you mean 'put-block-in-bowl-seen-colors'" in err[0]
    assert not run.exists()
    # A bad spec override names the option.
    assert tr.main(base + ["--task", TASK, "--out", str(run), "--set", "place.crop_sise=48"]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "place.crop_sise" in err[0] and "crop_size" in err[0]
    assert not run.exists()
    # A multi-task group is checked too.
    assert tr.main(base + ["--task", "multi-language-conditioned-x", "--out", str(run)]) == 1
    assert "did you mean 'multi-language-conditioned'" in capsys.readouterr().err
    assert not run.exists()


def test_damaged_episodes_stop_training_before_step_0_naming_the_files(tmp_path, data_root, capsys):
    import shutil

    root = tmp_path / "data"
    shutil.copytree(data_root / f"{TASK}-train", root / f"{TASK}-train")
    episodes = sorted((root / f"{TASK}-train" / "episodes").glob("*.npz"))
    base = ["--preset", "transporter", "--task", TASK, "--steps", "1", "--data", str(root), "--no-progress",
            "--set", "place.n_rotations=4"]
    run = tmp_path / "run"
    # Truncated (the size no longer matches the manifest): refused, naming the file.
    original = episodes[1].read_bytes()
    episodes[1].write_bytes(original[:len(original) // 2])
    assert tr.main(base + ["--demos", "2", "--out", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and episodes[1].name in err[0] and "truncated or replaced" in err[0], err
    assert "cliport data verify" in err[0] and not run.exists()
    # The same size but damaged inside: the full read before step 0 finds it.
    damaged = bytearray(original)
    middle = len(damaged) // 2
    damaged[middle:middle + 64] = bytes(64)
    episodes[1].write_bytes(bytes(damaged))
    assert tr.main(base + ["--demos", "2", "--out", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and episodes[1].name in err[0] and not run.exists(), err
    # An episode the run does not use does not stop it.
    assert tr.main(base + ["--demos", "1", "--out", str(run)]) == 0
    assert (run / "checkpoints" / "last").is_file()


@pytest.mark.slow
def test_too_few_demos_and_too_little_memory_leave_no_run_folder(tmp_path, data_root, capsys, monkeypatch):
    base = ["--preset", "transporter", "--task", TASK, "--steps", "1", "--data", str(data_root),
            "--no-progress", "--set", "place.n_rotations=4"]
    run = tmp_path / "run"
    assert tr.main(base + ["--demos", "50", "--out", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "n_demos=50" in err[0] and "manifest.json" in err[0]
    assert not run.exists()
    monkeypatch.setattr(tr, "available_memory", lambda: 2**20)
    assert tr.main(base + ["--demos", "1", "--out", str(run)]) == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not enough memory to train" in err[0]
    assert not run.exists()


@pytest.mark.slow
def test_only_the_newest_checkpoint_keeps_the_optimizer_and_resume_still_works(tmp_path, data_root):
    kw = dict(overrides=TINY_TRANSPORTER, data_dir=data_root, seed=5, save_steps=[1, 2], progress=False)
    full = tr.train("transporter", TASK, 2, 3, tmp_path / "full", keep_optimizer="all", **kw)
    light = tr.train("transporter", TASK, 2, 3, tmp_path / "light", stop_after=2, **kw)
    folders = dict(ckpt.list_checkpoints(tmp_path / "light"))
    assert sorted(folders) == [1, 2]
    assert not ckpt.has_optimizer(folders[1]) and ckpt.has_optimizer(folders[2])
    assert not (folders[1] / "optimizer.safetensors").exists()
    ckpt.verify(folders[1])  # the manifest no longer lists what was removed
    size = {s: sum(p.stat().st_size for p in f.iterdir()) for s, f in folders.items()}
    assert size[1] < 0.5 * size[2]
    with pytest.raises(ckpt.CheckpointError, match="holds no optimizer state.*--keep-optimizer all"):
        ckpt.load_training_state(folders[1])
    assert all(ckpt.has_optimizer(f) for _, f in ckpt.list_checkpoints(tmp_path / "full"))
    # The run resumes from the newest checkpoint and continues exactly.
    rest = tr.train("transporter", TASK, 2, 3, tmp_path / "light", **kw)
    assert rest.resumed_from == 2
    got = [r["total"] for r in light.losses + rest.losses]
    assert got == [r["total"] for r in full.losses]
    assert [s for s, f in ckpt.list_checkpoints(tmp_path / "light") if ckpt.has_optimizer(f)] == [3]


def _tiny_checkpoint_run(run: Path, steps: list[tuple[int, str]], keep: str) -> None:
    model = torch.nn.Linear(64, 64)
    model.spec = {"type": "stand-in"}  # what cliport.save stores beside the weights
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)
    for step, kind in steps:
        model(torch.ones(1, 64)).sum().backward()
        opt.step()
        ckpt.save_checkpoint(run, step, model, opt, {"rng": {}}, kind=kind, keep_optimizer=keep)


def test_older_checkpoints_drop_the_optimizer_state_unless_asked(tmp_path):
    run = tmp_path / "light"
    _tiny_checkpoint_run(run, [(1, "checkpoints"), (2, "resume"), (3, "checkpoints"), (4, "resume")], "last")
    folders = dict(ckpt.list_checkpoints(run))
    assert sorted(folders) == [1, 3]
    for folder in folders.values():  # evaluation's files are intact and still verified
        assert not ckpt.has_optimizer(folder)
        assert not (folder / "optimizer.safetensors").exists() and not (folder / "optimizer.json").exists()
        assert ckpt.verify(folder)["optimizer"].startswith("removed")
        assert (folder / "weights.safetensors").is_file() and (folder / "state.json").is_file()
    with pytest.raises(ckpt.CheckpointError, match="step-0000003: holds no optimizer state.*--keep-optimizer all"):
        ckpt.load_training_state(folders[3])
    step, newest = ckpt.latest_for_resume(run)
    assert step == 4 and ckpt.has_optimizer(newest)
    assert ckpt.load_training_state(newest)["state"]["step"] == 4
    assert [p.name for p in (run / "resume").iterdir() if p.is_dir()] == ["step-0000004"]
    # A checkpoint newer than the rolling one replaces it for resuming.
    _tiny_checkpoint_run(run, [(5, "checkpoints")], "last")
    assert not [p for p in (run / "resume").iterdir() if p.is_dir()]
    assert [s for s, f in ckpt.list_checkpoints(run) if ckpt.has_optimizer(f)] == [5]

    full = tmp_path / "full"
    _tiny_checkpoint_run(full, [(1, "checkpoints"), (2, "checkpoints")], "all")
    assert all(ckpt.has_optimizer(f) for _, f in ckpt.list_checkpoints(full))
    with pytest.raises(ValueError, match="keep_optimizer"):
        _tiny_checkpoint_run(tmp_path / "bad", [(1, "checkpoints")], "some")
