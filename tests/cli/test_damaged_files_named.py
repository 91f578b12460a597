"""A damaged file of the episode store is named in one line (exit 2) by every command that reads it:
the file that is damaged, not the index as a whole, and never a decoder's traceback."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from ravla.errors import RavlaError
from ravla.store.zarr_store import ZarrStore


def ravla(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "ravla.cli", *args], capture_output=True, text=True, timeout=120)


def store(tmp_path: Path, episode_factory) -> Path:
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    st.episodes.extend([episode_factory(T=8 + i, seed=i) for i in range(3)])
    return tmp_path / "st"


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def one_line(r: subprocess.CompletedProcess, lines: int = 1) -> str:
    """The error said (exit 2, no traceback) in ``lines`` lines: one, or verify's problem and its summary."""
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    assert len([ln for ln in r.stderr.splitlines() if ln.strip()]) == lines, r.stderr
    return r.stderr


DAMAGED = {
    # what is damaged -> the file the message must name
    "a truncated zstd chunk of meta/episode_info": "episodes.zarr/meta/episode_info/c/0",
    "a truncated data/state/zarr.json": "episodes.zarr/data/state/zarr.json",
    "a truncated meta/episode_ends chunk": "episodes.zarr/meta/episode_ends/c/0",
}


@pytest.mark.parametrize("case", DAMAGED)
@pytest.mark.parametrize("command", ["info", "verify"])
def test_buffer_info_and_verify_name_the_damaged_file_in_one_line(tmp_path, episode_factory, case, command):
    st = store(tmp_path, episode_factory)
    named = DAMAGED[case]
    truncate(st / named)
    said = one_line(ravla("buffer", command, str(st)), lines=2 if command == "verify" else 1)
    assert named in said, said
    if "episode_ends" not in named:
        assert "meta/episode_ends" not in said, said  # not blamed on the index
    if command == "verify":  # the one problem, once, then the summary
        assert "1 problem(s) found" in said, said


def test_reading_metadata_of_a_damaged_chunk_is_a_ravla_error_naming_it(tmp_path, episode_factory):
    # what load_policy and serve read the episodes' metadata through
    st = store(tmp_path, episode_factory)
    truncate(st / "episodes.zarr/meta/episode_info/c/0")
    with pytest.raises(RavlaError, match=r"meta/episode_info/c/0: unreadable chunk of meta/episode_info"):
        ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st", create=False).episodes.metas()
