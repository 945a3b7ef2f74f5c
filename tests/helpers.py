"""Helpers shared by several test modules (plain functions and constants; fixtures live in
conftest.py). pytest puts this folder on ``sys.path``, so test modules ``import helpers``.

End-to-end set-up (test_train, test_eval, test_show, test_ablate, test_learning): ``e2e_data``
and ``e2e_run`` build one small dataset and one trained run per test session under pytest's base
temporary folder, reusing them when they already exist (demo generation and training both
resume).

The fake environment (test_data_demos, test_data_dataset, test_ray_backend): a small deterministic
stand-in for a cliport.envs environment.

Scene ``seed`` has ``1 + seed % 3`` oracle actions. Seeds with ``seed % 5 == 4`` end with a
total reward below the success threshold; seeds with ``seed % 7 == 6`` have an oracle that
gives up (returns None). Each scene draws one bright block whose pixel is the pick pixel.

Two environment variables simulate trouble without changing the generation options (so a
resumed run is the same command): ``FAKE_ENV_INTERRUPT_SEED`` raises KeyboardInterrupt (a
kill) when that seed is reset, ``FAKE_ENV_STEP_DELAY`` sleeps that many seconds per step.

This module stays light to import (no torch training stack at import time): the demo workers,
spawned processes and Ray actors, import it to rebuild ``fake_env_factory``.
"""
from __future__ import annotations

import contextlib
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from cliport.geometry import BOUNDS, PIXEL_SIZE

# ----------------------------------------------------------------------------- end to end

TASK = "put-block-in-bowl-seen-colors"
#: The cheapest real policy: the Transporter preset with 4 place rotations.
TINY_TRANSPORTER = ["place.n_rotations=4"]
#: CLIPort with random-init encoders (nothing to download) and 4 place rotations.
TINY_CLIPORT = ["streams.semantic.vision.weights=null", "streams.semantic.text.weights=null",
                "place.n_rotations=4"]
N_EPISODES = {"train": 2, "val": 2, "test": 2}


def _shared(base: Path) -> Path:
    # Under pytest-xdist every worker has its own base folder; share the parent instead.
    base = Path(base)
    return base.parent if os.environ.get("PYTEST_XDIST_WORKER") else base


@contextlib.contextmanager
def _locked(base: Path):
    """Serialise the set-up between xdist workers (POSIX file lock; no-op elsewhere)."""
    try:
        import fcntl
    except ImportError:  # pragma: no cover - not POSIX
        yield
        return
    with open(base / "cliport-e2e.lock", "w") as f:
        fcntl.flock(f, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f, fcntl.LOCK_UN)


def e2e_data(base: Path) -> Path:
    """A data root with 2 train, 2 val and 2 test episodes of TASK (generated once)."""
    from cliport import train  # noqa: F401  (first, before any simulator: see the torch._dynamo note in train.py)
    from cliport import data

    base = _shared(base)
    root = base / "cliport-e2e-data"
    with _locked(base):
        for split, n in N_EPISODES.items():
            data.generate(TASK, split, n, root, progress=False)
    return root


def e2e_run(base: Path) -> Path:
    """A transporter run trained 2 steps with checkpoints at steps 1 and 2 (trained once)."""
    from cliport import train as tr

    root = e2e_data(base)
    base = _shared(base)
    run = base / "cliport-e2e-run"
    with _locked(base):
        tr.train("transporter", TASK, 2, 2, run, overrides=TINY_TRANSPORTER, data_dir=root, seed=0,
                 save_steps=[1, 2], progress=False)
    return run


# ----------------------------------------------------------------------------- fake environment


class FakeEnv:
    def __init__(self, task: str, split: str, *, fail_all: bool = False, step_delay: float = 0.0,
                 crash_seed: int | None = None, interrupt_seed: int | None = None, cameras: bool = False):
        self.task, self.split = task, split
        self.fail_all = fail_all
        self.step_delay = step_delay or float(os.environ.get("FAKE_ENV_STEP_DELAY", "0"))
        self.crash_seed = crash_seed
        env_seed = os.environ.get("FAKE_ENV_INTERRUPT_SEED")
        self.interrupt_seed = interrupt_seed if env_seed is None else int(env_seed)
        self.cameras = cameras
        self.resets = 0
        self.camera_config = [{"name": "fake", "image_size": [12, 16]}]

    def _obs(self):
        color = np.zeros((320, 160, 3), np.uint8)
        height = np.zeros((320, 160), np.float32)
        u, v = self.block
        color[u - 3:u + 4, v - 3:v + 4] = (250, 40, 40)
        height[u - 3:u + 4, v - 3:v + 4] = 0.04 + 0.001 * self.t
        obs = {"color": color, "height": height}
        if self.cameras:
            obs["camera_color"] = np.full((3, 12, 16, 3), self.t, np.uint8)
            obs["camera_depth"] = np.full((3, 12, 16), 0.5 + self.t, np.float32)
        return obs

    def _info(self):
        done = self.t >= self.n_actions
        return {
            "lang_goal": "done placing blocks." if done else f"put block {self.t} of seed {self.seed} in the bowl",
            "score": self.total,
            "success": bool(done and not self.failing),
            "renderer": "fake",
            "max_steps": self.n_actions + 1,
            "objects": {7: (np.array(self.xyz), np.array([0.0, 0.0, 0.0, 1.0]), (0.04, 0.04, 0.04))},
        }

    def reset(self, seed: int | None = None, options=None):
        self.resets += 1
        if self.crash_seed is not None and seed == self.crash_seed:
            raise RuntimeError(f"simulated crash at seed {seed}")
        if self.interrupt_seed is not None and seed == self.interrupt_seed:
            raise KeyboardInterrupt(f"simulated kill at seed {seed}")
        self.seed = int(seed)
        self.rng = np.random.default_rng(self.seed)
        self.n_actions = 1 + self.seed % 3
        self.failing = self.fail_all or self.seed % 5 == 4
        self.gives_up = self.seed % 7 == 6
        self.t = 0
        self.total = 0.0
        self._place_block()
        return self._obs(), self._info()

    def _place_block(self):
        u = int(self.rng.integers(20, 300))
        v = int(self.rng.integers(20, 140))
        self.block = (u, v)
        self.xyz = (BOUNDS[0, 0] + v * PIXEL_SIZE, BOUNDS[1, 0] + u * PIXEL_SIZE, 0.02)

    def oracle_action(self):
        if self.gives_up and self.t == self.n_actions - 1:
            return None
        yaw = float(self.rng.uniform(-math.pi, math.pi))
        place = (float(self.rng.uniform(0.3, 0.7)), float(self.rng.uniform(-0.45, 0.45)), 0.03)
        return {"pick": np.array([*self.xyz, 0.0], np.float32), "place": np.array([*place, yaw], np.float32)}

    def step(self, action):
        if self.step_delay:
            time.sleep(self.step_delay)
        self.t += 1
        reward = (0.5 if self.failing else 1.0) / self.n_actions
        self.total += reward
        self._place_block()
        terminated = self.t >= self.n_actions
        return self._obs(), reward, terminated, False, self._info()

    def close(self):
        pass


def fake_env_factory(task: str, split: str, **options) -> FakeEnv:
    return FakeEnv(task, split, **options)


def generate_and_kill(run: Path, n: int, at: int, backend: str = "local", step_delay: float = 0.3,
                      driver_only: bool = False) -> tuple[int, str]:
    """Start generating ``n`` fake-task train episodes into ``run`` with two workers in a driver
    process of its own session, wait (bounded) until ``at`` episodes are written, then SIGKILL the
    session (the driver, its workers, its private Ray), or with ``driver_only`` the driver alone
    (its workers and multiprocessing's resource tracker then end by themselves). Returns the
    driver's exit code and the end of everything written to its stderr."""
    script = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from helpers import fake_env_factory;"
        "from cliport.data.demos import generate;"
        f"generate('fake-task', 'train', {n}, sys.argv[2], workers=2, env_factory=fake_env_factory,"
        f" progress=False, backend={backend!r})"
    )
    proc = subprocess.Popen([sys.executable, "-c", script, str(Path(__file__).parent), str(run)],
                            start_new_session=True, env={**os.environ, "FAKE_ENV_STEP_DELAY": str(step_delay)},
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    ep_dir = Path(run) / "fake-task-train" / "episodes"
    try:
        for _ in range(2400):  # bounded poll until enough episodes exist
            if ep_dir.is_dir() and len(list(ep_dir.glob("seed-*.npz"))) >= at:
                break
            if proc.poll() is not None:
                break
            time.sleep(0.05)
    finally:
        if proc.poll() is None:
            if driver_only:
                os.kill(proc.pid, signal.SIGKILL)
            else:
                os.killpg(proc.pid, signal.SIGKILL)
        try:
            _, err = proc.communicate(timeout=120)  # until the workers and the tracker let go of stderr
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            _, err = proc.communicate()
    return proc.returncode, err.decode(errors="replace")[-2000:]


def expected_successes(split_seeds):
    """Seeds the fake oracle solves, in order."""
    return [s for s in split_seeds if s % 5 != 4 and s % 7 != 6]
