"""Ray as the engine beyond one machine: the toolkit's pieces of work as Ray tasks (issue 17).

Every stage that splits its work into independent pieces (the simulator's dialog batches, the
dataset build's trajectories and shards, a training product's stacks, the folds' evaluations and
the truth's rollouts) hands them to one pool (:func:`backchannel._workers.worker_pool`). With a
cluster connected (:func:`connected`, the CLI's ``--ray ADDRESS``), that pool is a :class:`RayPool`:
each piece becomes a Ray task of one CPU, which reads its inputs from and writes its outputs to the
shared path the command was given (never through Ray's object store: a piece returns a small
summary), and Ray retries a piece whose node died. Because the pieces are the same and are joined
in the same order, the outputs are byte for byte those of the same command without Ray.

Ray is an optional extra (``pip install 'backchannel[ray]'``); without it every command works as
before, and ``--ray`` says in one line how to install it.
"""

from __future__ import annotations

import contextlib
import os
import re
import socket
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from typing import Any

from backchannel._threads import one_thread
from backchannel.errors import BackchannelError, ParameterError

__all__ = ["RAY_INSTALL", "RayPool", "active", "cluster_cpus", "connected"]

RAY_INSTALL = "pip install 'backchannel[ray]'"
_RETRIES = 5
"""How often Ray reruns a piece whose worker or node died (each piece is idempotent: it rewrites its
own output files atomically, and a training piece resumes its runs' checkpoints)."""

_PROBE_S = 5.0
"""Seconds to wait for a head node's port to accept a connection before giving up on the address."""

_state: dict[str, Any] = {"active": False}


def active() -> bool:
    """Whether this process is connected to a Ray cluster through :func:`connected`."""
    return bool(_state["active"])


def cluster_cpus() -> int:
    """The CPUs of the connected cluster (all nodes), at least 1."""
    import ray

    return max(1, int(ray.cluster_resources().get("CPU", 1)))


def _import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise ParameterError(f"--ray: Ray is not installed; install it with {RAY_INSTALL}") from None
    return ray


@contextlib.contextmanager
def connected(address: str | None) -> Iterator[None]:
    """Run the body with every pool of the toolkit on the Ray cluster at ``address`` (None: no Ray).

    ``address`` is ``auto`` (the cluster this machine belongs to, as ``ray start`` left it),
    ``HOST:PORT`` (a head node's GCS address) or ``local`` (start a one-machine Ray instance for this
    command, with every core). The driver leaves the cluster when the body ends, however it ends.
    """
    if address is None:
        yield
        return
    if address not in ("auto", "local") and not re.fullmatch(r"[A-Za-z0-9.\-]+:[0-9]{1,5}", address):
        raise ParameterError(f"--ray {address!r}: expected auto, local or HOST:PORT of a Ray head node")
    ray = _import_ray()
    if address not in ("auto", "local"):  # Ray itself retries a silent address for minutes
        host, port = address.rsplit(":", 1)
        try:
            socket.create_connection((host, int(port)), timeout=_PROBE_S).close()
        except OSError as exc:
            raise ParameterError(
                f"--ray {address}: no Ray head node answers there ({exc.strerror or type(exc).__name__}); "
                "start one with ray start --head, or pass its GCS address"
            ) from None
    options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "configure_logging": False}
    try:
        if address == "local":
            ray.init(num_cpus=len(os.sched_getaffinity(0)), **options)
        else:
            ray.init(address=address, **options)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        first = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise ParameterError(f"--ray {address}: could not connect to a Ray cluster ({first})") from None
    _state["active"] = True
    try:
        yield
    finally:
        _state["active"] = False
        ray.shutdown()


def _piece(cwd: str, function: Callable[..., Any], args: tuple[Any, ...], kwargs: dict[str, Any]) -> tuple[bool, Any]:
    """A Ray task: ``function(*args, **kwargs)`` in a worker of one thread, in the driver's folder.

    A path the user gave relative to the driver's working folder means the same file in the task:
    the task runs in that folder, where the node has it (a shared file system mounted at the same
    place on every node); a node without it keeps its own, and absolute paths work everywhere.

    A user-facing error comes back as a value (so the driver re-raises it as itself, with its one-line
    message, rather than as Ray's wrapper with a remote traceback); anything else is a bug and stays
    Ray's error, traceback included.
    """
    one_thread()
    if os.path.isdir(cwd):
        os.chdir(cwd)
    try:
        return True, function(*args, **kwargs)
    except BackchannelError as exc:
        return False, exc


class RayPool:
    """The :class:`concurrent.futures.Executor` subset the toolkit's pools use, on Ray tasks.

    ``submit`` returns a standard :class:`~concurrent.futures.Future`, so ``as_completed`` and
    ``result()`` work as with a process pool. Each task declares one CPU; Ray places it on any node
    with one free and reruns it (up to a few times) if that node dies.
    """

    def __init__(self) -> None:
        ray = _import_ray()
        self._ray = ray
        self._task = ray.remote(num_cpus=1, max_retries=_RETRIES)(_piece)
        self._refs: list[Any] = []

    def submit(self, function: Callable[..., Any], /, *args: Any, **kwargs: Any) -> Future[Any]:
        """Run ``function(*args, **kwargs)`` as a Ray task; its result (or error) as a Future."""
        ref = self._task.remote(os.getcwd(), function, args, kwargs)
        self._refs.append(ref)
        done: Future[Any] = Future()

        def settle(inner: Future[Any]) -> None:
            try:
                ok, value = inner.result()
            except self._ray.exceptions.RayTaskError as exc:  # a bug in the piece: its traceback kept
                done.set_exception(exc)
                return
            except self._ray.exceptions.RayError as exc:  # its worker or node died more often than Ray retries
                done.set_exception(
                    BackchannelError(
                        f"the Ray cluster lost a piece of work {_RETRIES + 1} times ({type(exc).__name__}: "
                        f"{str(exc).splitlines()[0] if str(exc) else ''}); what finished is kept: rerun the "
                        "same command to resume (train: with --resume)"
                    )
                )
                return
            if ok:
                done.set_result(value)
            else:
                done.set_exception(value)

        ref.future().add_done_callback(settle)
        return done

    def __enter__(self) -> RayPool:
        return self

    def __exit__(self, kind: object, exc: object, tb: object) -> None:
        if exc is not None:  # the command failed: the pieces still queued or running are of no use
            for ref in self._refs:
                with contextlib.suppress(Exception):
                    self._ray.cancel(ref, force=True)
