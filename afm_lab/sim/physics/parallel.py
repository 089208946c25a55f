"""Run a study over a parameter grid through a ``concurrent.futures`` executor.

Local processes by default; a Dask distributed cluster when a scheduler address is given
(``distributed.Client(address).get_executor()`` is a concurrent.futures executor).
Results come back in task order; the numba kernels are cached on disk, so each worker
process loads them instead of compiling.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from typing import Any, Callable, Optional, Sequence

from afm_lab.errors import Cancelled, InputError


def _call(func: Callable, kwargs: dict) -> Any:
    return func(**kwargs)


def default_workers() -> int:
    """Worker processes used when none is given (the machine's cores, at most 8)."""
    return max(1, min(8, os.cpu_count() or 1))


def run_grid(
    func: Callable,
    tasks: Sequence[dict],
    *,
    executor: cf.Executor | str | None = None,
    scheduler: str | None = None,
    max_workers: int | None = None,
    progress: Optional[Callable[[float, str], None]] = None,
    cancel=None,
) -> list:
    """Evaluate ``func(**task)`` for every task; returns the results in task order.

    ``executor``: an Executor instance (used as is), or "process" (default), "thread"
    or "serial". ``scheduler``: a Dask scheduler address ("tcp://host:port"); when given
    the tasks run on that cluster. ``func`` must be a module-level function (picklable).
    ``progress(fraction, status)`` is called as tasks finish; ``cancel.is_set()`` stops
    waiting, cancels pending tasks and raises Cancelled. A task's exception is re-raised.
    """
    tasks = list(tasks)
    if not tasks:
        return []
    if executor == "serial" and scheduler is None:
        results = []
        for i, kw in enumerate(tasks):
            if cancel is not None and cancel.is_set():
                raise Cancelled("grid cancelled")
            results.append(func(**kw))
            if progress is not None:
                progress((i + 1) / len(tasks), f"{i + 1}/{len(tasks)} tasks done")
        return results
    own = None
    client = None
    cancelled = False
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - dask is an optional extra
            raise InputError("scheduler", scheduler, "needs the 'dask' extra (pip install afm_lab[dask])") from None
        client = Client(scheduler, timeout=10)
        pool = client.get_executor()
    elif isinstance(executor, cf.Executor):
        pool = executor
    elif executor in (None, "process"):
        workers = max_workers or min(default_workers(), len(tasks))
        # spawn: safe when the caller is a Qt GUI or holds threads (fork is not).
        own = pool = cf.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"))
    elif executor == "thread":
        own = pool = cf.ThreadPoolExecutor(max_workers or default_workers())
    else:
        raise InputError("executor", executor, "an Executor, 'process', 'thread' or 'serial'")
    try:
        futures = {pool.submit(_call, func, kw): i for i, kw in enumerate(tasks)}
        results: list = [None] * len(tasks)
        pending = set(futures)
        done_count = 0
        while pending:
            done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                results[futures[fut]] = fut.result()
                done_count += 1
                if progress is not None:
                    progress(done_count / len(tasks), f"{done_count}/{len(tasks)} tasks done")
            if cancel is not None and cancel.is_set():
                for fut in pending:
                    fut.cancel()
                cancelled = True
                raise Cancelled("grid cancelled")
        return results
    finally:
        if own is not None:
            # After a cancel, do not block on tasks that are already running.
            own.shutdown(wait=not cancelled, cancel_futures=True)
        if client is not None:
            client.close()
