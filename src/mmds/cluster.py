"""Ray, for collection and evaluation sweeps beyond one machine (the optional ``ray`` extra).

``mmds collect --backend ray`` and ``mmds sweep --backend ray`` connect with :func:`connected`:
to the cluster at ``--ray-address`` (``auto``: the one ``ray start`` left on this machine, or
``RAY_ADDRESS``; ``HOST:PORT``: a head node's GCS port), or without an address to a private Ray
started for the command and stopped after it. A ``HOST:PORT`` is probed with a plain TCP connect
first (5 s): ``ray.init`` itself waits minutes for an address nobody answers on.

Workers report progress through one small :class:`_Counter` actor; :class:`Throttled` batches a
worker's per-frame ticks into at most two actor calls a second.
"""

from __future__ import annotations

import contextlib
import logging
import os
import socket
import sys
import tempfile
import time
from collections.abc import Callable, Iterator

from mmds.errors import MmdsError, MmdsRuntimeError

BACKENDS = ("local", "ray")
_PROBE_S = 5.0


def require_ray():
    """The ``ray`` module, or a one-line error saying how to install it."""
    try:
        import ray
    except ImportError:
        raise MmdsError("--backend ray needs Ray: pip install 'mmds-toolkit[ray]' (or use --backend local)") from None
    return ray


def check_backend(backend: str) -> None:
    if backend not in BACKENDS:
        raise MmdsError(f"unknown --backend {backend!r}: choose local or ray")


def check_address(address: str) -> None:
    """Refuse a malformed ``--ray-address``, or a ``HOST:PORT`` that does not accept a TCP connection
    within 5 s (before anything is written)."""
    address = address or os.environ.get("RAY_ADDRESS", "")
    if address == "auto":  # the address `ray start` left on this machine: a stale one must not hang ray.init
        try:
            from ray._private.services import canonicalize_bootstrap_address

            address = canonicalize_bootstrap_address("auto") or ""
        except ConnectionError:
            raise MmdsRuntimeError("--ray-address auto: no Ray cluster was started on this machine: start one "
                                   "with `ray start --head`, or give --ray-address HOST:PORT") from None
        except Exception:  # noqa: BLE001 - Ray's private helper changed: let ray.init find it
            return
    if address:
        _probe(address.removeprefix("ray://"))


def _probe(address: str) -> None:
    host, sep, port = address.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise MmdsError(f"--ray-address {address!r}: give auto or HOST:PORT (the head's port, e.g. 127.0.0.1:6379)")
    try:
        with socket.create_connection((host.strip("[]"), int(port)), timeout=_PROBE_S):
            pass
    except OSError as exc:
        raise MmdsRuntimeError(f"cannot reach the Ray cluster at {address} ({exc.strerror or exc}): start it with "
                               f"`ray start --head --port {port}` or check --ray-address") from None


@contextlib.contextmanager
def connected(address: str = "", local_cpus: int | None = None) -> Iterator:
    """``with connected(address) as ray:`` a connection for the command's lifetime.

    ``address`` empty and no ``RAY_ADDRESS``: a private local Ray with ``local_cpus`` CPUs (dashboard
    off). An already initialised Ray (a caller's) is used as it is and left running.
    """
    ray = require_ray()
    if ray.is_initialized():
        yield ray
        return
    kw: dict = {"logging_level": logging.ERROR, "log_to_driver": False}
    os.environ.setdefault("RAY_BACKEND_LOG_LEVEL", "fatal")  # Ray's C++ warnings on stderr (e.g. no internet)
    check_address(address)
    address = address or os.environ.get("RAY_ADDRESS", "")
    if address:
        kw["address"] = address
    else:
        kw.update(num_cpus=local_cpus, include_dashboard=False)
    _cluster_messages_to_stderr()
    try:
        with _quiet_stderr():
            ray.init(**kw)
    except ConnectionError as exc:
        raise MmdsRuntimeError(f"no Ray cluster found ({str(exc).split('.')[0]}): start one with `ray start --head`, "
                               "or give --ray-address HOST:PORT") from None
    except Exception as exc:  # noqa: BLE001 - ray.exceptions.AuthenticationError and friends
        if "auth" in type(exc).__name__.lower() or "token" in str(exc).lower():
            raise MmdsRuntimeError("the Ray cluster wants its authentication token: copy `ray get-auth-token` from "
                                   "the head node to ~/.ray/auth_token (or set RAY_AUTH_TOKEN_PATH)") from None
        raise
    try:
        yield ray
    finally:
        ray.shutdown()


def _cluster_messages_to_stderr() -> None:
    """Ray's driver prints the cluster's error messages (a node died, with its last log lines) on
    stdout, where they would break ``--json``: they go to stderr with ``MMDS_DEBUG``, else nowhere
    (the command's own summary says what happened). Ray 2.61's ``_private.worker.print_to_stdstream``."""
    from ray._private import worker

    original = getattr(worker, "print_to_stdstream", None)
    if original is None or getattr(original, "mmds", False):
        return

    def to_stderr(data, ignore_prefix: bool):
        if os.environ.get("MMDS_DEBUG"):
            original(dict(data, is_err=True), ignore_prefix)

    to_stderr.mmds = True
    worker.print_to_stdstream = to_stderr


@contextlib.contextmanager
def _quiet_stderr() -> Iterator[None]:
    """Ray's C++ core writes warnings straight to file descriptor 2 while it connects (that it cannot
    reach 8.8.8.8 to find its own address, its log level): hidden unless ``MMDS_DEBUG`` is set."""
    if os.environ.get("MMDS_DEBUG"):
        yield
        return
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with tempfile.TemporaryFile() as sink:
            os.dup2(sink.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def check_fits(ray, cpus: float, gpus: float, what: str) -> None:
    """Refuse a request no live node can hold (Ray would leave it pending forever, silently)."""
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    if nodes and not any(n.get("CPU", 0) >= cpus and n.get("GPU", 0) >= gpus for n in nodes):
        most = max(nodes, key=lambda n: (n.get("GPU", 0), n.get("CPU", 0)))
        raise MmdsError(f"{what}: {cpus:g} CPUs and {gpus:g} GPUs, but no node of the cluster has that (the "
                        f"largest: {most.get('CPU', 0):g} CPUs, {most.get('GPU', 0):g} GPUs): ask for less")


def counter(name: str):
    """A progress counter actor (no CPU) called ``name`` on the driver's node (it lives as long as the
    driver does, whichever worker node is lost): workers ``add``, the driver ``take``s."""
    ray = require_ray()
    from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

    here = NodeAffinitySchedulingStrategy(ray.get_runtime_context().get_node_id(), soft=True)

    @ray.remote(num_cpus=0, max_restarts=-1, scheduling_strategy=here)
    class _Counter:
        def __init__(self):
            self.n = 0

        def add(self, n: int) -> None:
            self.n += n

        def take(self) -> int:
            n, self.n = self.n, 0
            return n

    return _Counter.options(name=name).remote()


class Throttled:
    """A worker's ``progress(n)`` callback that forwards to the counter at most every ``every`` s."""

    def __init__(self, counter_actor, every: float = 0.5):
        self.actor, self.every, self.pending, self.last = counter_actor, every, 0, time.monotonic()

    def __call__(self, n: int = 1) -> None:
        self.pending += n
        if time.monotonic() - self.last >= self.every:
            self.flush()

    def flush(self) -> None:
        if self.pending and self.actor is not None:
            with contextlib.suppress(Exception):  # the driver's counter gone: progress is only shown
                self.actor.add.remote(self.pending)
        self.pending, self.last = 0, time.monotonic()


def drain(counter_actor, progress: Callable[[int], None] | None) -> None:
    """Move the counter's frames to the driver's progress bar."""
    if progress is None or counter_actor is None:
        return
    ray = require_ray()
    try:
        n = ray.get(counter_actor.take.remote(), timeout=10)
    except (ray.exceptions.RayActorError, ray.exceptions.GetTimeoutError):
        return  # a lost count only slows the bar; the work itself is unaffected
    if n:
        progress(n)


def worker_environment(num_gpus: float) -> None:
    """In a Ray worker before it renders: the renderer on the GPU Ray gave it (EGL), software
    rasterisation single-threaded otherwise (as local collection)."""
    ray = require_ray()
    gpus = ray.get_gpu_ids() if num_gpus else []
    if gpus:
        os.environ.setdefault("MUJOCO_GL", "egl")
        os.environ.setdefault("MUJOCO_EGL_DEVICE_ID", str(gpus[0]))
    else:
        os.environ.setdefault("LP_NUM_THREADS", "0")
