"""The Ray executor's rule for lost workers, on an in-process stand-in for the ``ray`` module.

A worker that dies (node lost, out of memory, killed) surfaces in Ray as an actor error from
``ray.get``; the executor must kill that actor, start a fresh one, retry the task up to its budget
and then fail the future with :class:`WorkerLost`. Killing real worker processes takes the whole
Ray session with it on small machines, so the rule is checked here against a stand-in that
raises the same kinds of errors, and runs without Ray installed.
"""
from __future__ import annotations

import itertools
import socket
import types

import pytest

from cliport import backends


class _ActorDied(Exception):
    pass


class _WorkerCrashed(Exception):
    pass


class _RayActorError(Exception):
    pass


class _RayTaskError(Exception):
    def __init__(self, cause):
        super().__init__(str(cause))
        self.cause = cause

    def as_instanceof_cause(self):
        return self.cause


class Die(BaseException):
    """Raised by a task to stand for the death of the process that runs it."""


class _Ref:
    def __init__(self, actor, fn, args, kwargs):
        self.actor, self.fn, self.args, self.kwargs = actor, fn, args, kwargs


class FakeRay:
    """What RayExecutor uses of ``ray``: remote actors, wait, get, kill and the error types."""

    exceptions = types.SimpleNamespace(ActorDiedError=_ActorDied, RayActorError=_RayActorError,
                                       WorkerCrashedError=_WorkerCrashed, RayTaskError=_RayTaskError)

    def __init__(self):
        self.actors: list = []
        self.killed: list = []
        self.died: list = []
        self._ids = itertools.count()

    def is_initialized(self):
        return True

    def shutdown(self):  # pragma: no cover - the executor does not own this "cluster"
        raise AssertionError("the executor must not shut down a Ray it did not start")

    def remote(self, **options):
        fake = self

        def wrap(cls):
            class ActorClass:
                @staticmethod
                def remote(*init):
                    actor = types.SimpleNamespace(id=next(fake._ids), body=cls(*init), dead=False)
                    actor.run = types.SimpleNamespace(
                        remote=lambda fn, args, kwargs: _Ref(actor, fn, args, kwargs))
                    fake.actors.append(actor)
                    return actor
            return ActorClass
        return wrap

    def wait(self, refs, num_returns=1, timeout=None):
        return refs[:num_returns], refs[num_returns:]

    def get(self, ref):
        if ref.actor.dead:
            raise _RayActorError(f"actor {ref.actor.id} is dead")
        try:
            return ref.actor.body.run(ref.fn, ref.args, ref.kwargs)
        except Die:
            ref.actor.dead = True
            self.died.append(ref.actor.id)
            raise _ActorDied(f"actor {ref.actor.id} died unexpectedly") from None
        except Exception as err:
            raise _RayTaskError(err) from None

    def kill(self, actor, no_restart=True):
        self.killed.append(actor.id)
        actor.dead = True


@pytest.fixture
def fake_ray(monkeypatch):
    fake = FakeRay()
    monkeypatch.setattr(backends, "_import_ray", lambda: fake)
    return fake


def _square(x):
    return x * x


def _fail(x):
    raise ValueError(f"the work failed: {x}")


class _DieTimes:
    """Dies the first ``n`` calls, then answers."""

    def __init__(self, n):
        self.n, self.calls = n, 0
        self.__qualname__ = "_DieTimes"

    def __call__(self, x):
        self.calls += 1
        if self.calls <= self.n:
            raise Die()
        return f"survived {x}"


def test_results_keep_order_and_task_errors_are_not_retried(fake_ray):
    with backends.RayExecutor(2, poll_s=0.01) as ex:
        assert list(ex.map(_square, range(5))) == [0, 1, 4, 9, 16]
        with pytest.raises(ValueError, match="the work failed: 7"):
            ex.submit(_fail, 7).result()
        assert ex.retried == []
    assert len(fake_ray.actors) == 2  # no actor was replaced


def test_a_lost_worker_is_replaced_and_its_task_retried(fake_ray):
    task = _DieTimes(1)
    with backends.RayExecutor(2, max_retries=1, poll_s=0.01) as ex:
        assert ex.submit(task, "a").result(timeout=10) == "survived a"
        assert task.calls == 2
        assert ex.retried == ["_DieTimes('a')"]
        # The dead actor was killed and a fresh one started in its place; work goes on.
        assert len(fake_ray.actors) == 3 and fake_ray.killed == fake_ray.died and len(fake_ray.died) == 1
        assert list(ex.map(_square, range(4))) == [0, 1, 4, 9]
    dead = [a for a in fake_ray.actors if a.dead]
    assert len(dead) == 3  # the lost one, and the two live ones killed at shutdown


def test_a_task_that_kills_every_worker_is_reported_after_its_budget(fake_ray):
    task = _DieTimes(10)
    with backends.RayExecutor(1, max_retries=2, poll_s=0.01) as ex:
        with pytest.raises(backends.WorkerLost,
                           match=r"_DieTimes\(0\): its Ray worker died 3 times \(retry budget 2\): _ActorDied"):
            ex.submit(task, 0).result(timeout=10)
        assert task.calls == 3 and len(ex.retried) == 2
        # The executor still serves other work on fresh actors.
        assert ex.submit(_square, 3).result(timeout=10) == 9
    assert len(fake_ray.actors) == 4


def test_no_retry_budget_reports_the_first_loss(fake_ray):
    with backends.RayExecutor(1, max_retries=0, poll_s=0.01) as ex:
        with pytest.raises(backends.WorkerLost, match=r"died 1 times \(retry budget 0\)"):
            ex.submit(_DieTimes(1), 0).result(timeout=10)
        assert ex.retried == []


def test_bad_sizes_are_refused(fake_ray):
    with pytest.raises(ValueError, match="max_workers must be >= 1"):
        backends.RayExecutor(0)
    with pytest.raises(ValueError, match="max_retries must be >= 0"):
        backends.RayExecutor(1, max_retries=-1)


class _Uninitialised(FakeRay):
    def __init__(self):
        super().__init__()
        self.init_calls = []

    def is_initialized(self):
        return False

    def init(self, **kwargs):
        self.init_calls.append(kwargs)


def _closed_port() -> int:
    with socket.socket() as s:  # a port that was just free: nothing listens there
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_an_address_where_nothing_listens_fails_at_once_and_names_itself(monkeypatch):
    fake = _Uninitialised()
    monkeypatch.setattr(backends, "_import_ray", lambda: fake)
    for address in (f"127.0.0.1:{_closed_port()}", f"ray://127.0.0.1:{_closed_port()}"):
        with pytest.raises(backends.BackendUnavailable, match=r"cannot reach the Ray cluster at "
                                                              rf"'{address}' \(ConnectionRefusedError"):
            backends.RayExecutor(2, address=address)
    assert fake.init_calls == []  # Ray was not asked to retry it for minutes


def test_a_reachable_address_is_handed_to_ray(monkeypatch):
    fake = _Uninitialised()
    monkeypatch.setattr(backends, "_import_ray", lambda: fake)
    with socket.socket() as server:
        server.bind(("127.0.0.1", 0))
        server.listen()
        address = f"127.0.0.1:{server.getsockname()[1]}"
        assert backends.unreachable(address) is None
        assert backends.unreachable("auto") is None  # Ray's to resolve
        ex = backends.RayExecutor(1, address=address, poll_s=0.01)
        ex.shutdown(wait=False)
    assert fake.init_calls and fake.init_calls[0]["address"] == address


def test_the_demos_command_reports_an_unreachable_cluster(monkeypatch, tmp_path, capsys):
    from cliport.data.cli import demos_main

    monkeypatch.setattr(backends, "_import_ray", _Uninitialised)
    address = f"127.0.0.1:{_closed_port()}"
    assert demos_main(["--task", "fake-task", "--split", "val", "--episodes", "1", "--data", str(tmp_path),
                       "--workers", "2", "--env-factory", "helpers:fake_env_factory", "--backend", "ray",
                       "--address", address, "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("cliport demos: error: cannot reach the Ray cluster at") and address in err
