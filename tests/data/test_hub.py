"""Hub ids where a path is expected (ravla.data.hub): ``ravla buffer import user/dataset --format
lerobot`` reads a LeRobot dataset from huggingface_hub's cache (laid out on disk as huggingface_hub
writes it, tests/policy/hub_cache.py) with HF_HUB_OFFLINE=1 and no network; an id that is neither a
path nor cached is one line saying which, and leaves no store behind."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parents[1] / "policy"))
import artifact_world as aw  # noqa: E402
import hub_cache  # noqa: E402

from ravla.data.hub import is_hub_id  # noqa: E402
from ravla.store import open_store  # noqa: E402
from ravla.store.interchange import export_episodes  # noqa: E402

RAVLA = [sys.executable, "-m", "ravla.cli"]


def _cli(*args, cache: Path, cwd: Path):
    env = {**os.environ, "HF_HUB_CACHE": str(cache), "HF_HUB_OFFLINE": "1", "HF_HOME": str(cache.parent / "home")}
    return subprocess.run(RAVLA + [str(a) for a in args], capture_output=True, text=True, timeout=240, env=env, cwd=cwd)


def test_what_reads_as_a_hub_id():
    assert is_hub_id("lerobot/pusht") and is_hub_id("me/ra-vla_2.0")
    for not_one in ("stores/quickstart/extra", "configs/quickstart.yaml", "/abs/path", "a/../b", "a--b/c", "pusht"):
        assert not is_hub_id(not_one), not_one


@pytest.mark.slow
@pytest.mark.timeout(400)
def test_buffer_import_of_a_hub_dataset_id_reads_it_from_the_hub_cache_offline(tmp_path):
    """Before, `ravla buffer import lerobot/pusht --format lerobot` said "no such file or directory"."""
    src = aw.make_store(tmp_path / "src")
    n = export_episodes(src.path, tmp_path / "dataset", format="lerobot", fps=10.0, robot_type="toy")
    snap = hub_cache.lay_out(tmp_path / "hub", "me/toy-demos", tmp_path / "dataset", repo_type="dataset")
    assert (snap / "meta" / "info.json").is_symlink()
    r = _cli(
        "buffer",
        "import",
        "me/toy-demos",
        "--format",
        "lerobot",
        "--store",
        "stores/toy",
        cache=tmp_path / "hub",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert f"imported {n} episodes from me/toy-demos into stores/toy" in r.stdout
    got = open_store(tmp_path / "stores" / "toy")
    assert len(got.episodes) == n == len(src.episodes)
    assert {got.episodes.meta(i).task for i in range(n)} == {src.episodes.meta(i).task for i in range(n)}
    # an id neither a path nor cached: one line, offline named, no store left behind
    r = _cli(
        "buffer",
        "import",
        "lerobot/pusht",
        "--format",
        "lerobot",
        "--store",
        "stores/pusht",
        cache=tmp_path / "hub",
        cwd=tmp_path,
    )
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.startswith(
        "error: lerobot/pusht: neither a local path nor a downloadable Hugging Face Hub dataset id (a LeRobot "
        "dataset): offline (HF_HUB_OFFLINE is set) and not in the Hugging Face cache"
    ), r.stderr
    assert not (tmp_path / "stores" / "pusht").exists()
