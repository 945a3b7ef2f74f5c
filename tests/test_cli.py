"""The ``cliport`` command as a new user meets it: fast help, one-line errors, a readable console."""
from __future__ import annotations

import json
import logging
import os
import subprocess
import sys
from pathlib import Path

import pytest

from cliport import cli

ROOT = Path(__file__).resolve().parent.parent
TASK = "put-block-in-bowl-seen-colors"


def _python(code: str, *args: str, timeout: int = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, cwd=ROOT,
                          env=env, timeout=timeout)


def test_train_help_and_argument_errors_do_not_import_torch():
    code = (
        "import sys\n"
        "from cliport.cli import main\n"
        "for argv in (['train', '--help'], ['train', '--preset', 'cliport']):\n"
        "    try:\n"
        "        main(argv)\n"
        "    except SystemExit as e:\n"
        "        print('exit', e.code)\n"
        "print('torch loaded:', 'torch' in sys.modules)\n"
    )
    res = _python(code)
    assert res.returncode == 0, res.stderr
    assert "--keep-optimizer" in res.stdout and "--demos" in res.stdout
    assert "exit 0" in res.stdout and "exit 2" in res.stdout
    assert "the following arguments are required" in res.stderr
    assert "torch loaded: False" in res.stdout


def _fake_command(argv):
    logging.getLogger("open_clip.factory").warning(
        "No pretrained weights loaded for model 'RN50-quickgelu'. Model initialized randomly.")
    logging.getLogger("open_clip.factory").warning("some other open_clip warning")
    return 0


def test_the_command_drops_open_clips_random_init_notice_only(monkeypatch, caplog):
    monkeypatch.setitem(cli.COMMANDS, "fake", ("test_cli:_fake_command", "test only"))
    logger = logging.getLogger("open_clip.factory")
    monkeypatch.setattr(logger, "filters", list(logger.filters))  # undone after the test
    with caplog.at_level(logging.WARNING):
        assert cli.main(["fake"]) == 0
    messages = [r.getMessage() for r in caplog.records]
    assert "some other open_clip warning" in messages
    assert not any("initialized randomly" in m for m in messages)


@pytest.mark.slow
def test_demos_console_holds_the_progress_bar_and_the_result_only(tmp_path):
    """No PyBullet or EGL banner on stdout or stderr: only tqdm's bar and the JSON report."""
    res = subprocess.run([sys.executable, "-m", "cliport", "demos", "--task", TASK, "--split", "val",
                          "--episodes", "1", "--data", str(tmp_path)], capture_output=True, text=True, cwd=ROOT,
                         env={**os.environ, "OMP_NUM_THREADS": "1"}, timeout=600)
    assert res.returncode == 0, res.stderr
    lines = res.stdout.strip().splitlines()
    assert len(lines) == 1 and json.loads(lines[0])["episodes"] == 1, res.stdout
    for banner in ("pybullet build time", "argv[0]", "EGL", "ven =", "GL_VENDOR", "Destroy"):
        assert banner not in res.stdout + res.stderr, (banner, res.stdout, res.stderr)
    assert f"{TASK}-val" in res.stderr  # the progress bar itself is still there


def test_misspelled_task_is_refused_before_any_attempt(tmp_path, capsys):
    from cliport.data.cli import demos_main

    rc = demos_main(["--task", "put-block-in-bowl-seen-color", "--split", "train", "--episodes", "2",
                     "--data", str(tmp_path), "--no-progress"])
    assert rc == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "did you mean 'put-block-in-bowl-seen-colors'" in err[0]
    assert list(tmp_path.iterdir()) == []  # nothing was attempted or written
