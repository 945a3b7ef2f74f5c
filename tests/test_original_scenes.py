"""Our scenes against the original simulator's recorded ones (``bench/bench_original_scenes.py``):
the bench runs on two tasks whose scenes hold the same objects every time (block-insertion: the
block and its fixture; towers-of-hanoi-seq: the stand and three disks), at three val seeds, and
the figures that must hold do: the oracle solves every scene, the object cells are within 5 % of
the original's, and under 1 % of cells are empty.

The original's figures are ``tests/data/original_scenes.json``, written by the bench from the
original's files (``--write-reference``)."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pybullet")

BENCH = Path(__file__).parents[1] / "bench" / "bench_original_scenes.py"
REFERENCE = Path(__file__).parent / "data" / "original_scenes.json"
TASKS = ["block-insertion", "towers-of-hanoi-seq-seen-colors"]


def test_the_scene_figures_of_an_observation():
    from cliport.envs import scene_stats

    color = np.zeros((320, 160, 3), np.float32)
    height = np.zeros((320, 160), np.float32)
    color[:, :] = 40.0
    height[:, :] = 0.0016  # the table
    height[10:20, 10:20], color[10:20, 10:20] = 0.04, 200.0  # a 100-cell block
    height[100:105, 50:54], color[100:105, 50:54] = 0.02, 100.0  # a 20-cell block
    height[200, 100] = 0.05  # a speck, not a piece
    color[300:302, :], height[300:302, :] = 0.0, 0.0  # two rows no point reached
    f = scene_stats.observation_figures(color, height)
    assert (f["object_cells"], f["pieces"], f["piece_cells"]) == (121, 2, 60)
    assert f["table_height_mm"] == pytest.approx(1.6, abs=1e-4) and f["table_gray"] == pytest.approx(40.0)
    assert f["empty_cells"] == pytest.approx(100 * 320 / (320 * 160))
    assert "bowl_cells" not in f  # no bowl in this scene
    s = scene_stats.summarize([{**f, "oracle_success": 100.0}, {**f, "oracle_success": 0.0, "object_cells": 221}])
    assert s["object_cells"]["mean"] == 171 and s["object_cells"]["n"] == 2
    assert s["oracle_success"]["mean"] == 50 and s["oracle_success"]["low"] < 50 < s["oracle_success"]["high"]


@pytest.mark.slow
def test_our_scenes_hold_the_originals_figures():
    out = subprocess.run([sys.executable, str(BENCH), "--reference-figures", str(REFERENCE), "--tasks", *TASKS,
                          "--seeds", "1", "3", "5", "--json"], capture_output=True, text=True, check=True,
                         cwd=BENCH.parent)
    rows = [json.loads(line) for line in out.stdout.splitlines() if line.startswith("{")]
    assert [r["task"] for r in rows] == TASKS
    for r in rows:
        ours, original = r["ours"], r["original"]
        assert ours["oracle_success"]["mean"] == 100.0 and ours["oracle_success"]["n"] == 3, r["task"]
        assert ours["actions"]["mean"] == pytest.approx(original["actions"]["mean"], rel=0.05), r["task"]
        cells, theirs = ours["object_cells"]["mean"], original["object_cells"]["mean"]
        assert abs(cells - theirs) <= 0.05 * theirs, (r["task"], cells, theirs)
        assert ours["empty_cells"]["high"] < 1.0, r["task"]


def test_our_bowls_have_the_originals_profile():
    """The bowls seen from above: footprint, the sloped wall's cells and the height of floor,
    groove, wall and rim, against the 50 bowls of the original's place-red-in-green scenes
    (ours: the first observations of val seeds 1 and 3, five bowls)."""
    from cliport import envs
    from cliport.envs import scene_stats

    original = scene_stats.summarize(list(json.loads(REFERENCE.read_text())["tasks"]["place-red-in-green"].values()))
    env = envs.make("place-red-in-green", mode="val")
    try:
        rows = [scene_stats.bowl_figures(env.reset(seed=seed)[0]["height"]) for seed in (1, 3)]
    finally:
        env.close()
    ours = scene_stats.summarize(rows)
    assert ours["bowl_cells"]["mean"] == pytest.approx(original["bowl_cells"]["mean"], rel=0.05)
    assert ours["bowl_wall_cells"]["mean"] == pytest.approx(original["bowl_wall_cells"]["mean"], rel=0.15)
    for ring in ("bowl_floor_mm", "bowl_groove_mm", "bowl_wall_mm", "bowl_rim_mm"):
        assert ours[ring]["mean"] == pytest.approx(original[ring]["mean"], abs=1.5), ring
