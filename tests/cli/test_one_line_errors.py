"""The cases that gave tracebacks (rc 1) now give one line, exit status 2, and change nothing."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import stat
import subprocess
import sys
import time
from pathlib import Path

import pyarrow.parquet as pq
import pytest

from ravla.data.lerobot import write_lerobot
from ravla.store.zarr_store import ZarrStore


def ravla(*args: str, as_unprivileged: bool = False) -> subprocess.CompletedProcess:
    cmd = [sys.executable, "-m", "ravla.cli", *args]
    if as_unprivileged and os.geteuid() == 0:  # root ignores permission bits: drop the capabilities that do
        cmd = ["setpriv", "--bounding-set=-dac_override,-dac_read_search,-fowner", *cmd]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=120)


def assert_one_line(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, r.stdout + r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    lines = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(lines) == 1, r.stderr
    said = " ".join(r.stderr.split())  # the console may wrap it
    for n in needles:
        assert n in said, said


def digest(path: Path) -> dict[str, str]:
    if path.is_file():
        return {"": hashlib.sha256(path.read_bytes()).hexdigest()}
    return {
        str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(path.rglob("*"))
        if p.is_file() and p.name != ".writer.lock"
    }


def store(tmp_path: Path, episode_factory, name: str = "st") -> Path:
    st = ZarrStore(ZarrStore.Options(root=str(tmp_path)), name=name)
    with st.writer():
        for i in range(2):
            st.episodes.append(episode_factory(T=8, seed=i))
    return tmp_path / name


@pytest.fixture
def dataset(tmp_path, episode_factory) -> Path:
    write_lerobot([episode_factory(T=8, seed=10 + i) for i in range(2)], tmp_path / "ds", fps=10)
    return tmp_path / "ds"


def test_a_store_path_that_is_a_file(tmp_path, dataset):
    f = tmp_path / "not-a-store"
    f.write_text("hello")
    for args in (
        ("buffer", "info", str(f)),
        ("buffer", "verify", str(f)),
        ("buffer", "import", str(dataset), "--store", str(f), "--format", "lerobot"),
    ):
        assert_one_line(ravla(*args), "not-a-store", "this is a file")
    assert f.read_text() == "hello"


def test_an_export_destination_that_is_a_file(tmp_path, episode_factory):
    path = store(tmp_path, episode_factory)
    dest = tmp_path / "out.txt"
    dest.write_text("keep me")
    assert_one_line(ravla("buffer", "export", str(path), str(dest)), "out.txt", "is a file")
    assert dest.read_text() == "keep me"


@pytest.mark.skipif(os.geteuid() == 0 and shutil.which("setpriv") is None, reason="root without setpriv")
def test_a_read_only_store_is_read_but_not_written(tmp_path, episode_factory, dataset):
    path = store(tmp_path, episode_factory)
    before = digest(path)
    modes = {p: p.stat().st_mode for p in [path, *path.rglob("*")]}
    for p in modes:
        p.chmod(stat.S_IMODE(modes[p]) & ~0o222)
    try:
        r = ravla("buffer", "import", str(dataset), "--store", str(path), "--format", "lerobot", as_unprivileged=True)
        assert_one_line(r, str(path), "writable")
        ok = ravla("buffer", "verify", str(path), as_unprivileged=True)
        assert ok.returncode == 0 and "ok: 2 episodes" in ok.stdout, ok.stderr
        # a read-only parent directory: the new store cannot be made
        assert_one_line(
            ravla(
                "buffer",
                "import",
                str(dataset),
                "--store",
                str(path / "sub"),
                "--format",
                "lerobot",
                as_unprivileged=True,
            ),
            "sub",
        )
    finally:
        for p, m in modes.items():
            p.chmod(stat.S_IMODE(m))
    assert digest(path) == before


def test_port_99999_is_refused_before_the_model_loads(tmp_path):
    t0 = time.perf_counter()
    r = ravla("serve", str(tmp_path / "no-such-store"), "--method", "ra-vla", "--port", "99999")
    # the store does not even exist: had anything been loaded, that would be the error
    assert_one_line(r, "--port", "99999", "not a TCP port")
    assert time.perf_counter() - t0 < 60


def test_a_spec_or_manifest_that_is_not_utf8(tmp_path, episode_factory):
    spec = tmp_path / "spec.yaml"
    spec.write_bytes(b"name: caf\xe9\n")
    assert_one_line(ravla("validate", str(spec)), "spec.yaml", "not UTF-8")
    path = store(tmp_path, episode_factory)
    m = path / "manifest.json"
    m.write_bytes(m.read_bytes().replace(b'"layout"', b'"lay\xffout"'))
    before = digest(path)
    for args in (("buffer", "info", str(path)), ("buffer", "verify", str(path))):
        assert_one_line(ravla(*args), "manifest.json", "not UTF-8")
    assert digest(path) == before


def test_a_server_url_that_is_not_ws(tmp_path, episode_factory):
    path = store(tmp_path, episode_factory)
    for url in ("http://127.0.0.1:8000", "127.0.0.1:8000", "ws://127.0.0.1:99999"):
        assert_one_line(ravla("buffer", "add", str(path), "-e", "0", "--server", url), "--server")


def test_a_truncated_parquet_file_and_a_corrupt_png(tmp_path, episode_factory, dataset):
    path = store(tmp_path, episode_factory)
    before = digest(path)
    data = next((dataset / "data").glob("chunk-*/file-*.parquet"))
    good = data.read_bytes()
    data.write_bytes(good[: len(good) * 2 // 3])
    assert_one_line(
        ravla("buffer", "import", str(dataset), "--store", str(path), "--format", "lerobot"),
        "file-000.parquet",
        "unreadable parquet file",
    )
    data.write_bytes(good)
    t = pq.read_table(data)
    import pyarrow as pa

    col = t.column("observation.images.wrist").to_pylist()
    col[2] = {"bytes": b"\x89PNG\r\n\x1a\n" + b"\0" * 30, "path": None}
    i = t.schema.get_field_index("observation.images.wrist")
    pq.write_table(t.set_column(i, t.schema.field(i), pa.array(col, t.schema.field(i).type)), data)
    assert_one_line(
        ravla("buffer", "import", str(dataset), "--store", str(path), "--format", "lerobot"),
        "episode 0",
        "camera wrist, frame 2",
        "corrupt image",
    )
    assert digest(path) == before
    assert json.loads((path / "manifest.json").read_text())["episodes"]["count"] == 2


FULL_DISK = r"""
import json, subprocess, sys
sys.path.insert(0, sys.argv[3])
from conftest import make_episode
from pathlib import Path
from ravla.store.zarr_store import ZarrStore
root, ds = Path(sys.argv[1]), sys.argv[2]
st = ZarrStore(ZarrStore.Options(root=str(root)), name="st")
with st.writer():
    for i in range(2):
        st.episodes.append(make_episode(T=8, seed=i, image=32))
r = subprocess.run([sys.executable, "-m", "ravla.cli", "buffer", "import", ds, "--store", str(root / "st"),
                    "--format", "lerobot"], capture_output=True, text=True)
after = ZarrStore(ZarrStore.Options(root=str(root)), name="st", create=False)
print(json.dumps({"rc": r.returncode, "stderr": r.stderr, "n": len(after.episodes), "problems": after.verify()}))
"""


def test_a_full_disk_fails_the_import_with_one_line_and_the_store_as_it_was(tmp_path, episode_factory):
    """A tmpfs of 1 MiB in a private mount namespace: the store fits, the import does not."""
    if (
        shutil.which("unshare") is None
        or subprocess.run(["unshare", "-m", "true"], capture_output=True).returncode != 0
    ):
        pytest.skip("no private mount namespace here (unshare -m)")
    write_lerobot([episode_factory(T=30, seed=20 + i, image=32) for i in range(12)], tmp_path / "big", fps=10)
    mnt = tmp_path / "small-disk"
    mnt.mkdir()
    script = tmp_path / "full_disk.py"
    script.write_text(FULL_DISK)
    conftest_dir = str(Path(__file__).parents[1])
    r = subprocess.run(
        [
            "unshare",
            "-m",
            "sh",
            "-c",
            f"mount -t tmpfs -o size=1m tmpfs {mnt} && "
            f"{sys.executable} {script} {mnt} {tmp_path / 'big'} {conftest_dir}",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 0, r.stderr
    res = json.loads(r.stdout.strip().splitlines()[-1])
    child = subprocess.CompletedProcess([], res["rc"], "", res["stderr"])
    assert_one_line(child, "No space left on device", "nothing of this append was committed")
    assert res["n"] == 2 and res["problems"] == []


@pytest.mark.parametrize("code", ["ENOSPC", "EDQUOT"])
def test_a_full_disk_is_one_line_naming_the_file(monkeypatch, capsys, code) -> None:
    """main()'s last resort for a full disk any command meets outside the episode store (a stage's
    outputs, the frozen cache): the command raises what such a write raises, and main() must turn it
    into one line naming the file and what to do, exit status 2. A real full disk, made with a tmpfs,
    is the import test above (the episode store's own error)."""
    import errno

    import ravla.cli as cli

    def full(*_: object, **__: object) -> None:
        raise OSError(getattr(errno, code), os.strerror(getattr(errno, code)), "stores/s/pretrain/cache/tokens.npy")

    monkeypatch.setattr(cli, "app", full)
    with pytest.raises(SystemExit) as exc:
        cli.main(["compose", "x.yaml"])
    assert exc.value.code == 2
    said = " ".join(capsys.readouterr().err.split())
    assert said.startswith("error: ") and said.count("error:") == 1, said
    assert "stores/s/pretrain/cache/tokens.npy" in said and "run the same command again" in said, said
    assert ("no space left" in said) == (code == "ENOSPC"), said


def test_other_os_errors_are_not_called_a_full_disk(monkeypatch) -> None:
    import errno

    import ravla.cli as cli

    def broken(*_: object, **__: object) -> None:
        raise OSError(errno.EIO, "Input/output error", "x")

    monkeypatch.setattr(cli, "app", broken)
    with pytest.raises(OSError, match="Input/output"):
        cli.main(["compose", "x.yaml"])
