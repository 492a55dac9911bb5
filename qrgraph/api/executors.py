"""Where ``qrgraph survey`` runs its tasks: local processes, or a Ray cluster.

An :class:`Executor` maps one function over many inputs; :class:`LocalExecutor` is a pool of
spawned processes, one core each, and :class:`RayExecutor` runs Ray tasks (``pip install
qrgraph[ray]``). Both return the results in the inputs' order, so the results are the same
whichever runs them.
"""

from __future__ import annotations

import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Final, Protocol, TypeVar

from qrgraph.errors import QrgraphError

if TYPE_CHECKING:
    from collections.abc import Callable, Sequence

T = TypeVar("T")
R = TypeVar("R")

RAY_HINT: Final = "pip install qrgraph[ray]"


class SurveyError(QrgraphError):
    """A survey could not run: no sessions, names that clash, a missing executor."""


class Executor(Protocol):
    """Runs one function over many inputs, in any order, and returns the results in order."""

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """``[function(item) for item in items]``, computed wherever the executor runs."""
        ...


@dataclass(frozen=True, slots=True)
class LocalExecutor:
    """A pool of ``workers`` local processes (None: one per core, at most one per item)."""

    workers: int | None = None

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """Run ``function`` over ``items`` in a ``ProcessPoolExecutor``, one core per worker.

        Each worker is pinned to a core of its own (where the platform allows), so that the
        detection inside it runs on one core instead of spawning a pool per worker.
        """
        context = multiprocessing.get_context("spawn")
        workers = min(self.workers or os.cpu_count() or 1, max(len(items), 1))
        counter = context.Value("i", 0)
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=context, initializer=_pin, initargs=(counter,)
        ) as pool:
            return list(pool.map(function, items))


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

    A Ray already initialized in this process is used as it is.
    """

    address: str | None = None

    def map(self, function: Callable[[T], R], items: Sequence[T]) -> list[R]:
        """Run ``function`` over ``items`` as Ray tasks, one per item."""
        ray = import_ray()
        if not ray.is_initialized():
            ray.init(address=self.address or os.environ.get("RAY_ADDRESS"))
        remote = ray.remote(function)
        return list(ray.get([remote.remote(item) for item in items]))


def import_ray() -> Any:  # noqa: ANN401 - ray is an optional dependency without stubs here
    """The ``ray`` module, or a :class:`SurveyError` saying how to install it."""
    try:
        import ray  # noqa: PLC0415
    except ImportError as err:
        msg = f"the Ray executor needs ray, which is not installed: {RAY_HINT}"
        raise SurveyError(msg) from err
    return ray
