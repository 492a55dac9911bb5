"""Where ``qrgraph survey`` runs its tasks: local processes, or a Ray cluster.

An :class:`Executor` maps one function over many inputs; :class:`LocalExecutor` is a pool of
spawned processes, one core each, and :class:`RayExecutor` runs Ray tasks (``pip install
qrgraph[ray]``). Both return the results in the inputs' order, so the results are the same
whichever runs them.

A worker that dies (killed by the out-of-memory killer, a crash in native code) takes its
task with it: both executors run such tasks again, up to ``retries`` times, and then fail
naming them. A task that raises is not run again (it would raise again): its error comes back
as a :class:`SurveyError` naming the task (its :attr:`Task.label`: the session, the recording
and, for detection, the time range) and the original error.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Final, Protocol, Self, TypeVar, runtime_checkable

from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence
    from types import TracebackType

T = TypeVar("T")
R = TypeVar("R")

RAY_HINT: Final = "pip install qrgraph[ray]"
RETRIES: Final = 2
"""Times a task whose worker died is run again before the map fails."""


class SurveyError(QrgraphError):
    """A survey could not run: no sessions, names that clash, a missing executor, a task failed."""


@runtime_checkable
class Task(Protocol):
    """A task that says what it is, for the errors that name it."""

    @property
    def label(self) -> str:
        """The task in a few words: ``session 'a' (a/session.mcap), log times t=0.000-6.000 s``."""
        ...


def task_label(item: object) -> str:
    """What an error calls the task of ``item``: its :attr:`Task.label`, else its repr."""
    if isinstance(item, Task):
        return item.label
    text = repr(item)
    return text if len(text) <= 200 else f"{text[:200]}..."


def task_failed(item: object, err: BaseException) -> SurveyError:
    """The :class:`SurveyError` of a task that raised ``err``: the task, then the error.

    The findings of a :class:`QrgraphError` are kept, for the commands to print.
    """
    failed = SurveyError(f"{task_label(item)} failed: {type(err).__name__}: {err}")
    failed.findings = getattr(err, "findings", ())
    return failed


def workers_died(items: Sequence[object], attempts: int) -> SurveyError:
    """The :class:`SurveyError` of tasks whose worker died on each of ``attempts`` runs."""
    names = "; ".join(task_label(item) for item in items)
    return SurveyError(
        f"{len(items)} task(s) lost their worker process {attempts} times (the process ended"
        f" abruptly: killed by the out-of-memory killer, or a crash in native code): {names}"
    )


class Executor(Protocol):
    """Runs one function over many inputs, in any order, and returns the results in order."""

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """``[function(item) for item in items]``, computed wherever the executor runs.

        A task that raises is a :class:`SurveyError` naming it (:func:`task_failed`).
        """
        ...

    def capacity(self) -> int:
        """How many tasks run at once: what keeps every worker busy."""
        ...


def local_cores() -> int:
    """The cores this process may run on."""
    if hasattr(os, "sched_getaffinity"):
        return max(1, len(os.sched_getaffinity(0)))
    return max(1, os.cpu_count() or 1)  # pragma: no cover - platforms without affinity


@dataclass(slots=True)
class LocalExecutor:
    """A pool of ``workers`` local processes (None: one per core, at most one per item).

    Used as a context manager, one pool serves every :meth:`map` inside the block (the
    workers start once); otherwise each map starts its own. A pool that breaks because a
    worker died is replaced, and the tasks it lost are run again, up to ``retries`` times.
    """

    workers: int | None = None
    retries: int = RETRIES
    _depth: int = field(default=0, init=False, repr=False, compare=False)
    _pool: ProcessPoolExecutor | None = field(default=None, init=False, repr=False, compare=False)

    def capacity(self) -> int:
        """The number of workers."""
        return self.workers or local_cores()

    def __enter__(self) -> Self:
        self._depth += 1
        return self

    def __exit__(
        self,
        kind: type[BaseException] | None,
        error: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self._depth -= 1
        if not self._depth:
            self._close(cancel=error is not None)

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """Run ``function`` over ``items`` in spawned processes, one core per worker.

        Each worker is pinned to a core of its own (where the platform allows), so that the
        detection inside it runs on one core instead of spawning a pool per worker. The tasks
        of a pool that broke (a worker died) run again on a fresh pool, at most ``retries``
        times; an error raised by a task is a :class:`SurveyError` naming it.
        """
        if not items:
            return []
        results: dict[int, R] = {}
        pending = list(range(len(items)))
        try:
            for _ in range(self.retries + 1):
                pending = self._round(function, items, pending, results)
                if not pending:
                    return [results[k] for k in range(len(items))]
        finally:
            if not self._depth:
                self._close(cancel=True)
        raise workers_died([items[k] for k in pending], self.retries + 1)

    def _round(
        self,
        function: Callable[[T], R],
        items: Sequence[T],
        pending: Sequence[int],
        results: dict[int, R],
    ) -> list[int]:
        """Run the ``pending`` items on the pool; returns those lost with a broken pool.

        A task that raised ends the round: the tasks not started are cancelled, the running
        ones finish, and its error is raised, naming it.
        """
        if self._pool is None:
            workers = self.capacity() if self._depth else min(self.capacity(), len(pending))
            self._pool = _new_pool(max(workers, 1))
        futures = {self._pool.submit(function, items[k]): k for k in pending}
        lost: list[int] = []
        failed: tuple[int, BaseException] | None = None
        try:
            for future in as_completed(futures):
                k = futures[future]
                err = future.exception()
                if err is None:
                    results[k] = future.result()
                elif isinstance(err, BrokenProcessPool):
                    lost.append(k)
                else:
                    failed = (k, err)
                    break
        except BaseException:  # Ctrl-C: end the pool on the way out
            self._close(cancel=True)
            raise
        if failed is not None:
            self._close(cancel=True)
            raise task_failed(items[failed[0]], failed[1]) from failed[1]
        if lost:  # a worker died: the pool is broken, the next round starts another
            self._close(cancel=True)
        return sorted(lost)

    def _close(self, *, cancel: bool) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=cancel)
            self._pool = None


def _new_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes, each pinned to a core of its own (:func:`_pin`)."""
    context = multiprocessing.get_context("spawn")
    counter = context.Value("i", 0)
    return ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_pin, initargs=(counter,)
    )


def _pin(counter: Any) -> None:  # noqa: ANN401 - a multiprocessing Value
    """Pin this worker process to one core, the next one free."""
    if not hasattr(os, "sched_setaffinity"):  # pragma: no cover - platforms without affinity
        return
    with counter.get_lock():
        k = int(counter.value)
        counter.value = k + 1
    cores = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {cores[k % len(cores)]})


@dataclass(frozen=True, slots=True)
class RayExecutor:
    """Ray tasks: a local Ray (``ray.init()``) or the cluster at ``address`` (or RAY_ADDRESS).

    A Ray already initialized in this process is used as it is. A task whose worker died
    is run again by Ray, up to ``retries`` times (``max_retries``); one that raised is not
    (``retry_exceptions=False``).
    """

    address: str | None = None
    retries: int = RETRIES

    def _ray(self) -> Any:  # noqa: ANN401 - ray has no stubs here
        ray = import_ray()
        if not ray.is_initialized():
            ray.init(address=self.address or os.environ.get("RAY_ADDRESS"))
        return ray

    def capacity(self) -> int:
        """The CPUs of the cluster."""
        return max(1, int(self._ray().cluster_resources().get("CPU", 1)))

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """Run ``function`` over ``items`` as Ray tasks, one per item.

        An error raised by a task is a :class:`SurveyError` naming it; a task whose worker
        died more than ``retries`` times too.
        """
        ray = self._ray()
        remote = ray.remote(max_retries=self.retries, retry_exceptions=False)(function)
        refs = [remote.remote(item) for item in items]
        results: list[R] = []
        # On an error the tasks still running are left to finish: ray.cancel racing a task
        # that completes can abort this process (Ray 2.61, task_manager.cc "Tried to
        # complete task that was not pending").
        for item, ref in zip(items, refs, strict=True):
            try:
                results.append(ray.get(ref))
            except ray.exceptions.RayTaskError as err:
                cause = err.cause if isinstance(err.cause, BaseException) else err
                raise task_failed(item, cause) from err
            except ray.exceptions.RayError as err:
                lost = workers_died([item], self.retries + 1)
                raise SurveyError(f"{lost}: {type(err).__name__}") from err
        return results


def import_ray() -> Any:  # noqa: ANN401 - ray is an optional dependency without stubs here
    """The ``ray`` module, or a :class:`SurveyError` saying how to install it."""
    try:
        import ray  # noqa: PLC0415
    except ImportError as err:
        msg = f"the Ray executor needs ray, which is not installed: {RAY_HINT}"
        raise SurveyError(msg) from err
    return ray
