"""Ablation tables: the shipped table files, and the runner end to end at tiny scale."""
from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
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


def _scales(path):
    return [None] + list(yaml.safe_load(path.read_text()).get("scales") or {})


@pytest.mark.parametrize("path,scale", [(p, s) for p in TABLES for s in _scales(p)],
                         ids=[f"{p.stem}-{s or 'paper'}" for p in TABLES for s in _scales(p)])
def test_every_row_of_every_table_is_a_valid_spec(path, scale):
    table = ablate.load_table(path, scale)
    presets = set(cliport.list_presets())
    for row in table.rows:
        assert row.preset in presets, f"{path.name}: {row.label}: unknown preset {row.preset}"
        cliport.validate(cliport.load_spec(row.preset, ablate.cell_overrides(table, row)))
        # Every row of every scale finds the paper's numbers of its columns.
        for task in table.tasks:
            if table.row_has(row, task) and any(d in (1, 10, 100, 1000) for d in table.demos):
                assert any(table.paper_score(row, task, d) is not None for d in table.demos), (row.label, task)
    if scale in ("smoke", "cpu"):
        # These scales run on a CPU, offline: random-init encoders (where a row would use pretrained
        # ones, its if_no_pretrained fallback) and a few hundred steps at most.
        assert table.train["steps"] <= 200 and table.eval["val_episodes"] <= 20
        assert table.description, "a CPU scale says what its numbers are"
        table.without_pretrained = {r.label: "offline" for r in table.rows if r.if_no_pretrained is not None}
        for row in table.rows:
            resolved = json.dumps(cliport.load_spec(row.preset, ablate.cell_overrides(table, row)))
            assert '"openai"' not in resolved and "IMAGENET1K" not in resolved.upper()
    if scale == "smoke":
        assert "near 0 are expected" in table.description


def test_cpu_scales_use_tasks_the_simulator_has():
    from cliport import envs

    have = set(envs.list_tasks())
    for path in TABLES:
        for scale in _scales(path):
            if scale is not None:
                table = ablate.load_table(path, scale)
                assert set(table.tasks) <= have, (path.name, scale)


def test_scale_names_small_is_an_alias_of_smoke_and_paper_is_the_top_level():
    path = ROOT / "ablations" / "demo_conditioned.yaml"
    small, smoke = ablate.load_table(path, "small"), ablate.load_table(path, "smoke")
    assert small.scale == "smoke" and small.tasks == smoke.tasks and small.train == smoke.train
    assert "now called 'smoke'" in small.scale_note and smoke.scale_note is None
    paper, top = ablate.load_table(path, "paper"), ablate.load_table(path)
    assert paper.scale == "paper" and paper.tasks == top.tasks and paper.train == top.train
    cpu = ablate.load_table(path, "cpu")
    assert cpu.recipe == "cpu" and cpu.split == "test" and cpu.eval["test_episodes"] >= 50
    assert cpu.eval["val_episodes"] >= 20 and cpu.eval["workers"] >= 2
    from cliport.quickstart import CPU_RECIPE

    assert ablate.cell_overrides(cpu, cpu.rows[0])[:len(CPU_RECIPE)] == CPU_RECIPE
    with pytest.raises(ablate.TableError, match=r"no scale 'huge' \(have smoke, cpu, gpu, paper\)"):
        ablate.load_table(path, "huge")


# ----------------------------------------------------------------------------- the paper's numbers


def _tex_rows(tex: str, label: str) -> list[tuple[str, list[float | None]]]:
    """The numeric rows (name, values) of the tabular of the table labelled ``label`` in the paper."""
    import re

    stop = tex.rindex(r"\end{tabular}", 0, tex.index(r"\label{" + label + "}"))
    body = tex[tex.rindex(r"\begin{tabular}{", 0, stop):stop]
    rows = []
    for line in body.split("\\\\"):
        cells = [re.sub(r"\\(textbf|textit)\{|[{}]", "", c).strip() for c in line.split("&")]
        name = re.sub(r"\\(midrule|toprule|bottomrule)|\\rowcolor\[rgb\][0-9.,]*", "", cells[0]).strip()
        if len(cells) < 5 or not name or "cmidrule" in name or "Method" in name:
            continue
        try:
            rows.append((name, [None if v in ("–", "-") else float(v) for v in cells[1:]]))
        except ValueError:
            continue
    return rows


#: Each table file -> the label of its table in the paper, and its column blocks as printed there.
PAPER_LAYOUT = {
    "table1_language.yaml": ("table:lang-cond", [
        ["packing-boxes-pairs-seen-colors", "packing-boxes-pairs-unseen-colors", "packing-seen-google-objects-seq",
         "packing-unseen-google-objects-seq", "packing-seen-google-objects-group",
         "packing-unseen-google-objects-group"],
        ["stack-block-pyramid-seq-seen-colors", "stack-block-pyramid-seq-unseen-colors",
         "separating-piles-seen-colors", "separating-piles-unseen-colors", "towers-of-hanoi-seq-seen-colors",
         "towers-of-hanoi-seq-unseen-colors"],
        ["align-rope", "packing-shapes", "assembling-kits-seq-seen-colors", "assembling-kits-seq-unseen-colors",
         "put-block-in-bowl-seen-colors", "put-block-in-bowl-unseen-colors"]]),
    "ablations.yaml": ("table:ablation_results", [
        ["stack-block-pyramid-seq-seen-colors", "stack-block-pyramid-seq-unseen-colors",
         "packing-seen-google-objects-seq", "packing-unseen-google-objects-seq"]]),
    "demo_conditioned.yaml": ("table:demo_conditioned_tasks", [
        ["block-insertion", "place-red-in-green", "towers-of-hanoi", "align-box-corner", "stack-block-pyramid"],
        ["palletizing-boxes", "assembling-kits", "packing-boxes", "manipulating-rope", "sweeping-piles"]]),
}
PAPER_TEX = ROOT.parent / "shared" / "paper" / "cliport-paper.tex"


@pytest.mark.parametrize("name", sorted(PAPER_LAYOUT))
def test_every_table_carries_the_papers_number_for_every_cell(name):
    table = ablate.load_table(ROOT / "ablations" / name)
    assert table.demos == [1, 10, 100, 1000]
    missing = [(r.label, t, d) for r in table.rows for t in table.tasks if table.row_has(r, t)
               for d in table.demos if table.paper_score(r, t, d) is None]
    assert not missing, missing
    extra = [(label, t) for label, per_task in table.paper.items() for t in per_task
             if not table.row_has(next(r for r in table.rows if r.label == label), t)]
    assert not extra, f"paper scores for cells the table does not define: {extra}"


def test_paper_numbers_spot_checks():
    demo = ablate.load_table(ROOT / "ablations" / "demo_conditioned.yaml")
    transporter = demo.rows[0]
    assert [demo.paper_score(transporter, "block-insertion", d) for d in demo.demos] == [97.0, 100, 100, 100]
    assert demo.paper_score(transporter, "align-box-corner", 10) == 85.0
    assert demo.paper_score(demo.rows[3], "sweeping-piles", 1) == 6.5
    t1 = ablate.load_table(ROOT / "ablations" / "table1_language.yaml")
    rows = {r.label: r for r in t1.rows}
    assert t1.paper_score(rows["Transporter-only"], "put-block-in-bowl-seen-colors", 10) == 33.3
    assert t1.paper_score(rows["CLIPort (single)"], "towers-of-hanoi-seq-seen-colors", 1000) == 100
    assert t1.paper_score(rows["CLIPort (multi-attr)"], "put-block-in-bowl-unseen-colors", 100) == 66.5
    assert t1.paper_score(rows["CLIPort (multi-attr)"], "put-block-in-bowl-seen-colors", 100) is None
    abl = ablate.load_table(ROOT / "ablations" / "ablations.yaml")
    rows = {r.label: r for r in abl.rows}
    assert abl.paper_score(rows["One-Stream Language Transporter"], "packing-seen-google-objects-seq", 1000) == 0.2
    assert abl.paper_score(rows["Two-Stream CLIP-Transporter (ours)"], "stack-block-pyramid-seq-seen-colors",
                           10) == 64.7


@pytest.mark.skipif(not PAPER_TEX.is_file(), reason="the paper's source is not beside the repository")
@pytest.mark.parametrize("name", sorted(PAPER_LAYOUT))
def test_paper_numbers_are_the_papers_tex(name):
    """Every transcribed number against the paper's LaTeX source, cell by cell."""
    label, blocks = PAPER_LAYOUT[name]
    table = ablate.load_table(ROOT / "ablations" / name)
    rows = _tex_rows(PAPER_TEX.read_text(), label)
    assert len(rows) == len(table.rows) * len(blocks)
    for b, tasks in enumerate(blocks):
        for i, row in enumerate(table.rows):
            values = rows[b * len(table.rows) + i][1]
            assert len(values) == 4 * len(tasks)
            for j, task in enumerate(tasks):
                for k, d in enumerate(table.demos):
                    assert table.paper_score(row, task, d) == values[4 * j + k], (row.label, task, d)


def test_bad_paper_blocks_name_the_field(tmp_path):
    good = {"rows": [{"label": "A", "preset": "transporter"}], "tasks": [TASK], "demos": [1], "train": {"steps": 2}}
    cases = [
        ({"demos": [1, 10], "scores": {"B": {TASK: [1, 2]}}}, r"paper.scores.B: no row has this label"),
        ({"demos": [1, 10], "scores": {"A": {"x-task": [1, 2]}}}, r"paper.scores.A.x-task: not a task"),
        ({"demos": [1, 10], "scores": {"A": {TASK: [1]}}}, r"paper.scores.A.%s: expected 2 scores" % TASK),
        ({"demos": [1], "scores": {"A": {TASK: [101]}}}, r"scores are percentages"),
        ({"demos": [1], "scores": {"A": {TASK: [1]}}, "source": 1}, r"paper: unknown field"),
    ]
    for i, (paper, message) in enumerate(cases):
        path = tmp_path / f"p{i}.yaml"
        path.write_text(yaml.safe_dump({**good, "paper": paper}))
        with pytest.raises(ablate.TableError, match=message) as err:
            ablate.load_table(path)
        assert str(path) in str(err.value)
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump({**good, "recipe": "gpu"}))
    with pytest.raises(ablate.TableError, match="recipe: unknown recipe 'gpu'"):
        ablate.load_table(path)


def test_bad_table_files_name_the_field(tmp_path):
    good = {"rows": [{"preset": "transporter"}], "tasks": [TASK], "demos": [1], "train": {"steps": 2}}
    cases = [
        ({**good, "tablez": 1}, "top level: unknown field"),
        ({**good, "rows": [{"preset": "transporter", "overides": []}]}, r"rows\[0\]: unknown field"),
        ({**good, "train": {}}, "train.steps: missing"),
        ({**good, "demos": [0]}, "demos: expected positive"),
        ({k: v for k, v in good.items() if k != "tasks"}, "tasks: missing"),
        ({**good, "data": {"renderer": "opengl"}}, "data.renderer: expected one of auto, egl, tiny"),
        ({**good, "train": {"steps": 2, "lr": "fast"}}, "train.lr: expected a positive learning rate"),
        ({**good, "rows": [{"preset": "transporter", "train": {"lr": 0}}]}, r"rows\[0\].train.lr: expected a positive"),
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


def _cell(row, task, demos, seed, scores, key="test"):
    return {"row": row, "task": task, "demos": demos, "seed": seed, "status": "done", "best_step": 1,
            "val": 0.0, "test": float(np.mean(scores)), "scores": {"val": [0.0], "test": list(scores)}}


def test_every_cell_prints_ours_with_its_interval_the_paper_and_the_difference(tmp_path):
    path = tmp_path / "t.yaml"
    path.write_text(yaml.safe_dump({
        "title": "T", "rows": [{"label": "A", "preset": "transporter"}, {"label": "B", "preset": "cliport"}],
        "tasks": ["x-seen-colors", "x-unseen-colors"], "demos": [1, 10], "seeds": [0, 1, 2], "train": {"steps": 1},
        "paper": {"demos": [1, 10], "scores": {"A": {"x-seen-colors": [40, 95.5]}}}}))
    table = ablate.load_table(path)
    binary = {0: [100.0] * 9 + [0.0], 1: [100.0] * 8 + [0.0] * 2, 2: [100.0] * 10}   # 27 of 30
    cells = [_cell("A", "x-seen-colors", 10, s, binary[s]) for s in (0, 1, 2)]
    cells += [_cell("A", "x-seen-colors", 1, 0, [50.0, 25.0, 0.0, 100.0])]         # partial credit
    cells += [{"row": "B", "task": "x-seen-colors", "demos": 1, "seed": 0, "status": "failed", "error": "E: boom"}]
    md = ablate.markdown_table(table, cells)
    # 27/30 successes: Wilson 95 % interval [74.4, 96.5]; the per-seed means 90, 80, 100 have s.d. 8.2.
    assert "| A | x-seen-colors | 10 | 90.0 | [74.4, 96.5] wilson | 30 | 3 | 8.2 | 95.5 | -5.5 |" in md
    line = next(x for x in md.splitlines() if x.startswith("| A | x-seen-colors | 1 |"))
    assert "bootstrap" in line and "| 4 | 1 |  | 40.0 | +3.8 |" in line   # one seed: no seed spread
    assert "| A | x-unseen-colors | 1 | not run |" in md and "| B | x-seen-colors | 1 | failed |" in md
    assert "Failed cells:" in md and "E: boom" in md
    assert "Machine: " in md and "scale `paper`" in md and "Wilson" in md
    # cells.csv: the same columns, the bounds as numbers.
    rows = list(csv.DictReader(ablate.cells_csv(table, cells).splitlines()))
    first = next(r for r in rows if r["task"] == "x-seen-colors" and r["demos"] == "10" and r["method"] == "A")
    assert (first["ours"], first["ci_low"], first["ci_high"], first["paper"], first["difference"]) == \
        ("90.0", "74.4", "96.5", "95.5", "-5.5")
    assert set(ablate.PRINTED) <= set(rows[0])
    # table.csv: the paper's layout, ours and the paper's.
    wide = list(csv.reader(ablate.csv_table(table, cells).splitlines()))
    assert wide[0] == ["method", "x-seen-colors", "x-seen-colors", "x-unseen-colors", "x-unseen-colors"]
    assert wide[2] == ["A", "43.75", "90.00", "", ""] and wide[4] == ["A (paper)", "40.0", "95.5", "", ""]
    ablate.average_plot(table, cells, tmp_path / "avg.png")
    assert (tmp_path / "avg.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_header_says_scale_recipe_episodes_machine_and_time(tmp_path):
    from cliport.machine import cpu_name

    table = ablate.load_table(ROOT / "ablations" / "demo_conditioned.yaml", "cpu")
    cells = [dict(_cell("Transporter", "block-insertion", 10, 0, [100.0] * 50),
                  seconds={"demos": 60.0, "train": 1200.0, "val": 300.0, "test": 240.0}, machines=["M1, 2 CPUs"])]
    md = ablate.markdown_table(table, cells)
    assert "scale `cpu`" in md and "Recipe: `cpu`, not the paper's numerics" in md
    assert "`pick.loss_reduction=sum`" in md and "50 test episodes" in md and "20 val episodes" in md
    assert "Paper: the paper's reported validation score after 201000 steps" in md
    assert "Machine: M1, 2 CPUs." in md
    assert "Time (wall, summed over the finished cells): 30 min" in md and "evaluation (val + test) 30 %" in md
    assert "| Transporter | block-insertion | 10 | 100.0 | [92.9, 100.0] wilson | 50 | 1 |  | 100.0 | +0.0 |" in md
    # Cells scored from one run folder (trained once, tested on a seen and an unseen task) share
    # its timing file, which holds both cells' phases: it is counted once, not once per cell.
    shared = [dict(cells[0], run="runs/A/x-n10-s0"), dict(cells[0], task="place-red-in-green", run="runs/A/x-n10-s0")]
    assert "Time (wall, summed over the finished cells): 30 min" in ablate.markdown_table(table, shared)
    apart = [dict(shared[0]), dict(shared[1], run="runs/A/y-n10-s0")]
    assert "Time (wall, summed over the finished cells): 60 min" in ablate.markdown_table(table, apart)
    # Each cell's val curve, with its test score and the paper's line.
    assert not ablate.curves_plot(table, [], tmp_path / "none.png") and not (tmp_path / "none.png").exists()
    cells[0]["val_curve"] = {"50": 40.0, "100": 85.0, "200": 95.0}
    assert ablate.curves_plot(table, cells, tmp_path / "curves.png")
    assert (tmp_path / "curves.png").read_bytes()[:4] == b"\x89PNG"
    smoke = ablate.markdown_table(ablate.load_table(ROOT / "ablations" / "demo_conditioned.yaml", "smoke"), [])
    assert "near 0 are expected" in smoke and cpu_name() in smoke
    assert "learning rate" not in md  # the paper's rate is not worth a word; another one is
    table.train["lr"] = 5e-4
    assert "Adam's learning rate 0.0005 (the paper's: 1e-4)" in ablate.markdown_table(table, cells)


def test_rows_without_their_pretrained_weights_fall_back_and_say_so(tmp_path, capsys):
    from cliport.encoders import WeightsNotFoundError

    table = ablate.load_table(ROOT / "ablations" / "table1_language.yaml", "cpu")
    cliport_row = next(r for r in table.rows if r.preset == "cliport")
    with_weights = ablate.cell_overrides(table, cliport_row)
    calls = []

    def offline(preset, overrides):
        calls.append(preset)
        raise WeightsNotFoundError("CLIP RN50-quickgelu weights 'openai' are not available: no network")

    assert ablate.check_pretrained(table, probe=offline) == {"CLIPort (single)": "CLIP RN50-quickgelu weights "
                                                                                "'openai' are not available"}
    assert calls == ["cliport"]  # only rows with a fallback are probed
    assert "trains with streams.semantic.vision.weights=null" in capsys.readouterr().err
    fallback = ablate.cell_overrides(table, cliport_row)
    assert fallback[:len(with_weights)] == with_weights and fallback[-1] == "streams.semantic.text.weights=null"
    run = ablate._run_dir(table, tmp_path, cliport_row, table.tasks[0], 10, 0)
    assert run.parent.name == "CLIPort__single_-no-pretrained"   # never mixed with pretrained runs
    md = ablate.markdown_table(table, [])
    assert "**CLIPort (single): without pretrained weights**" in md and "tests the architecture" in md
    # A report of finished folders (nothing to run, no probe) finds the fallback from the folder
    # name and names it relative to the output folder: a committed table names no machine path.
    (tmp_path / "out" / "runs" / run.parent.name).mkdir(parents=True)
    ablate.run_table(ablate.load_table(ROOT / "ablations" / "table1_language.yaml", "cpu"), tmp_path / "out", demos=[])
    md = (tmp_path / "out" / "table.md").read_text()
    assert "(as its run folders runs/CLIPort__single_-no-pretrained record;" in md and str(tmp_path) not in md
    # Where the weights load, the row keeps them.
    online = ablate.load_table(ROOT / "ablations" / "table1_language.yaml", "cpu")
    assert ablate.check_pretrained(online, probe=lambda preset, overrides: None) == {}
    assert ablate.cell_overrides(online, cliport_row) == with_weights
    assert "without pretrained" not in ablate.markdown_table(online, [])


def test_run_table_filters_columns_and_reports_the_rest(tmp_path):
    table = ablate.load_table(ROOT / "ablations" / "demo_conditioned.yaml", "cpu")
    with pytest.raises(ablate.TableError, match=r"--demos: 5 not in the table \(it has 10\)"):
        ablate.run_table(table, tmp_path / "out", demos=[5])
    with pytest.raises(ablate.TableError, match="--tasks: sweeping-piles not in the table"):
        ablate.run_table(table, tmp_path / "out", tasks=["sweeping-piles"])
    cells = ablate.run_table(table, tmp_path / "out", demos=[])   # run nothing: report what stands
    assert len(cells) == len(table.tasks) * len(table.demos) and {c["status"] for c in cells} == {"not run"}
    assert (tmp_path / "out" / "table.md").read_text().count("| not run |") == len(cells)


@pytest.mark.slow
def test_runner_goes_through_the_four_phases_and_resumes(tmp_path):
    table_file = tmp_path / "tiny.yaml"
    table_file.write_text(yaml.safe_dump({
        "name": "tiny", "title": "tiny table",
        "rows": [{"label": "Transporter", "preset": "transporter"}],
        "tasks": [TASK, "no-such-task"], "demos": [1], "seeds": [0],
        "train": {"steps": 2, "batch_size": 1, "save_steps": [1, 2]},
        "eval": {"val_episodes": 1, "test_episodes": 1},
        "data": {"train": 1, "val": 1, "test": 1, "renderer": "tiny"},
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
        # the table's renderer, not the test run's CLIPORT_RENDERER
        assert data.load_manifest(data.dataset_dir(out / "data", TASK, split))["renderer"] == "tiny"
    assert (run / "checkpoints" / "step-0000002").is_dir()
    val = json.loads(ev.summary_path(run, TASK, "val").read_text())
    test = json.loads(ev.summary_path(run, TASK, "test").read_text())
    assert set(val["scores"]) == {"1", "2"}
    assert test["selected"]["step"] == val["best"]["step"] == done[0]["best_step"]
    score = test["selected"]["score"]
    assert done[0]["test"] == score

    md = (out / "table.md").read_text()
    assert f"| Transporter | {TASK} | 1 | {score:.1f} | [" in md and "| 1 | 1 |" in md
    assert "| Transporter | no-such-task | 1 | failed |" in md and "task not available" in md
    assert "Renderer of the demos and evaluation scenes: tiny" in md
    rows = list(csv.reader((out / "table.csv").read_text().splitlines()))
    assert rows[2] == ["Transporter", f"{score:.2f}", ""]
    assert (out / "average.png").read_bytes()[:4] == b"\x89PNG"
    # Each phase's wall seconds are kept in the run folder and reported.
    seconds = json.loads((run / ablate.TIMING_FILE).read_text())
    assert set(seconds) == {"demos", "train", "val", "test", "machines"} and seconds["train"] > 0
    assert done[0]["scores"]["test"] == [score] and "Time (wall" in md

    # Resume: the finished cell is skipped (nothing retrained or re-evaluated).
    stamp = {p: p.stat().st_mtime_ns for p in [ev.summary_path(run, TASK, "test"), run / "metrics.jsonl"]}
    table = ablate.load_table(table_file)
    again = ablate.run_table(table, out, progress=False)
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp
    assert [c for c in again if c["status"] == "done"][0]["test"] == score


def test_paper_reference_reads_the_cell_from_a_table_file_and_is_drawn(tmp_path):
    from cliport.learning import paper_reference, plot_curves

    table = ROOT / "ablations" / "demo_conditioned.yaml"
    ref = paper_reference(table, "transporter", "packing-boxes", 10)
    assert ref == {"paper": 96.0, "paper_steps": 201000, "paper_row": "Transporter",
                   "paper_table": "demo_conditioned"}
    assert paper_reference(table, "transporter", "block-insertion", 1)["paper"] == 97.0
    assert paper_reference(table, "cliport_nolang", "towers-of-hanoi", 10)["paper"] == 99.0
    assert paper_reference(table, "transporter", "sweeping-piles", 10, row="Transporter (multi)")["paper"] == 97.0
    assert paper_reference(table, "transporter", "put-block-in-bowl-seen-colors", 10) is None  # not in this table
    assert paper_reference(table, "transporter", "block-insertion", 3) is None  # no such demo count
    with pytest.raises(ablate.TableError, match=r"demo_conditioned\.yaml: no row labelled 'Nope'"):
        paper_reference(table, "transporter", "block-insertion", 10, row="Nope")
    # A record that carries the reference gets the paper's point drawn beside the curve.
    records = [{"label": "transporter n=10", "demos": 10, "split": "val", "episodes": 10, "step": s,
                "score": v, "ci95": [max(0.0, v - 20), min(100.0, v + 20)]} for s, v in [(0, 0.0), (200, 40.0)]]
    plain = plot_curves([records], tmp_path / "plain.png")
    drawn = plot_curves([[{**r, **ref} for r in records]], tmp_path / "paper.png")
    import imageio.v3 as iio

    a, b = iio.imread(plain), iio.imread(drawn)
    assert a.shape == b.shape
    # Ours reaches 40 at most: the paper's 96 adds ink in the top band of the axes that ours leaves empty.
    top = slice(int(a.shape[0] * 0.1), int(a.shape[0] * 0.25))
    assert (b[top] != a[top]).any(axis=-1).sum() > 200
