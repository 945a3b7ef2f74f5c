"""save_pretrained / from_pretrained / push_to_hub, offline."""
from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

import cliport
from cliport import hub


@pytest.fixture(scope="module")
def policy():
    torch.manual_seed(0)
    return cliport.create_policy("transporter")


def _same_weights(a, b):
    sa, sb = a.state_dict(), b.state_dict()
    assert set(sa) == set(sb)
    for k in sa:
        assert torch.equal(sa[k], sb[k]), k


def test_save_and_load_pretrained_with_a_model_card(tmp_path, policy):
    folder = cliport.save_pretrained(policy, tmp_path / "model", preset="transporter",
                                     training={"task": "put-block-in-bowl-seen-colors", "n_demos": 10},
                                     scores=[{"task": "put-block-in-bowl-seen-colors", "split": "test",
                                              "episodes": 100, "mean_score": 61.5}])
    assert {p.name for p in folder.iterdir()} >= {"weights.safetensors", "spec.json", "README.md", "pretrained.json"}
    card = (folder / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: cliport")
    assert "preset: `transporter`" in card and "n_demos: 10" in card and "| 61.5 |" in card
    loaded = cliport.from_pretrained(folder)
    _same_weights(policy, loaded)
    _same_weights(policy, cliport.load(folder))  # the plain loader reads the same folder


def test_a_run_folder_gives_training_data_and_scores(tmp_path, policy):
    from cliport import checkpoint as ckpt

    run = tmp_path / "run"
    step_dir = run / "checkpoints" / ckpt.step_dirname(20)
    cliport.save(policy, step_dir)
    (run / "checkpoints" / "last").write_text(step_dir.name + "\n")
    (run / "run.json").write_text(json.dumps({"preset": "transporter", "task": "stack-block-pyramid-seq-seen-colors",
                                              "n_demos": 100, "steps": 20, "batch_size": 1, "seed": 3}))
    result = run / "eval" / "stack-block-pyramid-seq-seen-colors" / "val" / "step-0000020.json"
    result.parent.mkdir(parents=True)
    result.write_text(json.dumps({"task": "stack-block-pyramid-seq-seen-colors", "split": "val", "n_episodes": 5,
                                  "mean_score": 40.0}))
    folder = hub.save_pretrained(run, tmp_path / "out")
    card = (folder / "README.md").read_text()
    assert "task: stack-block-pyramid-seq-seen-colors" in card and "n_demos: 100" in card
    assert "| stack-block-pyramid-seq-seen-colors | val | 5 | 40.0 |" in card
    _same_weights(policy, hub.from_pretrained(run))  # a run folder loads its last checkpoint


def _fill_hub_cache(cache: Path, repo_id: str, folder: Path, commit: str = "a" * 40) -> None:
    """The layout huggingface_hub's cache uses for a downloaded snapshot."""
    repo = cache / f"models--{repo_id.replace('/', '--')}"
    (repo / "refs").mkdir(parents=True)
    (repo / "refs" / "main").write_text(commit)
    shutil.copytree(folder, repo / "snapshots" / commit)


def test_from_a_hub_repo_id_through_the_cache(tmp_path, policy):
    folder = cliport.save_pretrained(policy, tmp_path / "model", preset="transporter")
    _fill_hub_cache(tmp_path / "hub", "someone/cliport-transporter", folder)
    loaded = cliport.from_pretrained("someone/cliport-transporter", cache_dir=str(tmp_path / "hub"),
                                     local_files_only=True)
    _same_weights(policy, loaded)
    with pytest.raises(FileNotFoundError):  # huggingface_hub.errors.LocalEntryNotFoundError
        cliport.from_pretrained("someone/not-there", cache_dir=str(tmp_path / "hub"), local_files_only=True)


class _RecordingApi:
    def __init__(self):
        self.calls = []

    def create_repo(self, repo_id, **kwargs):
        self.calls.append(("create_repo", repo_id, kwargs))

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        files = sorted(p.relative_to(folder_path).as_posix() for p in Path(folder_path).rglob("*") if p.is_file())
        card = (Path(folder_path) / "README.md").read_text()
        self.calls.append(("upload_folder", repo_id, files, card, kwargs))

        class Info:
            commit_url = f"https://huggingface.co/{repo_id}/commit/0"

        return Info()


def test_push_to_hub_uploads_a_pretrained_folder(policy):
    api = _RecordingApi()
    url = cliport.push_to_hub(policy, "someone/cliport-transporter", private=True, api=api, preset="transporter")
    assert url.endswith("/commit/0")
    (create, upload) = api.calls
    assert create[0] == "create_repo" and create[2]["private"] is True and create[2]["exist_ok"] is True
    assert upload[2] == ["README.md", "pretrained.json", "spec.json", "weights.safetensors"]
    assert "preset: `transporter`" in upload[3]


@pytest.mark.slow
def test_local_encoder_files_travel_with_the_folder(tmp_path):
    """A spec naming a local file (as a converted checkpoint's CLIP weights do): the file is
    copied in and re-pointed on load, so the folder works after the original file is gone."""
    import open_clip
    from safetensors.torch import save_file

    torch.manual_seed(0)
    clip = open_clip.create_model("RN50-quickgelu", pretrained=None)
    weights = tmp_path / "elsewhere" / "clip.safetensors"
    weights.parent.mkdir()
    save_file({k: v.contiguous() for k, v in clip.state_dict().items()}, str(weights))
    del clip
    policy = cliport.create_policy("transporter_lang", [f"streams.net.text.weights={weights}"])
    folder = cliport.save_pretrained(policy, tmp_path / "model")
    local = json.loads((folder / "pretrained.json").read_text())["local_files"]
    assert local == {"streams.net.text.weights": "files/clip.safetensors"}
    shutil.rmtree(weights.parent)
    moved = tmp_path / "moved"
    shutil.move(str(folder), moved)
    loaded = cliport.from_pretrained(moved)
    _same_weights(policy, loaded)
    texts = ["put the red block in a green bowl"]
    assert torch.equal(policy.pick.fcn.net.text.encode(texts).sentence, loaded.pick.fcn.net.text.encode(texts).sentence)


def test_cliport_load_takes_what_train_and_convert_write(tmp_path, policy, monkeypatch):
    """A checkpoint folder, a run folder (its newest checkpoint), the run's `last` file, a Hub id."""
    from cliport import checkpoint as ckpt
    from cliport import saving

    run = tmp_path / "run"
    older, newer = run / "checkpoints" / ckpt.step_dirname(10), run / "checkpoints" / ckpt.step_dirname(20)
    torch.manual_seed(1)
    cliport.save(cliport.create_policy("transporter"), older)
    cliport.save(policy, newer)
    (run / "checkpoints" / "last").write_text(newer.name + "\n")
    for given in (newer, run, run / "checkpoints" / "last", str(run)):
        _same_weights(policy, cliport.load(given))
    seen = []
    monkeypatch.setattr(hub, "from_pretrained", lambda name, **kw: seen.append((name, kw)) or "from the hub")
    assert cliport.load("someone/cliport-transporter") == "from the hub" and seen[0][0] == "someone/cliport-transporter"
    with pytest.raises(FileNotFoundError, match="nope: no such folder"):
        saving.load(tmp_path / "runs" / "nope")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "runs").mkdir()
    with pytest.raises(FileNotFoundError, match="runs/nope: no such folder"):  # a local path, not a Hub id
        saving.load("runs/nope")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"empty: neither a saved policy or checkpoint \(spec.json\)"):
        cliport.load(tmp_path / "empty")
