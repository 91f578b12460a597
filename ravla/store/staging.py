"""Stage outputs of a store on object storage: a local staging directory, synced.

Stages write their files (checkpoints, encoded features, evaluation records, reports) with ordinary
file APIs — ``torch.save``, ``numpy.savez``, matplotlib, ``Path.write_text`` — into
``store.stage_dir(stage)``. For a store on object storage that directory is a local copy, under
``store.staging`` (default ``$XDG_CACHE_HOME/ravla/stage/<protocol>/<bucket>/<prefix>/<name>``):

- **pull**: the first time a process asks for a stage's directory, the stage's objects are copied
  down (only those whose size or ETag changed since the last pull);
- **publish**: when a stage finishes, its files go up, commit-last like the episodes: the stage's
  remote ``manifest.json`` is deleted first, then the changed files are put and the files the
  stage no longer has are deleted, and ``manifest.json`` is put last. A crash before the last put
  leaves the stage without a manifest, so the next ``ravla compose`` runs it again.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ravla.store.location import Remote

SYNC = ".ravla-sync.json"  # in each local stage directory: what was last pulled or published
MANIFEST = "manifest.json"


def default_staging(url: str) -> Path:
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache")
    protocol, rest = url.split("://", 1)
    return cache / "ravla" / "stage" / protocol / rest.strip("/")


class StageMirror:
    def __init__(self, remote: Remote, local: Path):
        self.remote, self.local = remote, Path(local)

    def _record(self, d: Path) -> dict[str, Any]:
        try:
            return json.loads((d / SYNC).read_text())
        except (OSError, ValueError):
            return {}

    def _save_record(self, d: Path, record: dict[str, Any]) -> None:
        tmp = d / f".{SYNC}.{os.getpid()}.tmp"
        tmp.write_text(json.dumps(record, indent=1, sort_keys=True))
        os.replace(tmp, d / SYNC)

    def _remote_files(self, stage: str) -> dict[str, dict[str, Any]]:
        fs, root = self.remote.fs, f"{self.remote.path}/{stage}"
        fs.invalidate_cache(root)
        try:
            found = fs.find(root, detail=True)
        except FileNotFoundError:
            return {}
        return {name[len(root) + 1 :]: info for name, info in found.items() if info.get("type") == "file"}

    def manifest_tag(self, stage: str) -> str | None:
        """The ETag of the stage's remote manifest.json (None: the stage has none): one HEAD."""
        path = f"{self.remote.path}/{stage}/{MANIFEST}"
        self.remote.fs.invalidate_cache(path)
        try:
            return self.remote.fs.info(path).get("ETag") or "?"
        except FileNotFoundError:
            return None

    def pull(self, stage: str, *, prune: bool) -> Path:
        """The local directory of ``stage``, brought up to date with the object store.

        prune: also delete local files the object store does not have (only the writer does this:
        a reader must not delete what the writer is about to publish)."""
        d = self.local / stage
        d.mkdir(parents=True, exist_ok=True)
        record = self._record(d)
        remote = self._remote_files(stage)
        for rel, info in remote.items():
            dest = d / rel
            if _unchanged(record.get(rel), dest, info):
                continue
            dest.parent.mkdir(parents=True, exist_ok=True)
            tmp = dest.with_name(f".{dest.name}.{os.getpid()}.part")
            self.remote.fs.get_file(f"{self.remote.path}/{stage}/{rel}", str(tmp))
            os.replace(tmp, dest)
            record[rel] = [info.get("size"), info.get("ETag"), dest.stat().st_mtime_ns]
        if prune:
            for path in _local_files(d):
                rel = path.relative_to(d).as_posix()
                if rel not in remote:
                    path.unlink()
                    record.pop(rel, None)
        record = {rel: tag for rel, tag in record.items() if rel in remote or (d / rel).is_file()}
        self._save_record(d, record)
        return d

    def publish(self, stage: str) -> list[str]:
        """Put the stage's changed files, delete the ones it no longer has, ``manifest.json`` last.

        Returns the relative paths put."""
        d = self.local / stage
        fs, root = self.remote.fs, f"{self.remote.path}/{stage}"
        record = self._record(d)
        remote = self._remote_files(stage)
        local = {p.relative_to(d).as_posix(): p for p in _local_files(d)}
        if MANIFEST in remote:
            fs.rm_file(f"{root}/{MANIFEST}")  # the stage is not done until its manifest is back
        put = []
        for rel in sorted(set(local) - {MANIFEST}):
            if rel in remote and _unchanged(record.get(rel), local[rel], remote[rel]):
                continue  # the same on both sides since it was last pulled or put
            fs.put_file(str(local[rel]), f"{root}/{rel}")
            put.append(rel)
        for gone in sorted(set(remote) - set(local) - {MANIFEST}):
            fs.rm_file(f"{root}/{gone}")
        if MANIFEST in local:  # last: the commit
            fs.put_file(str(local[MANIFEST]), f"{root}/{MANIFEST}")
            put.append(MANIFEST)
        fs.invalidate_cache(root)
        after = self._remote_files(stage)
        self._save_record(
            d,
            {
                rel: [info.get("size"), info.get("ETag"), local[rel].stat().st_mtime_ns]
                for rel, info in after.items()
                if rel in local
            },
        )
        return put


def _local_files(d: Path) -> list[Path]:
    return sorted(
        p
        for p in d.rglob("*")
        if p.is_file() and not p.name.startswith(".ravla-sync") and not p.name.endswith((".part", ".tmp"))
    )


def _unchanged(record: Any, path: Path, info: dict[str, Any]) -> bool:
    """The local file and the object are what they were when last synced (size, ETag, mtime)."""
    if not record or len(record) != 3 or not path.is_file():
        return False
    st = path.stat()
    return record == [info.get("size"), info.get("ETag"), st.st_mtime_ns] and st.st_size == info.get("size")
