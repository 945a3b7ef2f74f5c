"""Ablation tables: the shipped table files, and the runner end to end at tiny scale."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
import yaml

import cliport
from cliport import ablate
from cliport import evaluate as ev
from helpers import TASK, TINY_TRANSPORTER

ROOT = Path(__file__).resolve().parents[1]
TABLES = sorted((ROOT / "ablations").glob("*.yaml"))


def test_the_paper_tables_are_shipped():
    names = {p.name for p in TABLES}
    assert {"table1_language.yaml", "ablations.yaml", "demo_conditioned.yaml"} <= names
    t1 = ablate.load_table(ROOT / "ablations" / "table1_language.yaml")
    assert t1.demos == [1, 10, 100, 1000] and len(t1.tasks) == 18
    assert [r.label for r in t1.rows][:4] == ["Transporter-only", "CLIP-only", "RN50-BERT", "CLIPort (single)"]
    assert t1.train["steps"] == 201000 and t1.eval == {"val_episodes": 100, "test_episodes": 100, "workers": 1}
    multi = [r for r in t1.rows if r.train_task]
    assert {r.train["steps"] for r in multi} == {601000}
    abl = ablate.load_table(ROOT / "ablations" / "ablations.yaml")
    assert len(abl.rows) == 8 and len(abl.tasks) == 4
    demo = ablate.load_table(ROOT / "ablations" / "demo_conditioned.yaml")
    assert len(demo.tasks) == 10 and demo.split == "val"


@pytest.mark.parametrize("path", TABLES, ids=[p.stem for p in TABLES])
@pytest.mark.parametrize("scale", [None, "small"])
def test_every_row_of_every_table_is_a_valid_spec(path, scale):
    table = ablate.load_table(path, scale)
    presets = set(cliport.list_presets())
    for row in table.rows:
        assert row.preset in presets, f"{path.name}: {row.label}: unknown preset {row.preset}"
        cliport.validate(cliport.load_spec(row.preset, table.overrides + row.overrides))
    if scale == "small":
        # Small scales run on a CPU: random-init (offline) encoders and a handful of steps.
        assert table.train["steps"] <= 50 and table.eval["val_episodes"] <= 5
        for row in table.rows:
            resolved = json.dumps(cliport.load_spec(row.preset, table.overrides + row.overrides))
            assert '"openai"' not in resolved and "IMAGENET1K" not in resolved.upper()


def test_small_scales_use_tasks_the_simulator_has():
    from cliport import envs

    have = set(envs.list_tasks())
    for name in ("table1_language.yaml", "ablations.yaml"):
        table = ablate.load_table(ROOT / "ablations" / name, "small")
        assert set(table.tasks) <= have, name


def test_bad_table_files_name_the_field(tmp_path):
    good = {"rows": [{"preset": "transporter"}], "tasks": [TASK], "demos": [1], "train": {"steps": 2}}
    cases = [
        ({**good, "tablez": 1}, "top level: unknown field"),
        ({**good, "rows": [{"preset": "transporter", "overides": []}]}, r"rows\[0\]: unknown field"),
        ({**good, "train": {}}, "train.steps: missing"),
        ({**good, "demos": [0]}, "demos: expected positive"),
        ({k: v for k, v in good.items() if k != "tasks"}, "tasks: missing"),
    ]
    for i, (node, message) in enumerate(cases):
        path = tmp_path / f"t{i}.yaml"
        path.write_text(yaml.safe_dump(node))
        with pytest.raises(ablate.TableError, match=message) as err:
            ablate.load_table(path)
        assert str(path) in str(err.value)
    path = tmp_path / "ok.yaml"
    path.write_text(yaml.safe_dump(good))
    with pytest.raises(ablate.TableError, match="no scale 'huge'"):
        ablate.load_table(path, "huge")


def test_tables_are_laid_out_like_the_papers(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump({
        "title": "T", "rows": [{"label": "A", "preset": "transporter"}, {"label": "B", "preset": "cliport"}],
        "tasks": ["x-seen-colors", "x-unseen-colors"], "demos": [1, 10], "seeds": [0, 1], "train": {"steps": 1}}))
    table = ablate.load_table(path)
    cells = [{"row": r, "task": t, "demos": d, "seed": s, "status": "done", "test": 10.0 * s + d + (t == "x-unseen-colors"),
              "val": 0.0, "best_step": 1}
             for r in "AB" for t in table.tasks for d in table.demos for s in (0, 1)]
    md = ablate.markdown_table(table, cells)
    assert "| Method | x-seen-colors (1) | (10) | x-unseen-colors (1) | (10) |" in md
    assert "| A | 6.0 ± 5.0 | 15.0 ± 5.0 | 7.0 ± 5.0 | 16.0 ± 5.0 |" in md
    rows = list(csv.reader(ablate.csv_table(table, cells).splitlines()))
    assert rows[0] == ["method", "x-seen-colors", "x-seen-colors", "x-unseen-colors", "x-unseen-colors"]
    assert rows[1] == ["demos", "1", "10", "1", "10"]
    assert rows[2] == ["A", "6.00", "15.00", "7.00", "16.00"]
    assert rows[4] == ["A (std)", "5.00", "5.00", "5.00", "5.00"]
    ablate.average_plot(table, cells, tmp_path / "avg.png")
    assert (tmp_path / "avg.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.slow
def test_runner_goes_through_the_four_phases_and_resumes(tmp_path):
    table_file = tmp_path / "tiny.yaml"
    table_file.write_text(yaml.safe_dump({
        "name": "tiny", "title": "tiny table",
        "rows": [{"label": "Transporter", "preset": "transporter"}],
        "tasks": [TASK, "no-such-task"], "demos": [1], "seeds": [0],
        "train": {"steps": 2, "batch_size": 1, "save_steps": [1, 2]},
        "eval": {"val_episodes": 1, "test_episodes": 1},
        "data": {"train": 1, "val": 1, "test": 1},
        "overrides": TINY_TRANSPORTER,
    }))
    out = tmp_path / "out"
    rc = ablate.main([str(table_file), "--out", str(out), "--no-progress"])
    assert rc == 1  # the unavailable task's cell failed, and says why
    cells = json.loads((out / "cells.json").read_text())["cells"]
    done = [c for c in cells if c["status"] == "done"]
    failed = [c for c in cells if c["status"] == "failed"]
    assert len(done) == 1 and len(failed) == 1
    assert "task not available" in failed[0]["error"] and "no-such-task" in failed[0]["error"]

    run = out / done[0]["run"]
    # Phase 1: the demos were generated; phase 2: trained; phases 3-4: val all, test best.
    from cliport import data

    for split in ("train", "val", "test"):
        assert len(data.seeds(out / "data", TASK, split)) == 1
    assert (run / "checkpoints" / "step-0000002").is_dir()
    val = json.loads(ev.summary_path(run, TASK, "val").read_text())
    test = json.loads(ev.summary_path(run, TASK, "test").read_text())
    assert set(val["scores"]) == {"1", "2"}
    assert test["selected"]["step"] == val["best"]["step"] == done[0]["best_step"]
    score = test["selected"]["score"]
    assert done[0]["test"] == score

    md = (out / "table.md").read_text()
    assert f"| Transporter | {score:.1f} | n/a |" in md
    assert "task not available" in md
    rows = list(csv.reader((out / "table.csv").read_text().splitlines()))
    assert rows[2] == ["Transporter", f"{score:.2f}", ""]
    assert (out / "average.png").read_bytes()[:4] == b"\x89PNG"

    # Resume: the finished cell is skipped (nothing retrained or re-evaluated).
    stamp = {p: p.stat().st_mtime_ns for p in [ev.summary_path(run, TASK, "test"), run / "metrics.jsonl"]}
    table = ablate.load_table(table_file)
    again = ablate.run_table(table, out, progress=False)
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    assert [c for c in again if c["status"] == "done"][0]["test"] == score
