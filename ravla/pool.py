"""Worker pools for the stages that roll out many episodes (collect, evaluate): local processes or
a Ray cluster, behind one interface.

``backend: local`` (the default) is a ``spawn`` multiprocessing pool on this machine (fork is
unsafe beside torch's and MuJoCo's threads). ``backend: ray`` is Ray's drop-in
``ray.util.multiprocessing.Pool`` — the same initializer / ``imap`` contract, one actor per worker,
each reserving one CPU — on the cluster at ``address``: ``"auto"`` (a running cluster this machine
belongs to), ``"ray://host:10001"`` (Ray Client), or ``None`` to start a local Ray bound to
127.0.0.1. Ray is an optional extra (``pip install 'ravla[ray]'``).

One Ray session per process: the Ray a pool connects to (or starts) stays up for the pools after it
— collect's and then evaluate's in one ``ravla compose`` — and Ray stops it when the process exits.
Starting Ray again in a process that shut it down is fragile (ray-project/ray#3045, #31145), so
ravla does it only for a pool that names another address than the live session's; one that wants
more workers than the local Ray has CPUs is refused.

Nothing leaves the machine that the user did not point at: Ray's usage statistics are off
(``RAY_USAGE_STATS_ENABLED=0``, set before Ray is imported) and no dashboard is started.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import os
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Literal

from ravla.errors import RavlaError

log = logging.getLogger(__name__)

Backend = Literal["local", "ray"]


class WorkerPool:
    """``with WorkerPool(...) as pool: pool.imap(fn, items)``; ``fn`` and ``items`` must pickle."""

    def __init__(
        self,
        workers: int,
        initializer: Callable[..., None],
        initargs: tuple[Any, ...],
        *,
        backend: Backend = "local",
        address: str | None = None,
        where: str = "backend",
    ):
        self.workers, self.backend, self.address, self.where = workers, backend, address, where
        self._init = (initializer, initargs)
        self._pool: Any = None

    def __enter__(self) -> WorkerPool:
        initializer, initargs = self._init
        if self.backend == "ray":
            from ray.util.multiprocessing import Pool as RayPool

            _connect_ray(self.address, self.workers, self.where)
            self._pool = RayPool(self.workers, initializer=initializer, initargs=initargs)
        else:
            self._pool = mp.get_context("spawn").Pool(self.workers, initializer=initializer, initargs=initargs)
        return self

    def __exit__(self, *exc: Any) -> None:
        # Ray's pool actors are killed, not asked to exit, even when every result is in: an actor
        # that exits by itself can spin in gRPC's shutdown with its CPU still held (seen with
        # ray 2.61 / grpcio 1.86 on collect's workers), and the next pool then waits for that CPU.
        if exc[0] is not None or self.backend == "ray":
            self._pool.terminate()
        else:
            self._pool.close()
        self._pool.join()

    def imap(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """Results in the order of ``items``."""
        return self._pool.imap(fn, items)

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """Results as they finish."""
        return self._pool.imap_unordered(fn, items)


def _connect_ray(address: str | None, workers: int, where: str) -> bool:
    """Connect to Ray at ``address`` (``None``: a local Ray with a CPU per core, or per worker where
    there are more), or keep the session this process already has there; True when this call
    started a new session."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
        from ray._private import ray_constants
    except ImportError:
        raise RavlaError("backend 'ray' needs Ray: pip install 'ravla[ray]'", where=where) from None
    if ray.is_initialized():
        if _session.get("address", address) != address:
            _stop_ray()  # another cluster was asked for: the one case that starts Ray again
        elif workers > _session.get("cpus", workers):
            raise RavlaError(
                f"{workers} workers, but the local Ray an earlier stage started in this process has "
                f"{_session['cpus']} CPUs (ravla does not start Ray twice in one process); give the stages "
                "no more workers than this machine's cores, or a running cluster (address: auto)",
                where=where,
            )
        else:
            return False  # the session of the pools before this one (or the user's own ray.init)
    opts: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        # A Ray of our own on this machine, reachable on loopback only. On Linux Ray replaces
        # 127.0.0.1 by the address of the default route's interface unless its single-machine mode
        # is on (the switch it uses on macOS/Windows, read once at import).
        _session["cluster"] = ray_constants.ENABLE_RAY_CLUSTER
        ray_constants.ENABLE_RAY_CLUSTER = False
        _session["cpus"] = max(workers, os.cpu_count() or 1)  # room for every later stage's workers
        opts.update(num_cpus=_session["cpus"], _node_ip_address="127.0.0.1")
    try:
        ray.init(address=address, **opts)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        _stop_ray()
        raise RavlaError(
            f"cannot reach the Ray cluster at {address!r}: {str(exc).splitlines()[0]}", where=f"{where} address"
        ) from None
    _session["address"] = address  # Ray's own exit hook stops the session with the process
    log.info("ray: %s", "started a local cluster" if address is None else f"connected to {address}")
    return True


# The session ravla connected: "address" it was asked for (None: local), "cpus" of a local one,
# "cluster" Ray's cluster mode before a local Ray of ours.
_session: dict[str, Any] = {}


def _stop_ray() -> None:
    """Stop the Ray session this process has and give Ray its cluster mode back."""
    import ray
    from ray._private import ray_constants

    ray.shutdown()
    _session.pop("address", None)
    _session.pop("cpus", None)
    if "cluster" in _session:
        ray_constants.ENABLE_RAY_CLUSTER = _session.pop("cluster")
