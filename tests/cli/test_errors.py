"""Bad input: one line on stderr naming the problem and where, exit status 2, no traceback."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from ravla.store.zarr_store import ZarrStore


def ravla(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "ravla.cli", *args], capture_output=True, text=True, cwd=cwd, timeout=120
    )


def assert_user_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, r.stderr
    for n in needles:
        assert n in lines[0], lines[0]


def spec(tmp_path: Path, text: str) -> str:
    p = tmp_path / "spec.yaml"
    p.write_text(text)
    return str(p)


def test_malformed_yaml_names_file_and_line(tmp_path):
    r = ravla("validate", spec(tmp_path, "name: x\nstore: {kind: zarr\nseed: 1\n"))
    assert_user_error(r, "spec.yaml:3:", "malformed YAML")


def test_unknown_top_level_key(tmp_path):
    assert_user_error(
        ravla("validate", spec(tmp_path, "name: x\nretriver: {kind: visual}\n")),
        "unknown top-level key 'retriver'",
        "retriever",
    )


def test_unknown_plugin_kind_lists_the_installed_ones(tmp_path):
    assert_user_error(
        ravla("validate", spec(tmp_path, "name: x\nstore: {kind: s3}\n")),
        "store.kind",
        "unknown store 's3'; installed: memory, zarr",
    )


def test_wrong_option_type_and_extra_option_name_the_field(tmp_path):
    assert_user_error(
        ravla("validate", spec(tmp_path, "name: x\nstore: {kind: zarr, lowdim_chunk: many}\n")),
        "store.lowdim_chunk",
        "integer",
    )
    assert_user_error(
        ravla("validate", spec(tmp_path, "name: x\nstore: {kind: zarr, chunk_size: 4}\n")),
        "store.chunk_size: extra field not permitted",
    )


def test_missing_spec_and_store_paths(tmp_path):
    assert_user_error(ravla("validate", str(tmp_path / "nope.yaml")), "nope.yaml", "not found")
    assert_user_error(ravla("buffer", "verify", str(tmp_path / "no-store")), "no-store", "does not exist")


def make_store(tmp_path: Path, episode_factory, n: int = 3) -> Path:
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    with st.writer():
        for i in range(n):
            st.episodes.append(episode_factory(T=10, seed=i))
    return tmp_path / "st"


def test_store_of_another_layout_or_version_is_refused(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory)
    m = json.loads((path / "manifest.json").read_text())
    (path / "manifest.json").write_text(json.dumps({**m, "layout": "ravla/0"}))
    assert_user_error(ravla("buffer", "info", str(path)), "layout 'ravla/0'")
    (path / "manifest.json").write_text(json.dumps({**m, "ravla_version": "7.3.0"}))
    assert_user_error(ravla("buffer", "info", str(path)), "written by ravla 7.3.0")
    (path / "manifest.json").write_text(json.dumps(m))
    assert ravla("buffer", "info", str(path)).returncode == 0


def test_verify_names_the_episode_of_a_corrupted_or_truncated_chunk(tmp_path, episode_factory):
    path = make_store(tmp_path, episode_factory)
    ok = ravla("buffer", "verify", str(path))
    assert ok.returncode == 0 and "ok: 3 episodes" in ok.stdout
    chunk = path / "episodes.zarr/data/image.wrist/c/15/0/0/0"  # frame 15 = episode 1
    data = chunk.read_bytes()
    chunk.write_bytes(data[: len(data) // 2])  # truncated
    r = ravla("buffer", "verify", str(path))
    assert_user_error(r, "1 problem(s) found")
    assert "episode 1: unreadable" in r.stderr
    chunk.write_bytes(data)
    act = path / "episodes.zarr/data/action/c/0/0"
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name="st")
    before = st.episodes.read("action", __import__("numpy").arange(30))
    import zarr

    arr = zarr.open_array(path / "episodes.zarr/data/action", mode="r+")
    arr[22, 3] = before[22, 3] + 1.0  # episode 2 changed behind ravla's back
    assert act.exists()
    r = ravla("buffer", "verify", str(path))
    assert_user_error(r, "1 problem(s) found")
    assert "episode 2 (lift): hash mismatch" in r.stderr


def test_bad_import_names_the_file_and_exits_2(tmp_path):
    bad = tmp_path / "x_demo.hdf5"
    bad.write_bytes(b"not hdf5")
    assert_user_error(
        ravla("buffer", "import", str(bad), "--store", str(tmp_path / "st"), "--format", "libero-hdf5"),
        "x_demo.hdf5",
        "not a readable hdf5 file",
    )
    assert_user_error(
        ravla("buffer", "import", str(bad), "--store", str(tmp_path / "st"), "--format", "rlds"),
        "unknown format 'rlds'",
    )


def test_validate_prints_a_resolved_spec_that_loads_to_itself(tmp_path):
    import yaml

    from ravla.spec import load_spec

    p = spec(
        tmp_path,
        "name: x\nembodiment: {kind: ur5e}\nstore: {kind: zarr, lowdim_chunk: 64}\n"
        "tasks: {train: [stack-box]}\nmethods: [{name: ra-vla, grounding: {kind: pairwise}}]\n",
    )
    r = ravla("validate", p)
    assert r.returncode == 0, r.stderr
    printed = yaml.safe_load(r.stdout)
    assert printed["store"]["lowdim_chunk"] == 64 and printed["segments"]["stride"] == 4
    again = tmp_path / "resolved.yaml"
    again.write_text(r.stdout)
    assert load_spec(again).resolved() == printed
