"""Where parallel work runs: a local process pool (the default) or a Ray cluster.

:func:`executor` returns a :class:`concurrent.futures.Executor` either way, so demo
generation, evaluation and ablation sweeps schedule their work the same way on both and write
the same files (the work functions, not the backend, decide what is written)::

    with backends.executor("ray", 8, initializer=init, initargs=(...), address="auto") as ex:
        futures = [ex.submit(work, item) for item in items]

Ray (``pip install cliport[ray]``): ``address=None`` starts a private local Ray with
``max_workers`` CPUs; ``"auto"`` or ``"ray://host:10001"`` joins an existing cluster. Each
worker is a Ray actor that runs ``initializer(*initargs)`` once, like a pool process. A task
whose actor dies (node lost, out of memory, killed) is retried on a fresh actor up to
``max_retries`` times and then fails with :class:`WorkerLost`, naming the task; exceptions
raised by the work itself are re-raised as they are (no retry: the work is deterministic).
Outputs go where the work functions write them, so on a multi-node cluster the output folder
must be on a file system every node sees.
"""
from __future__ import annotations

import concurrent.futures as cf
import contextlib
import multiprocessing
import os
import socket
import sys
import threading
from collections import deque
from typing import Any, Callable

from cliport.errors import CliportError

__all__ = ["BACKENDS", "executor", "RayExecutor", "WorkerLost", "BackendUnavailable", "add_arguments",
           "watches_parent"]

BACKENDS = ("local", "ray")


class BackendUnavailable(CliportError, RuntimeError):
    """The backend's package is not installed or the cluster cannot be reached."""


class WorkerLost(CliportError, RuntimeError):
    """A task's worker died more often than the retry budget allows."""


def watches_parent(backend: str) -> bool:
    """Whether workers should end with the driver process by watching its pid (local pools
    only: a Ray actor's parent is Ray's raylet, and Ray ends actors with their driver)."""
    return backend == "local"


def add_arguments(parser) -> None:
    """``--backend``, ``--address`` and ``--max-retries`` for a command's argparse parser."""
    parser.add_argument("--backend", choices=BACKENDS, default="local",
                        help="run workers in a local process pool (default) or on a Ray cluster")
    parser.add_argument("--address", default=None,
                        help="Ray cluster to join ('auto', 'ray://HOST:10001'); default: start a local Ray")
    parser.add_argument("--max-retries", type=int, default=2,
                        help="Ray: times a task is retried after its worker dies (default 2)")


@contextlib.contextmanager
def cancelling(futures):
    """Inside the block, an exception (a failed task, Ctrl-C) cancels every future of
    ``futures`` (a collection, read when it happens) that has not started, then propagates."""
    try:
        yield
    except BaseException:
        for fut in list(futures):
            fut.cancel()
        raise


#: The resource tracker's notice when a killed driver leaves its pool's semaphores behind.
_TRACKER_NOTICE = "ignore:resource_tracker:UserWarning"


def _quiet_resource_tracker() -> None:
    """A local pool's semaphores are registered with multiprocessing's resource tracker, which
    unlinks them when a driver is killed (kill -9: nothing in the driver can run) and says so
    ("There appear to be 5 leaked semaphore objects"). The tracker takes its warning options
    from this process when it starts: let it clean up without the notice."""
    import sys

    if _TRACKER_NOTICE not in sys.warnoptions:
        sys.warnoptions.append(_TRACKER_NOTICE)


def executor(backend: str, max_workers: int, *, initializer: Callable | None = None, initargs: tuple = (),
             mp_context=None, address: str | None = None, max_retries: int = 2,
             resources: dict | None = None) -> cf.Executor:
    """An executor for ``backend`` (``local`` or ``ray``) with ``max_workers`` workers."""
    if backend == "local":
        _quiet_resource_tracker()
        return cf.ProcessPoolExecutor(max_workers=max_workers, initializer=initializer, initargs=initargs,
                                      mp_context=mp_context or multiprocessing.get_context("spawn"))
    if backend == "ray":
        return RayExecutor(max_workers, initializer=initializer, initargs=initargs, address=address,
                           max_retries=max_retries, resources=resources)
    raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")


def _import_ray():
    try:
        import ray
    except ImportError:
        raise BackendUnavailable("the ray backend needs Ray: pip install 'cliport[ray]'") from None
    return ray


def unreachable(address: str, timeout_s: float = 5.0) -> str | None:
    """Why a TCP connection to a Ray address's ``host:port`` cannot be opened, or None when it
    can (or the address has no port to try: ``auto`` is Ray's to resolve). Ray itself keeps
    retrying an address where nothing listens for minutes before it gives up."""
    host, sep, port = address.split("://", 1)[-1].rstrip("/").rpartition(":")
    if not sep or not port.isdigit() or not host:
        return None
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=timeout_s):
            return None
    except OSError as err:
        return f"{type(err).__name__}: {err}"


class _Worker:
    """Body of the Ray actor (decorated with ``ray.remote`` when a RayExecutor starts)."""

    def __init__(self, initializer, initargs, threads: int = 1):
        os.environ.setdefault("OMP_NUM_THREADS", str(threads))
        if "torch" in sys.modules:
            sys.modules["torch"].set_num_threads(threads)
        if initializer is not None:
            initializer(*initargs)

    def run(self, fn, args, kwargs):
        return fn(*args, **kwargs)


class _Job:
    __slots__ = ("future", "fn", "args", "kwargs", "attempts")

    def __init__(self, future, fn, args, kwargs):
        self.future, self.fn, self.args, self.kwargs, self.attempts = future, fn, args, kwargs, 0

    def describe(self) -> str:
        name = getattr(self.fn, "__qualname__", repr(self.fn))
        shown = ", ".join(repr(a) for a in self.args)
        return f"{name}({shown[:200]})"


class RayExecutor(cf.Executor):
    """A :class:`concurrent.futures.Executor` over ``max_workers`` Ray actors (see module docs)."""

    def __init__(self, max_workers: int, *, initializer: Callable | None = None, initargs: tuple = (),
                 address: str | None = None, max_retries: int = 2, resources: dict | None = None,
                 poll_s: float = 0.2):
        if max_workers < 1:
            raise ValueError(f"max_workers must be >= 1, got {max_workers}")
        if max_retries < 0:
            raise ValueError(f"max_retries must be >= 0, got {max_retries}")
        ray = self._ray = _import_ray()
        self._own_ray = not ray.is_initialized()
        if self._own_ray:
            kwargs: dict[str, Any] = {"ignore_reinit_error": True, "log_to_driver": False,
                                      "include_dashboard": False, "configure_logging": False}
            if address is None:
                paths = [p for p in sys.path if p and os.path.isdir(p)]
                kwargs.update(num_cpus=max_workers, runtime_env={"env_vars": {
                    "PYTHONPATH": os.pathsep.join(paths), "OMP_NUM_THREADS": "1"}})
            else:
                reason = unreachable(address)
                if reason is not None:
                    raise BackendUnavailable(f"cannot reach the Ray cluster at {address!r} ({reason}): is a Ray "
                                             f"head running there (`ray start --head`)?")
                kwargs["address"] = address
            try:
                ray.init(**kwargs)
            except (ConnectionError, RuntimeError, ValueError) as err:
                raise BackendUnavailable(f"cannot start or join Ray (address {address!r}): {err}") from None
        res = dict(resources or {})
        self._actor_cls = ray.remote(num_cpus=res.pop("num_cpus", 1), num_gpus=res.pop("num_gpus", 0),
                                     resources=res or None, max_restarts=0)(_Worker)
        self._init = (initializer, initargs)
        self._max_retries = int(max_retries)
        self._poll_s = poll_s
        self._lock = threading.Lock()
        self._queue: deque[_Job] = deque()
        self._idle: list = [self._new_actor() for _ in range(max_workers)]
        self._running: dict[Any, tuple[_Job, Any]] = {}
        self._shutdown = False
        self._error: BaseException | None = None
        self.retried: list[str] = []  # tasks that were retried after a lost worker
        self._thread = threading.Thread(target=self._loop, name="cliport-ray-dispatch", daemon=True)
        self._thread.start()

    def _new_actor(self):
        return self._actor_cls.remote(*self._init)

    def submit(self, fn, /, *args, **kwargs) -> cf.Future:
        with self._lock:
            if self._shutdown:
                raise RuntimeError("cannot schedule new futures after shutdown")
            if self._error is not None:
                raise RuntimeError(f"the Ray dispatcher stopped: {self._error}")
            future: cf.Future = cf.Future()
            self._queue.append(_Job(future, fn, args, kwargs))
            return future

    def _dispatch(self) -> None:
        with self._lock:
            while self._queue and self._idle:
                job = self._queue.popleft()
                # A retried job's future is already running; a fresh one may have been cancelled.
                if job.attempts == 0 and not job.future.set_running_or_notify_cancel():
                    continue  # cancelled while queued
                actor = self._idle.pop()
                ref = actor.run.remote(job.fn, job.args, job.kwargs)
                self._running[ref] = (job, actor)

    def _loop(self) -> None:
        ray = self._ray
        errors = ray.exceptions
        lost = (errors.RayActorError, errors.ActorDiedError, errors.WorkerCrashedError)
        RayTaskError = errors.RayTaskError
        try:
            while True:
                self._dispatch()
                with self._lock:
                    refs = list(self._running)
                    if not refs and (self._shutdown and not self._queue):
                        return
                if not refs:
                    threading.Event().wait(self._poll_s)
                    continue
                ready, _ = ray.wait(refs, num_returns=1, timeout=self._poll_s)
                for ref in ready:
                    with self._lock:
                        job, actor = self._running.pop(ref)
                    try:
                        value = ray.get(ref)
                    except lost as err:
                        ray.kill(actor, no_restart=True)
                        job.attempts += 1
                        with self._lock:
                            self._idle.append(self._new_actor())
                            if job.attempts <= self._max_retries:
                                self.retried.append(job.describe())
                                self._queue.appendleft(job)
                                continue
                        job.future.set_exception(WorkerLost(
                            f"{job.describe()}: its Ray worker died {job.attempts} times "
                            f"(retry budget {self._max_retries}): {type(err).__name__}: {err}"))
                        continue
                    except RayTaskError as err:
                        with self._lock:
                            self._idle.append(actor)
                        cause = err.as_instanceof_cause()
                        job.future.set_exception(cause if isinstance(cause, BaseException) else err)
                        continue
                    with self._lock:
                        self._idle.append(actor)
                    job.future.set_result(value)
        except BaseException as err:  # pragma: no cover - a broken cluster connection
            with self._lock:
                self._error = err
                pending = [job for job, _ in self._running.values()] + list(self._queue)
                self._running.clear()
                self._queue.clear()
            for job in pending:
                if not job.future.done():
                    job.future.set_exception(BackendUnavailable(f"{job.describe()}: Ray failed: {err}"))

    def shutdown(self, wait: bool = True, *, cancel_futures: bool = False) -> None:
        with self._lock:
            self._shutdown = True
            if cancel_futures:
                while self._queue:
                    self._queue.popleft().future.cancel()
        if wait:
            self._thread.join()
        with self._lock:
            actors = list(self._idle) + [a for _, a in self._running.values()]
            self._idle.clear()
        for actor in actors:
            try:
                self._ray.kill(actor, no_restart=True)
            except Exception:  # pragma: no cover - already gone
                pass
        if self._own_ray and wait:
            self._ray.shutdown()
