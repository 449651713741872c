"""Running pvbench's work on Ray (the optional ``ray`` extra: ``pip install 'pvbench[ray]'``).

``pvbench render --executor ray`` and ``pvbench evaluate --executor ray``
hand their work to Ray as tasks. :func:`session` connects to a running
cluster (``--ray-address``) or starts a local instance on the loopback
address with the requested number of CPUs, and shuts down what it started.
A local instance listens on 127.0.0.1 only (:data:`LOOPBACK_ENV`, set
before ray is imported). A session inside an already initialised Ray (a user's own driver script) uses
that one and leaves it running.

An address is checked with a plain TCP connection first, so an unreachable
one fails in seconds with its name in the error, not after Ray's own
connection retries.
"""

from __future__ import annotations

import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager

from pvbench.errors import PvbenchError

__all__ = ["EXECUTORS", "INSTALL_HINT", "check_reachable", "import_ray", "result", "session"]

#: where the work of ``render`` and ``evaluate`` runs
EXECUTORS = ("local", "ray")
#: how to get Ray
INSTALL_HINT = "pip install 'pvbench[ray]'"
#: Ray's switch between a cluster node (servers on the machine's address) and a single machine
#: (servers on 127.0.0.1); "0" for the local instances pvbench starts
LOOPBACK_ENV = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def import_ray():
    """The ``ray`` module, or a :class:`PvbenchError` naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise PvbenchError(f"--executor ray needs Ray, which is not installed here; install the extra: {INSTALL_HINT}") from None
    return ray


def _host_port(address: str) -> tuple[str, int]:
    text = address.strip()
    for prefix in ("ray://", "http://", "https://"):
        if text.startswith(prefix):
            text = text[len(prefix):]
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise PvbenchError(f"--ray-address {address!r}: expected HOST:PORT (for example 127.0.0.1:6379 or "
                           f"ray://head:10001), or 'auto' for the cluster this machine belongs to")
    return host.strip("[]"), int(port)


def check_reachable(address: str, timeout_s: float = 5.0) -> None:
    """Raise a clear :class:`PvbenchError` unless ``address`` (``HOST:PORT``, ``ray://HOST:PORT``) accepts a TCP connection."""
    if address == "auto":
        return
    host, port = _host_port(address)
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise PvbenchError(f"--ray-address {address}: no Ray cluster answers there ({why}); start one with "
                           f"`ray start --head` or leave --ray-address out to run a local instance") from None


@contextmanager
def session(address: str | None = None, num_cpus: int | None = None) -> Iterator[object]:
    """Yield the ``ray`` module with a connected runtime.

    Args:
        address: a cluster to join (``HOST:PORT``, ``ray://HOST:PORT``, ``auto``);
            None starts a local instance on 127.0.0.1.
        num_cpus: CPUs of a local instance (None: Ray's default, every core).
    """
    if not address:
        # a local instance serves this machine only: Ray then binds every server to 127.0.0.1 (read when
        # ray is first imported, by this process and by the processes it starts)
        os.environ.setdefault(LOOPBACK_ENV, "0")
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    opts = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
    if address:
        check_reachable(address)
        try:
            ray.init(address=address, **opts)
        except (ConnectionError, RuntimeError, ValueError) as exc:
            raise PvbenchError(f"--ray-address {address}: could not join the Ray cluster ({exc})") from None
    else:
        ray.init(num_cpus=num_cpus, **opts)
    try:
        yield ray
    finally:
        ray.shutdown()


def result(ray, ref, what: str):
    """``ray.get(ref)``; a task's own :class:`PvbenchError` is raised as it is, any other failure as one naming ``what``."""
    try:
        return ray.get(ref)
    except ray.exceptions.RayError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, PvbenchError):
            raise cause from None
        raise PvbenchError(f"{what} failed: {exc}") from None
