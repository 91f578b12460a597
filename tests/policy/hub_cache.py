"""A Hugging Face Hub cache laid out on disk as huggingface_hub writes it, for the tests that read a
Hub id with no network (HF_HUB_CACHE=<dir>, HF_HUB_OFFLINE=1):

    <cache>/models--me--ra-vla/
        blobs/<etag>                          the files' bytes (sha256 for LFS files, git's sha1 for others)
        refs/main                             the commit the branch points at
        snapshots/<commit>/<path>             symlinks ../../blobs/<etag>
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path

COMMIT = "0123456789abcdef0123456789abcdef01234567"
GITATTRIBUTES = b"*.safetensors filter=lfs diff=lfs merge=lfs -text\n"  # what the Hub puts in a new repo


def _etag(data: bytes, lfs: bool) -> str:
    if lfs:
        return hashlib.sha256(data).hexdigest()
    return hashlib.sha1(b"blob %d\0" % len(data) + data).hexdigest()


def lay_out(cache: Path, repo_id: str, src: Path, *, repo_type: str = "model", commit: str = COMMIT) -> Path:
    """Put every file under ``src`` (and the Hub's .gitattributes) into ``cache`` as a snapshot of
    ``repo_id``; returns the snapshot directory."""
    repo = Path(cache) / f"{repo_type}s--{repo_id.replace('/', '--')}"
    snap = repo / "snapshots" / commit
    (repo / "blobs").mkdir(parents=True, exist_ok=True)
    (repo / "refs").mkdir(exist_ok=True)
    (repo / "refs" / "main").write_text(commit)  # no newline, as huggingface_hub writes it
    files = {p.relative_to(src).as_posix(): p.read_bytes() for p in sorted(Path(src).rglob("*")) if p.is_file()}
    files.setdefault(".gitattributes", GITATTRIBUTES)
    for rel, data in files.items():
        etag = _etag(data, lfs=rel.endswith((".safetensors", ".parquet", ".mp4", ".png")))
        (repo / "blobs" / etag).write_bytes(data)
        link = snap / rel
        link.parent.mkdir(parents=True, exist_ok=True)
        link.symlink_to(os.path.relpath(repo / "blobs" / etag, link.parent))
    return snap
