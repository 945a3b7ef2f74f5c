import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from cliport.data.cli import demos_main
from cliport.data.demos import GenerationError, generate, seed_index, split_seed
from cliport.data.episode import read_episode
from cliport.data.manifest import load_manifest, verify_dataset

sys.path.insert(0, str(Path(__file__).parent))
from helpers import expected_successes, fake_env_factory, generate_and_kill  # noqa: E402

TASK = "fake-task"


def _gen(tmp_path, split="train", n=5, **kw):
    kw.setdefault("progress", False)
    return generate(TASK, split, n, tmp_path, env_factory=fake_env_factory, **kw)


def _arrays(folder):
    out = {}
    for e in load_manifest(folder)["episodes"]:
        ep = read_episode(folder / e["file"])
        out[e["seed"]] = (ep.color, ep.height, ep.pick_pose, ep.place_pose, ep.reward, ep.instructions)
    return out


def _same(a, b):
    assert sorted(a) == sorted(b)
    for s in a:
        for x, y in zip(a[s], b[s]):
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
            else:
                assert x == y


def test_seed_scheme_matches_paper_and_splits_are_disjoint():
    assert [split_seed("train", k) for k in range(4)] == [0, 2, 4, 6]
    assert [split_seed("val", k) for k in range(4)] == [1, 3, 5, 7]
    assert [split_seed("test", k) for k in range(3)] == [10001, 10003, 10005]
    train = {split_seed("train", k) for k in range(6000)}
    val = {split_seed("val", k) for k in range(5000)}
    test = {split_seed("test", k) for k in range(6000)}
    assert not (train & val) and not (val & test) and not (train & test)
    assert max(val) == 9999
    with pytest.raises(GenerationError, match="overlap the test seeds"):
        split_seed("val", 5000)
    for split in ("train", "val", "test"):
        assert all(seed_index(split, split_seed(split, k)) == k for k in range(50))
    with pytest.raises(ValueError):
        seed_index("train", 3)
    with pytest.raises(ValueError):
        seed_index("test", 9999)


def test_keeps_first_n_successes_and_records_failures(tmp_path):
    rep = _gen(tmp_path, "train", 6)
    want = expected_successes([split_seed("train", k) for k in range(40)])[:6]
    assert rep.seeds == want and rep.n_episodes == 6 and rep.n_new == 6
    m = load_manifest(rep.path)
    assert m["seeds"] == want and m["complete"] and m["task"] == TASK and m["split"] == "train"
    assert m["renderer"] == "fake" and m["camera_config"] == [{"name": "fake", "image_size": [12, 16]}]
    assert m["generator"]["version"] >= 1
    fails = [json.loads(line) for line in (rep.path / "failures.jsonl").read_text().splitlines()]
    failed = {f["seed"]: f["reason"] for f in fails}
    assert set(failed) == {s for s in range(0, want[-1], 2) if s not in want}
    assert "oracle returned no action" in failed[6]
    assert "total reward 0.500" in failed[4]
    assert verify_dataset(rep.path).ok
    ep = read_episode(rep.path / "episodes" / "seed-000002.npz")
    assert ep.n_steps == 1 + 2 % 3 + 1 and ep.total_reward >= 0.99
    assert ep.instructions[0] == "put block 0 of seed 2 in the bowl"
    # seed 2's episode is the same scene as a fresh env gives
    env = fake_env_factory(TASK, "train")
    obs, info = env.reset(seed=2)
    np.testing.assert_array_equal(ep.color[0], obs["color"])


def test_val_and_test_splits_use_their_seeds(tmp_path):
    val = _gen(tmp_path, "val", 3)
    test = _gen(tmp_path, "test", 3)
    assert all(s % 2 == 1 and s < 10000 for s in val.seeds)
    assert all(s > 10000 and s % 2 == 1 for s in test.seeds)
    assert val.path.name == f"{TASK}-val" and test.path.name == f"{TASK}-test"


def test_resume_after_interrupt_no_duplicates_no_loss(tmp_path, monkeypatch):
    clean = _gen(tmp_path / "clean", "train", 8)
    monkeypatch.setenv("FAKE_ENV_INTERRUPT_SEED", "12")
    with pytest.raises(KeyboardInterrupt):
        _gen(tmp_path / "run", "train", 8)
    monkeypatch.delenv("FAKE_ENV_INTERRUPT_SEED")
    folder = tmp_path / "run" / f"{TASK}-train"
    partial = load_manifest(folder)
    assert not partial["complete"] and partial["seeds"] == clean.seeds[: len(partial["seeds"])]
    assert 0 < len(partial["seeds"]) < 8
    # leftovers of a write killed half-way and a failure line cut short
    (folder / "episodes" / ".seed-000012.npz.999.tmp").write_bytes(b"PK\x03\x04half")
    with open(folder / "failures.jsonl", "a") as f:
        f.write('{"seed": 12, "rea')
    assert not verify_dataset(folder).ok  # incomplete, with a temporary file
    rep = _gen(tmp_path / "run", "train", 8)  # the same command continues
    assert rep.seeds == clean.seeds
    assert len(rep.attempted) == len(set(rep.attempted))
    assert not set(rep.attempted) & set(partial["seeds"])  # finished episodes are not redone
    assert not list((folder / "episodes").glob(".*"))
    _same(_arrays(folder), _arrays(clean.path))
    assert verify_dataset(folder).ok
    failures = [json.loads(line) for line in (folder / "failures.jsonl").read_text().splitlines()]
    assert len({f["seed"] for f in failures}) == len(failures)
    again = _gen(tmp_path / "run", "train", 8)
    assert again.n_attempts == 0 and again.seeds == clean.seeds
    more = _gen(tmp_path / "run", "train", 10)
    assert more.seeds[:8] == clean.seeds and more.n_new == 2


def test_resume_rejects_changed_options(tmp_path):
    _gen(tmp_path, "train", 2)
    with pytest.raises(GenerationError, match="env_options"):
        _gen(tmp_path, "train", 3, env_options={"step_delay": 0.0})
    with pytest.raises(GenerationError, match="already holds a complete dataset of 2"):
        _gen(tmp_path, "train", 1)


def test_one_generator_per_folder(tmp_path):
    from cliport.data.demos import lock_folder

    folder = tmp_path / f"{TASK}-train"
    folder.mkdir()
    held = lock_folder(folder)
    try:
        with pytest.raises(GenerationError, match="another demo generation"):
            _gen(tmp_path, "train", 2)
    finally:
        held.close()
    assert _gen(tmp_path, "train", 2).n_episodes == 2


def test_oracle_that_keeps_failing_stops_with_error(tmp_path):
    with pytest.raises(GenerationError, match="5 consecutive") as e:
        _gen(tmp_path, "train", 3, env_options={"fail_all": True}, max_consecutive_failures=5)
    assert "failures.jsonl" in str(e.value)
    lines = (tmp_path / f"{TASK}-train" / "failures.jsonl").read_text().splitlines()
    assert len(lines) == 5
    with pytest.raises(GenerationError, match="4 in total"):
        _gen(tmp_path / "b", "train", 30, max_failures=4)


def test_simulator_exception_is_a_recorded_failure(tmp_path):
    rep = _gen(tmp_path, "train", 3, env_options={"crash_seed": 2})
    assert 2 not in rep.seeds
    fails = [json.loads(line) for line in (rep.path / "failures.jsonl").read_text().splitlines()]
    assert any(f["seed"] == 2 and "simulated crash" in f["reason"] for f in fails)


def test_cameras_stored_only_when_asked(tmp_path):
    plain = _gen(tmp_path / "a", "train", 2)
    ep = read_episode(plain.path / "episodes" / f"seed-{plain.seeds[0]:06d}.npz")
    assert ep.camera_color is None
    cams = _gen(tmp_path / "b", "train", 2, cameras=True, env_options={"cameras": True})
    ep = read_episode(cams.path / "episodes" / f"seed-{cams.seeds[0]:06d}.npz")
    assert ep.camera_color.shape == (ep.n_steps, 3, 12, 16, 3) and ep.camera_depth.dtype == np.float32
    assert load_manifest(cams.path)["cameras_stored"] is True


def test_cli_generates_and_resumes(tmp_path, capsys):
    args = ["--task", TASK, "--split", "val", "--episodes", "3", "--data", str(tmp_path), "--no-progress",
            "--env-factory", "helpers:fake_env_factory"]
    assert demos_main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["episodes"] == 3 and out["new"] == 3
    assert demos_main(args) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["attempts"] == 0
    bad = ["--task", TASK, "--split", "train", "--episodes", "2", "--data", str(tmp_path / "x"), "--no-progress",
           "--env-factory", "helpers:fake_env_factory", "--env-option", "fail_all=true",
           "--max-consecutive-failures", "3"]
    assert demos_main(bad) == 1
    assert "3 consecutive" in capsys.readouterr().err


@pytest.mark.slow
def test_worker_count_does_not_change_the_saved_set(tmp_path):
    one = _gen(tmp_path / "w1", "train", 9, workers=1)
    two = _gen(tmp_path / "w2", "train", 9, workers=2)
    assert one.seeds == two.seeds
    assert len(two.attempted) == len(set(two.attempted))  # no seed drawn twice
    _same(_arrays(one.path), _arrays(two.path))
    names = sorted(p.name for p in (two.path / "episodes").iterdir())
    assert names == [f"seed-{s:06d}.npz" for s in one.seeds]  # extras past the n-th removed
    assert verify_dataset(two.path).ok


@pytest.mark.slow
def test_resume_after_sigkill_of_parallel_run(tmp_path):
    clean = _gen(tmp_path / "clean", "train", 10)
    run = tmp_path / "run"
    rc, err = generate_and_kill(run, 10, at=3)
    assert rc != 0, f"the run finished before it could be killed: {err}"
    ep_dir = run / "fake-task-train" / "episodes"
    folder = run / "fake-task-train"
    done_before = set(int(p.name[5:11]) for p in ep_dir.glob("seed-*.npz"))
    rep = _gen(run, "train", 10, workers=2)
    assert rep.seeds == clean.seeds
    assert not set(rep.attempted) & done_before
    _same(_arrays(folder), _arrays(clean.path))
    assert verify_dataset(folder).ok


def test_a_killed_parallel_driver_leaves_no_notice_behind(tmp_path):
    """kill -9 of `demos --workers 2`'s driver alone: its workers stop and the resource tracker
    cleans up the pool's semaphores without printing "leaked semaphore objects"."""
    rc, err = generate_and_kill(tmp_path / "run", 10, at=2, driver_only=True)
    assert rc == -9, err
    assert "leaked" not in err and "resource_tracker" not in err, err


def _children(pid: int) -> list[int]:
    """Live (not zombie) processes whose parent is ``pid``, from /proc."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            stat = (entry / "stat").read_text()
        except OSError:
            continue
        fields = stat[stat.rindex(")") + 2:].split()  # after "pid (comm) "
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(entry.name))
    return out


def _alive(pid: int) -> bool:
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat[stat.rindex(")") + 2:].split()[0] != "Z"


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_workers_die_with_a_killed_parent(tmp_path):
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from helpers import fake_env_factory;"
        "from cliport.data.demos import generate;"
        "generate('fake-task', 'train', 60, sys.argv[2], workers=2, env_factory=fake_env_factory,"
        " progress=False)"
    )
    run = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-c", script, str(Path(__file__).parent), str(run)],
                            start_new_session=True, env={**os.environ, "FAKE_ENV_STEP_DELAY": "0.2"})
    ep_dir = run / "fake-task-train" / "episodes"
    workers: list[int] = []
    try:
        for _ in range(1200):  # poll (bounded) until both workers run and one episode is written
            workers = [c for c in _children(proc.pid)
                       if b"multiprocessing" in Path(f"/proc/{c}/cmdline").read_bytes()]
            if len(workers) >= 2 and ep_dir.is_dir() and any(ep_dir.glob("seed-*.npz")):
                break
            if proc.poll() is not None:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the run ended before it could be killed"
        assert len(workers) >= 2, f"expected two workers, found {workers}"
        os.kill(proc.pid, signal.SIGKILL)  # the parent only, as `kill -9 PID` does
        proc.wait()
        for _ in range(200):  # bounded: the workers must be gone within about 10 s
            left = [w for w in workers if _alive(w)]
            if not left:
                break
            time.sleep(0.05)
        assert not left, f"worker processes {left} outlived their killed parent"
    finally:
        for w in workers:
            if _alive(w):
                os.kill(w, signal.SIGKILL)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    rep = _gen(run, "train", 6, workers=1)  # the folder resumes cleanly afterwards
    assert verify_dataset(rep.path).ok


def test_verify_catches_an_edited_episode_count(tmp_path):
    rep = _gen(tmp_path, "train", 3)
    path = rep.path / "manifest.json"
    m = json.loads(path.read_text())
    m["n_episodes"] = 2
    path.write_text(json.dumps(m))
    res = verify_dataset(rep.path)
    assert not res.ok
    assert any("field 'n_episodes' is 2 but the episode list holds 3" in p for p in res.problems)


def test_a_misspelled_task_fails_before_any_folder_or_attempt(tmp_path):
    with pytest.raises(ValueError, match="unknown task 'put-block-in-bowl-seen-color'; did you mean "
                                         "'put-block-in-bowl-seen-colors'"):
        generate("put-block-in-bowl-seen-color", "train", 2, tmp_path, progress=False)
    assert list(tmp_path.iterdir()) == []
