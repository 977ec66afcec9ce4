"""One thread per library in this process: the start every worker of the toolkit's pools gets.

A leaf module (it imports nothing of the toolkit), so that the local pools
(:mod:`backchannel._workers`) and the Ray tasks (:mod:`backchannel.cluster`) share it without
importing each other.
"""

from __future__ import annotations

import os
import sys

__all__ = ["one_thread"]

_THREAD_VARIABLES = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")


def one_thread() -> None:
    """Limit this process to one thread per library (a pool initializer).

    The environment variables hold for the libraries a spawned worker loads later; the libraries
    a forked worker inherits already loaded are limited in place (threadpoolctl, and PyTorch's own).
    """
    for name in _THREAD_VARIABLES:
        os.environ[name] = "1"
    if "numpy" in sys.modules:
        from threadpoolctl import threadpool_limits

        threadpool_limits(limits=1)
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)
