"""A policy bundle: one trained method as a self-contained directory, to hand to someone else.

    ravla export stores/quickstart --method ra-vla --out bundles/ra-vla
    policy = ravla.load_policy("bundles/ra-vla")          # or: ravla serve bundles/ra-vla

Files (nothing pickled; weights safetensors, the rest JSON / YAML / Markdown):

    head.safetensors        the method's checkpoint as fit-policy wrote it (head, prompt encoder, grounding state)
    backbone.safetensors    pretrain's backbone
    retriever.safetensors   fit-retriever's retriever
    buffer.safetensors      the context buffer's segments (and their input tokens); no rows with --no-buffer
    spec.yaml               the resolved spec the method was trained with
    normalization.json      the store's normalisation statistics
    ravla-bundle.json       format, method, where it came from
    README.md               the model card: method, training data, results if evaluated
    hashes.json             sha256 of every file above

The checkpoints are byte copies of the store's, so each still checks itself and names the files
it was made from by hash. A bundle is exactly its listed files: loading one refuses, naming it,
anything else in the directory (a file, a directory, a symlink, listed or not), an entry of
``hashes.json`` that is not a plain file name, and a file whose hash differs; then it checks the
parts against each other -- the checkpoints by the hashes they recorded, ``ravla-bundle.json``'s
method, grounding, retriever and spec hash and ``spec.yaml`` against the head checkpoint,
``normalization.json`` against the statistics the checkpoints were trained with, and the buffer
against the digest its retriever recorded.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ravla.data.normalize import check_stats
from ravla.errors import RavlaError
from ravla.policy import checkpoint
from ravla.store import artifacts
from ravla.store.base import BufferData, attrs_hash, buffer_digest
from ravla.version import __version__

FORMAT = "ravla-bundle/1"
BUFFER_FORMAT = "ravla-buffer/1"
INFO, HASHES = "ravla-bundle.json", "hashes.json"
HEAD, BACKBONE, RETRIEVER, BUFFER = (
    "head.safetensors",
    "backbone.safetensors",
    "retriever.safetensors",
    "buffer.safetensors",
)
SPEC, NORMALIZATION, CARD = "spec.yaml", "normalization.json", "README.md"
HUB_GITATTRIBUTES, HUB_LOCAL_DIR_CACHE = ".gitattributes", ".cache"  # what the Hub adds (verify_bundle)
REQUIRED = (INFO, HEAD, BACKBONE, RETRIEVER, SPEC, NORMALIZATION, CARD)


def is_bundle(path: Path) -> bool:
    return Path(path).is_dir() and (Path(path) / INFO).is_file()


def serving_config(d: Path) -> dict[str, Any]:
    """The bundle's serving config (``ravla-bundle.json`` ``serve``: ``obs_map``, the observation map
    ``ravla serve`` uses unless given one); {} when it has none. Read after :func:`verify_bundle`."""
    try:
        info = json.loads((Path(d) / INFO).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        raise RavlaError("unreadable bundle info", where=str(Path(d) / INFO)) from None
    serve = info.get("serve") if isinstance(info, dict) else None
    return dict(serve) if isinstance(serve, dict) else {}


def hub_snapshot(target: Any) -> Path | None:
    """The local snapshot of the bundle a Hub model id names (``user/repo``, as ``ravla export
    --push-to-hub`` uploaded it), fetched through the Hub's cache (``ravla.data.hub``); None for a
    target that is a local path, or does not read as a Hub id. A repo that is no bundle is refused."""
    from ravla.data.hub import is_hub_id, snapshot

    if not isinstance(target, str | Path) or Path(target).exists() or not is_hub_id(target):
        return None
    d = snapshot(str(target), "model", what="a ravla bundle")
    if not is_bundle(d):
        have = sorted(p.name for p in d.iterdir())[:8]
        raise RavlaError(
            f"the Hub model repo holds no ravla bundle (no {INFO}; it has {', '.join(have) or 'no files'}); "
            "a bundle is what ravla export --push-to-hub uploads",
            where=str(target),
        )
    return d


def _partial_pid(name: str, out: str) -> int | None:
    """The PID in ``.<out>.partial-<PID>``, the name an export writes under; None for any other name."""
    prefix = f".{out}.partial-"
    tail = name[len(prefix) :] if name.startswith(prefix) else ""
    return int(tail) if tail.isdigit() else None


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process: alive
        return True
    return True


def clean_stale_partials(out: Path) -> list[Path]:
    """Remove what a killed export to ``out`` left beside it (``.<name>.partial-<PID>`` of a PID that
    is no longer running), as a stage's next run removes its ``.<stage>.partial``; an export under
    way in another process keeps its own. Returns what was removed."""
    out = Path(out)
    removed: list[Path] = []
    if not out.parent.is_dir():
        return removed
    for p in sorted(out.parent.iterdir()):
        pid = _partial_pid(p.name, out.name)
        if pid is None or pid == os.getpid() or _alive(pid) or p.is_symlink() or not p.is_dir():
            continue
        shutil.rmtree(p, ignore_errors=True)
        removed.append(p)
    return removed


def export_bundle(
    store: Any,
    method: str,
    out: Path,
    *,
    buffer: str = "context",
    include_buffer: bool = True,
    serve: dict[str, Any] | None = None,
) -> Path:
    """Write ``method`` of ``store`` as a bundle at ``out`` (a new or empty directory); returns ``out``.

    serve: the bundle's serving config (``{"obs_map": {...}}``, see :func:`serving_config`).

    Every part is checked as ``load_policy`` checks it before anything is written; the bundle
    appears whole (written beside ``out``, then renamed) or not at all.
    """
    from ravla.policy.load import store_parts
    from ravla.store import open_store

    out = Path(out)
    if out.exists() and not out.is_dir():
        raise RavlaError("the export destination is a file; give a new or empty directory", where=str(out))
    if out.is_dir() and any(out.iterdir()):
        raise RavlaError("the export destination is not empty; give a new or empty directory", where=str(out))
    store = open_store(store, create=False) if not hasattr(store, "episodes") else store
    parts = store_parts(store, method, buffer=buffer)
    mapped = ((serve or {}).get("obs_map") or {}).get("images")
    if isinstance(mapped, dict) and sorted(mapped) != sorted(parts.backbone["cameras"]):
        raise RavlaError(
            f"observation map names cameras {', '.join(sorted(mapped))}; '{method}' sees "
            f"{', '.join(parts.backbone['cameras'])}",
            where="--obs-map",
        )
    clean_stale_partials(out)
    tmp = out.with_name(f".{out.name}.partial-{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir(parents=True)
        fp, pre, fr = store.stage_dir("fit-policy"), store.stage_dir("pretrain"), store.stage_dir("fit-retriever")
        rid = parts.ckpt["retriever_id"]
        for src, dst in (
            (checkpoint.path(fp, method), HEAD),
            (checkpoint.path(pre, "backbone"), BACKBONE),
            (checkpoint.path(fr, rid), RETRIEVER),
        ):
            shutil.copyfile(src, tmp / dst)
        checkpoint.read(tmp / HEAD)  # the copies check themselves (a file changed while copying is refused)
        if parts.buffer is not None:
            data = parts.buffer if include_buffer else parts.buffer.subset(np.zeros(0, np.int64))
            tokens = parts.tokens
            if tokens is not None and not include_buffer:
                tokens = (tokens[0][:0], tokens[1][:0])
            (tmp / BUFFER).write_bytes(
                encode_buffer(
                    data,
                    parts.buffer_name,
                    tokens,
                    digest=store.buffer_digest(parts.buffer_name) if include_buffer else None,
                )
            )
        spec = parts.ckpt.get("spec") or {}
        (tmp / SPEC).write_text(yaml.safe_dump(spec, sort_keys=False, default_flow_style=None, width=110))
        # the statistics the head was trained with (store_parts checked the store's agree with them)
        (tmp / NORMALIZATION).write_text(json.dumps(parts.ckpt["normalization"], indent=1))
        info = {
            "format": FORMAT,
            "method": method,
            "ravla_version": __version__,
            "retriever_id": rid,
            "buffer": parts.buffer_name if parts.buffer is not None and include_buffer else None,
            "buffer_segments": int(len(parts.buffer)) if parts.buffer is not None and include_buffer else 0,
            "grounding": parts.ckpt["grounding"],
            "spec_hash": parts.ckpt.get("spec_hash"),
            "source": {"store": str(getattr(store, "path", "")), "spec": spec.get("name")},
        }
        if serve:
            info["serve"] = serve
        (tmp / INFO).write_text(json.dumps(info, indent=1))
        (tmp / CARD).write_text(model_card(store, parts, info))
        hashes = {p.name: artifacts.file_sha256(p) for p in sorted(tmp.iterdir()) if p.is_file()}
        (tmp / HASHES).write_text(json.dumps({"format": FORMAT, "sha256": hashes}, indent=1))
        if out.is_dir():
            out.rmdir()
        tmp.rename(out)
    except OSError as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        raise RavlaError(f"cannot write the bundle ({exc.strerror or exc})", where=str(out)) from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def encode_buffer(
    data: BufferData, name: str | None, tokens: tuple[np.ndarray, np.ndarray] | None, digest: str | None
) -> bytes:
    """A buffer's segments as safetensors; task names, attrs and the store's digest as JSON metadata."""
    from safetensors.numpy import save

    arrays = {f: np.ascontiguousarray(getattr(data, f)) for f in BufferData.ARRAYS if f != "task"}
    if tokens is not None:
        arrays["tokens"] = np.ascontiguousarray(tokens[0], dtype=np.float32)
        arrays["token_mask"] = np.ascontiguousarray(tokens[1])
    meta = {
        "format": BUFFER_FORMAT,
        "name": name or "",
        "task": json.dumps([str(t) for t in data.task]),
        "attrs": json.dumps(data.attrs, default=str),
        "digest": digest or "",
    }
    return save(arrays, metadata=meta)


def decode_buffer(path: Path) -> tuple[BufferData, tuple[np.ndarray, np.ndarray] | None, dict[str, str]]:
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="numpy") as f:
            meta = f.metadata() or {}
            arrays = {k: f.get_tensor(k) for k in f.keys()}
        if meta.get("format") != BUFFER_FORMAT:
            raise ValueError("format")
        task = np.array(json.loads(meta["task"]), dtype=object)
        data = BufferData(
            **{k: arrays[k] for k in BufferData.ARRAYS if k != "task"}, task=task, attrs=json.loads(meta["attrs"])
        )
    except Exception as exc:
        raise RavlaError(f"unreadable bundle buffer ({type(exc).__name__})", where=str(path)) from None
    tokens = (arrays["tokens"], arrays["token_mask"]) if "tokens" in arrays else None
    return data, tokens, meta


def _plain_name(name: Any) -> bool:
    """A file name directly inside the bundle: no directory part, no ``..``, not absolute."""
    return (
        isinstance(name, str)
        and name not in ("", ".", "..")
        and not any(c in name for c in "/\\\0")
        and Path(name).name == name
        and not Path(name).is_absolute()
    )


def _hub_extra(d: Path, entry: os.DirEntry[str], snapshot: bool) -> bool:
    """An entry the Hub puts beside a bundle's files, never read: its ``.gitattributes`` (a regular
    file, or in a cache snapshot a link to a blob) and the ``.cache/huggingface/`` of
    ``hf download --local-dir`` (a directory holding only that)."""
    if entry.name == HUB_GITATTRIBUTES:
        return entry.is_file(follow_symlinks=False) or (snapshot and _blob_link(d, entry.name) is not None)
    if entry.name == HUB_LOCAL_DIR_CACHE and entry.is_dir(follow_symlinks=False) and not entry.is_symlink():
        return [p.name for p in Path(entry.path).iterdir()] == ["huggingface"]
    return False


def _blob_link(d: Path, name: str) -> Path | None:
    """What ``d / name`` links to when ``d`` is a Hub cache snapshot and the link is the cache's own:
    a regular file in that repo's ``blobs/`` (``<repo>/snapshots/<rev>/name`` → ``../../blobs/<hash>``);
    None for any other link."""
    from ravla.data.hub import blobs_of

    try:
        target = Path(os.path.realpath(d / name))
        blobs = Path(os.path.realpath(blobs_of(d)))
    except OSError:
        return None
    if target.parent != blobs or target.is_symlink() or not target.is_file():
        return None
    return target


def verify_bundle(d: Path, *, snapshot: bool = False) -> dict[str, Any]:
    """The bundle is exactly the files of ``hashes.json``, each a regular file matching its hash;
    returns the bundle's info. Whether the parts agree with each other is :func:`read_parts`'.

    snapshot: ``d`` is a Hugging Face cache snapshot (``ravla.data.hub``), whose files are symlinks
    into the repo's ``blobs/``: there, and only there, a listed file may be such a link (its content is
    hashed like any other). The Hub's own ``.gitattributes`` and ``.cache/huggingface/`` are allowed
    beside the listed files; nothing else is."""
    d = Path(d)
    if (d / HASHES).is_symlink() and not (snapshot and _blob_link(d, HASHES) is not None):
        raise RavlaError("is a symlink; a bundle holds regular files only", where=str(d / HASHES))
    try:
        listed = json.loads((d / HASHES).read_text())["sha256"]
        if not isinstance(listed, dict):
            raise TypeError("sha256")
    except FileNotFoundError:
        raise RavlaError(f"not a ravla bundle (no {HASHES})", where=str(d)) from None
    except (OSError, ValueError, KeyError, TypeError, UnicodeDecodeError):
        raise RavlaError("corrupted bundle hashes", where=str(d / HASHES)) from None
    for name in sorted(listed, key=str):
        if not _plain_name(name) or name == HASHES:
            raise RavlaError(
                f"invalid path {name!r} in {HASHES}: a bundle lists only the names of the files directly inside it",
                where=str(d / HASHES),
            )
    missing = [f for f in REQUIRED if f not in listed]
    if missing:
        raise RavlaError(f"bundle hashes list no {', '.join(missing)}", where=str(d / HASHES))
    try:
        entries = sorted(os.scandir(d), key=lambda e: e.name)
    except OSError as exc:
        raise RavlaError(f"cannot list the bundle ({exc.strerror or exc})", where=str(d)) from None
    for entry in entries:
        p = d / entry.name
        if entry.name not in listed and entry.name != HASHES and _hub_extra(d, entry, snapshot):
            continue
        hub_link = snapshot and entry.is_symlink() and _blob_link(d, entry.name) is not None
        if entry.is_symlink() and not hub_link:
            raise RavlaError(
                "is a symlink; a bundle holds regular files only (a link may point outside it)", where=str(p)
            )
        if entry.name not in listed and entry.name != HASHES:
            what = "a directory" if entry.is_dir(follow_symlinks=False) else "a file"
            raise RavlaError(
                f"{what} not listed in {HASHES}; a bundle is exactly its listed files (remove it, or export again)",
                where=str(p),
            )
        if not (hub_link or entry.is_file(follow_symlinks=False)):
            raise RavlaError("listed in the bundle's hashes but not a regular file", where=str(p))
    for name, want in sorted(listed.items()):
        p = d / name
        if not p.is_file():
            raise RavlaError("listed in the bundle's hashes but missing", where=str(p))
        if artifacts.file_sha256(p) != want:
            raise RavlaError(
                f"hash mismatch: the file changed since the bundle was exported (sha256 "
                f"{artifacts.file_sha256(p)[:12]}…, {HASHES} says {str(want)[:12]}…)",
                where=str(p),
            )
    try:
        info = json.loads((d / INFO).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        raise RavlaError("unreadable bundle info", where=str(d / INFO)) from None
    if not isinstance(info, dict) or info.get("format") != FORMAT:
        raise RavlaError(f"not a {FORMAT} bundle", where=str(d / INFO))
    return info


def _spec_hash_of(path: Path) -> str | None:
    """sha256 of ``spec.yaml``'s spec as :func:`ravla.policy.checkpoint.spec_hash` computes it; None if unreadable."""
    import hashlib

    try:
        spec = yaml.safe_load(path.read_text())
        return hashlib.sha256(json.dumps(spec, sort_keys=True).encode()).hexdigest()
    except (OSError, ValueError, TypeError, yaml.YAMLError):
        return None


def check_consistent(d: Path, info: dict[str, Any], head: dict[str, Any], stats: Any) -> None:
    """The bundle's descriptions agree with its head checkpoint (hashed files can still be re-hashed
    together): ravla-bundle.json's method, grounding, retriever and spec hash, spec.yaml, and
    normalization.json, which must be the statistics the head was trained with."""
    trained = (head.get("method") or {}).get("name")
    for key, want in (
        ("method", trained),
        ("grounding", head.get("grounding")),
        ("retriever_id", head.get("retriever_id")),
        ("spec_hash", head.get("spec_hash")),
    ):
        if info.get(key) != want:
            raise RavlaError(
                f"'{key}' is {json.dumps(info.get(key))}, but {HEAD} was trained as {json.dumps(want)}; "
                "the bundle's parts do not belong together (export it again)",
                where=str(d / INFO),
            )
    got = _spec_hash_of(d / SPEC)
    if got != head.get("spec_hash"):
        raise RavlaError(
            f"is not the spec {HEAD} was trained with (its hash {str(got)[:12]}…, the checkpoint's "
            f"{str(head.get('spec_hash'))[:12]}…); export the bundle again",
            where=str(d / SPEC),
        )
    trained_stats = head.get("normalization")
    if stats != trained_stats:
        differ = _differing(stats, trained_stats)
        raise RavlaError(
            f"is not the normalisation statistics {HEAD} was trained with"
            + (f" ({', '.join(differ[:4])} differ{'s' if len(differ) == 1 else ''})" if differ else "")
            + "; export the bundle again",
            where=str(d / NORMALIZATION),
        )


def _differing(a: Any, b: Any, prefix: str = "") -> list[str]:
    """The dotted keys at which two JSON values differ (``state.mean``); [prefix] where they are not both maps."""
    if not isinstance(a, dict) or not isinstance(b, dict):
        return [] if a == b else [prefix or "the whole"]
    return [
        k
        for key in sorted(set(a) | set(b), key=str)
        for k in _differing(a.get(key), b.get(key), f"{prefix}.{key}" if prefix else str(key))
    ]


def read_parts(
    d: Path, method: str | None, *, buffer: str = "context", map_location: Any = "cpu", snapshot: bool = False
) -> Any:
    """A bundle's checked parts, for ``ravla.policy.load.assemble`` (snapshot: see :func:`verify_bundle`)."""
    from ravla.policy.load import Parts, _grounding

    info = verify_bundle(d, snapshot=snapshot)
    if method is not None and method != info["method"]:
        raise RavlaError(f"the bundle holds method '{info['method']}', not '{method}'", where=str(d))
    if buffer not in ("context", info.get("buffer") or "context"):
        raise RavlaError(
            f"a bundle retrieves from the buffer it carries ('{info.get('buffer')}'), not '{buffer}'", where="buffer"
        )
    head = checkpoint.read(d / HEAD, map_location)
    made_from = head.payload.get("inputs") or {}
    got: dict[str, dict[str, Any]] = {}
    for part, name, key in (
        ("backbone", BACKBONE, "pretrain/backbone.safetensors"),
        ("retriever", RETRIEVER, f"fit-retriever/{head.payload['retriever_id']}.safetensors"),
    ):
        loaded = checkpoint.read(d / name, map_location)
        artifacts.check_input(d / HEAD, made_from, key, loaded.sha256, d / name)
        got[part] = loaded.payload
    try:
        stats = json.loads((d / NORMALIZATION).read_text())
    except (OSError, ValueError, UnicodeDecodeError):
        raise RavlaError("unreadable normalisation statistics", where=str(d / NORMALIZATION)) from None
    check_consistent(d, info, head.payload, stats)
    for f, payload in ((HEAD, head.payload), (BACKBONE, got["backbone"])):
        check_stats(payload["normalization"], stats, where=str(d / f))
    parts = Parts(head.payload, got["backbone"], got["retriever"], stats, where={"method": str(d / HEAD)})
    grounding = _grounding(head.payload, info["method"])
    if grounding.uses_context:
        if not (d / BUFFER).is_file():
            raise RavlaError("the bundle has no context buffer", where=str(d))
        data, tokens, meta = decode_buffer(d / BUFFER)
        said = (info.get("buffer"), int(info.get("buffer_segments") or 0))
        if said[1] != len(data) or (len(data) and said[0] != meta.get("name")):
            raise RavlaError(
                f"says buffer {said[0]!r} of {said[1]} segments; {BUFFER} holds {meta.get('name')!r} of "
                f"{len(data)}; the bundle's parts do not belong together (export it again)",
                where=str(d / INFO),
            )
        if meta.get("digest"):  # the buffer fit-retriever keyed with this retriever, as stored
            digest = buffer_digest(data.segment_hashes(), attrs_hash(data.attrs))
            want = (got["retriever"].get("outputs") or {}).get(f"buffer:{meta['name']}", meta["digest"])
            if digest != meta["digest"] or digest != want:
                raise RavlaError("the bundle's buffer is not the one its retriever keyed", where=str(d / BUFFER))
        elif len(data):
            raise RavlaError("the bundle's buffer carries no digest", where=str(d / BUFFER))
        parts.buffer, parts.buffer_name, parts.tokens = data, meta.get("name") or "context", tokens
    return parts


def model_card(store: Any, parts: Any, info: dict[str, Any]) -> str:
    """README.md: what the method is, what it was trained on, how it did (when evaluated)."""
    spec = parts.ckpt.get("spec") or {}
    method = info["method"]
    tasks = spec.get("tasks") or {}
    episodes = (parts.backbone.get("inputs") or {}).get("episodes") or {}
    embodiment = parts.ckpt.get("embodiment", {}).get("name", spec.get("embodiment", {}).get("kind"))
    lines = [
        *card_metadata(spec, parts, method, embodiment),
        "",
        f"# {method} — a ravla policy",
        "",
        f"Exported by ravla {__version__} from store `{info['source']['store']}` (spec `{spec.get('name')}`).",
        "",
        "## Method",
        "",
        f"- grounding: `{json.dumps(parts.ckpt['grounding'])}`",
        f"- retriever: `{json.dumps(parts.retriever.get('kind'))}` (id `{parts.ckpt['retriever_id']}`)",
        f"- backbone: `{parts.backbone.get('kind')}`; action head: `{json.dumps(parts.ckpt['head'])}`",
        f"- embodiment: `{json.dumps(embodiment)}`",
        "",
        "## Training data",
        "",
        f"- train tasks: {', '.join(map(str, tasks.get('train') or [])) or '—'}",
        f"- held-out tasks (never trained on; their demonstrations only in the buffer): "
        f"{', '.join(map(str, tasks.get('held_out') or [])) or '—'}",
        f"- train episodes: {len(episodes.get('ids') or [])}",
        f"- context buffer: {info['buffer_segments']} segments"
        + (f" (`{info['buffer']}`)" if info.get("buffer") else " (left out: add demonstrations at run time)"),
        "",
        "## Results",
        "",
    ]
    res, why = evaluation_of(store, method)
    if res:
        rate = res.get("rates", {}).get("average", {}).get("success", {})
        ci = rate.get("ci95") or [None, None]
        lines.append(
            f"- success rate on the held-out tasks: {rate.get('rate')} ({rate.get('successes')} of "
            f"{rate.get('trials')} trials; 95 % interval {ci[0]:.2f}–{ci[1]:.2f})"
            if ci[0] is not None
            else f"- success rate on the held-out tasks: {rate.get('rate')}"
        )
        if (res.get("sctx") or {}).get("mean") is not None:
            lines.append(f"- S_ctx (context sensitivity): {res['sctx']['mean']:.3f}")
        if (res.get("latency_ms") or {}).get("median") is not None:
            lines.append(
                f"- inference latency: median {res['latency_ms']['median']:.1f} ms (on the machine that evaluated)"
            )
    else:
        lines.append(f"Not evaluated ({why}).")
    lines += [
        "",
        "## Use",
        "",
        "```python",
        "import ravla",
        'policy = ravla.load_policy("<this directory>")',
        'chunk = policy.infer({"images": {...}, "state": state, "instruction": "..."})["actions"]',
        "```",
        "",
        "or `ravla serve <this directory>`. `hashes.json` holds every file's sha256; loading checks them.",
        "",
    ]
    return "\n".join(lines)


def card_metadata(spec: dict[str, Any], parts: Any, method: str, embodiment: Any) -> list[str]:
    """The model card's YAML header, the Hub's metadata as LeRobot writes it for its policies: library,
    licence, pipeline tag, tags (robotics, ravla, the method, its grounding, the embodiment) and the
    Hub datasets it was trained on (a ``lerobot`` source named by a Hub id)."""
    from ravla.data.hub import is_hub_id

    grounding = (parts.ckpt.get("grounding") or {}).get("kind")
    tags = ["robotics", "ravla", "retrieval-augmented", method, grounding, embodiment]
    source = spec.get("source") or {}
    path = (source.get("options") or source).get("path") if isinstance(source, dict) else None
    meta: dict[str, Any] = {
        "library_name": "ravla",
        "license": "apache-2.0",
        "pipeline_tag": "robotics",
        "tags": list(dict.fromkeys(str(t) for t in tags if t)),
    }
    if source.get("kind") == "lerobot" and isinstance(path, str) and is_hub_id(path):
        meta["datasets"] = [path]
    return ["---", yaml.safe_dump(meta, sort_keys=False, default_flow_style=None, width=110).strip(), "---"]


def evaluation_of(store: Any, method: str) -> tuple[dict[str, Any] | None, str]:
    """The evaluate stage's record of ``method``, if that evaluation is of the checkpoints there now."""
    from ravla.store.artifacts import read_manifest

    ev, fp = read_manifest(store, "evaluate"), read_manifest(store, "fit-policy")
    if ev is None or fp is None:
        return None, "the store has no evaluation"
    if ev.get("inputs", {}).get("fit-policy") != fp["hash"] or (ev.get("input_outputs") or {}).get(
        "fit-policy"
    ) != fp.get("outputs"):
        return None, "the store's evaluation is of other checkpoints"
    try:
        res = json.loads((store.stage_dir("evaluate") / "evaluation.json").read_text()).get("methods", {}).get(method)
    except (OSError, ValueError):
        return None, "the store's evaluation is unreadable"
    return (res, "") if res else (None, "the store's evaluation has no such method")


def upload_folder(folder: Path, repo: str) -> str:
    """Upload a bundle directory to the Hugging Face Hub as model repo ``repo``; returns its URL."""
    try:
        from huggingface_hub import HfApi, constants
    except ImportError:
        raise RavlaError(
            "--push-to-hub needs huggingface_hub (pip install huggingface_hub)", where="--push-to-hub"
        ) from None
    if constants.HF_HUB_OFFLINE:
        raise RavlaError(
            f"cannot push while HF_HUB_OFFLINE is set; the bundle is in {folder}, push it later "
            f"(hf upload {repo} {folder})",
            where="--push-to-hub",
        )
    verify_bundle(folder)
    try:
        api = HfApi()
        api.create_repo(repo, repo_type="model", exist_ok=True)
        info = api.upload_folder(
            folder_path=str(folder), repo_id=repo, repo_type="model", commit_message=f"ravla bundle ({__version__})"
        )
    except Exception as exc:  # network, auth, a repo name the hub refuses: one line, the bundle stays
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise RavlaError(
            f"push to {repo} failed ({type(exc).__name__}: {first}); the bundle is in {folder}", where="--push-to-hub"
        ) from None
    return str(getattr(info, "commit_url", repo))
