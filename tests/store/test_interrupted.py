"""A Ctrl-C while zarr reads: with its pending reads cancelled first, the process ends with its own
line and nothing from zarr's event-loop thread (without it, asyncio reports each pending read)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zarr

READER = """
import sys, time, zarr
a = zarr.open_array(sys.argv[1], mode="r")
print("reading", flush=True)
try:
    while True:
        a[:].sum()
except KeyboardInterrupt:
    from ravla.store.interrupted import settle_zarr_reads
    settle_zarr_reads()
    print("interrupted", file=sys.stderr)
    sys.exit(130)
"""


def test_a_ctrl_c_during_zarr_reads_ends_without_asyncio_reports(tmp_path: Path):
    path = tmp_path / "a.zarr"
    a = zarr.open_array(path, mode="w", shape=(2000, 32, 32), chunks=(1, 32, 32), dtype="f4")
    a[:] = np.ones((2000, 32, 32), dtype="f4")  # 2000 chunks: a read of all of it is many tasks at once
    for _ in range(2):
        proc = subprocess.Popen(
            [sys.executable, "-c", READER, str(path)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            assert proc.stdout is not None and proc.stdout.readline() == "reading\n"
            time.sleep(1.0)  # a few whole-array reads in
            proc.send_signal(signal.SIGINT)
            _, stderr = proc.communicate(timeout=60)
        finally:  # a reader left behind on a timeout spins on both cores for the rest of the run
            proc.kill()
            proc.wait()
        assert proc.returncode == 130, stderr[-2000:]
        assert stderr == "interrupted\n", stderr[-2000:]
