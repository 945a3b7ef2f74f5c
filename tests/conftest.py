import os
import sys

import pytest

# Tests never download anything: make every hub client fail fast instead of trying the network.
os.environ.setdefault("HF_HUB_OFFLINE", "1")
os.environ.setdefault("TRANSFORMERS_OFFLINE", "1")
# ... and no Ray usage report is sent from the tests' local Rays.
os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
# Environments built without a renderer draw with EGL where it loads (about 5x faster than the
# default TinyRenderer): scenes, physics and oracles do not depend on the renderer, and the tests
# about images name the renderer they check. The default itself is tested with the variable
# removed (test_observations.py, test_learning.py).
os.environ.setdefault("CLIPORT_RENDERER", "auto")


def pytest_collection_modifyitems(items):
    # A test that starts a local Ray is a Ray test wherever it lives (`make test` runs them apart,
    # in their own PID namespace: tests/isolated.sh).
    for item in items:
        if "local_ray" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.ray)
    # The slow tests first (stable within each group): pytest-xdist hands tests out in this
    # order, so the long ones start on both workers at once instead of one of them ending the
    # run alone on a long test collected late.
    items.sort(key=lambda item: item.get_closest_marker("slow") is None)


@pytest.fixture(autouse=True, scope="session")
def _torch_threads():
    try:
        import torch
    except ImportError:  # pragma: no cover
        yield
        return
    # Under pytest-xdist each worker gets one thread, so the workers do not oversubscribe the cores.
    threads = 1 if os.environ.get("PYTEST_XDIST_WORKER") else min(2, os.cpu_count() or 1)
    torch.set_num_threads(max(1, threads))
    yield


@pytest.fixture(autouse=True)
def _return_freed_memory():
    """After each test, give the memory its tensors freed back to the OS. Without it a worker
    keeps the resident size of its largest test (10.6 GB after the full-size preset tests), and
    the other worker's next large test was killed for memory (two workers share 24 GiB)."""
    yield
    import ctypes
    import gc

    gc.collect()
    try:
        ctypes.CDLL("libc.so.6").malloc_trim(0)
    except (OSError, AttributeError):  # pragma: no cover - not glibc
        pass


@pytest.fixture(scope="module")
def local_ray():
    """A local Ray with 2 CPUs for the tests of one module (skipped where Ray is not installed);
    its workers import the test helpers and the library from this process's path."""
    ray = pytest.importorskip("ray")
    started = not ray.is_initialized()
    if started:
        ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False, configure_logging=False,
                 object_store_memory=200 * 1024 * 1024,
                 runtime_env={"env_vars": {"PYTHONPATH": os.pathsep.join(p for p in sys.path if p and os.path.isdir(p)),
                                           "OMP_NUM_THREADS": "1"}})
    yield ray
    if started:
        ray.shutdown()
