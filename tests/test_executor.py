"""Executors: the same results in task order inline, in a process pool and on a Dask cluster."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator

import mujoco
import numpy as np
import pytest

from identification.diagnosis import DaskExecutor, LocalExecutor, executor_for
from twin.errors import OptionError
from twin.model import DEFAULT_MODEL, Twin, spec_from_string

STEPS = 400  # 1 s at the shipped model's 2.5 ms step: enough for nearby starts to part visibly
ANGLES = (0.1, 0.2, 0.3, 0.4, 0.5)  # rad, the last link's start, one per task


def _swing(task: tuple[str, float]) -> np.ndarray:
    """qpos after STEPS single-threaded steps of the model in ``task[0]`` (MJCF text), released at
    rest with its last hinge at ``task[1]`` rad."""
    xml, angle = task
    twin = Twin.from_spec(spec_from_string(xml, source="task"))
    data = mujoco.MjData(twin.model)
    data.qpos[twin.qpos_adr(twin.rig.joint_names[-1])] = angle
    for _ in range(STEPS):
        mujoco.mj_step(twin.model, data)
    return data.qpos.copy()


def _refuse_negative(x: float) -> float:
    if x < 0:
        raise ValueError(f"negative task {x}")
    return x


def _tasks() -> list[tuple[str, float]]:
    xml = DEFAULT_MODEL.read_text()
    return [(xml, a) for a in ANGLES]


def _run(ex: LocalExecutor | DaskExecutor) -> tuple[list[np.ndarray], list[tuple[int, np.ndarray]]]:
    calls: list[tuple[int, np.ndarray]] = []
    results = ex.map(_swing, _tasks(), on_done=lambda i, r: calls.append((i, r)))
    return results, calls


def _assert_same(results: list[np.ndarray], reference: list[np.ndarray]) -> None:
    assert len(results) == len(reference) == len(ANGLES)
    for got, want in zip(results, reference, strict=True):
        assert got.dtype == want.dtype and got.tobytes() == want.tobytes()


@pytest.fixture(scope="module")
def inline() -> list[np.ndarray]:
    """The reference: every task run in this process, in order."""
    with LocalExecutor(1) as ex:
        results, _ = _run(ex)
    return results


@pytest.fixture(scope="module")
def pool() -> Iterator[LocalExecutor]:
    """A two-process pool, shared by the tests that need one (each worker starts an interpreter)."""
    with LocalExecutor(2) as ex:
        yield ex


def test_inline_results_are_each_tasks_own(inline: list[np.ndarray]) -> None:
    # the starts differ by 0.1 rad: no two tasks end in the same state, so order is observable
    assert len(inline) == len(ANGLES)
    assert len({r.tobytes() for r in inline}) == len(ANGLES)


def test_a_process_pool_gives_the_inline_results_in_task_order(
    inline: list[np.ndarray], pool: LocalExecutor
) -> None:
    results, calls = _run(pool)
    _assert_same(results, inline)
    assert len(calls) == len(ANGLES)
    assert sorted(i for i, _ in calls) == list(range(len(ANGLES)))
    for i, r in calls:
        assert r.tobytes() == results[i].tobytes()


def test_a_task_error_reaches_the_caller_and_the_pool_goes_on(pool: LocalExecutor) -> None:
    with pytest.raises(ValueError, match="negative task -1"):
        pool.map(_refuse_negative, [1.0, -1.0, 2.0])
    assert pool.map(_refuse_negative, [3.0, 4.0]) == [3.0, 4.0]


def test_no_tasks_no_results(pool: LocalExecutor) -> None:
    calls: list[int] = []
    assert pool.map(_refuse_negative, [], on_done=lambda i, r: calls.append(i)) == []
    assert calls == []


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    """The address of a two-worker Dask cluster of single-threaded worker processes."""
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
    ) as cluster:
        yield cluster.scheduler_address


def test_a_dask_cluster_gives_the_inline_results_in_task_order(
    inline: list[np.ndarray], scheduler: str
) -> None:
    with executor_for(workers=1, scheduler=scheduler) as ex:
        assert isinstance(ex, DaskExecutor)
        assert ex.workers == 2
        results, calls = _run(ex)
    _assert_same(results, inline)
    assert len(calls) == len(ANGLES)
    assert sorted(i for i, _ in calls) == list(range(len(ANGLES)))


def test_a_dask_task_error_reaches_the_caller(scheduler: str) -> None:
    with DaskExecutor(scheduler) as ex, pytest.raises(ValueError, match="negative task -1"):
        ex.map(_refuse_negative, [1.0, -1.0, 2.0])


def test_local_workers_by_option() -> None:
    with executor_for(workers=3) as ex:
        assert isinstance(ex, LocalExecutor) and ex.workers == 3
        assert ex.task_threads == 2  # a pool's lone last task uses a second core
    with executor_for(workers=1) as ex:
        assert ex.task_threads == 1  # inline: the tasks run one after the other on this process's thread


@pytest.mark.parametrize("workers", [0, -2, 1.5, True])
def test_impossible_workers_are_refused(workers: object) -> None:
    with pytest.raises(OptionError, match="--workers") as err:
        executor_for(workers=workers)  # type: ignore[arg-type]
    assert str(workers) in str(err.value)


def test_an_unreachable_scheduler_is_an_option_error() -> None:
    pytest.importorskip("distributed")
    address = "tcp://127.0.0.1:1"  # a port nothing listens on
    with pytest.raises(OptionError) as err:
        DaskExecutor(address, timeout=0.5)
    message = str(err.value)
    assert address in message and "\n" not in message


def test_a_malformed_scheduler_address_is_an_option_error() -> None:
    pytest.importorskip("distributed")
    with pytest.raises(OptionError, match="no-port-here") as err:
        DaskExecutor("no-port-here", timeout=0.5)
    assert "\n" not in str(err.value)


def test_the_executors_import_without_dask() -> None:
    probe = "import sys, identification.diagnosis; print(sorted(m for m in ('dask', 'distributed') if m in sys.modules))"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]"


def test_without_dask_the_scheduler_option_says_how_to_install_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed raises ImportError
    with pytest.raises(OptionError) as err:
        executor_for(scheduler="tcp://127.0.0.1:8786")
    assert str(err.value) == '--scheduler needs Dask: pip install -e ".[dask]"'
