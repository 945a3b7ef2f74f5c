"""Dataset manifests: loading, checking every file against them, and summaries."""
from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

from cliport.data.demos import DATASET_FORMAT, DATASET_VERSION, FAILURES, MANIFEST, SPLITS, _seed_from_filename, seed_index
from cliport.data.episode import EpisodeError, read_episode

__all__ = ["load_manifest", "verify_dataset", "dataset_info", "find_datasets", "VerifyResult"]


def load_manifest(folder: str | os.PathLike) -> dict:
    """Read and check ``<folder>/manifest.json``; errors name the file and field."""
    path = Path(folder) / MANIFEST
    if not path.exists():
        raise EpisodeError(path, "no dataset manifest here (generate the folder with `cliport demos`)")
    try:
        m = json.loads(path.read_text(encoding="utf-8"))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise EpisodeError(path, f"invalid JSON: {e}") from None
    if not isinstance(m, dict):
        raise EpisodeError(path, "expected a JSON object")
    if m.get("format") != DATASET_FORMAT:
        raise EpisodeError(path, f"field 'format': expected {DATASET_FORMAT!r}, got {m.get('format')!r}")
    if m.get("version") != DATASET_VERSION:
        raise EpisodeError(path, f"field 'version': this reader handles {DATASET_VERSION}, got {m.get('version')!r}")
    for key, typ in (("task", str), ("split", str), ("episodes", list), ("seeds", list)):
        if not isinstance(m.get(key), typ):
            raise EpisodeError(path, f"field {key!r}: expected {typ.__name__}, got {type(m.get(key)).__name__}")
    if m["split"] not in SPLITS:
        raise EpisodeError(path, f"field 'split': expected one of {SPLITS}, got {m['split']!r}")
    for i, e in enumerate(m["episodes"]):
        for key in ("file", "seed", "n_steps"):
            if key not in e:
                raise EpisodeError(path, f"field 'episodes[{i}].{key}' is missing")
    return m


@dataclass
class VerifyResult:
    folder: Path
    n_episodes: int
    n_steps: int
    n_bytes: int
    problems: list[str]

    @property
    def ok(self) -> bool:
        return not self.problems


def verify_dataset(folder: str | os.PathLike) -> VerifyResult:
    """Fully read every episode and check it against the manifest. Never raises for bad data:
    every problem is listed (each naming its file)."""
    folder = Path(folder)
    problems: list[str] = []
    try:
        m = load_manifest(folder)
    except EpisodeError as e:
        return VerifyResult(folder, 0, 0, 0, [str(e)])
    mpath = folder / MANIFEST
    listed = {}
    seen_seeds = set()
    for i, e in enumerate(m["episodes"]):
        if e["seed"] in seen_seeds:
            problems.append(f"{mpath}: seed {e['seed']} is listed twice")
        seen_seeds.add(e["seed"])
        listed[e["file"]] = e
        try:
            seed_index(m["split"], int(e["seed"]))
        except ValueError as err:
            problems.append(f"{mpath}: episodes[{i}]: {err}")
    if [e["seed"] for e in m["episodes"]] != m["seeds"]:
        problems.append(f"{mpath}: field 'seeds' does not match the episode list")
    if m["seeds"] != sorted(m["seeds"]):
        problems.append(f"{mpath}: field 'seeds' is not in seed order")
    if m.get("n_episodes") != len(m["episodes"]):
        problems.append(f"{mpath}: field 'n_episodes' is {m.get('n_episodes')!r} but the episode list holds {len(m['episodes'])}")
    if m.get("complete") and len(m["episodes"]) != m.get("n_requested"):
        problems.append(f"{mpath}: complete but holds {len(m['episodes'])} of {m.get('n_requested')} episodes")
    if not m.get("complete"):
        again = ("rerun `cliport convert original-dataset` to finish it" if isinstance(m.get("converted_from"), dict)
                 else "rerun `cliport demos` to finish it")
        problems.append(f"{mpath}: generation is not complete ({len(m['episodes'])} of {m.get('n_requested')} "
                        f"episodes); {again}")
    ep_dir = folder / "episodes"
    on_disk = sorted(p for p in ep_dir.iterdir()) if ep_dir.is_dir() else []
    for p in on_disk:
        rel = f"episodes/{p.name}"
        if p.name.startswith("."):
            problems.append(f"{p}: leftover temporary file (an interrupted write); rerun `cliport demos` to clean it")
        elif rel not in listed:
            problems.append(f"{p}: not listed in {mpath}")
    n_steps = n_bytes = 0
    for rel, e in listed.items():
        p = folder / rel
        try:
            ep = read_episode(p)
        except EpisodeError as err:
            problems.append(str(err))
            continue
        n_steps += ep.n_steps
        n_bytes += p.stat().st_size
        if _seed_from_filename(p.name) != e["seed"] or ep.seed != e["seed"]:
            problems.append(f"{p}: seed {ep.seed} does not match the manifest's {e['seed']}")
        if ep.task != m["task"] or ep.meta["split"] != m["split"]:
            problems.append(f"{p}: task/split {ep.task!r}/{ep.meta['split']!r} differ from the manifest's {m['task']!r}/{m['split']!r}")
        if ep.n_steps != e["n_steps"]:
            problems.append(f"{p}: {ep.n_steps} steps, manifest says {e['n_steps']}")
        if ep.n_steps < 2:
            problems.append(f"{p}: has no action step")
        if ep.total_reward < m.get("success_reward", 0.99) - 1e-6:
            problems.append(f"{p}: total reward {ep.total_reward:.3f} below the success threshold")
    fpath = folder / FAILURES
    if fpath.exists():
        for ln, line in enumerate(fpath.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
            try:
                rec = json.loads(line)
                int(rec["seed"])
            except (json.JSONDecodeError, KeyError, TypeError, ValueError):
                problems.append(f"{fpath}: line {ln} is not a failure record")
                continue
            if rec["seed"] in seen_seeds:
                problems.append(f"{fpath}: seed {rec['seed']} is recorded as failed but saved as an episode")
    return VerifyResult(folder, len(listed), n_steps, n_bytes, problems)


def dataset_info(folder: str | os.PathLike) -> dict:
    """A summary of a dataset folder from its manifest (no episode is decompressed)."""
    m = load_manifest(folder)
    eps = m["episodes"]
    steps = sum(int(e["n_steps"]) for e in eps)
    nbytes = sum(int(e.get("bytes", 0)) for e in eps)
    return {
        "folder": str(folder),
        "task": m["task"],
        "split": m["split"],
        "complete": m.get("complete"),
        "n_episodes": len(eps),
        "n_requested": m.get("n_requested"),
        "n_steps": steps,
        "n_actions": steps - len(eps),
        "n_failures": m.get("n_failures"),
        "bytes": nbytes,
        "bytes_per_step": nbytes / steps if steps else 0.0,
        "first_seed": m["seeds"][0] if m["seeds"] else None,
        "last_seed": m["seeds"][-1] if m["seeds"] else None,
        "renderer": m.get("renderer"),
        "generator": m.get("generator"),
    }


def find_datasets(root: str | os.PathLike) -> list[Path]:
    """``root`` itself if it holds a manifest, else its sub-folders that do (sorted)."""
    root = Path(root)
    if (root / MANIFEST).exists():
        return [root]
    if not root.is_dir():
        return []
    return sorted(p for p in root.iterdir() if (p / MANIFEST).exists())
