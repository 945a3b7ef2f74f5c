"""cliport convert original-dataset: original-layout folders written here with the standard
``pickle`` module, as the original code writes them (real shapes: [T, 3, 480, 640, 3] uint8
colour, [T, 3, 480, 640] float32 depth in metres), converted and read back.

The images are ray-cast through the library's D415 cameras (sampled where TinyRenderer samples
a pixel, the original's renderer): a table top at 1 mm and a 4 cm box that moves between
steps, so the fused heightmap has known heights.
"""
from __future__ import annotations

import json
import math
import os
import pickle
import shutil
from pathlib import Path

import numpy as np
import pytest

from cliport.convert.checkpoint import ConversionError
from cliport.convert.dataset import SUBFOLDERS, convert_original_dataset, main, original_cameras
from cliport.data.episode import encode_height, read_episode
from cliport.geometry import BOUNDS, PIXEL_SIZE, yaw_from_quat

TABLE = 0.001
BOX_TOP = 0.04
GRAY, RED = (47, 47, 47), (200, 30, 30)
TASK = "put-block-in-bowl-seen-colors"

# Two train episodes (seed 2 "failed" and was not saved, as the original skips failed seeds):
# seed -> box footprints (x0, x1, y0, y1) per step, rewards, instructions.
EPISODES = {
    0: {"boxes": [(0.40, 0.47, -0.10, -0.03), (0.55, 0.62, 0.10, 0.17), (0.55, 0.62, 0.10, 0.17)],
        "rewards": [0.0, 0.5, 0.5], "goals": ["put the red box in the green zone"] * 2 + ["done placing."]},
    4: {"boxes": [(0.50, 0.56, 0.00, 0.06), (0.35, 0.41, -0.30, -0.24)],
        "rewards": [0.0, 1.0], "goals": ["put the red box on the left", "done placing."]},
}


def render(cam, box):
    """(colour uint8 [480, 640, 3], depth float32 [480, 640]) of the table and ``box`` seen by ``cam``."""
    rays = cam.rays()
    pos = np.asarray(cam.position)
    with np.errstate(divide="ignore", invalid="ignore"):
        d_table = (TABLE - pos[2]) / rays[..., 2]
        lo = np.array([box[0], box[2], TABLE])
        hi = np.array([box[1], box[3], BOX_TOP])
        t1, t2 = (lo - pos) / rays, (hi - pos) / rays
        t_in = np.nanmax(np.minimum(t1, t2), axis=-1)
        t_out = np.nanmin(np.maximum(t1, t2), axis=-1)
    d_table = np.where(np.isfinite(d_table) & (d_table > 0), d_table, 10.0)
    hit = (t_out >= t_in) & (t_in > 0) & (t_in < d_table)
    depth = np.where(hit, t_in, d_table).astype(np.float32)
    color = np.where(hit[..., None], np.array(RED, np.uint8), np.array(GRAY, np.uint8)).astype(np.uint8)
    return color, depth


def box_pose(box, yaw=0.0):
    xyz = np.array([(box[0] + box[1]) / 2, (box[2] + box[3]) / 2, BOX_TOP / 2])
    return xyz, np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])


def episode_data(seed: int) -> dict:
    spec = EPISODES[seed]
    cams = original_cameras("tiny")
    images = [[render(cam, box) for cam in cams] for box in spec["boxes"]]
    t_count = len(spec["boxes"])
    color = np.stack([np.stack([c for c, _ in step]) for step in images])
    depth = np.stack([np.stack([d for _, d in step]) for step in images])
    action, info = [], []
    for t, box in enumerate(spec["boxes"]):
        pos, rot = box_pose(box)
        info.append({5: (tuple(pos), tuple(rot), (box[1] - box[0], box[3] - box[2], BOX_TOP)),
                     4: ((0.3, 0.4, 0.0), (0.0, 0.0, 0.0, 1.0), (0.12, 0.12, 0.0)), "lang_goal": spec["goals"][t]})
        if t < t_count - 1:
            pick = (pos + np.array([0, 0, BOX_TOP / 2]), np.array([0.0, 0.0, 0.0, 1.0]))
            place = box_pose(spec["boxes"][t + 1], yaw=0.3 * (t + 1))
            action.append({"pose0": pick, "pose1": (place[0] + np.array([0, 0, BOX_TOP / 2]), place[1])})
    action.append(None)
    return {"color": color, "depth": depth, "action": action, "reward": list(spec["rewards"]), "info": info}


def write_original(folder: Path, seed: int, index: int, data: dict | None = None) -> None:
    data = data or episode_data(seed)
    for sub in SUBFOLDERS:
        (folder / sub).mkdir(parents=True, exist_ok=True)
        with open(folder / sub / f"{index:06d}-{seed}.pkl", "wb") as f:
            pickle.dump(data[sub], f)


@pytest.fixture(scope="module")
def source(tmp_path_factory) -> Path:
    """A data root holding one original train folder of two episodes (seeds 0 and 4)."""
    root = tmp_path_factory.mktemp("original")
    for index, seed in enumerate(EPISODES):
        write_original(root / f"{TASK}-train", seed, index)
    return root


def linked_copy(src: Path, dst: Path) -> Path:
    """A copy of an original folder whose files are hard links (replace a file, never edit it)."""
    shutil.copytree(src, dst, copy_function=os.link)
    return dst


def replace(path: Path, data: bytes) -> None:
    path.unlink()
    path.write_bytes(data)


# ----------------------------------------------------------------------------- tests


def test_convert_keeps_everything_and_fuses_with_the_library(source, tmp_path):
    from cliport.data.cli import data_main
    from cliport.envs import cameras, heightmap

    out = tmp_path / "data"
    (report,) = convert_original_dataset(source, out)
    folder = out / f"{TASK}-train"
    assert report.path == folder and report.task == TASK and report.split == "train"
    assert report.n_episodes == 2 and report.n_converted == 2 and report.n_skipped == 0 and report.seeds == [0, 4]
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["seeds"] == [0, 4] and manifest["complete"] and manifest["n_episodes"] == 2
    assert manifest["renderer"] is None  # unknown: cliport eval warns and uses its default renderer
    assert manifest["converted_from"]["renderer"] == "original"
    assert manifest["physics"] == {"contact_hold": False, "tool_mount": "constraint"}  # the original's
    assert manifest["converted_from"]["back_projection"] == "tiny"
    assert [c["sample_offset"] for c in manifest["camera_config"]] == [[0.0, 1.0]] * 3
    assert [c["zrange"] for c in manifest["camera_config"]] == [[0.01, 10.0]] * 3
    assert [e["original"] for e in manifest["episodes"]] == ["000000-0", "000001-4"]

    d415 = [cameras.for_renderer(cam, "tiny") for cam in cameras.REALSENSE_D415]
    for seed, spec in EPISODES.items():
        original = episode_data(seed)
        ep = read_episode(folder / "episodes" / f"seed-{seed:06d}.npz")
        t_count = len(spec["boxes"])
        assert ep.seed == seed and ep.task == TASK and ep.meta["split"] == "train" and ep.n_steps == t_count
        assert ep.instructions == spec["goals"]
        np.testing.assert_array_equal(ep.reward, np.float32(spec["rewards"]))
        assert ep.meta["converted_from"]["episode"] == f"{list(EPISODES).index(seed):06d}-{seed}"
        assert ep.camera_color is None
        for t in range(t_count):
            info = ep.infos[t]
            assert info["lang_goal"] == spec["goals"][t]
            pos, rot, dims = original["info"][t][5]
            assert info["objects"]["5"] == [list(pos), list(rot), list(dims)] and set(info["objects"]) == {"4", "5"}
            # the same images fused by the library's own reconstruction, with the library's cameras
            images = [(original["color"][t, c], original["depth"][t, c]) for c in range(3)]
            color, height = heightmap.fused_heightmap(images, d415)
            np.testing.assert_array_equal(ep.color[t], color)
            np.testing.assert_array_equal(ep.height[t], encode_height(height))
            # and the heights are the scene's: the box top at 4 cm, the table at 1 mm away from it
            x0, x1, y0, y1 = spec["boxes"][t]
            h = ep.height_m(t)
            rows = slice(int((y0 - BOUNDS[1, 0]) / PIXEL_SIZE) + 1, int((y1 - BOUNDS[1, 0]) / PIXEL_SIZE) - 1)
            cols = slice(int((x0 - BOUNDS[0, 0]) / PIXEL_SIZE) + 1, int((x1 - BOUNDS[0, 0]) / PIXEL_SIZE) - 1)
            np.testing.assert_allclose(h[rows, cols], BOX_TOP, atol=1e-4)
            assert (ep.color[t][rows, cols] == RED).all()
            u, v = np.mgrid[0:320, 0:160]
            y, x = BOUNDS[1, 0] + (u + 0.5) * PIXEL_SIZE, BOUNDS[0, 0] + (v + 0.5) * PIXEL_SIZE
            far = (np.maximum(np.maximum(x0 - x, x - x1), np.maximum(y0 - y, y - y1)) > 0.1) & (h > 0)
            assert far.mean() > 0.8
            np.testing.assert_allclose(h[far], TABLE, atol=1e-4)
            assert (ep.color[t][far] == GRAY).all()
            # actions: the library's [x, y, z, yaw] pick and place; the original poses in the info
            if t < t_count - 1:
                act = original["action"][t]
                for key, pose in (("pick_pose", act["pose0"]), ("place_pose", act["pose1"])):
                    np.testing.assert_allclose(getattr(ep, key)[t, :3], pose[0], atol=1e-6)
                    assert getattr(ep, key)[t, 3] == pytest.approx(yaw_from_quat(pose[1]), abs=1e-6)
                assert ep.place_theta[t] == pytest.approx(-0.3 * (t + 1), abs=1e-6)
                assert info["original_action"] == {k: [list(map(float, p)) for p in act[k]] for k in ("pose0", "pose1")}
            else:
                assert np.isnan(ep.pick_pose[t]).all() and "original_action" not in info
    assert data_main(["verify", str(out)]) == 0


def test_resume_skips_finished_episodes(source, tmp_path):
    from cliport.data.cli import data_main

    out = tmp_path / "data"
    convert_original_dataset(source, out)
    folder = out / f"{TASK}-train"
    kept, damaged = folder / "episodes" / "seed-000000.npz", folder / "episodes" / "seed-000004.npz"
    before = kept.stat()
    manifest = (folder / "manifest.json").read_bytes()
    damaged.write_bytes(damaged.read_bytes()[:-100])  # cut short: must be converted again
    (folder / "episodes" / ".seed-000004.npz.x.tmp").write_bytes(b"left by a killed write")
    (report,) = convert_original_dataset(source, out)
    assert report.n_skipped == 1 and report.n_converted == 1
    after = kept.stat()
    assert (after.st_ino, after.st_mtime_ns) == (before.st_ino, before.st_mtime_ns)
    assert (folder / "manifest.json").read_bytes() == manifest
    assert not list((folder / "episodes").glob(".*"))
    shutil.copy(kept, folder / "episodes" / "seed-000008.npz")  # converted from a source episode now gone
    (report,) = convert_original_dataset(source, out)
    assert report.n_skipped == 2 and report.n_converted == 0
    assert not (folder / "episodes" / "seed-000008.npz").exists()
    assert data_main(["verify", str(folder)]) == 0
    # a folder that was not converted (cliport demos made it) is never written into
    demos = tmp_path / "demos" / f"{TASK}-train"
    demos.mkdir(parents=True)
    (demos / "manifest.json").write_text(json.dumps({"format": "cliport-dataset", "task": TASK, "split": "train"}))
    with pytest.raises(ConversionError, match="not converted from the original code"):
        convert_original_dataset(source, tmp_path / "demos")
    # different options are not mixed into the same folder
    with pytest.raises(ConversionError, match="back_projection"):
        convert_original_dataset(source, out, back_projection="original")


def test_the_command_and_a_data_root_of_several_folders(source, tmp_path, capsys):
    from cliport.convert.cli import main as convert_main

    root = tmp_path / "original"
    linked_copy(source / f"{TASK}-train", root / f"{TASK}-train")
    write_original(root / f"{TASK}-val", 3, 0, episode_data(4))
    out = tmp_path / "data"
    assert convert_main(["original-dataset", str(root), "--data", str(out), "--renderer", "tiny", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert f"{TASK}-train" in printed and f"{TASK}-val" in printed
    from cliport import evaluate

    assert evaluate.dataset_renderer(out, TASK, "val") == "tiny"  # a renderer the user named is used by eval
    val = read_episode(out / f"{TASK}-val" / "episodes" / "seed-000003.npz")
    assert val.meta["split"] == "val" and val.seed == 3 and val.meta["renderer"] == "tiny"
    assert convert_main(["--help"]) == 0 and "original-dataset" in capsys.readouterr().out


def test_unknown_renderer_makes_eval_warn_not_fail(source, tmp_path):
    from cliport import evaluate

    out = tmp_path / "data"
    convert_original_dataset(source, out)
    with pytest.warns(UserWarning, match="record no renderer"):
        assert evaluate.dataset_renderer(out, TASK, "train") == os.environ.get("CLIPORT_RENDERER", "tiny")


class _RunsCode:
    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_a_pickle_that_calls_code_is_refused_and_nothing_runs(source, tmp_path, capsys):
    src = linked_copy(source / f"{TASK}-train", tmp_path / f"{TASK}-train")
    marker = tmp_path / "ran"
    evil = src / "info" / "000001-4.pkl"
    info = episode_data(4)["info"]
    info[0]["lang_goal"] = _RunsCode(marker)
    replace(evil, pickle.dumps(info))
    out = tmp_path / "data"
    with pytest.raises(ConversionError) as err:
        convert_original_dataset(src, out)
    assert str(evil) in str(err.value) and "system" in str(err.value) and "refused" in str(err.value)
    assert not marker.exists()
    # The other episode was converted and is kept for a rerun, in a staging folder: nothing is
    # written under the dataset's own name until every episode is converted.
    from cliport.convert.dataset import staging_dir

    final = out / f"{TASK}-train"
    staged = staging_dir(final)
    assert f"1 of 2 were, and are kept in {staged}" in str(err.value) and not final.exists()
    manifest = json.loads((staged / "manifest.json").read_text())
    assert manifest["seeds"] == [0] and not manifest["complete"]
    assert main([str(src), "--out", str(out), "--no-progress"]) == 1
    assert str(evil) in capsys.readouterr().err
    assert not marker.exists() and not final.exists()
    # verify and demos agree on what to do with it: rerun the conversion.
    from cliport.data import generate
    from cliport.data.demos import GenerationError
    from cliport.data.manifest import verify_dataset

    assert any("rerun `cliport convert original-dataset`" in p for p in verify_dataset(staged).problems)
    # With the bad episode fixed, the same command finishes the staged folder and moves it into place.
    replace(evil, pickle.dumps(episode_data(4)["info"]))
    (report,) = convert_original_dataset(src, out)
    assert report.n_skipped == 1 and report.n_converted == 1 and report.path == final
    assert final.is_dir() and not staged.exists() and json.loads((final / "manifest.json").read_text())["complete"]
    with pytest.raises(GenerationError, match="rerun `cliport convert original-dataset`"):
        generate(TASK, "train", 3, out, progress=False)


def test_a_truncated_pickle_names_itself(source, tmp_path):
    src = linked_copy(source / f"{TASK}-train", tmp_path / f"{TASK}-train")
    cut = src / "depth" / "000000-0.pkl"
    replace(cut, cut.read_bytes()[: cut.stat().st_size // 2])
    with pytest.raises(ConversionError) as err:
        convert_original_dataset(src, tmp_path / "data")
    assert str(cut) in str(err.value) and "truncated" in str(err.value)


def _small(seed=0, t_count=2, **changes) -> dict:
    """An episode with small stand-in images, for the checks that fail before any fusion."""
    data = {"color": np.zeros((t_count, 3, 480, 640, 3), np.uint8), "depth": np.ones((t_count, 3, 480, 640), np.float32),
            "action": [{"pose0": box_pose(EPISODES[4]["boxes"][0]), "pose1": box_pose(EPISODES[4]["boxes"][1])}] * (t_count - 1) + [None],
            "reward": [0.0] + [1.0 / (t_count - 1)] * (t_count - 1), "info": [{"lang_goal": "x"}] * t_count}
    data.update(changes)
    return data


@pytest.mark.parametrize("problem", ["missing subfolder", "missing episode", "mismatched T", "color shape",
                                     "depth dtype", "seed of another split", "bad action"])
def test_layout_and_content_errors_name_the_file(tmp_path, problem):
    folder = tmp_path / "original" / f"{TASK}-train"
    write_original(folder, 0, 0, _small())
    named = None
    if problem == "missing subfolder":
        shutil.rmtree(folder / "reward")
        named = folder / "reward"
    elif problem == "missing episode":
        write_original(folder, 2, 1, _small())
        (folder / "depth" / "000001-2.pkl").unlink()
        named = folder / "depth" / "000001-2.pkl"
    elif problem == "mismatched T":
        write_original(folder, 0, 0, _small(reward=[0.0, 0.5, 0.5]))
        named, match = folder / "color" / "000000-0.pkl", "reward/000000-0.pkl has 3"
    elif problem == "color shape":
        write_original(folder, 0, 0, _small(color=np.zeros((2, 3, 240, 320, 3), np.uint8)))
        named, match = folder / "color" / "000000-0.pkl", r"\[2, 3, 240, 320, 3\]"
    elif problem == "depth dtype":
        write_original(folder, 0, 0, _small(depth=np.ones((2, 3, 480, 640), np.int32)))
        named, match = folder / "depth" / "000000-0.pkl", "int32"
    elif problem == "seed of another split":
        write_original(folder, 3, 1, _small())
        named = folder / "color" / "000001-3.pkl"
    elif problem == "bad action":
        write_original(folder, 0, 0, _small(action=[{"pose0": (np.zeros(3), np.zeros(2)), "pose1": None}, None]))
        named, match = folder / "action" / "000000-0.pkl", "quaternion"
    with pytest.raises(ConversionError) as err:
        convert_original_dataset(tmp_path / "original", tmp_path / "data")
    assert str(named) in str(err.value)
    if problem in ("mismatched T", "color shape", "depth dtype", "bad action"):
        import re

        assert re.search(match, str(err.value))


def _files(root: Path) -> dict:
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file() and p.name != ".lock"}


def test_ray_backend_gives_the_same_files_and_the_command_takes_it(source, tmp_path, local_ray, capsys):
    local, remote = tmp_path / "local", tmp_path / "ray"
    convert_original_dataset(source, local, workers=1)
    convert_original_dataset(source, remote, workers=2, backend="ray")
    a, b = _files(local), _files(remote)
    assert len(a) == 3 and a.keys() == b.keys()
    for rel in a:
        assert a[rel] == b[rel], rel
    assert main([str(source), "--data", str(tmp_path / "cli"), "--backend", "ray",
                 "--no-progress"]) == 0
    assert _files(tmp_path / "cli") == a
    with pytest.raises(SystemExit):
        main([str(source), "--data", str(tmp_path / "x"), "--backend", "spark"])
    with pytest.raises(ValueError, match="backend must be one of"):
        convert_original_dataset(source, tmp_path / "y", backend="spark")


@pytest.mark.slow
def test_workers_give_the_same_files(source, tmp_path):
    one, two = tmp_path / "one", tmp_path / "two"
    convert_original_dataset(source, one, workers=1)
    convert_original_dataset(source, two, workers=2)
    files = sorted(p.relative_to(one) for p in one.rglob("*") if p.is_file() and p.name != ".lock")
    assert files == sorted(p.relative_to(two) for p in two.rglob("*") if p.is_file() and p.name != ".lock")
    assert len(files) == 3
    for rel in files:
        assert (one / rel).read_bytes() == (two / rel).read_bytes(), rel
