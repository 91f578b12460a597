"""After a Ctrl-C: let zarr's reads in flight end before the interpreter does.

zarr runs its reads on an event loop in a thread of its own. A KeyboardInterrupt in the main thread
while it waits on one leaves that loop with pending tasks; at exit zarr shuts its executor down
under them and asyncio reports every one (a traceback per chunk read). Cancelling them first, on
their loop, lets them end quietly.
"""

from __future__ import annotations

import asyncio
import concurrent.futures


def settle_zarr_reads(timeout: float = 5.0) -> None:
    """Cancel the tasks pending on zarr's event loop and wait (up to ``timeout`` s) until they end."""
    from zarr.core import sync

    loop = sync.loop[0]
    if loop is None or loop.is_closed() or not loop.is_running():
        return

    async def cancel_all() -> None:
        tasks = [t for t in asyncio.all_tasks() if t is not asyncio.current_task()]
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)

    done = asyncio.run_coroutine_threadsafe(cancel_all(), loop)
    try:
        done.result(timeout)
    except (concurrent.futures.TimeoutError, concurrent.futures.CancelledError):
        done.cancel()
