"""One demonstration episode per file: a compressed numpy ``.npz`` readable without this package.

An episode of T observations (T-1 oracle actions and the final observation) is stored as:

=================  =====================  =====================================================
key                dtype, shape           meaning
=================  =====================  =====================================================
``color``          uint8 [T, 320, 160, 3]  fused top-down colormap
``height``         uint16 [T, 320, 160]    fused heightmap in units of ``HEIGHT_UNIT`` (0.1 mm)
``pick_pose``      float32 [T, 4]          oracle pick pose (x, y, z, yaw); NaN on the last row
``place_pose``     float32 [T, 4]          oracle place pose (x, y, z, yaw); NaN on the last row
``pick_pix``       int32 [T, 2]            ``xyz_to_pix`` of the pick position (u, v); -1 last
``place_pix``      int32 [T, 2]            ``xyz_to_pix`` of the place position; -1 last
``pick_theta``     float32 [T]             policy angle of the pick (-yaw); NaN last
``place_theta``    float32 [T]             policy angle of the place (-yaw, absolute); NaN last
``reward``         float32 [T]             delta reward received on arriving at step t (0 at t=0)
``meta``           uint8 [n]               UTF-8 JSON: task, split, seed, per-step instructions
                                           and info (objects, score, ...), format version
``camera_color``   uint8 [T, N, H, W, 3]   raw camera images (only when asked for)
``camera_depth``   float32 [T, N, H, W]    raw camera depth in metres (only when asked for)
=================  =====================  =====================================================

The info of step t is the one observed *before* action t, so ``instructions[t]`` is the
instruction for action t. Heights are quantised to 0.1 mm (error at most 0.05 mm), far below a
pixel (3.125 mm), so ``pix_to_xyz`` on the decoded heightmap is unchanged for any practical use.

Read it with plain numpy::

    with np.load(path, allow_pickle=False) as f:
        color, height = f["color"], f["height"] * 1e-4
        meta = json.loads(f["meta"].tobytes())
"""
from __future__ import annotations

import io
import json
import math
import os
import zipfile
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Iterable, Sequence

import numpy as np

from cliport.errors import CliportError
from cliport.geometry import IMAGE_SHAPE, policy_image, xyz_to_pix
from cliport.io import atomic_write_bytes  # re-exported: the data package's writes use it
from cliport.io import atomic_write_json as _atomic_write_json

__all__ = [
    "EPISODE_FORMAT",
    "EPISODE_VERSION",
    "HEIGHT_UNIT",
    "EpisodeError",
    "Episode",
    "Step",
    "encode_height",
    "decode_height",
    "to_json",
    "write_episode",
    "read_episode",
    "read_episode_meta",
    "atomic_write_bytes",
    "atomic_write_json",
]

EPISODE_FORMAT = "cliport-episode"
EPISODE_VERSION = 1
#: Metres per unit of the stored uint16 heightmap.
HEIGHT_UNIT = 1e-4
_HEIGHT_MAX = 65535 * HEIGHT_UNIT

_ARRAY_KEYS = {
    # key: (dtype, shape after the leading T)
    "color": (np.uint8, (*IMAGE_SHAPE, 3)),
    "height": (np.uint16, IMAGE_SHAPE),
    "pick_pose": (np.float32, (4,)),
    "place_pose": (np.float32, (4,)),
    "pick_pix": (np.int32, (2,)),
    "place_pix": (np.int32, (2,)),
    "pick_theta": (np.float32, ()),
    "place_theta": (np.float32, ()),
    "reward": (np.float32, ()),
}
_OPTIONAL_KEYS = {"camera_color": np.uint8, "camera_depth": np.float32}


class EpisodeError(CliportError, ValueError):
    """An episode or dataset file is missing, truncated, corrupted or malformed.

    The message always starts with the file's path and names the field or problem.
    """

    def __init__(self, path: str | os.PathLike, problem: str):
        self.path = str(path)
        self.problem = problem
        super().__init__(f"{self.path}: {problem}")


# --------------------------------------------------------------------------------------------
# Small helpers


def encode_height(height: np.ndarray) -> np.ndarray:
    """Float heightmap in metres -> uint16 in units of ``HEIGHT_UNIT`` (rounded, clipped at 0)."""
    h = np.asarray(height, dtype=np.float64)
    if not np.all(np.isfinite(h)):
        raise ValueError("heightmap contains NaN or infinite values")
    if h.max(initial=0.0) > _HEIGHT_MAX:
        raise ValueError(f"heightmap value {h.max():.4f} m exceeds the storable {_HEIGHT_MAX:.4f} m")
    return np.round(np.clip(h, 0.0, None) / HEIGHT_UNIT).astype(np.uint16)


def decode_height(height: np.ndarray) -> np.ndarray:
    """uint16 heightmap -> float32 metres."""
    return height.astype(np.float32) * np.float32(HEIGHT_UNIT)


def to_json(value: Any, where: str = "value") -> Any:
    """Convert numpy scalars/arrays, tuples and non-string keys to plain JSON data.

    Raises ``TypeError`` naming ``where`` for anything that has no JSON form.
    """
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, np.ndarray):
        return to_json(value.tolist(), where)
    if isinstance(value, dict):
        return {str(k): to_json(v, f"{where}.{k}") for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [to_json(v, f"{where}[{i}]") for i, v in enumerate(value)]
    raise TypeError(f"{where}: {type(value).__name__} has no JSON form")


def atomic_write_json(path: str | os.PathLike, data: Any) -> None:
    """The data package's JSON files (manifests, failure logs) keep their one-space indent."""
    _atomic_write_json(path, data, indent=1)


# --------------------------------------------------------------------------------------------
# In-memory form


@dataclass
class Step:
    """One recorded step as produced by demo generation (before encoding)."""

    color: np.ndarray  # uint8 [320, 160, 3]
    height: np.ndarray  # float [320, 160] metres
    info: dict
    action: dict | None  # {"pick": [x, y, z, yaw], "place": [x, y, z, yaw]} or None (last step)
    reward: float = 0.0  # delta reward received on arriving at this step
    camera_color: np.ndarray | None = None
    camera_depth: np.ndarray | None = None


@dataclass
class Episode:
    """A decoded episode. Arrays are as stored (see the module docstring)."""

    color: np.ndarray
    height: np.ndarray  # uint16, use ``heights_m`` or ``height_m(t)`` for metres
    pick_pose: np.ndarray
    place_pose: np.ndarray
    pick_pix: np.ndarray
    place_pix: np.ndarray
    pick_theta: np.ndarray
    place_theta: np.ndarray
    reward: np.ndarray
    meta: dict
    camera_color: np.ndarray | None = None
    camera_depth: np.ndarray | None = None
    path: str | None = field(default=None, compare=False)

    @property
    def n_steps(self) -> int:
        """Number of observations T (actions + 1)."""
        return int(self.color.shape[0])

    @property
    def n_actions(self) -> int:
        return self.n_steps - 1

    @property
    def task(self) -> str:
        return self.meta["task"]

    @property
    def seed(self) -> int:
        return int(self.meta["seed"])

    @property
    def instructions(self) -> list[str]:
        return self.meta["instructions"]

    @property
    def infos(self) -> list[dict]:
        return self.meta["infos"]

    @property
    def total_reward(self) -> float:
        return float(self.reward.sum())

    def height_m(self, t: int) -> np.ndarray:
        return decode_height(self.height[t])

    @property
    def heights_m(self) -> np.ndarray:
        return decode_height(self.height)

    def observation(self, t: int) -> dict[str, np.ndarray]:
        """Step t (negative counts from the end) as an env observation: color uint8, height float32 m."""
        return {"color": self.color[t], "height": self.height_m(t)}

    def image(self, t: int) -> np.ndarray:
        """The policy input ``[6, 320, 160]`` float32 of step t (negative counts from the end;
        :func:`cliport.geometry.policy_image`)."""
        return policy_image(self.color[t], self.height_m(t))

    @property
    def nbytes(self) -> int:
        n = sum(getattr(self, k).nbytes for k in _ARRAY_KEYS)
        for k in _OPTIONAL_KEYS:
            a = getattr(self, k)
            n += 0 if a is None else a.nbytes
        return n + len(json.dumps(self.meta))


# --------------------------------------------------------------------------------------------
# Encoding


def _pose_row(pose, where: str) -> np.ndarray:
    a = np.asarray(pose, dtype=np.float64).reshape(-1)
    if a.shape != (4,):
        raise ValueError(f"{where}: expected [x, y, z, yaw], got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{where}: pose has NaN or infinite values: {a.tolist()}")
    return a


def encode_steps(steps: Sequence[Step], meta: dict) -> dict[str, np.ndarray]:
    """Recorded steps -> the arrays stored in the file (``meta`` must hold task, split, seed)."""
    if len(steps) < 1:
        raise ValueError("an episode needs at least one step")
    t_count = len(steps)
    out = {k: np.zeros((t_count, *shape), dtype=dt) for k, (dt, shape) in _ARRAY_KEYS.items()}
    for k in ("pick_pose", "place_pose", "pick_theta", "place_theta"):
        out[k][:] = np.nan
    out["pick_pix"][:] = -1
    out["place_pix"][:] = -1
    instructions, infos = [], []
    for t, s in enumerate(steps):
        color = np.asarray(s.color)
        if color.shape != (*IMAGE_SHAPE, 3) or color.dtype != np.uint8:
            raise ValueError(f"step {t}: color must be uint8 {(*IMAGE_SHAPE, 3)}, got {color.dtype} {color.shape}")
        height = np.asarray(s.height)
        if height.shape != IMAGE_SHAPE:
            raise ValueError(f"step {t}: height must be {IMAGE_SHAPE}, got {height.shape}")
        out["color"][t] = color
        try:
            out["height"][t] = encode_height(height)
        except ValueError as e:
            raise ValueError(f"step {t}: {e}") from None
        out["reward"][t] = float(s.reward)
        if s.action is None:
            if t != t_count - 1:
                raise ValueError(f"step {t}: only the last step may have no action")
        else:
            if t == t_count - 1:
                raise ValueError(f"step {t}: the last step must have no action")
            pick = _pose_row(s.action["pick"], f"step {t}: action.pick")
            place = _pose_row(s.action["place"], f"step {t}: action.place")
            out["pick_pose"][t] = pick
            out["place_pose"][t] = place
            out["pick_pix"][t] = xyz_to_pix(pick[:3])
            out["place_pix"][t] = xyz_to_pix(place[:3])
            out["pick_theta"][t] = -pick[3]
            out["place_theta"][t] = -place[3]
        info = dict(s.info or {})
        instructions.append(str(info.get("lang_goal", "")))
        infos.append(to_json(info, f"step {t}: info"))
    cams = [s.camera_color is not None for s in steps]
    if any(cams):
        if not all(cams):
            raise ValueError("camera images must be given for every step or for none")
        out["camera_color"] = np.stack([np.asarray(s.camera_color, dtype=np.uint8) for s in steps])
        out["camera_depth"] = np.stack([np.asarray(s.camera_depth, dtype=np.float32) for s in steps])
    full_meta = {
        "format": EPISODE_FORMAT,
        "version": EPISODE_VERSION,
        "height_unit_m": HEIGHT_UNIT,
        **to_json(meta, "meta"),
        "n_steps": t_count,
        "total_reward": float(out["reward"].astype(np.float64).sum()),
        "instructions": instructions,
        "infos": infos,
    }
    for key in ("task", "split", "seed"):
        if key not in full_meta:
            raise ValueError(f"meta: missing {key!r}")
    out["meta"] = np.frombuffer(json.dumps(full_meta).encode("utf-8"), dtype=np.uint8).copy()
    return out


def write_episode(path: str | os.PathLike, steps: Sequence[Step] | dict[str, np.ndarray], meta: dict | None = None) -> int:
    """Encode and write an episode atomically. Returns the file size in bytes.

    ``steps`` is a list of :class:`Step` (then ``meta`` with task, split and seed is required)
    or the arrays of an already encoded episode (``Episode`` fields plus ``meta`` as dict).
    """
    if isinstance(steps, dict):
        arrays = dict(steps)
        if isinstance(arrays.get("meta"), dict):
            arrays["meta"] = np.frombuffer(json.dumps(arrays["meta"]).encode("utf-8"), dtype=np.uint8).copy()
    else:
        arrays = encode_steps(steps, meta or {})
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    data = buf.getvalue()
    atomic_write_bytes(path, data)
    return len(data)


def episode_arrays(ep: Episode) -> dict[str, Any]:
    """The arrays (and meta dict) of a decoded episode, e.g. to write it again."""
    out: dict[str, Any] = {k: getattr(ep, k) for k in _ARRAY_KEYS}
    for k in _OPTIONAL_KEYS:
        if getattr(ep, k) is not None:
            out[k] = getattr(ep, k)
    out["meta"] = ep.meta
    return out


# --------------------------------------------------------------------------------------------
# Decoding and validation

_READ_ERRORS = (zipfile.BadZipFile, zlib.error, EOFError, OSError, ValueError, KeyError, RuntimeError)


def _open(path: Path):
    if not path.exists():
        raise EpisodeError(path, "file does not exist")
    try:
        return np.load(path, allow_pickle=False)
    except _READ_ERRORS as e:
        raise EpisodeError(path, f"not a readable .npz file (truncated or corrupted?): {e}") from None


def _decode_meta(path: Path, raw: np.ndarray) -> dict:
    if raw.dtype != np.uint8 or raw.ndim != 1:
        raise EpisodeError(path, f"field 'meta': expected uint8 [n] JSON bytes, got {raw.dtype} {raw.shape}")
    try:
        meta = json.loads(raw.tobytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise EpisodeError(path, f"field 'meta': invalid JSON: {e}") from None
    if not isinstance(meta, dict):
        raise EpisodeError(path, "field 'meta': expected a JSON object")
    if meta.get("format") != EPISODE_FORMAT:
        raise EpisodeError(path, f"field 'meta.format': expected {EPISODE_FORMAT!r}, got {meta.get('format')!r}")
    if meta.get("version") != EPISODE_VERSION:
        raise EpisodeError(path, f"field 'meta.version': this reader handles version {EPISODE_VERSION}, got {meta.get('version')!r}")
    for key in ("task", "split", "seed", "n_steps", "instructions", "infos"):
        if key not in meta:
            raise EpisodeError(path, f"field 'meta.{key}' is missing")
    return meta


def read_episode_meta(path: str | os.PathLike) -> dict:
    """Read only the JSON metadata of an episode (cheap: the images are not decompressed)."""
    path = Path(path)
    with _open(path) as f:
        if "meta" not in f.files:
            raise EpisodeError(path, "field 'meta' is missing")
        try:
            raw = f["meta"]
        except _READ_ERRORS as e:
            raise EpisodeError(path, f"field 'meta': cannot be read (truncated or corrupted?): {e}") from None
        return _decode_meta(path, raw)


def read_episode(path: str | os.PathLike, *, cameras: bool = True) -> Episode:
    """Read and validate an episode file. Any problem raises :class:`EpisodeError` naming the file."""
    path = Path(path)
    with _open(path) as f:
        missing = [k for k in (*_ARRAY_KEYS, "meta") if k not in f.files]
        if missing:
            raise EpisodeError(path, f"missing field(s) {missing}")
        arrays: dict[str, np.ndarray] = {}
        wanted = [*_ARRAY_KEYS, "meta"] + ([k for k in _OPTIONAL_KEYS if k in f.files] if cameras else [])
        for key in wanted:
            try:
                arrays[key] = f[key]
            except _READ_ERRORS as e:
                raise EpisodeError(path, f"field {key!r}: cannot be read (truncated or corrupted?): {e}") from None
    meta = _decode_meta(path, arrays.pop("meta"))
    t_count = arrays["color"].shape[0] if arrays["color"].ndim else -1
    for key, (dt, shape) in _ARRAY_KEYS.items():
        a = arrays[key]
        if a.dtype != dt or a.shape != (t_count, *shape):
            raise EpisodeError(path, f"field {key!r}: expected {np.dtype(dt)} {(t_count, *shape)}, got {a.dtype} {a.shape}")
    if t_count < 1:
        raise EpisodeError(path, "episode has no steps")
    if meta["n_steps"] != t_count:
        raise EpisodeError(path, f"field 'meta.n_steps' is {meta['n_steps']} but the arrays have {t_count} steps")
    for key in ("instructions", "infos"):
        if len(meta[key]) != t_count:
            raise EpisodeError(path, f"field 'meta.{key}' has {len(meta[key])} entries for {t_count} steps")
    for key, dt in _OPTIONAL_KEYS.items():
        if key in arrays and (arrays[key].dtype != dt or arrays[key].shape[:1] != (t_count,)):
            raise EpisodeError(path, f"field {key!r}: expected {np.dtype(dt)} with {t_count} steps, got {arrays[key].dtype} {arrays[key].shape}")
    if t_count > 1:
        for key in ("pick_pose", "place_pose"):
            if not np.all(np.isfinite(arrays[key][:-1])):
                raise EpisodeError(path, f"field {key!r}: non-finite pose on an action step")
    return Episode(**arrays, meta=meta, path=str(path))


def iter_episode_files(folder: str | os.PathLike) -> Iterable[Path]:
    """Episode files of a dataset folder in name (= seed) order, temporary files excluded."""
    ep_dir = Path(folder) / "episodes"
    if not ep_dir.is_dir():
        return []
    return sorted(p for p in ep_dir.iterdir() if p.suffix == ".npz" and not p.name.startswith("."))
