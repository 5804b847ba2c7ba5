"""Parallelism of the pipeline, in one place: the graph builders beside the reader (`GraphPool`)
and forked workers for the geometric check (`fork_map`).

Processes, not threads, where fork is safe: building a graph or checking a shortlist is many
medium-sized numpy calls, and in threads they wait for the GIL behind the reader (first 90 s of
the bench drive, 2 cores: 2 threads no faster than 1). A worker's inputs are handed to its
initializer and inherited through the fork, never pickled per task; the parent keeps none.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import numpy as np

# Clouds handed to each graph worker ahead of the results taken back: room for the reader to run
# on while the workers catch up (each holds its xyz and labels, about 2 MB at 120k points).
INFLIGHT_PER_WORKER = 2
GRAPH_WORKER_NICENESS = 5

# In a worker process only: what its pool's initializer handed it. Empty in the parent.
_in_worker: dict[str, Any] = {}


def can_fork() -> bool:
    """Fork only on Linux: macOS lists it but its system libraries are unsafe after a fork, and
    spawned workers would re-import the caller's script (an unguarded one would never end)."""
    import sys
    from multiprocessing import get_all_start_methods

    return sys.platform.startswith("linux") and "fork" in get_all_start_methods()


def _init_worker(state: Any, niceness: int) -> None:
    import contextlib
    import os
    import signal

    _in_worker["state"] = state
    # Ctrl-C is the parent's to handle: a worker dying of it would print its own traceback.
    with contextlib.suppress(ValueError, OSError):
        signal.signal(signal.SIGINT, signal.SIG_IGN)
    if niceness:  # the reader feeds the graph workers: when cores are short it should run first
        with contextlib.suppress(AttributeError, OSError):
            os.nice(niceness)


def _call_in_worker(fn: Callable, *args: Any) -> Any:
    return fn(_in_worker["state"], *args)


def _forked_pool(workers: int, state: Any, niceness: int = 0):
    from concurrent.futures import ProcessPoolExecutor
    from multiprocessing import get_context

    return ProcessPoolExecutor(
        workers, mp_context=get_context("fork"), initializer=_init_worker, initargs=(state, niceness)
    )


def timed_graph(graph_of: Callable, xyz: np.ndarray, labels: np.ndarray) -> tuple[Any, float]:
    """(graph, seconds to build it)."""
    t0 = time.perf_counter()
    graph = graph_of(xyz, labels)
    return graph, time.perf_counter() - t0


class GraphPool:
    """`submit(xyz, labels)` -> a job, `result(job)` -> (graph, seconds): built here at once for
    one worker, else on `workers` processes (threads where fork is not safe, and for a builder
    that cannot be sent to a process, such as a test's closure).

    The processes are forked at once, before the reader starts its threads, so they copy a quiet
    process and never re-import the caller's script.
    """

    def __init__(self, graph_of: Callable, workers: int) -> None:
        self.graph_of = graph_of
        self.processes = False
        self.pool: Any = None
        if workers <= 1:
            return
        from multiprocessing.reduction import ForkingPickler

        try:
            ForkingPickler.dumps(graph_of)
            self.processes = can_fork()
        except Exception:  # a local function: threads share it
            self.processes = False
        if not self.processes:
            self.pool = ThreadPoolExecutor(workers, thread_name_prefix="graphs")
            return
        self.pool = _forked_pool(workers, graph_of, GRAPH_WORKER_NICENESS)
        for job in [self.pool.submit(int, 0) for _ in range(workers)]:  # start them now
            job.result()

    def submit(self, xyz: np.ndarray, labels: np.ndarray) -> Any:
        if self.pool is None:
            return timed_graph(self.graph_of, xyz, labels)
        if self.processes:
            return self.pool.submit(_call_in_worker, timed_graph, xyz, labels)
        return self.pool.submit(timed_graph, self.graph_of, xyz, labels)

    def result(self, job: Any) -> tuple[Any, float]:
        return job.result() if isinstance(job, Future) else job

    def shutdown(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def fork_map(fn: Callable, state: Any, tasks: Sequence[Any], workers: int) -> Iterator[Any]:
    """`fn(state, task)` for each task on `workers` forked processes, results in task order.
    `state` is inherited through the fork (a task is just what is small: indices)."""
    pool = _forked_pool(workers, state)
    try:
        for job in [pool.submit(_call_in_worker, fn, t) for t in tasks]:
            yield job.result()
    finally:  # on an error (or Ctrl-C) the tasks not started yet are dropped, not run
        pool.shutdown(wait=True, cancel_futures=True)
