"""Worker pools for the stages that roll out many episodes (collect, evaluate): local processes or
a Ray cluster, behind one interface.

``backend: local`` (the default) is a ``spawn`` multiprocessing pool on this machine (fork is
unsafe beside torch's and MuJoCo's threads). ``backend: ray`` is Ray's drop-in
``ray.util.multiprocessing.Pool`` — the same initializer / ``imap`` contract, one actor per worker,
each reserving one CPU — on the cluster at ``address``: ``"auto"`` (a running cluster this machine
belongs to), ``"ray://host:10001"`` (Ray Client), or ``None`` to start a local Ray for the run,
bound to 127.0.0.1, and stop it afterwards. Ray is an optional extra (``pip install 'ravla[ray]'``).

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
        self._started_ray = False

    def __enter__(self) -> WorkerPool:
        initializer, initargs = self._init
        if self.backend == "ray":
            from ray.util.multiprocessing import Pool as RayPool

            self._started_ray = _connect_ray(self.address, self.workers, self.where)
            self._pool = RayPool(self.workers, initializer=initializer, initargs=initargs)
        else:
            self._pool = mp.get_context("spawn").Pool(self.workers, initializer=initializer, initargs=initargs)
        return self

    def __exit__(self, *exc: Any) -> None:
        if exc[0] is not None:
            self._pool.terminate()
        else:
            self._pool.close()
        self._pool.join()
        if self._started_ray:
            _stop_ray()

    def imap(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """Results in the order of ``items``."""
        return self._pool.imap(fn, items)

    def imap_unordered(self, fn: Callable[[Any], Any], items: Iterable[Any]) -> Iterator[Any]:
        """Results as they finish."""
        return self._pool.imap_unordered(fn, items)


def _connect_ray(address: str | None, workers: int, where: str) -> bool:
    """Connect to Ray (or start a local one); True when this call started it."""
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")
    try:
        import ray
        from ray._private import ray_constants
    except ImportError:
        raise RavlaError("backend 'ray' needs Ray: pip install 'ravla[ray]'", where=where) from None
    if ray.is_initialized():
        return False
    opts: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
    if address is None:
        # A Ray of our own on this machine, for this run, reachable on loopback only. On Linux Ray
        # replaces 127.0.0.1 by the address of the default route's interface unless its
        # single-machine mode is on (the switch it uses on macOS/Windows, read once at import).
        _saved["cluster"] = ray_constants.ENABLE_RAY_CLUSTER
        ray_constants.ENABLE_RAY_CLUSTER = False
        opts.update(num_cpus=workers, _node_ip_address="127.0.0.1")
    try:
        ray.init(address=address, **opts)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        _stop_ray()
        raise RavlaError(
            f"cannot reach the Ray cluster at {address!r}: {str(exc).splitlines()[0]}", where=f"{where} address"
        ) from None
    log.info("ray: %s", "started a local cluster" if address is None else f"connected to {address}")
    return True


_saved: dict[str, bool] = {}  # Ray's cluster mode as it was before a local Ray of ours


def _stop_ray() -> None:
    """Stop the Ray this process started and give Ray its cluster mode back."""
    import ray
    from ray._private import ray_constants

    ray.shutdown()
    if "cluster" in _saved:
        ray_constants.ENABLE_RAY_CLUSTER = _saved.pop("cluster")
