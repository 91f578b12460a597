"""Crash safety and one-writer-at-a-time, proven with real processes (SIGKILL, two writers)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import zarr

from ravla.store.zarr_store import ZarrStore

PROCS = str(Path(__file__).with_name("procs.py"))
sys.path.insert(0, str(Path(PROCS).parent))
import procs  # noqa: E402  (the same episodes the writer processes make)
from writers import kill_mid_append, spawn, wait_line  # noqa: E402

sys.path.pop(0)

LINE_TIMEOUT = 60  # seconds for a local writer's next progress line (S3's get 120)


def open_store(path: Path) -> ZarrStore:
    return ZarrStore(ZarrStore.Options(root=str(path.parent)), path=path)


@pytest.mark.slow
def test_sigkill_mid_append_leaves_committed_episodes_intact(tmp_path):
    path = tmp_path / "crash"
    mid_append_kills = 0
    for attempt, fraction in enumerate((0.5, 0.75, 0.9, 0.3)):
        start = 100 * attempt
        proc = spawn("write", path, start, 50, 120, 24, 0, "nowait")
        kill_mid_append(proc, start, fraction, LINE_TIMEOUT)
        st = open_store(path)
        n = len(st.episodes)
        # every committed episode verifies; nothing half-written is visible
        assert st.verify() == []
        rows = zarr.open_group(path / "episodes.zarr", mode="r")["data/action"].shape[0]
        mid_append_kills += rows > int(st.episodes.episode_ends[-1])
        # the next append works and lands right after the last committed episode
        with st.writer():
            i = st.episodes.append(procs.episode(999, 30, 24))
        assert i == n and st.episodes.episode_ends[-1] - st.episodes.episode_ends[-2] == 30
        assert st.verify() == []
    assert mid_append_kills >= 1, "no kill landed inside an append; the test proved nothing"


@pytest.mark.slow
def test_second_writer_gets_a_clear_error_then_waits(tmp_path):
    path = tmp_path / "locked"
    first = spawn("write", path, 0, 3, 20, 16, 2.0, "nowait")
    wait_line(first, "locked", LINE_TIMEOUT)
    second = subprocess.run(
        [sys.executable, PROCS, "write", str(path), "10", "1", "20", "16", "0", "nowait"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert second.returncode != 0
    assert f"another process (pid {first.pid}) is writing to this store" in second.stderr
    waiter = spawn("write", path, 10, 2, 20, 16, 0, "wait")
    assert first.wait(60) == 0 and waiter.wait(60) == 0
    st = open_store(path)
    assert sorted(m.seed for m in st.episodes.metas()) == [0, 1, 2, 10, 11]
    assert st.verify() == []


@pytest.mark.slow
def test_reader_never_sees_a_partial_episode(tmp_path):
    path = tmp_path / "live"
    writer = spawn("write", path, 0, 12, 80, 24, 0, "nowait")
    wait_line(writer, "begin 0", LINE_TIMEOUT)
    reader = spawn("read", path, 4.0)
    out, errs = reader.communicate(timeout=60)
    assert writer.wait(60) == 0
    assert reader.returncode == 0, out + errs
    assert out.startswith("seen ") and int(out.split()[1]) >= 1
