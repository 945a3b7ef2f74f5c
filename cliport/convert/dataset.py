"""Convert a dataset written by the original CLIPort code into this library's dataset folders.

The original code saves one dataset folder per task and split, ``<data_dir>/<task>-<mode>/``,
with five subfolders ``color/ depth/ action/ reward/ info/`` that each hold one pickle per
episode, ``{episode_index:06d}-{seed}.pkl``. An episode of T steps (T = actions + 1) is:

* ``color``: uint8 [T, 3, 480, 640, 3], the three RealSense D415 images (front, left, right);
* ``depth``: float32 [T, 3, 480, 640], their depth in metres;
* ``action``: T entries ``{'pose0': (xyz, quaternion xyzw), 'pose1': (...)}``, the last None;
* ``reward``: T floats, entry t the delta reward of the step that led to step t (0 at t=0);
* ``info``: T dicts, object id -> (position, quaternion, visual dims), plus ``'lang_goal'``;
  entry t is the info observed before action t.

:func:`convert_original_dataset` turns ``SRC`` (one such folder, or a data root holding
several) into ``OUT/<task>-<mode>/`` folders that ``cliport train``, ``cliport eval`` and
``cliport data verify`` read like the ones ``cliport demos`` writes:

1. every episode must be in all five subfolders, with a seed of its split (train even, val
   odd, test from 10001); the folder fails as a whole, naming the file, before anything runs;
2. each pickle is read with the restricted unpickler in its ``data_only`` mode: numpy arrays
   and plain containers only, nothing pickled is ever imported or run; T, dtypes and shapes
   are checked, naming the file;
3. each step's three images are fused into the 320x160 colormap and heightmap with the
   library's own reconstruction (:func:`cliport.envs.heightmap.fused_heightmap`, the D415
   cameras of :mod:`cliport.envs.cameras`), back-projected through the point where the renderer
   sampled each pixel (``back_projection``: ``tiny`` by default, since the original rendered with
   TinyRenderer; ``egl``; or ``original``, the original's own rule, which reproduces its
   heightmaps);
4. seeds, per-step instructions and infos (objects under ``info["objects"]``, ids as strings),
   rewards and actions are kept: each action becomes the pick and place ``[x, y, z, yaw]`` that
   the library's episodes store (:func:`cliport.envs.pose_to_action`), and the original poses
   (position, quaternion) stay in ``info["original_action"]``. ``cameras=True`` also keeps the
   camera images;
5. each episode is written with :func:`cliport.data.episode.write_episode` (atomically) and the
   folder's manifest records ``converted_from`` (the source, ``renderer: "original"``, the
   back-projection) and ``renderer``: None unless ``renderer`` names the one that made the
   images. ``cliport eval`` evaluates with the renderer a manifest records; with None it warns
   and uses the default renderer, so a converted dataset never claims a renderer nobody
   stated.

Converting again resumes: an episode whose output file reads back whole and records the same
source files (names and sizes) and options is kept; anything else is converted again. A folder
that ``cliport demos`` made is never written into. ``workers > 1`` converts episodes in a
process pool (``backend="ray"``, ``--backend ray``: on a Ray cluster); the files are the same
whatever the number of workers and the backend.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from cliport.convert.checkpoint import ConversionError
from cliport.convert.unpickle import DamagedFileError, UnsafePickleError, restricted_load
from cliport.data.demos import (
    DATASET_FORMAT,
    DATASET_VERSION,
    MANIFEST,
    SPLITS,
    SUCCESS_REWARD,
    dataset_dir,
    episode_filename,
    lock_folder,
    seed_index,
)
from cliport.data.episode import EpisodeError, Step, atomic_write_json, read_episode, to_json, write_episode
from cliport.errors import CliportError
from cliport.geometry import BOUNDS, IMAGE_SHAPE, PIXEL_SIZE

__all__ = [
    "SUBFOLDERS",
    "BACK_PROJECTIONS",
    "CONVERTER_VERSION",
    "OriginalEpisode",
    "DatasetReport",
    "find_original_datasets",
    "scan_original_folder",
    "original_cameras",
    "read_original_episode",
    "convert_original_dataset",
    "main",
]

#: The five subfolders of an original dataset folder, one pickle per episode in each.
SUBFOLDERS = ("color", "depth", "action", "reward", "info")
#: Where the stored images' pixels are back-projected from: a renderer's sample positions
#: (:data:`cliport.envs.cameras.SAMPLE_OFFSETS`) or the original's rule (the pixel's corner).
BACK_PROJECTIONS = ("tiny", "egl", "original")
DEFAULT_BACK_PROJECTION = "tiny"
CONVERTER_VERSION = 1
#: ``manifest["generator"]`` of a converted folder. Its version is not ``cliport demos``'s, so
#: demos refuses to add episodes of its own simulator to a folder of the original's images.
GENERATOR = {"name": "the original CLIPort code", "converted_by": "cliport.convert.dataset",
             "version": f"original-{CONVERTER_VERSION}"}
#: The original D415 near and far planes (the images were rendered with them; back-projection
#: does not use them, the stored depth is already in metres).
ORIGINAL_ZRANGE = (0.01, 10.0)
_SOURCE_FORMAT = "original-cliport-dataset"
_NAME = re.compile(r"(\d+)-(\d+)\.pkl")
_MANIFEST_EVERY_S = 10.0


@dataclass(frozen=True)
class OriginalEpisode:
    """One episode of an original dataset folder: ``{index:06d}-{seed}.pkl`` in each subfolder."""

    folder: Path
    stem: str
    index: int
    seed: int

    def file(self, sub: str) -> Path:
        return self.folder / sub / f"{self.stem}.pkl"


@dataclass
class DatasetReport:
    """What :func:`convert_original_dataset` did for one ``<task>-<mode>`` folder."""

    source: Path
    path: Path
    task: str
    split: str
    n_episodes: int = 0
    n_converted: int = 0
    n_skipped: int = 0
    seeds: list[int] = field(default_factory=list)
    errors: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def complete(self) -> bool:
        return not self.errors and len(self.seeds) == self.n_episodes


# ----------------------------------------------------------------------------- the source layout


def _is_original_folder(path: Path) -> bool:
    return any((path / sub).is_dir() for sub in SUBFOLDERS)


def _task_split(folder: Path) -> tuple[str, str]:
    task, sep, split = folder.name.rpartition("-")
    if not sep or not task or split not in SPLITS:
        raise ConversionError(f"{folder}: the folder name is not <task>-<mode> with mode one of {', '.join(SPLITS)} "
                              f"(the original code names its dataset folders so; the task and split come from it)")
    return task, split


def find_original_datasets(src: str | os.PathLike) -> list[tuple[Path, str, str]]:
    """``(folder, task, split)`` of ``src`` itself if it is an original dataset folder, else of
    its ``<task>-<mode>`` sub-folders that are (sorted by name)."""
    src = Path(src)
    if not src.is_dir():
        raise FileNotFoundError(f"{src}: no such folder")
    if _is_original_folder(src):
        folders = [src]
    else:
        folders = sorted(p for p in src.iterdir() if p.is_dir() and _is_original_folder(p))
    if not folders:
        raise ConversionError(f"{src}: no original dataset here: expected <task>-<mode>/ folders holding "
                              f"{'/, '.join(SUBFOLDERS)}/ (or such a folder itself)")
    return [(f, *_task_split(f)) for f in folders]


def scan_original_folder(folder: str | os.PathLike, split: str) -> list[OriginalEpisode]:
    """The episodes of an original dataset folder in seed order. Raises :class:`ConversionError`
    naming the file or folder for a missing subfolder, an episode missing from a subfolder, a
    file name that is not ``{index:06d}-{seed}.pkl``, a seed of another split or a seed twice."""
    folder = Path(folder)
    names: dict[str, set[str]] = {}
    for sub in SUBFOLDERS:
        d = folder / sub
        if not d.is_dir():
            raise ConversionError(f"{d}: missing; an original dataset folder holds {'/, '.join(SUBFOLDERS)}/")
        names[sub] = {p.name for p in d.iterdir() if p.suffix == ".pkl" and not p.name.startswith(".")}
    everywhere = set().union(*names.values())
    if not everywhere:
        raise ConversionError(f"{folder}: no episodes (*.pkl files) in its subfolders")
    episodes: list[OriginalEpisode] = []
    seeds: dict[int, str] = {}
    for name in sorted(everywhere):
        missing = [sub for sub in SUBFOLDERS if name not in names[sub]]
        if missing:
            present = [sub for sub in SUBFOLDERS if sub not in missing]
            raise ConversionError(f"{folder / missing[0] / name}: missing; the episode is in "
                                  f"{'/, '.join(present)}/ but not in {'/, '.join(missing)}/")
        m = _NAME.fullmatch(name)
        if m is None:
            raise ConversionError(f"{folder / 'color' / name}: not an episode file name ({{index:06d}}-{{seed}}.pkl)")
        index, seed = int(m[1]), int(m[2])
        try:
            seed_index(split, seed)
        except ValueError:
            raise ConversionError(f"{folder / 'color' / name}: seed {seed} is not a {split} seed "
                                  f"(the original's seeds: train 0, 2, 4, ...; val 1, 3, ...; test 10001, 10003, ...)") from None
        if seed in seeds:
            raise ConversionError(f"{folder / 'color' / name}: seed {seed} is also the seed of {seeds[seed]}")
        seeds[seed] = name
        episodes.append(OriginalEpisode(folder, name[:-4], index, seed))
    return sorted(episodes, key=lambda e: e.seed)


# ----------------------------------------------------------------------------- cameras

_CAMERAS: dict[str, tuple] = {}


def original_cameras(back_projection: str = DEFAULT_BACK_PROJECTION) -> tuple:
    """The three D415 cameras of :mod:`cliport.envs.cameras` (the original's configuration,
    with its near plane) whose pixels are back-projected as ``back_projection`` says."""
    if back_projection not in BACK_PROJECTIONS:
        raise ValueError(f"back_projection must be one of {BACK_PROJECTIONS}, got {back_projection!r}")
    if back_projection not in _CAMERAS:
        from cliport.envs import cameras

        cams = []
        for cam in cameras.REALSENSE_D415:
            if back_projection == "original":  # the original back-projected (px - cx, py - cy)
                cam = dataclasses.replace(cam, sample_offset=(0.0, 0.0), _cache={})
            else:
                cam = cameras.for_renderer(cam, back_projection)
            cams.append(dataclasses.replace(cam, zrange=ORIGINAL_ZRANGE, _cache={}))
        _CAMERAS[back_projection] = tuple(cams)
    return _CAMERAS[back_projection]


def _camera_config(back_projection: str) -> list[dict]:
    return [to_json({f.name: getattr(cam, f.name) for f in dataclasses.fields(cam) if not f.name.startswith("_")},
                    "camera_config") for cam in original_cameras(back_projection)]


# ----------------------------------------------------------------------------- one episode


def _load(path: Path) -> Any:
    return restricted_load(path, data_only=True)


def _check_images(path: Path, value: Any, kind: str, n_cams: int, size: tuple[int, int]) -> np.ndarray:
    h, w = size
    want = f"[T, {n_cams}, {h}, {w}, 3] uint8" if kind == "color" else f"[T, {n_cams}, {h}, {w}] float32"
    if not isinstance(value, np.ndarray):
        raise ConversionError(f"{path}: expected a numpy array {want}, got {type(value).__name__}")
    shape_ok = value.shape[1:] == ((n_cams, h, w, 3) if kind == "color" else (n_cams, h, w)) and value.shape[0] >= 1
    dtype_ok = value.dtype == np.uint8 if kind == "color" else np.issubdtype(value.dtype, np.floating)
    if not (shape_ok and dtype_ok):
        raise ConversionError(f"{path}: expected {want}, got {value.dtype} {list(value.shape)}")
    return value


def _list(path: Path, value: Any, kind: str) -> list:
    if isinstance(value, np.ndarray) and kind == "reward" and value.ndim == 1:
        return value.tolist()
    if not isinstance(value, (list, tuple)):
        raise ConversionError(f"{path}: expected a list of {kind} entries (one per step), got {type(value).__name__}")
    return list(value)


def _pose(path: Path, t: int, key: str, value: Any) -> tuple[list[float], list[float]]:
    where = f"{path}: action[{t}][{key!r}]"
    if not isinstance(value, (tuple, list)) or len(value) != 2:
        raise ConversionError(f"{where}: expected (position xyz, quaternion xyzw), got {type(value).__name__}")
    try:
        pos = np.asarray(value[0], dtype=np.float64).reshape(-1)
        quat = np.asarray(value[1], dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as err:
        raise ConversionError(f"{where}: not numbers ({err})") from None
    if pos.shape != (3,) or quat.shape != (4,):
        raise ConversionError(f"{where}: expected a position of 3 and a quaternion of 4 numbers, got {pos.size} and {quat.size}")
    if not (np.all(np.isfinite(pos)) and np.all(np.isfinite(quat))) or not np.linalg.norm(quat) > 0:
        raise ConversionError(f"{where}: not a finite pose with a non-zero quaternion")
    return pos.tolist(), quat.tolist()


def _info(path: Path, t: int, value: Any) -> dict:
    """An original info dict in the library's form: ``lang_goal`` and the other named entries
    as they are, object ids -> (position, quaternion, dims) under ``objects``."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ConversionError(f"{path}: info[{t}] is a {type(value).__name__}, expected a dict")
    named, objects = {}, {}
    try:
        for key, item in value.items():
            if isinstance(key, (int, np.integer)) and not isinstance(key, (bool, np.bool_)):
                objects[str(int(key))] = to_json(item, f"info[{t}][{key}]")
            else:
                named[str(key)] = to_json(item, f"info[{t}][{key!r}]")
    except TypeError as err:
        raise ConversionError(f"{path}: {err}") from None
    if "objects" in named:
        named["original_objects"] = named.pop("objects")
    return {**named, "objects": objects}


def read_original_episode(episode: OriginalEpisode, n_cams: int = 3, size: tuple[int, int] = (480, 640)) -> dict:
    """The five pickles of ``episode``, read without running anything and checked: ``color``
    and ``depth`` arrays, ``actions`` (pick/place poses per step, None last), ``rewards``,
    ``infos`` (the library's form) and ``T``. Errors name the file."""
    raw = {sub: _load(episode.file(sub)) for sub in ("action", "reward", "info")}
    lists = {sub: _list(episode.file(sub), raw[sub], sub) for sub in raw}
    color = _check_images(episode.file("color"), _load(episode.file("color")), "color", n_cams, size)
    depth = _check_images(episode.file("depth"), _load(episode.file("depth")), "depth", n_cams, size)
    lengths = {"color": len(color), "depth": len(depth), **{sub: len(v) for sub, v in lists.items()}}
    if len(set(lengths.values())) != 1:
        detail = ", ".join(f"{sub}/{episode.stem}.pkl has {n}" for sub, n in lengths.items())
        raise ConversionError(f"{episode.file('color')}: the episode's files disagree on T (the number of steps): {detail}")
    t_count = lengths["color"]
    if t_count < 2:
        raise ConversionError(f"{episode.file('action')}: the episode has {t_count} step and no action")
    actions: list[dict | None] = []
    for t, act in enumerate(lists["action"]):
        path = episode.file("action")
        if t == t_count - 1:
            if act is not None:
                raise ConversionError(f"{path}: action[{t}], the last step's, is not None (the last step has no action)")
            actions.append(None)
            continue
        if not isinstance(act, dict) or "pose0" not in act or "pose1" not in act:
            got = "None" if act is None else type(act).__name__
            raise ConversionError(f"{path}: action[{t}] is {got}, expected {{'pose0': ..., 'pose1': ...}} "
                                  f"(only the last step may have no action)")
        actions.append({"pose0": _pose(path, t, "pose0", act["pose0"]), "pose1": _pose(path, t, "pose1", act["pose1"])})
    rewards = []
    for t, r in enumerate(lists["reward"]):
        try:
            r = float(r)
        except (TypeError, ValueError):
            raise ConversionError(f"{episode.file('reward')}: reward[{t}] is a {type(r).__name__}, not a number") from None
        if not math.isfinite(r):
            raise ConversionError(f"{episode.file('reward')}: reward[{t}] is {r}")
        rewards.append(r)
    infos = [_info(episode.file("info"), t, v) for t, v in enumerate(lists["info"])]
    return {"color": color, "depth": depth, "actions": actions, "rewards": rewards, "infos": infos, "T": t_count}


def _source_record(episode: OriginalEpisode, back_projection: str) -> dict:
    """What an output episode records of its source; a resumed conversion keeps an episode only
    if its record is this one."""
    sizes = {sub: episode.file(sub).stat().st_size for sub in SUBFOLDERS}
    return {"format": _SOURCE_FORMAT, "converter_version": CONVERTER_VERSION, "folder": episode.folder.name,
            "episode": episode.stem, "index": episode.index, "bytes": sizes, "renderer": "original",
            "back_projection": back_projection}


def _record(seed: int, path: Path, n_steps: int, total_reward: float, stem: str, skipped: bool) -> dict:
    return {"seed": seed, "file": f"episodes/{path.name}", "n_steps": int(n_steps), "total_reward": float(total_reward),
            "bytes": path.stat().st_size, "original": stem, "skipped": skipped}


def _kept(path: Path, job: dict, source: dict) -> dict | None:
    """The record of an already converted, whole output episode that matches ``job``, else None."""
    if not path.is_file():
        return None
    try:
        ep = read_episode(path, cameras=True)  # every field is decompressed: its CRC is checked
    except EpisodeError:
        return None
    meta = ep.meta
    same = (meta.get("converted_from") == source and ep.task == job["task"] and meta.get("split") == job["split"]
            and ep.seed == job["seed"] and meta.get("renderer") == job["renderer"]
            and (ep.camera_color is not None) == job["cameras"])
    if not same:
        return None
    return _record(job["seed"], path, ep.n_steps, meta["total_reward"], job["stem"], True)


def _convert_one(job: dict) -> dict:
    """Convert (or keep) one episode. Returns its manifest record, or ``{"seed", "error"}``."""
    from cliport.envs import heightmap, pose_to_action

    episode = OriginalEpisode(Path(job["folder"]), job["stem"], job["index"], job["seed"])
    path = Path(job["out"]) / "episodes" / episode_filename(episode.seed)
    try:
        source = _source_record(episode, job["back_projection"])
        kept = _kept(path, job, source)
        if kept is not None:
            return kept
        cams = original_cameras(job["back_projection"])
        ep = read_original_episode(episode, len(cams), cams[0].image_size)
        steps = []
        for t in range(ep["T"]):
            images = [(ep["color"][t, c], ep["depth"][t, c]) for c in range(len(cams))]
            color, height = heightmap.fused_heightmap(images, cams)
            info = dict(ep["infos"][t])
            act = ep["actions"][t]
            action = None
            if act is not None:
                info["original_action"] = act
                action = {k: np.asarray(v, dtype=np.float64).tolist()
                          for k, v in pose_to_action(act["pose0"], act["pose1"]).items()}
            steps.append(Step(color=color, height=height, info=info, action=action, reward=ep["rewards"][t],
                              camera_color=ep["color"][t] if job["cameras"] else None,
                              camera_depth=np.asarray(ep["depth"][t], np.float32) if job["cameras"] else None))
        meta = {"task": job["task"], "split": job["split"], "seed": episode.seed, "renderer": job["renderer"],
                "converted_from": source}
        try:
            write_episode(path, steps, meta)
        except ValueError as err:
            raise ConversionError(f"{episode.file('color')}: {err}") from None
        total = float(np.asarray(ep["rewards"], dtype=np.float32).astype(np.float64).sum())
        return _record(episode.seed, path, ep["T"], total, episode.stem, False)
    except (ConversionError, DamagedFileError, UnsafePickleError, EpisodeError, FileNotFoundError) as err:
        return {"seed": episode.seed, "error": str(err)}


def _worker_init(parent_pid: int | None) -> None:
    from cliport.data.demos import simulator_worker_init

    os.environ.setdefault("OMP_NUM_THREADS", "1")
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
    simulator_worker_init(parent_pid)


# ----------------------------------------------------------------------------- one output folder


def staging_dir(final: Path) -> Path:
    """Where a conversion into ``final`` is written until it is complete (a rerun resumes there)."""
    return final.parent / f".{final.name}.converting"


class _Output:
    """An output dataset folder, locked while it is written. A new folder is written under
    :func:`staging_dir` and renamed into place only when every episode was converted, so a
    failed or interrupted conversion never leaves a partial dataset under the final name; an
    existing converted folder (complete or from an older version) is written in place."""

    def __init__(self, source: Path, final: Path, task: str, split: str, episodes: list[OriginalEpisode], options: dict):
        self.final = final
        path = final if (final / MANIFEST).exists() else staging_dir(final)
        self.source, self.path, self.task, self.split = source, path, task, split
        self.episodes, self.options = episodes, options
        self.records: dict[int, dict] = {}
        self.report = DatasetReport(source=source, path=path, task=task, split=split, n_episodes=len(episodes))
        if final.resolve() == source.resolve():
            raise ConversionError(f"{final}: the output folder is the source folder; pass another --data root")
        (path / "episodes").mkdir(parents=True, exist_ok=True)
        self._lock = lock_folder(self.path, ConversionError,
                                 "another conversion or demo generation is writing to this folder")
        try:
            self._check_manifest()
            self._clean()
        except BaseException:
            self._lock.close()
            raise

    def _check_manifest(self) -> None:
        mpath = self.path / MANIFEST
        if not mpath.exists():
            return
        import json

        try:
            old = json.loads(mpath.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ConversionError(f"{mpath}: invalid JSON ({err}); remove it to convert into this folder") from None
        if not isinstance(old, dict) or not isinstance(old.get("converted_from"), dict):
            raise ConversionError(f"{mpath}: this folder holds a dataset that was not converted from the original "
                                  f"code (`cliport demos` made it?); it is not written into, use another --data root")
        checks = {"task": self.task, "split": self.split, "renderer": self.options["renderer"],
                  "cameras_stored": self.options["cameras"]}
        for key, want in checks.items():
            if old.get(key) != want:
                raise ConversionError(f"{mpath}: field {key!r} is {old.get(key)!r} but this run asks for {want!r}; "
                                      f"use another --data root, or the same options")
        bp = old["converted_from"].get("back_projection")
        if bp != self.options["back_projection"]:
            raise ConversionError(f"{mpath}: field 'converted_from.back_projection' is {bp!r} but this run asks for "
                                  f"{self.options['back_projection']!r}; use another --data root, or the same options")

    def _clean(self) -> None:
        """Remove what an interrupted write left, and converted episodes whose source is gone;
        refuse a folder holding episodes that were not converted (they are never overwritten)."""
        from cliport.data.demos import _seed_from_filename
        from cliport.data.episode import read_episode_meta

        for tmp in list(self.path.glob(".*.tmp")) + list((self.path / "episodes").glob(".*.tmp")):
            tmp.unlink()
        wanted = {e.seed for e in self.episodes}
        for p in sorted((self.path / "episodes").glob("seed-*.npz")):
            try:
                converted = isinstance(read_episode_meta(p).get("converted_from"), dict)
            except EpisodeError:
                converted = True  # unreadable, in a folder of converted episodes: a damaged one of ours
            if not converted:
                raise ConversionError(f"{p}: an episode that was not converted from the original code; "
                                      f"this folder is not written into, use another --data root")
            if _seed_from_filename(p.name) not in wanted:
                p.unlink()

    def add(self, rec: dict) -> None:
        if "error" in rec:
            self.report.errors.append(rec["error"])
            return
        self.records[rec["seed"]] = {k: rec[k] for k in ("file", "seed", "n_steps", "total_reward", "bytes", "original")}
        if rec["skipped"]:
            self.report.n_skipped += 1
        else:
            self.report.n_converted += 1

    def write_manifest(self, final: bool) -> None:
        from cliport.envs.environment import ORIGINAL_PHYSICS

        seeds = sorted(self.records)
        self.report.seeds = seeds
        complete = final and self.report.complete
        manifest = {
            "format": DATASET_FORMAT,
            "version": DATASET_VERSION,
            "task": self.task,
            "split": self.split,
            "complete": complete,
            "n_requested": len(self.episodes),
            "n_episodes": len(seeds),
            "seeds": seeds,
            "seed_rule": {"train": "2k", "val": "2k+1 (<= 9999)", "test": "10001+2k"}[self.split],
            "success_reward": SUCCESS_REWARD,
            "generator": GENERATOR,
            "renderer": self.options["renderer"],
            "physics": dict(ORIGINAL_PHYSICS),  # the original code simulated them: cliport eval uses the same
            "converted_from": {
                "format": _SOURCE_FORMAT,
                "path": str(self.source.resolve()),
                "renderer": "original",
                "back_projection": self.options["back_projection"],
                "note": "images rendered by the original code and fused here; failed seeds were not recorded by it",
            },
            "camera_config": _camera_config(self.options["back_projection"]),
            "cameras_stored": self.options["cameras"],
            "env_options": {},
            "image": {
                "shape": list(IMAGE_SHAPE),
                "pixel_size": PIXEL_SIZE,
                "bounds": BOUNDS.tolist(),
                "color": "uint8 [T, 320, 160, 3]",
                "height": "uint16 [T, 320, 160], 1e-4 m per unit",
            },
            "n_failures": None,
            "failures_file": None,
            "episodes": [self.records[s] for s in seeds],
        }
        atomic_write_json(self.path / MANIFEST, manifest)

    def close(self) -> None:
        self._lock.close()

    def publish(self) -> None:
        """Move a complete staged conversion to its final name (after :meth:`close`)."""
        if self.path != self.final and self.report.complete:
            os.replace(self.path, self.final)
            self.path = self.report.path = self.final


# ----------------------------------------------------------------------------- driver


def _task_warning(task: str) -> str | None:
    from cliport.envs.tasks import get_task

    try:
        get_task(task)
    except KeyError as err:
        return f"{err.args[0]}: training works, `cliport eval` needs a simulated task of this name"
    return None


def convert_original_dataset(src: str | os.PathLike, out: str | os.PathLike, *, workers: int = 1,
                             cameras: bool = False, renderer: str | None = None, back_projection: str | None = None,
                             progress: bool = False, backend: str = "local", address: str | None = None,
                             max_retries: int = 2) -> list[DatasetReport]:
    """Convert the original dataset folder ``src`` (or every ``<task>-<mode>`` folder of the
    data root ``src``) into ``out/<task>-<mode>/`` (see the module docstring).

    ``workers``: processes converting episodes (1: in this process). ``cameras``: keep the
    camera images in the episodes. ``renderer`` (``tiny`` or ``egl``): the renderer that made
    the images, if known; it is recorded for ``cliport eval`` and sets the default
    ``back_projection`` (``tiny``, ``egl`` or ``original``). Raises :class:`ConversionError`
    naming the files when any episode could not be converted (the others are written, and the
    manifest says the folder is incomplete).
    ``backend="ray"`` converts the episodes on Ray workers (``address``, ``max_retries``: see
    :mod:`cliport.backends`), even with ``workers=1``; the written files are the same.
    """
    from cliport.data.demos import quiet_simulator_import

    quiet_simulator_import()  # PyBullet's banner (the cameras and the tasks live in cliport.envs)
    from cliport.envs.cameras import SAMPLE_OFFSETS

    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    from cliport.backends import BACKENDS

    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    if renderer is not None and renderer not in SAMPLE_OFFSETS:
        raise ValueError(f"renderer must be one of {sorted(SAMPLE_OFFSETS)} or None (unknown), got {renderer!r}")
    back_projection = back_projection or renderer or DEFAULT_BACK_PROJECTION
    if back_projection not in BACK_PROJECTIONS:
        raise ValueError(f"back_projection must be one of {BACK_PROJECTIONS}, got {back_projection!r}")
    options = {"cameras": bool(cameras), "renderer": renderer, "back_projection": back_projection}
    found = find_original_datasets(src)
    plans = [(folder, task, split, scan_original_folder(folder, split)) for folder, task, split in found]
    outputs: list[_Output] = []
    try:
        for folder, task, split, episodes in plans:
            outputs.append(_Output(folder, dataset_dir(out, task, split), task, split, episodes, options))
            if (warning := _task_warning(task)) is not None:
                outputs[-1].report.warnings.append(warning)
        jobs = [(o, {"folder": str(e.folder), "stem": e.stem, "index": e.index, "seed": e.seed, "task": o.task,
                     "split": o.split, "out": str(o.path), **options}) for o in outputs for e in o.episodes]
        _run(jobs, workers, progress, backend=backend, address=address, max_retries=max_retries)
        for o in outputs:
            o.write_manifest(final=True)
    finally:
        for o in outputs:
            o.close()
    for o in outputs:
        o.publish()
    reports = [o.report for o in outputs]
    errors = [e for r in reports for e in r.errors]
    if errors:
        shown = "\n  ".join(errors[:10]) + (f"\n  ... and {len(errors) - 10} more" if len(errors) > 10 else "")
        kept = [o for o in outputs if not o.report.complete]
        done = sum(len(o.records) for o in kept)
        where = ", ".join(str(o.path) for o in kept)
        raise ConversionError(
            f"{len(errors)} episode(s) could not be converted; {done} of {sum(len(o.episodes) for o in kept)} were, "
            f"and are kept in {where} (no dataset is written under the final name until all are). Fix or remove "
            f"the failed ones and run the same `cliport convert original-dataset` command again:\n  {shown}")
    return reports


def _run(jobs: list[tuple[_Output, dict]], workers: int, progress: bool, *, backend: str = "local",
         address: str | None = None, max_retries: int = 2) -> None:
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs), desc="convert", unit="ep", dynamic_ncols=True)
    last_write = {id(o): time.monotonic() for o, _ in jobs}

    def done(output: _Output, rec: dict) -> None:
        output.add(rec)
        if bar is not None:
            bar.update(1)
        if time.monotonic() - last_write[id(output)] > _MANIFEST_EVERY_S:
            output.write_manifest(final=False)
            last_write[id(output)] = time.monotonic()

    try:
        if backend == "local" and (workers == 1 or len(jobs) <= 1):
            for output, job in jobs:
                done(output, _convert_one(job))
            return
        from cliport import backends

        parent = os.getpid() if backends.watches_parent(backend) else None
        with backends.executor(backend, max(1, min(workers, len(jobs))), initializer=_worker_init,
                               initargs=(parent,), address=address, max_retries=max_retries) as pool:
            futures = {pool.submit(_convert_one, job): output for output, job in jobs}
            with backends.cancelling(futures):
                for fut in cf.as_completed(futures):
                    done(futures[fut], fut.result())
    finally:
        if bar is not None:
            bar.close()


# ----------------------------------------------------------------------------- CLI


def build_parser() -> argparse.ArgumentParser:
    from cliport.cli_util import add_data_root, command_parser

    p = command_parser(
        "cliport convert original-dataset",
        "convert a dataset made with the original CLIPort code (a <task>-<mode>/ folder with "
        "color/ depth/ action/ reward/ info/, or a data root holding several) into dataset folders "
        "ROOT/<task>-<mode>/ (parallel, resumable: run the same command again to continue)",
        ["cliport convert original-dataset original_data --data data --workers 4"])
    p.add_argument("src", help="an original dataset folder <task>-<mode>/, or a data root holding several")
    add_data_root(p, "the converted datasets go to ROOT/<task>-<mode>/", required=True)
    p.deprecate("--out", "--data")
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    p.add_argument("--cameras", action="store_true", help="also keep the raw camera images in the episodes")
    p.add_argument("--renderer", choices=("tiny", "egl"), default=None,
                   help="the renderer that made the images, if known (recorded for cliport eval; default: unknown, "
                        "recorded as none; the unmodified original code used TinyRenderer: tiny)")
    p.add_argument("--back-projection", choices=BACK_PROJECTIONS, default=None,
                   help="where each camera pixel is back-projected from: a renderer's sample positions (tiny, egl) "
                        "or the original's rule (original: reproduces the original's heightmaps); default: "
                        "--renderer, else tiny")
    p.add_argument("--no-progress", action="store_true")
    from cliport.backends import add_arguments as add_backend_arguments

    add_backend_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        reports = convert_original_dataset(args.src, args.data, workers=args.workers, cameras=args.cameras,
                                           renderer=args.renderer, back_projection=args.back_projection,
                                           progress=not args.no_progress, backend=args.backend,
                                           address=args.address, max_retries=args.max_retries)
    except (CliportError, FileNotFoundError, ValueError) as err:
        print(f"cliport convert: {err}", file=sys.stderr)
        return 1
    for r in reports:
        print(f"converted {r.source} -> {r.path}: {len(r.seeds)} episodes ({r.n_converted} converted, "
              f"{r.n_skipped} already done)")
        for w in r.warnings:
            print(f"warning: {w}", file=sys.stderr)
    if args.renderer is None:
        print("note: the manifests record no renderer (pass --renderer if you know it: the unmodified original code "
              "rendered with TinyRenderer, --renderer tiny); cliport eval warns and uses its default one",
              file=sys.stderr)
    print(f"check the result with: cliport data verify {args.data}")
    return 0
