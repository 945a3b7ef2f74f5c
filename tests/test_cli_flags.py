"""One meaning per flag across the commands, an example at the end of every --help, and the old
flag spellings that still work (with a warning) for one release."""
from __future__ import annotations

import json
import re
import shlex

import pytest

from cliport import cli
from cliport.cli_util import FLAG_CONVENTIONS, add_output, command_parser

TASK = "fake-task"

# Every command and sub-command, as typed after `cliport`.
HELP_PATHS = [[name] for name in cli.COMMANDS if name != "convert"] + [
    ["convert", "original-checkpoint"], ["convert", "original-dataset"],
    ["show", "gallery"], ["data", "verify"], ["data", "info"],
]


def _help(path: list[str], capsys) -> str:
    with pytest.raises(SystemExit) as exc:
        cli.main(path + ["--help"])
    assert exc.value.code == 0
    return capsys.readouterr().out


@pytest.mark.parametrize("path", HELP_PATHS, ids=" ".join)
def test_every_help_ends_with_an_example_of_that_command(path, capsys):
    text = _help(path, capsys)
    head, sep, examples = text.rpartition("Example")
    assert sep, f"cliport {' '.join(path)} --help has no example"
    lines = [ln.strip() for ln in examples.splitlines()[1:] if ln.strip()]
    assert lines and all(ln.startswith("cliport " + " ".join(path[:1])) for ln in lines), lines
    for line in lines:  # each example parses: its flags are flags of the command
        words = shlex.split(line)[1:]
        assert words[: len(path)] == path or words[0] == path[0]
        flags = {w.split("=")[0] for w in words if w.startswith("--")}
        assert flags <= set(re.findall(r"--[a-z][a-z0-9-]*", head)), (line, flags)


@pytest.mark.parametrize("path", HELP_PATHS, ids=" ".join)
def test_data_and_out_mean_the_same_in_every_command(path, capsys):
    text = _help(path, capsys)
    if re.search(r"--data\b", text):
        assert "--data ROOT" in text, f"cliport {' '.join(path)}: --data is not a data root"
    for match in re.finditer(r"--out (\S+)\s+(.*)", text):
        assert "data root" not in match.group(2), f"cliport {' '.join(path)}: --out names a data root"
    assert "--n " not in text and "--n N" not in text  # counts are --demos or --episodes


def test_top_level_help_lists_the_flag_conventions_and_a_workflow(capsys):
    assert cli.main(["--help"]) == 0
    out = capsys.readouterr().out
    assert FLAG_CONVENTIONS in out
    assert "cliport demos" in out and "cliport train" in out and "cliport eval" in out


def test_deprecated_demos_flags_still_work_and_warn(tmp_path, capsys):
    from cliport.data.cli import demos_main

    old = ["--task", TASK, "--split", "val", "--n", "2", "--out", str(tmp_path / "old"), "--no-progress",
           "--env-factory", "helpers:fake_env_factory"]
    assert demos_main(old) == 0
    captured = capsys.readouterr()
    assert "--n is deprecated" in captured.err and "use --episodes" in captured.err
    assert "--out is deprecated" in captured.err and "use --data" in captured.err
    assert json.loads(captured.out.strip().splitlines()[-1])["episodes"] == 2
    assert (tmp_path / "old" / f"{TASK}-val" / "manifest.json").is_file()
    new = ["--task", TASK, "--split", "val", "--episodes", "2", "--data", str(tmp_path / "old"), "--no-progress",
           "--env-factory", "helpers:fake_env_factory"]
    assert demos_main(new) == 0  # the same dataset: nothing new to generate, no warning
    captured = capsys.readouterr()
    assert "deprecated" not in captured.err
    assert json.loads(captured.out.strip().splitlines()[-1])["new"] == 0
    # --n=2 spelling, and the required flag is satisfied by its old spelling
    assert demos_main(["--task", TASK, "--split", "val", "--n=2", "--out=" + str(tmp_path / "old"),
                       "--no-progress", "--env-factory", "helpers:fake_env_factory"]) == 0
    capsys.readouterr()
    with pytest.raises(SystemExit):
        demos_main(["--task", TASK, "--split", "val", "--data", str(tmp_path)])  # --episodes missing
    assert "--episodes" in capsys.readouterr().err


def test_deprecation_and_output_helpers_refuse_misuse():
    p = command_parser("cliport x", "x", ["cliport x --a 1"])
    p.add_argument("--a")
    with pytest.raises(ValueError, match="--b is not an option"):
        p.deprecate("--old", "--b")
    with pytest.raises(ValueError, match="still an option of its own"):
        p.deprecate("--a", "--a")
    with pytest.raises(ValueError, match="never names a data root"):
        add_output(p, "the data root to write")
    p.add_argument("words", nargs="*")
    p.deprecate("--old", "--a")
    args = p.parse_args(["--old", "5", "--", "--old"])  # after --, the old spelling is a word, not a flag
    assert (args.a, args.words) == ("5", ["--old"])


def test_data_info_names_its_seed_fields(tmp_path, capsys):
    """`data info` says which seeds it prints (it printed "seeds": [0, 6] for four episodes)."""
    import json

    from cliport.data import generate
    from cliport.data.cli import data_main
    from helpers import fake_env_factory

    generate("fake-task", "train", 4, tmp_path, env_factory=fake_env_factory, progress=False)
    folder = tmp_path / "fake-task-train"
    assert data_main(["info", str(folder)]) == 0
    info = json.loads(capsys.readouterr().out.strip().splitlines()[0])
    assert "seeds" not in info and info["n_episodes"] == 4
    manifest = json.loads((folder / "manifest.json").read_text())
    assert (info["first_seed"], info["last_seed"]) == (manifest["seeds"][0], manifest["seeds"][-1])


def test_demos_renderer_flag_is_recorded_and_must_agree_with_env_options(tmp_path, capsys):
    from cliport import data
    from cliport.data.cli import demos_main

    task = "place-red-in-green"
    assert demos_main(["--task", task, "--split", "val", "--episodes", "1", "--data", str(tmp_path),
                       "--renderer", "tiny", "--no-progress"]) == 0
    assert data.load_manifest(data.dataset_dir(tmp_path, task, "val"))["renderer"] == "tiny"
    capsys.readouterr()
    with pytest.raises(SystemExit):
        demos_main(["--task", task, "--split", "val", "--episodes", "1", "--data", str(tmp_path),
                    "--renderer", "egl", "--env-option", "renderer=tiny"])
    assert "--renderer egl and --env-option renderer=tiny disagree" in capsys.readouterr().err
