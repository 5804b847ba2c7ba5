"""Parallelism of the pipeline, in one place: the graph builders beside the reader (`GraphPool`)
and forked workers for the geometric check (`fork_map`).

Processes, not threads, where fork is safe: building a graph or checking a shortlist is many
medium-sized numpy calls, and in threads they wait for the GIL behind the reader (first 90 s of
the bench drive, 2 cores: 2 threads no faster than 1). A graph worker is handed its builder (small)
with each cloud; a geometry worker's inputs (every graph) are too large to send per task, so they
are handed to the pool's initializer and inherited through the fork, never pickled; the parent
keeps none.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sgpr_logs.pipeline.stages import GraphBuilder
    from sgpr_logs.records import NodeGraph

# Clouds handed to each graph worker ahead of the results taken back: room for the reader to run
# on while the workers catch up (each holds its xyz and labels, about 2 MB at 120k points).
INFLIGHT_PER_WORKER = 2
GRAPH_WORKER_NICENESS = 5

# A forked geometry worker's inputs, set by the pool's initializer in the child only (empty in the
# parent). A module-level name because a process pool sends a task's function by its qualified
# name: that is the only way the task can reach what the child inherited through the fork.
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


def timed_graph(graph_of: GraphBuilder, xyz: np.ndarray, labels: np.ndarray) -> tuple[NodeGraph, float]:
    """(graph, seconds to build it)."""
    t0 = time.perf_counter()
    graph = graph_of(xyz, labels)
    return graph, time.perf_counter() - t0


class GraphPool:
    """`submit(xyz, labels)` -> a job, `result(job)` -> (graph, seconds): built here at once for
    one worker, else on `workers` processes (threads where fork is not safe). The builder goes
    with each cloud, so it must pickle (a `stages.GraphBuilder`).

    The processes are forked at once, before the reader starts its threads, so they copy a quiet
    process and never re-import the caller's script.
    """

    def __init__(self, graph_of: GraphBuilder, workers: int) -> None:
        self.graph_of = graph_of
        self.pool: Executor | None = None
        if workers <= 1:
            return
        if not can_fork():
            self.pool = ThreadPoolExecutor(workers, thread_name_prefix="graphs")
            return
        self.pool = _forked_pool(workers, None, GRAPH_WORKER_NICENESS)
        for job in [self.pool.submit(int, 0) for _ in range(workers)]:  # start them now
            job.result()

    def submit(self, xyz: np.ndarray, labels: np.ndarray) -> Any:
        if self.pool is None:
            return timed_graph(self.graph_of, xyz, labels)
        return self.pool.submit(timed_graph, self.graph_of, xyz, labels)

    def result(self, job: Any) -> tuple[NodeGraph, float]:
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
