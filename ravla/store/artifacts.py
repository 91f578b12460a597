"""Stage outputs as artifacts: content hashes, what each was made from, and their checks.

Torch-free, so that ``ravla buffer verify`` and the store layer read checkpoints without loading
a model. A checkpoint is a safetensors file whose header metadata holds (JSON, never a pickle):

* ``format``: ``ravla-checkpoint/2``;
* ``payload``: everything but the tensors, tensors referenced by name;
* ``content_sha256``: sha256 over the payload and every tensor's name, dtype, shape and bytes, so
  a file checks itself even where no manifest lists it;
* inside the payload, ``inputs``: ``{"<stage>/<file>": sha256, "buffer:<name>": digest,
  "episodes": {"ids", "sha256"}}`` of what it was made from.

A stage's ``manifest.json`` lists its files (``files``: ``{relative path: {sha256, bytes}}``) and
the episodes it read; see ``ravla.runner``. ``read_manifest`` reads it back.
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import TYPE_CHECKING, Any

from ravla.errors import RavlaError
from ravla.store.base import STAGE_DIRS

if TYPE_CHECKING:
    from ravla.store.base import Store

FORMAT = "ravla-checkpoint/2"
EXT = ".safetensors"
OLD_EXT = ".pt"
MANIFEST = "manifest.json"


def manifest_path(store: Store, stage: str) -> Path:
    return store.stage_dir(stage) / MANIFEST


def read_manifest(store: Store, stage: str) -> dict[str, Any] | None:
    """A stage's ``manifest.json``; None when it has none (or a torn one)."""
    p = manifest_path(store, stage)
    if not p.is_file():
        return None
    try:
        return json.loads(p.read_text())
    except json.JSONDecodeError:
        return None  # a torn manifest means the stage did not finish: run it again


_sha_cache: dict[tuple[str, int, int, int], str] = {}


def file_sha256(path: Path) -> str:
    """sha256 of a file's bytes (cached per process by path, size, inode and mtime)."""
    st = os.stat(path)
    key = (str(Path(path).resolve()), st.st_size, st.st_ino, st.st_mtime_ns)
    if key in _sha_cache:
        return _sha_cache[key]
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    _sha_cache[key] = h.hexdigest()
    return _sha_cache[key]


def bytes_sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def files_record(d: Path) -> dict[str, dict[str, Any]]:
    """Every file under ``d`` but its manifest: ``{relative path: {"sha256", "bytes"}}``."""
    out = {}
    for p in sorted(Path(d).rglob("*")):
        if p.is_file() and p.relative_to(d).as_posix() != MANIFEST:
            out[p.relative_to(d).as_posix()] = {"sha256": file_sha256(p), "bytes": p.stat().st_size}
    return out


def outputs_digest(files: dict[str, dict[str, Any]]) -> str:
    """One hash of a stage's outputs, its ``logs/`` left out (per-step rates differ from run to run)."""
    return bytes_sha256(
        json.dumps({k: v["sha256"] for k, v in sorted(files.items()) if not k.startswith("logs/")}).encode()
    )


def old_format_error(path: Path) -> RavlaError:
    stage = Path(path).parent.name if Path(path).parent.name in STAGE_DIRS else "<stage>"
    return RavlaError(
        f"checkpoint of the old pickled format, which ravla no longer loads; re-run the stage: "
        f"ravla compose --force {stage} SPEC",
        where=str(path),
    )


# -- safetensors files, read without torch ------------------------------------------------------


def split_file(data: bytes, where: str) -> tuple[dict[str, Any], int]:
    """(header, offset of the data section) of a safetensors file's bytes."""
    n = int.from_bytes(data[:8], "little") if len(data) >= 8 else 0
    if not (0 < n and 8 + n <= len(data) and data[8:9] == b"{"):  # not a safetensors header
        if data[:4] == b"PK\x03\x04" or (data[:1] == b"\x80" and data[1:2] in (b"\x02", b"\x03", b"\x04", b"\x05")):
            raise old_format_error(Path(where))  # a torch zip or a bare pickle
        raise RavlaError("unreadable checkpoint (not a safetensors file, or truncated)", where=where)
    try:
        header = json.loads(data[8 : 8 + n].decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise RavlaError("unreadable checkpoint (corrupted header)", where=where) from None
    if not isinstance(header, dict):
        raise RavlaError("unreadable checkpoint (corrupted header)", where=where)
    return header, 8 + n


def content_sha256(payload_json: str, data: bytes, header: dict[str, Any], start: int) -> str:
    """The hash a checkpoint carries: its payload and every tensor (name, dtype, shape, bytes)."""
    h = hashlib.sha256(FORMAT.encode())
    h.update(payload_json.encode())
    for name in sorted(k for k in header if k != "__metadata__"):
        t = header[name]
        a, b = t["data_offsets"]
        h.update(json.dumps([name, t["dtype"], t["shape"]]).encode())
        h.update(data[start + a : start + b])
    return h.hexdigest()


def read_header(path: Path, data: bytes | None = None) -> dict[str, Any]:
    """A checkpoint's payload (tensors left as references), after checking its own hash."""
    path = Path(path)
    if data is None:
        if not path.is_file():
            if path.with_suffix(OLD_EXT).is_file():
                raise old_format_error(path.with_suffix(OLD_EXT))
            raise RavlaError("checkpoint not found (run ravla compose first)", where=str(path))
        try:
            data = path.read_bytes()
        except OSError as exc:
            raise RavlaError(f"cannot read ({exc.strerror or exc})", where=str(path)) from None
    header, start = split_file(data, str(path))
    meta = header.get("__metadata__") or {}
    if meta.get("format") != FORMAT:
        raise RavlaError(f"not a {FORMAT} file", where=str(path))
    try:
        payload = json.loads(meta["payload"])
        for name, t in header.items():
            if name != "__metadata__":
                a, b = t["data_offsets"]
                if not 0 <= a <= b <= len(data) - start:
                    raise ValueError(name)
        got = content_sha256(meta["payload"], data, header, start)
    except (KeyError, TypeError, ValueError):
        raise RavlaError("unreadable checkpoint (corrupted header)", where=str(path)) from None
    if got != meta.get("content_sha256"):
        raise RavlaError(
            f"checkpoint content does not match its hash (sha256 {got[:12]}…, recorded "
            f"{str(meta.get('content_sha256'))[:12]}…): the file changed since it was written",
            where=str(path),
        )
    return payload


# -- stage manifests ---------------------------------------------------------------------------


def read_stage_manifest(d: Path) -> dict[str, Any] | None:
    p = Path(d) / MANIFEST
    if not p.is_file():
        return None
    try:
        m = json.loads(p.read_bytes().decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError, OSError):
        raise RavlaError("corrupted stage manifest", where=str(p)) from None
    return m if isinstance(m, dict) else None


def no_manifest_error(d: Path) -> RavlaError:
    return RavlaError(
        f"the {Path(d).name} stage has no manifest.json, so its outputs are not a finished stage's "
        f"(the stage was interrupted, or the manifest was deleted): nothing there is loaded; re-run "
        f"ravla compose SPEC (or --force {Path(d).name})",
        where=str(d),
    )


def check_listed(path: Path, sha: str, *, required: bool = True) -> None:
    """``path`` (a stage output) must be what its stage's manifest recorded; a stage directory
    without a manifest holds nothing a finished stage wrote, and is refused (``required``: False only
    for a store whose stages may run without the runner, the memory store)."""
    path = Path(path)
    m = read_stage_manifest(path.parent)
    if m is None or "files" not in m:
        if required:
            raise no_manifest_error(path.parent)
        return  # stages called directly on an in-process store: the file's own hash was checked
    rec = m["files"].get(path.name)
    if rec is None:
        raise RavlaError(
            f"not among the outputs its stage's manifest lists ({', '.join(sorted(m['files'])) or 'none'}):"
            f" a leftover; re-run ravla compose --force {path.parent.name} SPEC",
            where=str(path),
        )
    if rec.get("sha256") != sha:
        raise RavlaError(
            f"content (sha256 {sha[:12]}…) is not what the {path.parent.name} stage wrote "
            f"({str(rec.get('sha256'))[:12]}…): the file changed since; re-run ravla compose --force "
            f"{path.parent.name} SPEC",
            where=str(path),
        )


def check_input(path: Path, made_from: dict[str, Any], key: str, sha: str, what: Path) -> None:
    """``path`` was made from the file ``key`` (``<stage>/<file>``); it must be the one there now (``sha``)."""
    want = (made_from or {}).get(key)
    if want is None:
        raise RavlaError(
            f"records no hash of its input {key} (written by an older ravla); re-run ravla compose "
            f"--force {Path(path).parent.name} SPEC",
            where=str(path),
        )
    if want != sha:
        raise RavlaError(
            f"was made from another {key} (sha256 {str(want)[:12]}…) than the one in the store now "
            f"({sha[:12]}…, {what}): it is stale; re-run ravla compose (or --force "
            f"{Path(path).parent.name})",
            where=str(path),
        )


def episodes_record(episodes: Any, ids: list[int]) -> dict[str, Any]:
    """The episodes a stage read: ids and a hash over their content hashes."""
    ids = sorted(int(i) for i in ids)
    h = hashlib.sha256()
    for i in ids:
        h.update(f"{i}:{episodes.meta(i).sha256}\n".encode())
    return {"ids": ids, "sha256": h.hexdigest()}


def episodes_problem(episodes: Any, record: dict[str, Any] | None) -> str | None:
    """Why the store's episodes are not those a record names, or None."""
    if not record:
        return None
    n = len(episodes)
    gone = [i for i in record["ids"] if not 0 <= i < n]
    if gone:
        return f"episode(s) {gone[:5]} it was made from are not in the store ({n} episodes)"
    if episodes_record(episodes, record["ids"])["sha256"] != record["sha256"]:
        return "the store's episodes are not those it was made from (their content hashes differ)"
    return None


def stats_sha256(stats: Any) -> str:
    return bytes_sha256(json.dumps(json.loads(json.dumps(stats, default=str)), sort_keys=True).encode())


def outputs_problems(d: Path, m: dict[str, Any] | None) -> list[str]:
    """What in stage directory ``d`` is not what its manifest ``m`` lists: a file missing or changed, a
    checkpoint it does not list; and outputs with no manifest at all. Hashes every listed file (the
    checkpoints, the stage's reports), which costs what reading them once does."""
    d = Path(d)
    if m is None or "files" not in m:
        files = [p for p in d.rglob("*") if p.is_file() and p.name != MANIFEST]
        return [str(no_manifest_error(d))] if files and d.name in STAGE_DIRS else []
    listed = m["files"]
    problems = []
    for rel, rec in sorted(listed.items()):
        p = d / rel
        if not p.is_file():
            problems.append(f"{d.name}/{rel}: listed in its manifest but missing")
        elif file_sha256(p) != rec.get("sha256"):
            problems.append(f"{d.name}/{rel}: hash mismatch (changed since the {d.name} stage wrote it)")
    for p in sorted(d.rglob("*")):
        rel = p.relative_to(d).as_posix()
        if p.is_file() and p.suffix == EXT and rel not in listed:
            problems.append(f"{d.name}/{rel}: not among the outputs its manifest lists")
    return problems


def stage_problems(store: Any) -> list[str]:
    """For ``verify``: every stage output whose bytes, own hash or inputs do not check out, named."""
    from ravla.data.normalize import check_stats

    root = store.stage_root()
    if root is None or not Path(root).is_dir():
        return []
    problems: list[str] = []
    stats = store.manifest().get("normalization")
    shas: dict[str, str] = {}
    payloads: dict[Path, dict[str, Any]] = {}
    for d in sorted(p for p in Path(root).iterdir() if p.is_dir() and not p.name.startswith(".")):
        if d.name.endswith(".zarr") or d.name == "buffers":
            continue
        for old in sorted(d.glob(f"*{OLD_EXT}")):
            problems.append(str(old_format_error(old)))
        try:
            m = read_stage_manifest(d)
        except RavlaError as exc:
            problems.append(str(exc))
            m = None
        problems.extend(outputs_problems(d, m))
        if (
            m is not None
            and m.get("normalization_sha256")
            and d.name == "collect"
            and stats is not None
            and stats_sha256(stats) != m["normalization_sha256"]
        ):
            problems.append("store manifest: normalisation statistics changed since collect computed them")
        for p in sorted(d.glob(f"*{EXT}")):
            shas[f"{d.name}/{p.name}"] = file_sha256(p)
            try:
                payloads[p] = read_header(p)
            except RavlaError as exc:
                problems.append(str(exc))
    for p, payload in payloads.items():
        label = f"{p.parent.name}/{p.name}"
        if stats is not None and payload.get("normalization") is not None:
            try:
                check_stats(payload["normalization"], stats, where=label)
            except RavlaError as exc:
                problems.append(f"{label}: its normalisation statistics differ from the store manifest's ({exc})")
        for key, want in sorted({**(payload.get("outputs") or {}), **(payload.get("inputs") or {})}.items()):
            if key == "episodes":
                why = episodes_problem(store.episodes, want)
                if why:
                    problems.append(f"{label}: {why}")
            elif key.startswith("buffer:"):
                name = key.split(":", 1)[1]
                if name in store.buffers() and store.buffer_digest(name) != want:
                    problems.append(f"{label}: buffer '{name}' is not the one it was made with")
            elif "/" in key:
                f = Path(root) / key
                got = shas.get(key) or (file_sha256(f) if f.is_file() else "missing")
                if got != want:
                    problems.append(f"{label}: made from another {key} than the one in the store (stale)")
    return problems
