"""Run a study over a parameter grid through a ``concurrent.futures`` executor.

Local processes by default; a Dask distributed cluster when a scheduler address is given
(``distributed.Client(address).get_executor()`` is a concurrent.futures executor).
Results come back in task order; the numba kernels are cached on disk, so each worker
process loads them instead of compiling.

A failing task does not throw the grid away: the other tasks finish, and the failure is
reported per task (``TaskFailure``: which task, which error). On a Dask cluster the
workers must run the same afm_lab version as the client (checked before any task is
sent; a mismatch is refused: results of another version would not be reproducible).
A scheduler address is checked for its form (``check_scheduler_address``) before anything
starts; a scheduler that does not answer within ``SCHEDULER_CONNECT_TIMEOUT_S`` is refused
with InputError naming ``scheduler`` and the address (exit status 2 in the CLI, like a
cluster whose workers run another version).
"""

from __future__ import annotations

import concurrent.futures as cf
import ipaddress
import multiprocessing
import os
import re
from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

from afm_lab.errors import Cancelled, InputError

ON_ERROR = ("raise", "keep")
#: Seconds to wait for a Dask scheduler to answer before the run is refused.
SCHEDULER_CONNECT_TIMEOUT_S = 5.0
SCHEDULER_FORM = "tcp://HOST:PORT with a host name or IP address and a port 1..65535"
_HOST_NAME = re.compile(r"^(?=.{1,253}$)[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)*$")


def check_scheduler_address(address: str, field: str = "scheduler") -> str:
    """``address`` if it is a Dask scheduler address ``tcp://HOST:PORT`` (HOST a host
    name, an IPv4 address or a bracketed IPv6 address; PORT 1..65535); raises
    InputError naming ``field`` otherwise. Nothing is contacted."""
    text = address.strip() if isinstance(address, str) else address
    if not isinstance(text, str) or not text.startswith("tcp://"):
        raise InputError(field, address, SCHEDULER_FORM)
    rest = text[len("tcp://"):]
    host, sep, port = rest.rpartition(":")
    if not sep or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise InputError(field, address, SCHEDULER_FORM, "the port must be 1..65535")
    if host.startswith("[") and host.endswith("]"):
        try:
            ipaddress.IPv6Address(host[1:-1])
        except ValueError:
            raise InputError(field, address, SCHEDULER_FORM, f"{host} is not an IPv6 address") from None
    elif re.fullmatch(r"[0-9.]+", host):
        try:
            ipaddress.IPv4Address(host)
        except ValueError:
            raise InputError(field, address, SCHEDULER_FORM, f"{host} is not an IPv4 address") from None
    elif not _HOST_NAME.match(host):
        raise InputError(field, address, SCHEDULER_FORM, f"{host!r} is not a host name")
    return text


@dataclass(frozen=True)
class TaskFailure:
    """One failed task of a grid: its index, its keyword arguments and the error
    (``"TypeName: message"``; ``error`` is the exception itself)."""

    index: int
    task: dict
    message: str
    error: BaseException

    def __str__(self) -> str:
        args = ", ".join(f"{k}={v}" for k, v in self.task.items() if isinstance(v, (int, float, str, bool)))
        return f"task {self.index} ({args}) failed: {self.message}"


def _call(func: Callable, kwargs: dict) -> Any:
    return func(**kwargs)


def worker_version() -> str:
    """The afm_lab version of the process this runs in (called on each Dask worker)."""
    import afm_lab

    return afm_lab.__version__


def check_worker_versions(client, scheduler: str) -> dict:
    """``{worker address: afm_lab version}`` of every worker of ``client``; raises
    InputError when a worker cannot import afm_lab or runs another version than this
    process (``afm_lab.__version__``)."""
    import afm_lab

    try:
        versions = client.run(worker_version)
    except ImportError as exc:
        raise InputError("scheduler", scheduler, "workers that can import afm_lab", str(exc)) from None
    if not versions:
        raise InputError("scheduler", scheduler, "a cluster with at least one worker")
    other = {w: v for w, v in versions.items() if v != afm_lab.__version__}
    if other:
        found = ", ".join(f"{w}: {v}" for w, v in sorted(other.items()))
        raise InputError("scheduler", scheduler, f"workers running afm_lab {afm_lab.__version__} like this "
                         f"process (found {found}); install the same version on the workers")
    return versions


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
    on_error: str = "raise",
) -> list:
    """Evaluate ``func(**task)`` for every task; returns the results in task order.

    ``executor``: an Executor instance (used as is), or "process" (default), "thread"
    or "serial". ``scheduler``: a Dask scheduler address ("tcp://host:port"); when given
    the tasks run on that cluster. ``func`` must be a module-level function (picklable).
    ``progress(fraction, status)`` is called as tasks finish; ``cancel.is_set()`` stops
    waiting, cancels pending tasks and raises Cancelled.

    A failing task does not stop the others. ``on_error="raise"`` (default): once every
    task has finished, the first failed task's exception is re-raised with ``results``
    (the finished results, None where a task failed) and ``failures`` (``TaskFailure``
    per failed task) attached, and one note per failure. ``on_error="keep"``: the results
    are returned with a ``TaskFailure`` in place of each failed task.
    """
    if on_error not in ON_ERROR:
        raise InputError("on_error", on_error, f"one of {ON_ERROR}")
    tasks = list(tasks)
    if not tasks:
        return []
    results: list = [None] * len(tasks)
    failures: list[TaskFailure] = []

    def finish() -> list:
        if not failures or on_error == "keep":
            for f in failures:
                results[f.index] = f
            return results
        first = failures[0].error
        first.results = list(results)  # type: ignore[attr-defined]
        first.failures = list(failures)  # type: ignore[attr-defined]
        for f in failures:
            first.add_note(str(f))
        raise first

    def failed(i: int, exc: BaseException) -> None:
        if isinstance(exc, (Cancelled, KeyboardInterrupt)):
            raise exc
        failures.append(TaskFailure(i, dict(tasks[i]), f"{type(exc).__name__}: {exc}", exc))

    if executor == "serial" and scheduler is None:
        for i, kw in enumerate(tasks):
            if cancel is not None and cancel.is_set():
                raise Cancelled("grid cancelled")
            try:
                results[i] = func(**kw)
            except Exception as exc:  # noqa: BLE001 - reported per task in finish()
                failed(i, exc)
            if progress is not None:
                progress((i + 1) / len(tasks), f"{i + 1}/{len(tasks)} tasks done")
        return finish()
    own: cf.Executor | None = None
    client = None
    cancelled = False
    if scheduler is not None:
        try:
            from distributed import Client
        except ImportError:  # pragma: no cover - dask is an optional extra
            raise InputError("scheduler", scheduler, "needs the 'dask' extra (pip install afm_lab[dask])") from None
        check_scheduler_address(scheduler)
        try:
            client = Client(scheduler, timeout=SCHEDULER_CONNECT_TIMEOUT_S)
        except Exception as exc:  # noqa: BLE001 - unreachable, or something else answers (it may send garbage)
            raise InputError("scheduler", scheduler,
                             f"a Dask scheduler that answers within {SCHEDULER_CONNECT_TIMEOUT_S:g} s",
                             f"{type(exc).__name__}: {exc}".splitlines()[0]) from None
        try:
            check_worker_versions(client, scheduler)
        except BaseException:
            client.close()
            raise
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
        pending = set(futures)
        done_count = 0
        while pending:
            done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                try:
                    results[futures[fut]] = fut.result()
                except Exception as exc:  # noqa: BLE001 - reported per task in finish()
                    failed(futures[fut], exc)
                done_count += 1
                if progress is not None:
                    progress(done_count / len(tasks), f"{done_count}/{len(tasks)} tasks done")
            if cancel is not None and cancel.is_set():
                for fut in pending:
                    fut.cancel()
                cancelled = True
                raise Cancelled("grid cancelled")
        return finish()
    finally:
        if own is not None:
            # After a cancel, do not block on tasks that are already running.
            own.shutdown(wait=not cancelled, cancel_futures=True)
        if client is not None:
            client.close()
