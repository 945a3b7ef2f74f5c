"""Pictures: affordance heatmaps and rollout videos."""
from __future__ import annotations

import numpy as np
import pytest

from cliport import show
from cliport.policy import Action
from helpers import TASK, TINY_CLIPORT, e2e_data, e2e_run


def test_affordance_figure_marks_the_argmax_and_the_best_rotation():
    color = np.zeros((320, 160, 3), np.uint8)
    pick = np.zeros((1, 320, 160), np.float32)
    pick[0, 40, 30] = 1.0
    place = np.zeros((4, 320, 160), np.float32)
    place[2, 200, 100] = 0.9
    place[0, 10, 10] = 0.5
    action = Action((40, 30), 0.0, (200, 100), np.pi, np.zeros(4), np.zeros(4),
                    heatmaps={"pick": pick, "place": place})
    fig = show.affordance_figure(color, action, "put the red block in the green bowl")
    axes = fig.axes
    assert len(axes) == 3
    assert "rotation 2/4 (180 deg)" in axes[2].get_title()
    (x, y), = np.asarray(axes[1].lines[0].get_xydata())
    assert (y, x) == (40, 30)
    (x, y), = np.asarray(axes[2].lines[0].get_xydata())
    assert (y, x) == (200, 100)
    # The place panel shows the best rotation's map.
    shown = axes[2].images[1].get_array()
    assert shown[200, 100] == 1.0 and shown[10, 10] == 0.0
    with pytest.raises(ValueError, match="return_heatmaps"):
        show.affordance_figure(color, Action((0, 0), 0.0, (0, 0), 0.0, np.zeros(4), np.zeros(4)))


@pytest.mark.slow
def test_picture_and_videos_of_a_trained_run(tmp_path, tmp_path_factory):
    import imageio.v2 as imageio

    run = e2e_run(tmp_path_factory.getbasetemp())
    png, gif = tmp_path / "aff.png", tmp_path / "ep.gif"
    res = show.show(run, TASK, 10001, out=png, video=gif, checkpoint="last", split="test")
    image = imageio.imread(png)
    assert image.ndim == 3 and image.shape[0] > 300 and image.shape[1] > 300
    frames = imageio.mimread(gif)
    assert len(frames) == res["frames"] >= 2
    assert 0.0 <= res["score"] <= 100.0
    assert len({f.tobytes() for f in frames}) > 1  # the score/step text and the scene change
    mp4 = tmp_path / "ep.mp4"
    assert show.main(["--run", str(run), "--task", TASK, "--seed", "10001", "--video", str(mp4)]) == 0
    reader = imageio.get_reader(mp4)
    assert reader.count_frames() == res["frames"]
    reader.close()
    assert show.main(["--run", str(run), "--task", TASK, "--seed", "1", "--video", str(tmp_path / "x.avi")]) == 1


@pytest.mark.slow
def test_language_policy_picture_with_a_custom_instruction(tmp_path, tmp_path_factory):
    import imageio.v2 as imageio

    import cliport
    from cliport import data

    root = e2e_data(tmp_path_factory.getbasetemp())
    seed = data.seeds(root, TASK, "val")[0]
    obs = data.read_episode_by_seed(root, TASK, "val", seed).observation(0)
    policy = cliport.create_policy("cliport", TINY_CLIPORT)
    out = tmp_path / "clip.png"
    action = show.save_affordances(policy, obs, "put the blue block in the red bowl", out,
                                   instruction="put the blue block in the red bowl")
    assert action.heatmaps["place"].shape == (4, 320, 160)
    assert imageio.imread(out).ndim == 3


def test_gallery_sheet_with_references_and_unbuildable_tasks(tmp_path, capsys):
    pytest.importorskip("pybullet")
    from PIL import Image

    from cliport import show

    ref = tmp_path / "ref" / "align-rope"
    ref.mkdir(parents=True)
    rng = np.random.default_rng(0)
    cmap = rng.integers(0, 255, (320, 160, 3), dtype=np.uint8)
    hmap = np.zeros((320, 160), np.float32)
    hmap[:, 80:] = 0.05
    np.savez(ref / "seed1_obs0.npz", cmap=cmap, hmap=hmap)
    out = tmp_path / "gallery.png"
    rc = show.main(["gallery", "--out", str(out), "--tasks", "align-rope", "packing-seen-google-objects-seq",
                    "--reference", str(tmp_path / "ref"), "--renderer", "tiny", "--columns", "3"])
    assert rc == 0, capsys.readouterr().err
    sheet = np.asarray(Image.open(out).convert("RGB"))
    tile_h, tile_w = 160 + show._LABEL, 2 * 320 + 4
    assert sheet.shape == (22 + tile_h + 6, 3 * (tile_w + 6), 3)
    y = 22 + show._LABEL
    ours = sheet[y:y + 160, :320]
    assert ours.std() > 10  # a rendered scene, not a blank tile
    # the second tile is the original's observation, drawn in the same view as ours
    x = tile_w + 6
    assert np.array_equal(sheet[y:y + 160, x:x + 320], show.top_view(cmap))
    height = sheet[y:y + 160, x + 324:x + 644]
    assert np.array_equal(height, show.top_view(show._height_rgb(hmap)))
    # the Google-objects task cannot be built without its meshes: a captioned tile, no crash
    third = sheet[y:y + 160, 2 * x:2 * x + tile_w]
    dark = (third < 200).any(axis=-1)
    assert dark.any() and dark.mean() < 0.1  # text on white
    assert "'errors': 1" in capsys.readouterr().out
    assert show.main(["gallery", "--out", str(tmp_path / "x.png"), "--tasks", "no-such-task"]) == 1
