"""The Ray backend on a local 2-CPU Ray: the same outputs as the local pool (episodes, result
files, an ablation table), real lost workers (killed from outside, crashing inside) retried on
fresh actors, and generation resumed after its driver was killed. The retry rule's corner cases
are tested without Ray, in test_backend_retries.py.

These tests kill real processes; ``make test`` runs them in their own PID namespace where the
machine allows it (``tests/isolated.sh``), so nothing outside them can be signalled."""
from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import sys
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from cliport import backends  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from helpers import TASK, TINY_TRANSPORTER, fake_env_factory, generate_and_kill  # noqa: E402,F401  (importable by the Ray workers too)

pytestmark = pytest.mark.ray


_STATE = {}


def _init(tag):
    _STATE["tag"] = tag
    _STATE["pid"] = os.getpid()


def _work(x):
    if x == "boom":
        raise ValueError("the work failed: boom")
    return (_STATE["tag"], x * x, _STATE["pid"])


def test_executor_runs_initializer_once_per_worker_and_keeps_order(local_ray):
    with backends.executor("ray", 2, initializer=_init, initargs=("ready",)) as ex:
        out = list(ex.map(_work, range(6)))
        assert [o[1] for o in out] == [x * x for x in range(6)]
        assert {o[0] for o in out} == {"ready"}
        assert len({o[2] for o in out}) <= 2 and os.getpid() not in {o[2] for o in out}
        with pytest.raises(ValueError, match="boom"):
            ex.submit(_work, "boom").result()
        assert ex.retried == []  # an exception of the work is not a lost worker


def _digests(root: Path) -> dict[str, str]:
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*.npz"))}


def test_demos_on_ray_are_byte_identical_to_the_local_pool(local_ray, tmp_path):
    from cliport.data.demos import generate

    local = generate("fake-task", "train", 6, tmp_path / "local", workers=2, env_factory=fake_env_factory,
                     progress=False)
    remote = generate("fake-task", "train", 6, tmp_path / "ray", workers=2, env_factory=fake_env_factory,
                      progress=False, backend="ray")
    assert remote.seeds == local.seeds
    a, b = _digests(tmp_path / "local"), _digests(tmp_path / "ray")
    assert a and a == b
    # Resumable: asking for more continues the same folder on Ray.
    more = generate("fake-task", "train", 8, tmp_path / "ray", workers=2, env_factory=fake_env_factory,
                    progress=False, backend="ray")
    assert more.seeds[:6] == local.seeds and more.n_new == 2


def test_the_cli_flags(tmp_path, capsys):
    from cliport.data.cli import demos_main

    assert demos_main(["--task", "fake-task", "--split", "val", "--episodes", "3", "--data", str(tmp_path), "--workers", "2",
                       "--env-factory", "helpers:fake_env_factory", "--backend", "ray",
                       "--no-progress"]) == 0
    assert '"episodes": 3' in capsys.readouterr().out


def test_an_unknown_backend_is_refused():
    with pytest.raises(ValueError, match="backend must be one of"):
        backends.executor("slurm", 2)


# ----------------------------------------------------------------------------- lost workers


def _square(x):
    return x * x


def _stall_first_attempt(marks: str, name: str):
    """The first attempt records its pid and stalls (bounded, far past the test's kill); the
    retried attempt, on a fresh worker, returns at once."""
    pid_file = Path(marks) / f"{name}.pid"
    if not pid_file.exists():
        tmp = pid_file.with_suffix(".tmp")
        tmp.write_text(str(os.getpid()))
        os.replace(tmp, pid_file)
        for _ in range(12000):
            time.sleep(0.01)
        return ("never killed", os.getpid())
    return ("retried", os.getpid())


def _meet(marks: str, me: str, other: str):
    """Marks its arrival and waits (bounded) for the other task's: both arrive only when two
    workers run them at the same time."""
    (Path(marks) / f"{me}.here").touch()
    for _ in range(1200):
        if (Path(marks) / f"{other}.here").exists():
            return ("met", os.getpid())
        time.sleep(0.01)
    return ("alone", os.getpid())


def _wait_for(path: Path, what: str, steps: int = 2400) -> None:
    for _ in range(steps):  # bounded poll
        if path.exists():
            return
        time.sleep(0.05)
    raise AssertionError(f"{what}: {path} never appeared")


def test_a_worker_killed_mid_task_is_replaced_and_its_task_retried(local_ray, tmp_path):
    with backends.executor("ray", 2, max_retries=1) as ex:
        stalled = ex.submit(_stall_first_attempt, str(tmp_path), "a")
        _wait_for(tmp_path / "a.pid", "the stalling task never started")
        pid = int((tmp_path / "a.pid").read_text())
        others = [ex.submit(_square, i) for i in range(5)]
        os.kill(pid, signal.SIGKILL)  # what the OOM killer or a lost node does to a worker
        status, new_pid = stalled.result(timeout=300)
        assert status == "retried" and new_pid != pid
        assert [f.result(timeout=300) for f in others] == [i * i for i in range(5)]
        assert ex.retried == [f"_stall_first_attempt({str(tmp_path)!r}, 'a')"]
        # Two workers again, not one: two tasks that wait for each other both get through.
        met = [ex.submit(_meet, str(tmp_path), me, other) for me, other in (("x", "y"), ("y", "x"))]
        assert [f.result(timeout=300)[0] for f in met] == ["met", "met"]
        assert len({f.result()[1] for f in met} | {pid}) == 3


def _crash(x):
    if x == "crash":
        os._exit(7)  # the process dies inside the work, as a segfault would take it
    return x


def test_a_task_whose_worker_keeps_dying_fails_with_worker_lost_and_the_rest_finish(local_ray):
    with backends.executor("ray", 2, max_retries=1) as ex:
        bad = ex.submit(_crash, "crash")
        good = [ex.submit(_crash, i) for i in range(4)]
        with pytest.raises(backends.WorkerLost, match=r"_crash\('crash'\): its Ray worker died 2 times "
                                                      r"\(retry budget 1\)"):
            bad.result(timeout=300)
        assert [g.result(timeout=300) for g in good] == [0, 1, 2, 3]
        assert ex.retried == ["_crash('crash')"]


# ----------------------------------------------------------------------------- resuming after the driver


@pytest.mark.slow
def test_generation_on_ray_resumes_after_its_driver_is_killed(local_ray, tmp_path):
    from cliport.data.demos import generate
    from cliport.data.manifest import verify_dataset

    clean = generate("fake-task", "train", 10, tmp_path / "clean", workers=2, env_factory=fake_env_factory,
                     progress=False)
    # The driver starts its own private Ray; it and its Ray are killed together, half-way.
    run = tmp_path / "run"
    rc, err = generate_and_kill(run, 10, at=3, backend="ray")
    assert rc == -signal.SIGKILL, f"the driver ended before it was killed: {err}"
    ep_dir = run / "fake-task-train" / "episodes"
    done_before = {int(p.name[5:11]) for p in ep_dir.glob("seed-*.npz")}
    assert 3 <= len(done_before) < 10
    resumed = generate("fake-task", "train", 10, run, workers=2, env_factory=fake_env_factory, progress=False,
                       backend="ray")
    assert resumed.seeds == clean.seeds
    assert not set(resumed.attempted) & done_before  # finished episodes are kept, not redone
    assert _digests(run) == _digests(tmp_path / "clean")
    assert verify_dataset(run / "fake-task-train").ok


# ----------------------------------------------------------------------------- evaluation and ablation


def _results(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted((root / "eval").rglob("*.json"))}


@pytest.mark.slow
def test_an_ablation_table_runs_its_demos_and_evaluation_on_ray(local_ray, tmp_path):
    """Ray's demos and its evaluation result files (validation of every checkpoint, then the
    best on test) are the local pool's, byte for byte."""
    import yaml

    from cliport import ablate
    from cliport import data
    from cliport import evaluate as ev

    table_file = tmp_path / "tiny.yaml"
    table_file.write_text(yaml.safe_dump({
        "name": "tiny", "title": "tiny table",
        "rows": [{"label": "Transporter", "preset": "transporter"}],
        "tasks": [TASK], "demos": [1], "seeds": [0],
        "train": {"steps": 2, "batch_size": 1, "save_steps": [1, 2]},
        "eval": {"val_episodes": 2, "test_episodes": 2, "workers": 2},
        "data": {"train": 1, "val": 2, "test": 2, "workers": 2},
        "overrides": TINY_TRANSPORTER,
    }))
    out = tmp_path / "out"
    assert ablate.main([str(table_file), "--out", str(out), "--backend", "ray", "--no-progress"]) == 0
    cells = json.loads((out / "cells.json").read_text())["cells"]
    assert [c["status"] for c in cells] == ["done"]
    # The demos are the local pool's, byte for byte.
    for split, n in (("train", 1), ("val", 2), ("test", 2)):
        data.generate(TASK, split, n, tmp_path / "local-data", workers=2, progress=False)
        assert _digests(out / "data" / f"{TASK}-{split}") == _digests(tmp_path / "local-data" / f"{TASK}-{split}")
    # The result files are what the local pool writes for the same checkpoints.
    run = out / cells[0]["run"]
    copy = tmp_path / "local-run"
    shutil.copytree(run, copy, ignore=shutil.ignore_patterns("eval"))
    ev.evaluate(copy, TASK, "val", 2, "all", data_dir=out / "data", workers=2, progress=False)
    ev.evaluate(copy, TASK, "test", 2, "best", data_dir=out / "data", workers=2, progress=False)
    assert _results(copy) == _results(run)
    # the long-form table: method | task | demos | ours | interval | episodes | seeds | ...
    assert f"| Transporter | {TASK} | 1 | {cells[0]['test']:.1f} | [" in (out / "table.md").read_text()
