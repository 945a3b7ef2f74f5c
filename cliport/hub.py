"""Hugging Face style saving and loading: ``save_pretrained``, ``from_pretrained``, ``push_to_hub``.

A pretrained folder is what :func:`cliport.save` writes (``weights.safetensors`` +
``spec.json``) plus:

* ``README.md``: a model card (preset, architecture, training data, scores when known);
* ``pretrained.json``: local files the spec names (for example the CLIP weights of a converted
  released checkpoint), copied into the folder and re-pointed on load, so the folder works
  wherever it is downloaded.

``from_pretrained`` takes a pretrained folder, a checkpoint folder or a run folder (its
``last`` checkpoint), or a Hub repo id (downloaded through ``huggingface_hub`` into its cache;
only ``*.json``, ``*.safetensors`` and ``README.md`` are fetched, never a pickle).
``cliport.load`` keeps working on every such folder.
"""
from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from cliport.io import atomic_write_json, atomic_write_text, read_json
from cliport.saving import SPEC_FILE, WEIGHTS_FILE, resolve_policy_folder, save

__all__ = ["save_pretrained", "from_pretrained", "push_to_hub", "model_card", "PRETRAINED_FILE", "CARD_FILE"]

PRETRAINED_FILE = "pretrained.json"
CARD_FILE = "README.md"
_LOCAL_SUFFIXES = (".safetensors", ".pt", ".pth", ".bin", ".txt", ".json")
_ALLOW_PATTERNS = ["*.json", "*.safetensors", CARD_FILE, "*/*.json", "*/*.safetensors", "*/*.txt"]


# ----------------------------------------------------------------------------- local files of a spec


def _local_files(node: Any, path: str = "") -> list[tuple[str, Path]]:
    """(dotted spec path, file) of every option naming an existing local file (``weights`` of a
    converted checkpoint, a tokenizer vocabulary, ...)."""
    found = []
    if isinstance(node, dict):
        for key, value in node.items():
            found.extend(_local_files(value, f"{path}.{key}" if path else str(key)))
    elif isinstance(node, str) and os.path.isabs(node) and node.endswith(_LOCAL_SUFFIXES) and os.path.isfile(node):
        found.append((path, Path(node)))
    return found


def _run_dir_of(folder: Path) -> Path | None:
    """The run folder of a checkpoint folder ``RUN/checkpoints/step-N``, if it is one."""
    if folder.parent.name == "checkpoints" and (folder.parent.parent / "run.json").is_file():
        return folder.parent.parent
    return None


def _known_scores(run_dir: Path | None, step: int | None) -> list[dict]:
    if run_dir is None or step is None or not (run_dir / "eval").is_dir():
        return []
    rows = []
    for result in sorted((run_dir / "eval").glob(f"*/*/step-{step:07d}.json")):
        try:
            data = read_json(result)
        except (ValueError, FileNotFoundError):
            continue
        if isinstance(data, dict) and "mean_score" in data:
            rows.append({"task": data.get("task"), "split": data.get("split"),
                         "episodes": data.get("n_episodes"), "mean_score": data["mean_score"]})
    return rows


def model_card(spec: dict, *, preset: str | None = None, training: dict | None = None,
               scores: list[dict] | None = None, source: str | None = None) -> str:
    """The model card text (YAML front matter for the Hub, then Markdown)."""
    streams = spec.get("streams", {}) if isinstance(spec, dict) else {}
    encoders = sorted({n.get("type") for _, n in _typed_nodes(streams) if n.get("type", "").startswith(
        ("clip", "imagenet", "distilbert", "open_clip", "timm", "hf"))} - {None})
    lines = ["---", "library_name: cliport", "license: apache-2.0", "pipeline_tag: robotics",
             "tags:", "- cliport", "- robotics", "- pick-and-place", "- language-conditioned", "---", ""]
    title = preset or spec.get("type", "policy")
    lines += [f"# cliport policy: {title}", "",
              "A language-conditioned pick-and-place policy (CLIPort, Shridhar, Manuelli and Fox, CoRL 2021) "
              "saved by the `cliport` library.", ""]
    lines += ["## Model", "", f"- preset: `{preset or 'custom spec'}`", f"- policy: `{spec.get('type')}`, goal "
              f"`{spec.get('goal')}`", f"- streams: `{streams.get('type')}`"]
    if encoders:
        lines.append(f"- encoders: {', '.join(f'`{e}`' for e in encoders)}")
    place = spec.get("place", {}) if isinstance(spec.get("place"), dict) else {}
    if place:
        lines.append(f"- place head: `{place.get('type')}`, {place.get('n_rotations')} rotations, crop "
                     f"{place.get('crop_size')}")
    if source:
        lines.append(f"- converted from: `{source}`")
    lines += ["", "## Training data", ""]
    if training:
        for key in ("task", "n_demos", "steps", "batch_size", "seed"):
            if training.get(key) is not None:
                lines.append(f"- {key}: {training[key]}")
    else:
        lines.append("Not recorded with this folder.")
    lines += ["", "## Scores", ""]
    if scores:
        lines += ["| task | split | episodes | mean score |", "|---|---|---|---|"]
        lines += [f"| {s['task']} | {s['split']} | {s['episodes']} | {s['mean_score']:.1f} |" for s in scores]
    else:
        lines.append("Not evaluated yet (`cliport eval`).")
    lines += ["", "## Use", "", "```python", "import cliport", "",
              "policy = cliport.from_pretrained(\"REPO_OR_FOLDER\")",
              "action = policy.act(obs, \"put the red blocks in a blue bowl\")", "```", ""]
    return "\n".join(lines)


def _typed_nodes(node: Any, path: str = ""):
    if isinstance(node, dict):
        if "type" in node and isinstance(node["type"], str):
            yield path, node
        for key, value in node.items():
            yield from _typed_nodes(value, f"{path}.{key}" if path else str(key))


# ----------------------------------------------------------------------------- save / load


def save_pretrained(policy, directory: str | os.PathLike, *, preset: str | None = None,
                    training: dict | None = None, scores: list[dict] | None = None,
                    source: str | None = None) -> Path:
    """Save ``policy`` (a module or a saved policy/checkpoint folder) as a pretrained folder
    with its model card; local files its spec names are copied in. Returns the folder."""
    directory = Path(directory)
    run_dir = step = None
    if isinstance(policy, (str, os.PathLike)):
        src = resolve_policy_folder(Path(policy))
        run_dir = _run_dir_of(src)
        step = _step_of(src)
        directory.mkdir(parents=True, exist_ok=True)
        if src.resolve() != directory.resolve():
            for name in (WEIGHTS_FILE, SPEC_FILE):
                shutil.copyfile(src / name, directory / name)
            if (src / PRETRAINED_FILE).is_file():
                for rel in read_json(src / PRETRAINED_FILE).get("local_files", {}).values():
                    (directory / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copyfile(src / rel, directory / rel)
                shutil.copyfile(src / PRETRAINED_FILE, directory / PRETRAINED_FILE)
        spec = read_json(directory / SPEC_FILE)["spec"]
    else:
        save(policy, directory)
        spec = policy.spec
    local = dict(read_json(directory / PRETRAINED_FILE).get("local_files", {})) if (
        directory / PRETRAINED_FILE).is_file() else {}
    copied: dict[Path, str] = {}
    for dotted, file in _local_files(spec):
        if file.resolve() in copied:
            local[dotted] = copied[file.resolve()]
            continue
        rel = f"files/{file.name}"
        target = directory / rel
        copied[file.resolve()] = rel
        if file.resolve() != target.resolve():
            target.parent.mkdir(parents=True, exist_ok=True)
            tmp = target.with_name(f".{target.name}.tmp")
            shutil.copyfile(file, tmp)
            os.replace(tmp, target)
        local[dotted] = rel
    atomic_write_json(directory / PRETRAINED_FILE, {"format": "cliport-pretrained/1", "local_files": local})
    if run_dir is not None:
        run = read_json(run_dir / "run.json")
        preset = preset or run.get("preset")
        training = training or {k: run.get(k) for k in ("task", "n_demos", "steps", "batch_size", "seed")
                                if run.get(k) is not None} or None
        source = source or run.get("converted_from")
        scores = scores or _known_scores(run_dir, step) or None
    atomic_write_text(directory / CARD_FILE, model_card(spec, preset=preset, training=training, scores=scores,
                                                        source=Path(source).name if source else None))
    return directory


def _step_of(folder: Path) -> int | None:
    name = folder.name
    return int(name[5:]) if name.startswith("step-") and name[5:].isdigit() else None


def _overrides_for(folder: Path) -> list[str]:
    if not (folder / PRETRAINED_FILE).is_file():
        return []
    local = read_json(folder / PRETRAINED_FILE).get("local_files", {})
    out = []
    for dotted, rel in local.items():
        path = folder / rel
        if not path.is_file():
            raise FileNotFoundError(f"{path}: listed in {folder / PRETRAINED_FILE} but missing")
        out.append(f"{dotted}={path.resolve()}")
    return out


def from_pretrained(name_or_path: str | os.PathLike, *, device: str = "cpu", revision: str | None = None,
                    cache_dir: str | None = None, token: str | bool | None = None,
                    local_files_only: bool | None = None, overrides=None):
    """Load a policy from a local folder (pretrained, checkpoint or run folder) or a Hub repo id."""
    from cliport.saving import load

    path = Path(name_or_path)
    if path.exists():
        folder = resolve_policy_folder(path)
    else:
        from huggingface_hub import snapshot_download

        kwargs = {"revision": revision, "cache_dir": cache_dir, "token": token, "allow_patterns": _ALLOW_PATTERNS}
        if local_files_only is not None:
            kwargs["local_files_only"] = local_files_only
        folder = Path(snapshot_download(str(name_or_path), **kwargs))
        if not (folder / SPEC_FILE).is_file():
            raise FileNotFoundError(f"Hub repo {name_or_path!r} ({folder}) has no {SPEC_FILE}: not a cliport policy")
    return load(folder, device=device, overrides=[*_overrides_for(folder), *(overrides or [])])


def push_to_hub(policy, repo_id: str, *, private: bool = False, token: str | None = None,
                commit_message: str = "Upload cliport policy", revision: str | None = None, api=None,
                **card) -> str:
    """Save ``policy`` (module or folder) as a pretrained folder and upload it to ``repo_id``.
    Returns the commit URL. ``api`` defaults to ``huggingface_hub.HfApi(token=token)``."""
    if api is None:
        from huggingface_hub import HfApi

        api = HfApi(token=token)
    with tempfile.TemporaryDirectory(prefix="cliport-push-") as tmp:
        folder = save_pretrained(policy, Path(tmp) / "model", **card)
        api.create_repo(repo_id, private=private, exist_ok=True, repo_type="model")
        info = api.upload_folder(repo_id=repo_id, folder_path=str(folder), commit_message=commit_message,
                                 revision=revision, repo_type="model")
    return str(getattr(info, "commit_url", info))
