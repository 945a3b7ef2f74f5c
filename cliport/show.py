"""Pictures: ``cliport show``.

* Affordances (``--out FILE.png``): the observation's color image, the pick heatmap over it and
  the place heatmap at its best rotation, with the argmax pick and place marked, as in the
  paper's figures.
* Rollout (``--video FILE.mp4|.gif``): one episode played by the policy, every frame with the
  instruction, the step and the running score drawn in.
* Gallery (``cliport show gallery --out FILE.png``): one contact sheet with the first colour
  and height observation of every task variant, and the original environment's observations
  beside them where a ``--reference DIR`` holds them (``DIR/<task>/seed<N>_obs0.npz`` with
  ``cmap`` and ``hmap``).
"""
from __future__ import annotations

import io
import sys
from pathlib import Path

import numpy as np

from cliport import checkpoint as ckpt
from cliport.errors import CliportError

__all__ = ["affordance_figure", "save_affordances", "rollout_frames", "save_video", "show", "main",
           "gallery_sheet", "save_gallery", "gallery_main", "top_view"]


def _figure(**kwargs):
    """A matplotlib Figure drawn by the Agg canvas: no backend selection, no pyplot state."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**kwargs)
    FigureCanvasAgg(fig)
    return fig


def _normalise(h: np.ndarray) -> np.ndarray:
    h = np.asarray(h, dtype=np.float64)
    lo, hi = float(h.min()), float(h.max())
    return np.zeros_like(h) if hi <= lo else (h - lo) / (hi - lo)


def affordance_figure(color: np.ndarray, action, instruction: str | None = None):
    """A matplotlib figure of the pick and place affordances of ``action`` (from
    ``policy.act(..., return_heatmaps=True)``) over ``color`` ([H, W, 3] uint8)."""
    if action.heatmaps is None:
        raise ValueError("the action carries no heatmaps; call policy.act(..., return_heatmaps=True)")
    pick = np.asarray(action.heatmaps["pick"])
    place = np.asarray(action.heatmaps["place"])
    pick_map = pick.max(axis=0) if pick.ndim == 3 else pick
    if place.ndim == 3:
        best_rot = int(np.argmax(place.reshape(place.shape[0], -1).max(axis=1)))
        place_map = place[best_rot]
        rot_text = f"rotation {best_rot}/{place.shape[0]} ({360.0 * best_rot / place.shape[0]:.0f} deg)"
    else:
        place_map, rot_text = place, ""
    fig = _figure(figsize=(9, 6.2))
    axes = fig.subplots(1, 3)
    (u0, v0), (u1, v1) = action.pick, action.place
    axes[0].imshow(color)
    axes[0].set_title("observation")
    axes[1].imshow(color)
    axes[1].imshow(_normalise(pick_map), cmap="jet", alpha=0.55)
    axes[1].plot([v0], [u0], marker="o", ms=10, mfc="none", mec="white", mew=2.5)
    axes[1].set_title(f"pick affordance\nargmax ({u0}, {v0})", fontsize=9)
    axes[2].imshow(color)
    axes[2].imshow(_normalise(place_map), cmap="jet", alpha=0.55)
    axes[2].plot([v1], [u1], marker="x", ms=12, mec="white", mew=3)
    axes[2].plot([v0], [u0], marker="o", ms=8, mfc="none", mec="white", mew=1.5)
    axes[2].set_title(f"place affordance\n{rot_text}\nargmax ({u1}, {v1})", fontsize=9)
    for ax in axes:
        ax.set_xticks([])
        ax.set_yticks([])
    if instruction:
        fig.suptitle(f'"{instruction}"', fontsize=11)
    fig.tight_layout()
    return fig


def _png_bytes(fig) -> bytes:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    return buf.getvalue()


def save_affordances(policy, obs: dict, goal, out: str | Path, instruction: str | None = None):
    """Run ``policy.act`` on ``obs`` and write the affordance picture to ``out`` (PNG).
    Returns the action."""
    action = policy.act(obs, goal, return_heatmaps=True)
    fig = affordance_figure(np.asarray(obs["color"]), action, instruction)
    ckpt.atomic_write_bytes(out, _png_bytes(fig))
    return action


def _frame(color: np.ndarray, lines: list[str]) -> np.ndarray:
    h, w = color.shape[:2]
    scale = 2.0
    fig = _figure(figsize=(w * scale / 100 + 2.4, h * scale / 100 + 0.9), dpi=100)
    ax = fig.add_axes([0.0, 0.14, 1.0, 0.86])
    ax.imshow(color)
    ax.set_axis_off()
    fig.text(0.02, 0.02, "\n".join(lines), fontsize=8, family="monospace", va="bottom")
    fig.canvas.draw()
    frame = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()
    # Even sizes for video encoders.
    return frame[: frame.shape[0] // 2 * 2, : frame.shape[1] // 2 * 2]


def rollout_frames(policy, env, seed: int, instruction: str | None = None, goal_obs=None) -> tuple[list[np.ndarray], float]:
    """Play scene ``seed``; one frame per observation. Returns (frames, score 0-100)."""
    from cliport.evaluate import rollout

    frames = []
    for state in rollout(policy, env, seed, goal_obs=goal_obs, instruction=instruction):
        goal_text = instruction or state.info.get("lang_goal") or ""
        lines = [f"{goal_text}", f"step {state.step}/{state.max_steps}   score {100 * state.total:.1f}"]
        frames.append(_frame(np.asarray(state.obs["color"]), lines))
    return frames, 100.0 * state.total


def save_video(frames: list[np.ndarray], out: str | Path, fps: float = 2.0) -> None:
    """Write frames as MP4 (ffmpeg) or GIF, atomically."""
    import imageio.v2 as imageio

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in (".mp4", ".gif"):
        raise ValueError(f"{out}: the video must end in .mp4 or .gif")
    tmp = out.parent / f".tmp-{out.stem}{suffix}"
    out.parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".gif":
        imageio.mimsave(tmp, frames, format="GIF", duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(tmp, frames, format="FFMPEG", fps=fps, macro_block_size=1)
    with open(tmp, "rb") as f:
        data = f.read()
    tmp.unlink()
    ckpt.atomic_write_bytes(out, data)


def show(run: str | Path, task: str, seed: int, out: str | Path | None = None, video: str | Path | None = None,
         checkpoint: str | int = "last", instruction: str | None = None, split: str = "test",
         data_dir: str | Path | None = None, device: str | None = None) -> dict:
    """Draw the affordances at the first step of scene ``seed`` and/or a rollout video."""
    from cliport import envs
    from cliport.evaluate import _load_policy, best_checkpoint, goal_image

    run = Path(run)
    if out is None and video is None:
        raise ValueError("nothing to draw: give --out FILE.png and/or --video FILE.mp4|.gif")
    if video is not None and Path(video).suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"{video}: the video must end in .mp4 or .gif")
    if checkpoint == "best":
        checkpoint = best_checkpoint(run, task)
    (step, folder), = ckpt.resolve(run, checkpoint)
    policy = _load_policy(folder, device)
    goal_obs = None
    if policy.goal_kind == "image":
        if data_dir is None:
            data_dir = ckpt.read_json(run / "run.json").get("data_dir")
        goal_obs = goal_image(data_dir, task, split, seed)
    env = envs.make(task, mode=split)
    result = {"checkpoint": step}
    try:
        if out is not None:
            obs, info = env.reset(seed=int(seed))
            text = instruction or info.get("lang_goal")
            goal = text if policy.goal_kind == "language" else goal_obs
            action = save_affordances(policy, obs, goal, out, instruction=text)
            result.update({"picture": str(out), "pick": list(action.pick), "place": list(action.place)})
        if video is not None:
            frames, score = rollout_frames(policy, env, seed, instruction, goal_obs)
            save_video(frames, video)
            result.update({"video": str(video), "frames": len(frames), "score": score})
    finally:
        env.close()
    return result


# ----------------------------------------------------------------------------- gallery

#: heights above this are drawn white in the gallery's height tiles
GALLERY_MAX_HEIGHT = 0.1
_LABEL = 14  # pixels of caption above each tile


def top_view(image: np.ndarray) -> np.ndarray:
    """A [320, 160(, C)] heightmap-shaped array as seen from the far side of the table
    (the reference images' view): [160, 320(, C)], far x at the top."""
    a = np.asarray(image)
    return np.swapaxes(a, 0, 1)[::-1, ::-1]


def _height_rgb(height: np.ndarray) -> np.ndarray:
    h = np.clip(np.asarray(height, dtype=np.float64) / GALLERY_MAX_HEIGHT, 0.0, 1.0)
    g = np.round(255 * np.sqrt(h)).astype(np.uint8)  # square root: low objects stay visible
    out = np.repeat(g[..., None], 3, axis=-1)
    out[np.asarray(height) == 0] = (160, 0, 160)  # empty cells (no point reached them) in magenta
    return out


def _tile(title: str, color=None, height=None, message: str | None = None) -> np.ndarray:
    from PIL import Image, ImageDraw

    w, h = 2 * 320 + 4, 160 + _LABEL
    tile = np.full((h, w, 3), 255, dtype=np.uint8)
    if color is not None:
        tile[_LABEL:, :320] = top_view(color)
        tile[_LABEL:, 324:] = top_view(_height_rgb(height))
    img = Image.fromarray(tile)
    draw = ImageDraw.Draw(img)
    draw.text((2, 1), title[:100], fill=(0, 0, 0))
    if message:
        y = _LABEL + 20
        for line in _wrap(message, 100)[:8]:
            draw.text((8, y), line, fill=(150, 0, 0))
            y += 14
    return np.asarray(img)


def _wrap(text: str, width: int) -> list[str]:
    words, lines, line = text.split(), [], ""
    for word in words:
        if line and len(line) + 1 + len(word) > width:
            lines.append(line)
            line = word
        else:
            line = f"{line} {word}".strip()
    return lines + ([line] if line else [])


def _reference_tiles(reference: Path, task: str, seed: int) -> list[np.ndarray]:
    folder = reference / task
    files = sorted(folder.glob("seed*_obs0.npz")) if folder.is_dir() else []
    if not files:
        return []
    preferred = folder / f"seed{seed}_obs0.npz"
    path = preferred if preferred.is_file() else files[0]
    with np.load(path, allow_pickle=False) as d:
        try:
            cmap, hmap = np.asarray(d["cmap"], dtype=np.uint8), np.asarray(d["hmap"], dtype=np.float32)
        except KeyError as e:
            raise ValueError(f"{path}: missing array {e} (expected 'cmap' and 'hmap')") from None
    if cmap.shape != (320, 160, 3) or hmap.shape != (320, 160):
        raise ValueError(f"{path}: cmap {cmap.shape} / hmap {hmap.shape}, expected (320, 160, 3) / (320, 160)")
    empty = 100.0 * float((hmap == 0).mean())
    return [_tile(f"ORIGINAL {task} {path.stem.split('_')[0]}  (empty {empty:.2f} %)", cmap, hmap)]


def gallery_sheet(tasks: list[str] | None = None, seed: int = 1, mode: str = "val", renderer: str | None = None,
                  reference: str | Path | None = None, columns: int = 3, progress=None) -> tuple[np.ndarray, list[dict]]:
    """The contact sheet (uint8 [H, W, 3]) and one record per task: the first colour and height
    observation of scene ``seed`` of every task (all registered ids by default), each followed
    by the original's observation from ``reference`` where it has one."""
    from cliport import envs

    tasks = list(tasks) if tasks else envs.list_tasks()
    ref = Path(reference) if reference is not None else None
    if ref is not None and not ref.is_dir():
        raise FileNotFoundError(f"{ref}: no reference folder here")
    tiles, records = [], []
    for task in tasks:
        rec = {"task": task}
        try:
            env = envs.make(task, mode=mode, renderer=renderer)
        except KeyError as e:
            raise ValueError(str(e)) from None
        try:
            obs, info = env.reset(seed=int(seed))
        except Exception as e:  # a task that cannot be built here (e.g. missing object meshes)
            rec["error"] = f"{type(e).__name__}: {e}"
            tiles.append(_tile(f"{task}  seed {seed}", message=rec["error"]))
        else:
            empty = 100.0 * float((obs["height"] == 0).mean())
            rec.update(renderer=info["renderer"], empty_percent=empty, instruction=info["lang_goal"])
            tiles.append(_tile(f"{task}  seed {seed}  {info['renderer']}  (empty {empty:.2f} %)", obs["color"], obs["height"]))
        finally:
            env.close()
        if ref is not None:
            refs = _reference_tiles(ref, task, seed)
            rec["reference"] = bool(refs)
            tiles.extend(refs)
        records.append(rec)
        if progress is not None:
            progress(rec)
    th, tw = tiles[0].shape[:2]
    gap = 6
    rows = (len(tiles) + columns - 1) // columns
    header = 22
    sheet = np.full((header + rows * (th + gap), columns * (tw + gap), 3), 255, dtype=np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = header + r * (th + gap), c * (tw + gap)
        sheet[y:y + th, x:x + tw] = tile
    from PIL import Image, ImageDraw

    img = Image.fromarray(sheet)
    ImageDraw.Draw(img).text(
        (4, 4), f"first observation, {mode} seed {seed}: colour | height (0 to {GALLERY_MAX_HEIGHT} m, square-root "
                "scale; empty cells magenta); far side of the table at the top", fill=(0, 0, 0))
    return np.asarray(img), records


def save_gallery(out: str | Path, **kwargs) -> list[dict]:
    """Write ``gallery_sheet(**kwargs)`` to ``out`` (PNG, atomically); returns the records."""
    from PIL import Image

    out = Path(out)
    if out.suffix.lower() != ".png":
        raise ValueError(f"{out}: the gallery must end in .png")
    sheet, records = gallery_sheet(**kwargs)
    buf = io.BytesIO()
    Image.fromarray(sheet).save(buf, format="PNG", optimize=True)
    ckpt.atomic_write_bytes(out, buf.getvalue())
    return records


def gallery_main(argv: list[str] | None = None) -> int:
    from cliport.cli_util import add_output, command_parser

    p = command_parser("cliport show gallery", "One contact sheet with the first observation of every task variant.",
                       ["cliport show gallery --out gallery.png --split val --seed 1"])
    add_output(p, "the contact sheet to write (a .png file)", metavar="FILE", required=True)
    p.add_argument("--tasks", nargs="*", default=None, help="task ids (default: every registered task)")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--split", choices=["train", "val", "test"], default="val", help="env mode of the scenes")
    p.add_argument("--renderer", choices=["tiny", "egl", "auto"], default=None,
                   help="default: TinyRenderer, the original benchmark's images ($CLIPORT_RENDERER names another)")
    p.add_argument("--reference", default=None, help="folder of the original's observations, DIR/<task>/seed<N>_obs0.npz")
    p.add_argument("--columns", type=int, default=3)
    args = p.parse_args(argv)
    try:
        records = save_gallery(args.out, tasks=args.tasks, seed=args.seed, mode=args.split, renderer=args.renderer,
                               reference=args.reference, columns=max(1, args.columns),
                               progress=lambda r: print(r, file=sys.stderr, flush=True))
    except (FileNotFoundError, ValueError) as e:
        print(f"cliport show gallery: {e}", file=sys.stderr)
        return 1
    print({"gallery": str(args.out), "tasks": len(records), "errors": sum("error" in r for r in records)})
    return 0


def main(argv: list[str] | None = None) -> int:
    if argv is None:
        argv = sys.argv[1:]
    if argv and argv[0] == "gallery":
        return gallery_main(argv[1:])
    from cliport.cli_util import add_data_root, add_output, command_parser

    p = command_parser("cliport show", "Draw affordance heatmaps or an episode video "
                       "(`cliport show gallery --help`: the first observation of every task).",
                       ["cliport show --run runs/cliport-pbib-n100 --checkpoint best --task put-block-in-bowl-seen-colors "
                        "--seed 10001 --out affordances.png --video episode.mp4"])
    p.add_argument("--run", required=True, metavar="DIR", help="run folder (from cliport train)")
    p.add_argument("--checkpoint", default="last", help="last | best | STEP")
    p.add_argument("--task", required=True)
    p.add_argument("--seed", type=int, required=True, help="scene seed")
    p.add_argument("--split", choices=["train", "val", "test"], default="test", help="env mode of the scene")
    p.add_argument("--instruction", default=None, help="replace the task's instruction")
    add_output(p, "the affordance picture to write (a .png file)", metavar="FILE", default=None)
    p.add_argument("--video", default=None, metavar="FILE", help="the rollout video to write (.mp4 or .gif)")
    add_data_root(p, "the stored goal images of image-goal policies (default: the one the run trained on)",
                  default=None)
    p.add_argument("--device", default=None)
    args = p.parse_args(argv)
    try:
        res = show(args.run, args.task, args.seed, args.out, args.video, args.checkpoint, args.instruction,
                   args.split, args.data, args.device)
    except (CliportError, OSError, ValueError) as e:
        print(f"cliport show: {e}", file=sys.stderr)
        return 1
    print(res)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
