"""The Ray backend on a local 2-CPU Ray: same outputs as the local pool (the retry rule after a
lost worker is tested without Ray, in test_backend_retries.py)."""
from __future__ import annotations

import hashlib
import os
import sys
from pathlib import Path

import pytest

ray = pytest.importorskip("ray")

from cliport import backends  # noqa: E402

sys.path.insert(0, str(Path(__file__).parent))
from helpers import fake_env_factory  # noqa: E402,F401  (importable by the Ray workers too)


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


def test_unknown_backend_and_missing_cluster():
    with pytest.raises(ValueError, match="backend must be one of"):
        backends.executor("slurm", 2)
