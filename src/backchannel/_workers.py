"""Worker processes of one thread each: the pools that share a machine's cores among pieces of work.

Every pool of the toolkit runs one piece per core, so a worker that opened thread pools of its own
(PyTorch's intra-op threads, OpenBLAS's behind NumPy, OpenMP's behind faiss) would oversubscribe the
cores, and an idle OpenMP or OpenBLAS thread spins before it sleeps: on 2 cores, measured, the
evaluation stage of ``reproduce --quick`` took 128 s with NumPy's default BLAS threads and 108 s
with one per worker. :func:`spawn_pool` gives every pool the same start: spawned processes, one thread each.

A worker also ends with the process that started it (:func:`pool_worker`): a pool's own shutdown
never runs when its parent is killed (SIGKILL, or a SIGTERM that Python does not turn into an
exception), and its workers would otherwise finish their queue, and hold the cores, for nothing.

With a Ray cluster connected (:mod:`backchannel.cluster`), :func:`worker_pool` hands the same pieces
to Ray tasks instead, and :func:`in_parallel` sends even a single piece there (the cluster, not this
machine, is where the work belongs).
"""

from __future__ import annotations

import multiprocessing
import os
import threading
import time
from concurrent.futures import Executor, ProcessPoolExecutor
from typing import Any, Literal

from backchannel import cluster
from backchannel._threads import one_thread

__all__ = ["default_workers", "in_parallel", "pool_worker", "spawn_pool", "worker_pool"]

_PARENT_POLL_S = 1.0


def pool_worker(parent: int) -> None:
    """A pool initializer: :func:`one_thread`, and exit as soon as process ``parent`` is gone.

    ``parent`` is the pid of the process that makes the pool (``os.getpid()`` there): once it dies
    this process is re-parented, which a daemon thread notices within a second and ends the
    process at once (its piece of work is lost; a resumed run redoes it).
    """
    one_thread()

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(_PARENT_POLL_S)
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def spawn_pool(workers: int) -> ProcessPoolExecutor:
    """A pool of ``workers`` spawned processes, each of one thread and ending with this one (:func:`pool_worker`)."""
    return ProcessPoolExecutor(
        max_workers=workers,
        mp_context=multiprocessing.get_context("spawn"),
        initializer=pool_worker,
        initargs=(os.getpid(),),
    )


def default_workers() -> int:
    """Pieces at once when the user named none: the cluster's CPUs when Ray is connected, else this machine's."""
    return cluster.cluster_cpus() if cluster.active() else len(os.sched_getaffinity(0))


def in_parallel(workers: int) -> bool:
    """Whether ``workers`` pieces at once need a pool (more than one, or a Ray cluster to run them on)."""
    return workers > 1 or cluster.active()


def worker_pool(workers: int, start: Literal["spawn", "fork"] = "spawn") -> Executor | Any:
    """The pool of a stage: Ray tasks when a cluster is connected, else ``workers`` local processes.

    ``start`` is the local processes' start method: ``spawn`` for stages that import PyTorch or faiss
    (a forked OpenMP runtime can deadlock), ``fork`` for the cheap NumPy-only workers.
    """
    if cluster.active():
        return cluster.RayPool()
    if start == "spawn":
        return spawn_pool(workers)
    return ProcessPoolExecutor(max_workers=workers, initializer=pool_worker, initargs=(os.getpid(),))
