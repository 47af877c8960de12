"""The one engine every multi-run command (`planner bench`, `planner sweep`) runs its runs on.

``run_tasks(fn, tasks)`` calls ``fn(task)`` for every task and returns the results in task order.
Where the calls run:

- ``jobs=1`` (and no scheduler): in this process, one after another, no pool (a debugger and a
  profiler see the runs);
- by default a local ``concurrent.futures.ProcessPoolExecutor`` of ``jobs`` worker processes
  (0: one per core);
- ``scheduler="tcp://HOST:PORT"``: a Dask distributed cluster (``distributed.Client``), imported
  only then; it is the optional extra ``[cluster]``. The workers must have this package (and its
  dependencies) installed: ``fn`` is sent by reference (module and name), each task by value.

``fn`` is a top-level (picklable) function of one task. A run's result depends only on its task
(its seed is in it), never on where or in which order it runs, so a sweep gives the same rows on
one core, a process pool or a cluster. ``on_result(task, result)`` is called in this process as
each result arrives (in the order they finish), so a caller can append a finished run to a file at
once; a bar (planner.progress) counts the finished runs. A task that raises does not lose the
others: every other task still runs and reaches ``on_result``, then ``TaskError`` names the
failed tasks and the first one's error.
"""

from __future__ import annotations

import argparse
import os
from collections.abc import Callable, Sequence
from concurrent.futures import FIRST_COMPLETED, Future, ProcessPoolExecutor, wait
from typing import Any

from planner.errors import PlannerError
from planner.progress import progress

__all__ = ["CONNECT_TIMEOUT_S", "TaskError", "add_engine_options", "check_jobs", "check_scheduler", "describe_task", "run_tasks"]

CONNECT_TIMEOUT_S = 10.0  # a scheduler that does not answer within this is unreachable


class TaskError(PlannerError):
    """One or more tasks raised; the others' results were delivered. ``failures``: (index, task, error)."""

    def __init__(self, message: str, failures: list[tuple[int, Any, BaseException]]) -> None:
        super().__init__(message)
        self.failures = failures


def describe_task(task: Any) -> str:
    """A short text for a task in a message: its str/number fields when it has any (a tuple, a
    dataclass), else its repr, cut to one readable line."""
    fields = task if isinstance(task, (tuple, list)) else getattr(task, "__dict__", {}).values()
    plain = [str(v) for v in fields if isinstance(v, (str, int, float)) and not isinstance(v, bool)]
    text = ", ".join(plain) if plain else repr(task)
    return text if len(text) <= 120 else text[:117] + "..."


def check_jobs(jobs: int) -> None:
    """PlannerError unless `jobs` is a worker count run_tasks takes (0: every core); a command
    calls it before it touches any file."""
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs < 0:
        raise PlannerError(f"--jobs {jobs}: must be >= 1 (0: every core)")


def run_tasks(
    fn: Callable[[Any], Any],
    tasks: Sequence[Any],
    *,
    jobs: int = 0,
    scheduler: str | None = None,
    desc: str = "runs",
    on_result: Callable[[Any, Any], None] | None = None,
) -> list:
    """``[fn(t) for t in tasks]``, run in process (jobs=1), on a process pool (default; jobs=0:
    every core) or on the Dask cluster at ``scheduler``; ``on_result(task, result)`` as each
    finishes. ``PlannerError`` for a bad ``jobs``, a missing ``[cluster]`` extra or an unreachable
    scheduler; ``TaskError`` after all others finished when any task raised."""
    check_jobs(jobs)
    tasks = list(tasks)
    results: list[Any] = [None] * len(tasks)
    failures: list[tuple[int, Any, BaseException]] = []

    def done(i: int, result: Any = None, error: BaseException | None = None) -> None:
        if error is not None:
            failures.append((i, tasks[i], error))
            bar.write(f"{desc}: task {i + 1} of {len(tasks)} ({describe_task(tasks[i])}) failed: {_error_text(error)}")
        else:
            results[i] = result
            if on_result is not None:
                on_result(tasks[i], result)
        bar.update(1)

    with progress(len(tasks), desc=desc, unit="run") as bar:
        if not tasks:
            pass
        elif scheduler is not None:
            _run_dask(fn, tasks, scheduler, done)
        elif jobs == 1:
            for i, task in enumerate(tasks):
                try:
                    result = fn(task)
                except Exception as exc:  # noqa: BLE001 - reported below, the other tasks still run
                    done(i, error=exc)
                else:
                    done(i, result)
        else:
            _run_pool(fn, tasks, jobs or os.cpu_count() or 1, done)
    if failures:
        i, task, error = failures[0]
        more = f" (and {len(failures) - 1} more)" if len(failures) > 1 else ""
        raise TaskError(
            f"{desc}: {len(failures)} of {len(tasks)} tasks failed; first: task {i + 1} ({describe_task(task)}): "
            f"{_error_text(error)}{more}",
            failures,
        )
    return results


def _error_text(error: BaseException) -> str:
    """``Type: message`` on one line (a long message cut)."""
    text = " ".join(str(error).split())
    if len(text) > 300:
        text = text[:297] + "..."
    return f"{type(error).__name__}: {text}" if text else type(error).__name__


def _run_pool(fn: Callable[[Any], Any], tasks: list[Any], workers: int, done: Callable[..., None]) -> None:
    pool = ProcessPoolExecutor(max_workers=min(workers, len(tasks)))
    try:
        pending: dict[Future, int] = {pool.submit(fn, task): i for i, task in enumerate(tasks)}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for future in sorted(finished, key=pending.__getitem__):  # a batch in task order: deterministic
                i = pending.pop(future)
                error = future.exception()
                if error is not None:
                    done(i, error=error)
                else:
                    done(i, future.result())
    except BaseException:  # Ctrl-C or an on_result error: the runs not started are not started
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()


def _client(address: str) -> Any:
    """A ``distributed.Client`` of the scheduler at ``address``; PlannerError (one line) when the
    extra is missing or the scheduler does not answer."""
    try:
        from distributed import Client
    except ImportError:
        raise PlannerError(
            f"--scheduler {address}: needs the cluster extra (dask, distributed): pip install 'decsmu-planner[cluster]'"
        ) from None
    try:
        return Client(address, timeout=CONNECT_TIMEOUT_S, set_as_default=False)
    except Exception as exc:  # noqa: BLE001 - OSError, TimeoutError, ValueError (a bad address): one line
        raise PlannerError(f"--scheduler {address}: cannot reach the Dask scheduler ({_error_text(exc)})") from None


def check_scheduler(address: str | None) -> None:
    """Fail now, before a command writes anything, if ``address`` (None: no cluster) cannot be used;
    the workers it has, or none yet, are not checked (they may join later)."""
    if address is not None:
        _client(address).close()


def _run_dask(fn: Callable[[Any], Any], tasks: list[Any], address: str, done: Callable[..., None]) -> None:
    client = _client(address)  # first: it says so when distributed is missing
    from distributed import as_completed

    futures: list[Any] = []
    try:
        # pure=False: every task is its own run, even two equal ones (no result shared by key)
        futures = client.map(fn, tasks, pure=False)
        index = {future.key: i for i, future in enumerate(futures)}
        for future in as_completed(futures, loop=client.loop):
            i = index[future.key]
            if future.status == "error":
                done(i, error=future.exception())
            else:
                done(i, future.result())
            future.release()
    except BaseException:  # Ctrl-C: the cluster drops the runs not finished
        if futures:
            client.cancel(futures)
        raise
    finally:
        client.close()


def add_engine_options(p: argparse.ArgumentParser) -> None:
    """Where the runs run: a local process pool, or a Dask cluster."""
    p.add_argument("--jobs", type=int, default=0, help="worker processes (default 0: every core; 1: in this process)")
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:PORT",
        help="run on this Dask distributed scheduler's workers instead (needs `pip install '.[cluster]'` here, on the "
        "scheduler and on every worker; docs/clusters.md) (default: the local process pool)",
    )
