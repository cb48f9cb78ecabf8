"""The executor seam for batch work (demonstrations, relabelling, large evaluations).

Work goes through a concurrent.futures-style executor: a serial one in this process (jobs = 1), a
local process pool (jobs > 1, the default for heavy work), or a dask.distributed cluster's executor
(scheduler = "tcp://host:8786", optional extra).  Work items carry their own inputs and seeds, so the
results do not depend on the executor or the number of workers.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
from typing import Any, Callable, Iterable, Optional

from .progress import Progress


class SerialExecutor(cf.Executor):
    """Runs each submitted call at once in this process (deterministic, debuggable)."""

    def submit(self, fn, /, *args, **kwargs):
        fut = cf.Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - delivered through the future like a pool would
            fut.set_exception(exc)
        return fut


def default_jobs() -> int:
    """The CPUs this process may run on (1 when pinned to one core)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:
        return max(1, os.cpu_count() or 1)


def make_executor(jobs: int = 1, scheduler: Optional[str] = None) -> cf.Executor:
    """An executor: dask's for a scheduler address, else a process pool of `jobs`, else serial."""
    if scheduler:
        try:
            from distributed import Client
        except ImportError as exc:
            raise RuntimeError("--scheduler needs dask.distributed: pip install 'dask[distributed]'") from exc
        client = Client(scheduler)
        executor = client.get_executor()
        executor._adaptive_reach_client = client  # keep the client alive with its executor
        shutdown = executor.shutdown

        def shutdown_and_close(wait=True, **kwargs):   # the client goes with its executor
            try:
                shutdown(wait=wait, **kwargs)
            finally:
                client.close()
        executor.shutdown = shutdown_and_close
        return executor
    if jobs <= 1:
        return SerialExecutor()
    # spawn: workers start clean (no inherited DDS participants or BLAS thread pools).
    return cf.ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"))


def run_items(fn: Callable[[Any], Any], items: Iterable[Any], executor: cf.Executor, label: str,
              on_result: Optional[Callable[[int, Any], None]] = None, show: bool = True) -> list:
    """fn(item) for every item through the executor, with a progress bar; results in item order.

    on_result(index, result) is called in this process as each item finishes (e.g. to write its bag),
    so finished work is kept even if a later item fails.
    """
    items = list(items)
    progress = Progress(len(items), label, enabled=show)
    results: list = [None] * len(items)
    try:
        if isinstance(executor, SerialExecutor):
            # One at a time, each result handed on before the next starts: a serial run that is
            # stopped keeps everything finished so far (its submit() would run them all up front).
            for i, item in enumerate(items):
                results[i] = fn(item)
                if on_result is not None:
                    on_result(i, results[i])
                progress.update(i + 1)
            return results
        futures = {executor.submit(fn, item): i for i, item in enumerate(items)}
        for done, fut in enumerate(cf.as_completed(futures), start=1):
            i = futures[fut]
            results[i] = fut.result()
            if on_result is not None:
                on_result(i, results[i])
            progress.update(done)
    finally:
        progress.close()
    return results
