"""Where independent tasks run: in this process, in a local process pool, or on a Dask cluster.

The diagnosis engine's candidate refits are independent tasks: one pure function applied to each
of a list of picklable tasks (plain data such as MJCF XML strings and arrays). An
:class:`Executor` runs them and returns the results in task order, whatever order they finish in,
calling ``on_done(index, result)`` as each one finishes (a progress bar's hook)::

    with executor_for(workers=2, scheduler=None) as ex:
        results = ex.map(refit, tasks, on_done=lambda i, r: bar.update())

- :class:`LocalExecutor` — one worker runs the tasks inline; more use a
  ``concurrent.futures.ProcessPoolExecutor``.
- :class:`DaskExecutor` — a ``dask.distributed.Client`` connected to a scheduler's address. Dask
  is the optional extra ``rotpend[dask]``, imported only here.

A task gives bitwise the same result wherever it runs and on however many threads it simulates
(a batched ``mujoco.rollout`` computes each row alone), so the results do not depend on the
executor or the number of workers; every task runs with one BLAS thread
(twin.reproducible.one_blas_thread). :attr:`Executor.task_threads` is how many simulation
threads a task may use where it runs.
"""

from __future__ import annotations

import abc
import multiprocessing
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor, as_completed
from types import ModuleType, TracebackType
from typing import Any, Self, TypeVar

from twin.errors import OptionError, one_line, show
from twin.reproducible import OnOneBlasThread

T = TypeVar("T")
R = TypeVar("R")

CONNECT_TIMEOUT = 10.0  # s a DaskExecutor waits for its scheduler to answer
POOL_TASK_THREADS = 2
"""Simulation threads of a task in a :class:`LocalExecutor` pool. The last tasks of a batch (five
refits on two workers end with one alone) would leave a core idle on one thread; on two they use
it, and while every worker is busy the OS shares the cores (``python scripts/bench_diagnose.py``
on 2 cores and 2 workers: the same result bit for bit, faster; figures in docs/benchmarks.md).
Two, not the pool's size: a batched rollout waits for its slowest thread, so more threads per
task than a lone task can use only add waiting when the pool is full."""
DASK_MISSING = '--scheduler needs Dask: pip install -e ".[dask]"'


class Executor(abc.ABC):
    """Runs ``fn`` on each task and returns the results in task order; closes what it holds on exit."""

    @property
    @abc.abstractmethod
    def workers(self) -> int:
        """How many tasks can run at once."""

    @property
    def task_threads(self) -> int:
        """Simulation threads a task may use (identification.objective.Simulator ``nthread``)."""
        return 1

    @abc.abstractmethod
    def map(
        self, fn: Callable[[T], R], tasks: Iterable[T], *, on_done: Callable[[int, R], None] | None = None
    ) -> list[R]:
        """``[fn(t) for t in tasks]``, computed by the workers; ``on_done(index, result)`` is called
        in this process once per task as it finishes. A task's exception is raised here and the
        tasks not yet started are cancelled."""

    @abc.abstractmethod
    def close(self) -> None:
        """Release the pool or the connection (idempotent)."""

    def __enter__(self) -> Self:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()


def _in_task_order(
    finished: Iterator[tuple[int, R]], count: int, on_done: Callable[[int, R], None] | None
) -> list[R]:
    """The ``count`` results of ``finished`` ((index, result) pairs in completion order) by index."""
    results: list[Any] = [None] * count
    for index, result in finished:
        results[index] = result
        if on_done is not None:
            on_done(index, result)
    return results


def _checked_workers(workers: object) -> int:
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise OptionError(f"--workers must be a whole number of at least 1, got {show(workers)}")
    return workers


class LocalExecutor(Executor):
    """Tasks on this machine: inline with one worker, else in a pool of ``workers`` processes.

    With more than one worker, ``fn`` and each task cross a process boundary: ``fn`` must be a
    module-level function and the tasks plain picklable data (MJCF XML strings, arrays, frozen
    dataclasses). The workers are fresh interpreters (``spawn``): they inherit no thread, cache or
    open file of this process, the same on every OS. For the results to be bitwise identical
    with one worker and with several, each task must be a pure function of its input (a
    simulation's thread count changes none of its bits).
    """

    def __init__(self, workers: int) -> None:
        self._workers = _checked_workers(workers)
        self._pool: ProcessPoolExecutor | None = None

    @property
    def workers(self) -> int:
        return self._workers

    @property
    def task_threads(self) -> int:
        """:data:`POOL_TASK_THREADS` in a pool (one thread inline): once fewer tasks are left than
        workers, a task running alone would leave the others' cores idle."""
        return POOL_TASK_THREADS if self._workers > 1 else 1

    def map(
        self, fn: Callable[[T], R], tasks: Iterable[T], *, on_done: Callable[[int, R], None] | None = None
    ) -> list[R]:
        tasks, fn = list(tasks), OnOneBlasThread(fn)
        if self._workers == 1:
            return _in_task_order(((i, fn(t)) for i, t in enumerate(tasks)), len(tasks), on_done)
        if self._pool is None:
            self._pool = ProcessPoolExecutor(self._workers, mp_context=multiprocessing.get_context("spawn"))
        futures: dict[Future[R], int] = {self._pool.submit(fn, t): i for i, t in enumerate(tasks)}
        try:
            return _in_task_order(
                ((futures[f], f.result()) for f in as_completed(futures)), len(tasks), on_done
            )
        except BaseException:
            for f in futures:
                f.cancel()
            raise

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(cancel_futures=True)
            self._pool = None


def _distributed() -> ModuleType:
    """The ``distributed`` module (Dask's scheduler client), or OptionError when it is not installed."""
    try:
        import distributed
    except ImportError:
        raise OptionError(DASK_MISSING) from None
    return distributed


class DaskExecutor(Executor):
    """Tasks on a Dask cluster, through a ``dask.distributed.Client`` connected to ``address``
    (``tcp://host:8786``, a running ``dask scheduler``). ``timeout`` (s) bounds the connection; a
    server that accepts it but is no Dask scheduler and never answers holds the handshake longer
    (distributed's handshake read has no timeout).

    The cluster's workers import ``fn`` by its module, so they need the same rotpend and mujoco
    installed; tasks are plain picklable data, as for :class:`LocalExecutor`. A task gives the
    same result there as in this process. Closing the executor closes the client; the cluster
    keeps running.
    """

    def __init__(self, address: str, *, timeout: float = CONNECT_TIMEOUT) -> None:
        distributed = _distributed()
        if not timeout > 0:
            raise OptionError(
                f"the Dask scheduler's connection timeout must be positive, got {show(timeout)} s"
            )
        self.address = address
        self._as_completed = distributed.as_completed
        try:
            self._client = distributed.Client(address, timeout=timeout, set_as_default=False)
        except (OSError, ValueError) as err:
            raise OptionError(
                f"--scheduler {address}: cannot reach a Dask scheduler ({one_line(err)})"
            ) from err

    @property
    def workers(self) -> int:
        """The worker threads the cluster has now (it may grow or shrink)."""
        return sum(self._client.nthreads().values())

    def map(
        self, fn: Callable[[T], R], tasks: Iterable[T], *, on_done: Callable[[int, R], None] | None = None
    ) -> list[R]:
        tasks = list(tasks)
        if not tasks:
            return []
        futures = self._client.map(OnOneBlasThread(fn), tasks, pure=False)
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            finished = (
                (index[f.key], f.result()) for f in self._as_completed(futures, loop=self._client.loop)
            )
            return _in_task_order(finished, len(tasks), on_done)
        except BaseException:
            self._client.cancel(futures)
            raise

    def close(self) -> None:
        self._client.close()


def executor_for(*, workers: int = 2, scheduler: str | None = None) -> Executor:
    """The executor of the command-line options: a :class:`DaskExecutor` on ``scheduler`` (an
    address such as ``tcp://host:8786``) when given, else a :class:`LocalExecutor` of ``workers``
    processes. ``workers`` (>= 1, else OptionError) is checked either way; on a cluster the
    cluster's own workers run the tasks."""
    workers = _checked_workers(workers)
    if scheduler is not None:
        return DaskExecutor(scheduler)
    return LocalExecutor(workers)
