"""The stage runner of ``ravla compose``: the stages in order, their manifests, skip / force / until.

The stages themselves are ``ravla.stages`` (one module each, ``run(ctx)`` over a ``StageContext``);
``ravla.compose(spec, ...)`` is this module's :func:`compose`.

Each stage reads what earlier stages wrote to the store and writes under ``stage_dir(name)`` a
``manifest.json``: the hash of the spec sections it depends on, its input stages' manifest hashes,
ravla's version, and what it read and wrote: ``input_outputs`` (the digests of its input stages'
outputs), ``files`` (every output's sha256 and size), ``episodes`` (the ids and a hash of the
content hashes of the episodes it read) and ``normalization_sha256``. A stage whose hash and
``input_outputs`` match is skipped; ``force`` re-runs it (and so the stages after it, when the
re-run wrote other bytes).

A stage writes into a fresh directory beside its own (``.<stage>.partial``); only when it has
finished is its manifest written there and the directory swapped in, so a stage killed half way
leaves the previous outputs, with their manifest, as they were.

A stage is a function ``run(ctx: StageContext) -> dict`` (its summary, stored in the manifest).
Stages not yet available in this installation are reported as such and stop the run there.

Under torchrun (``ravla.distributed``) every process runs the training stages (pretrain,
fit-retriever, fit-policy) together, with DDP; rank 0 alone decides what to skip, writes stage
outputs and manifests, while the others compute and write nothing. collect, encode, evaluate and
report run on rank 0 only; the other processes wait at a barrier and then read what it wrote.
"""

from __future__ import annotations

import hashlib
import importlib
import json
import logging
import shutil
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ravla.errors import RavlaError
from ravla.spec import Spec, values_hash
from ravla.stages import DISTRIBUTED_STAGES, PRECISION_STAGES, STAGE_NAMES, STAGES, StageDef
from ravla.stages.context import Progress, StageContext, _no_progress
from ravla.store.artifacts import manifest_path, read_manifest
from ravla.store.base import Store
from ravla.version import __version__

log = logging.getLogger(__name__)

__all__ = [
    "DISTRIBUTED_STAGES",
    "PRECISION_STAGES",
    "STAGES",
    "STAGE_NAMES",
    "Progress",
    "StageContext",
    "StageDef",
    "StageResult",
    "compose",
    "manifest_path",
    "read_manifest",
    "run_stage",
]


def _stage(name: str) -> StageDef:
    for s in STAGES:
        if s.name == name:
            return s
    raise RavlaError(f"unknown stage '{name}'; stages: {', '.join(STAGE_NAMES)}")


@dataclass
class StageResult:
    name: str
    status: str  # "ran" | "skipped" | "unavailable"
    seconds: float = 0.0
    summary: dict[str, Any] = field(default_factory=dict)


def _input_hash(spec: Spec, store: Store, stage: StageDef) -> dict[str, str]:
    inputs = {}
    for name in stage.inputs:
        m = read_manifest(store, name)
        inputs[name] = m["hash"] if m else "missing"
    return inputs


def _input_outputs(store: Store, stage: StageDef) -> dict[str, str | None]:
    """Per input stage, the digest of its outputs: a re-run that wrote other bytes (another backbone)
    makes the stages after it run again, while the stage hash stays what the spec and the inputs'
    hashes make it (the same under any world size)."""
    out: dict[str, str | None] = {}
    for name in stage.inputs:
        m = read_manifest(store, name)
        out[name] = m.get("outputs") if m else None
    return out


def _up_to_date(
    old: dict[str, Any] | None,
    digest: str,
    store: Store,
    stage: StageDef,
    spec: Spec | None = None,
    embodiment: Any = None,
) -> bool:
    if not old or "files" not in old:
        return False
    fresh = old.get("hash") == digest and old.get("input_outputs") == _input_outputs(store, stage)
    if not (fresh or (spec is not None and _same_reads(old, spec, store, stage, embodiment))):
        return False
    return _outputs_intact(store, stage.name, old)


def _say_what_changed(old: dict[str, Any], spec: Spec, stage: StageDef, inputs: dict[str, str]) -> None:
    """Log which spec sections and input stages differ from what the stage's outputs were made from."""
    recorded = old.get("section_hashes") or {}
    current = spec.section_values(*stage.sections)
    sections = [s for s in stage.sections if s in recorded and recorded[s] != values_hash({s: current[s]})]
    stages = [n for n, h in inputs.items() if (old.get("inputs") or {}).get(n) != h]
    values = old.get("section_values") or {}
    what = []
    for s in sections:
        fields = _changed_fields(values[s], current[s], s) if s in values else []
        what += fields[:_FIELDS_SAID] or [f"spec section {s}"]
        if len(fields) > _FIELDS_SAID:
            what.append(f"{len(fields) - _FIELDS_SAID} more field(s) of {s}")
    what += [f"the outputs of {n}" for n in stages]
    if what:
        log.warning("%s: %s changed since its outputs were made; running it again", stage.name, ", ".join(what))


_FIELDS_SAID = 4  # changed fields named one by one in the log line; the rest are counted


def _changed_fields(old: Any, new: Any, path: str) -> list[str]:
    """Each leaf that differs between two spec values, as "path old → new" (lists of equal length
    compared item by item, as `methods[2].adherence.margin`; other lists as a whole)."""
    if isinstance(old, dict) and isinstance(new, dict):
        out = []
        for k in sorted(set(old) | set(new), key=str):
            if old.get(k) != new.get(k):
                out += _changed_fields(old.get(k), new.get(k), f"{path}.{k}")
        return out
    if isinstance(old, list) and isinstance(new, list) and len(old) == len(new):
        return [f for i, (a, b) in enumerate(zip(old, new, strict=True)) for f in _changed_fields(a, b, f"{path}[{i}]")]
    return [] if old == new else [f"{path} {_short(old)} → {_short(new)}"]


def _short(value: Any, limit: int = 40) -> str:
    text = json.dumps(value, sort_keys=True, default=str)
    return text if len(text) <= limit else text[: limit - 1] + "…"


def _outputs_intact(store: Store, name: str, manifest: dict[str, Any]) -> bool:
    """A stage is skipped only if its outputs are the bytes its manifest lists (every file hashed:
    checkpoints and reports, megabytes); otherwise it runs again, and says why."""
    from ravla.store.artifacts import outputs_problems

    problems = outputs_problems(store.stage_dir(name), manifest)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        log.warning("%s: %s%s; running %s again", name, problems[0], more, name)
    return not problems


def _same_reads(old: dict[str, Any], spec: Spec, store: Store, stage: StageDef, embodiment: Any) -> bool:
    """A stage that names what it reads (``StageDef.reads``, pretrain) and whose only changed input
    is ``collect`` is up to date when it would read the same episodes, by content, with the same
    normalisation: adding a held-out task or changing N does not re-train the backbone."""
    if stage.reads is None or "collect" not in stage.inputs:
        return False
    recorded = dict(old.get("inputs") or {})
    inputs = {**_input_hash(spec, store, stage), "collect": recorded.get("collect", "missing")}
    if _stage_hash(spec, stage, inputs, embodiment) != old.get("hash"):
        return False  # its own sections (or another input) changed
    others = {k: v for k, v in _input_outputs(store, stage).items() if k != "collect"}
    if others != {k: v for k, v in (old.get("input_outputs") or {}).items() if k != "collect"}:
        return False
    from ravla.store.artifacts import episodes_record, stats_sha256

    module, _, fn = stage.reads.partition(":")
    try:
        ctx = StageContext(spec, store, stage.name, _embodiment=embodiment)
        ids = getattr(importlib.import_module(module), fn)(ctx)
    except RavlaError:
        return False  # it cannot run as things are: let it run and say why
    stats = store.manifest().get("normalization")
    return bool(
        episodes_record(store.episodes, list(ids)) == old.get("episodes")
        and (stats_sha256(stats) if stats is not None else None) == old.get("normalization_sha256")
    )


def _stage_hash(spec: Spec, stage: StageDef, inputs: dict[str, str], embodiment: Any = None) -> str:
    payload: dict[str, Any] = {"spec": spec.section_hash(*stage.sections), "inputs": inputs, "version": __version__}
    if spec.precision != "fp32" and stage.name in PRECISION_STAGES:  # fp32 hashes stay as they were
        payload["precision"] = spec.precision
    if "embodiment" in stage.sections:
        from ravla.embodiment import data_version

        version = (
            data_version(spec.embodiment.kind) if embodiment is None else getattr(embodiment, "data_version", None)
        )
        if version is not None:  # absent for embodiments that set none: their hashes stay as they were
            payload["embodiment_data_version"] = version
    return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()


def _load(stage: StageDef) -> Callable[[StageContext], dict[str, Any]] | None:
    module, _, fn = stage.target.partition(":")
    try:
        mod = importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name and (exc.name == module or module.startswith(exc.name + ".")):
            return None  # this stage is not part of this installation yet
        raise
    return getattr(mod, fn)


def compose(
    spec: Spec,
    *,
    until: str | None = None,
    force: Iterable[str] = (),
    store: Store | None = None,
    progress: Progress = _no_progress,
    on_stage: Callable[[StageResult], None] | None = None,
    embodiment: Any = None,
) -> list[StageResult]:
    """Run the stages in order, skipping those whose manifest matches; returns one result each.

    Under torchrun, joins the process group first (``ravla.distributed``); see the module docstring.
    embodiment: an embodiment object to use instead of building the spec's (an in-process one)."""
    from ravla import distributed
    from ravla.device import check_precision, resolve
    from ravla.store import open_store

    force = set(force)
    if "all" in force:
        force = set(STAGE_NAMES)
    for f in force:
        _stage(f)
    last = _stage(until).name if until else STAGE_NAMES[-1]
    device = resolve(spec.device)
    check_precision(spec.precision, device)
    distributed.init(device)
    device = distributed.local_device(device)
    world, main = distributed.world_size(), distributed.is_main()
    store = store or open_store(spec)
    if main:
        with store.writer():
            _recover(store)
        from ravla.store.integrity import check_episodes

        checked = check_episodes(store)  # a damaged episode: nothing runs
        log.info(
            "episodes checked against their content hashes: %(episodes)d (%(decoded)d decoded, %(files)d files "
            "hashed) in %(seconds).2f s",
            checked,
        )
    results: list[StageResult] = []
    for stage in STAGES:
        if not main:
            store = open_store(spec) if spec.store.kind != "memory" else store  # what rank 0 wrote since
        inputs = _input_hash(spec, store, stage)
        digest = _stage_hash(spec, stage, inputs, embodiment)
        old = read_manifest(store, stage.name)
        fn = _load(stage)
        if world > 1:  # rank 0's view decides, so every process runs (or skips) the same stages
            fresh = _up_to_date(old, digest, store, stage, spec, embodiment)
            skip = distributed.broadcast(fresh and stage.name not in force)
            if not main and stage.name not in DISTRIBUTED_STAGES and fn is not None:
                distributed.barrier()  # rank 0 runs it and writes; then read its manifest
                m = read_manifest(open_store(spec) if spec.store.kind != "memory" else store, stage.name) or {}
                result = StageResult(
                    stage.name, "skipped" if skip else "ran", float(m.get("seconds", 0.0)), m.get("summary", {})
                )
                results.append(result)
                if stage.name == last:
                    break
                continue
        if fn is None:
            result = StageResult(stage.name, "unavailable")
            results.append(result)
            if on_stage:
                on_stage(result)
            log.warning("stage %s is not available in this installation; stopping here", stage.name)
            break
        if world > 1 and skip:
            result = StageResult(stage.name, "skipped", 0.0, (old or {}).get("summary", {}))
        elif world == 1 and _up_to_date(old, digest, store, stage, spec, embodiment) and stage.name not in force:
            result = StageResult(stage.name, "skipped", 0.0, (old or {}).get("summary", {}))
        elif not main:  # a training stage: compute with rank 0, write nothing
            ctx = StageContext(spec, store, stage.name, progress, force=stage.name in force, device=device)
            t0 = time.perf_counter()
            summary = fn(ctx) or {}
            result = StageResult(stage.name, "ran", time.perf_counter() - t0, summary)
        else:
            if old and old.get("hash") != digest and stage.name not in force:
                _say_what_changed(old, spec, stage, inputs)
            t0 = time.perf_counter()
            with store.writer():
                summary = _run_stage(
                    spec,
                    store,
                    stage,
                    fn,
                    digest,
                    inputs,
                    progress,
                    t0,
                    stage.name in force,
                    device=device,
                    world=world,
                    embodiment=embodiment,
                )
                store.publish_stage(stage.name)  # an object store: the staging copy goes up, manifest last
            result = StageResult(stage.name, "ran", time.perf_counter() - t0, summary)
        if world > 1:
            distributed.barrier()  # rank 0's outputs are written before any process reads them
        results.append(result)
        if on_stage and main:
            on_stage(result)
        if stage.name == last:
            break
    return results


def run_stage(
    spec: Spec,
    store: Store,
    name: str,
    *,
    force: bool = False,
    progress: Progress = _no_progress,
    embodiment: Any = None,
) -> dict[str, Any]:
    """Run one stage as compose runs it (fresh directory, manifest, swap), whatever its manifest says;
    its summary. For a stage whose inputs come from elsewhere than ``collect`` (tests, notebooks)."""
    stage = _stage(name)
    fn = _load(stage)
    if fn is None:
        raise RavlaError(f"stage {name} is not available in this installation")
    from ravla.device import resolve

    inputs = _input_hash(spec, store, stage)
    with store.writer():
        _recover(store)
        summary = _run_stage(
            spec,
            store,
            stage,
            fn,
            _stage_hash(spec, stage, inputs, embodiment),
            inputs,
            progress,
            time.perf_counter(),
            force,
            device=resolve(spec.device),
            embodiment=embodiment,
        )
        store.publish_stage(name)
        return summary


def _run_stage(
    spec: Spec,
    store: Store,
    stage: StageDef,
    fn: Callable[[StageContext], dict[str, Any]],
    digest: str,
    inputs: dict[str, str],
    progress: Progress,
    t0: float,
    forced: bool,
    device: Any = None,
    world: int = 1,
    embodiment: Any = None,
) -> dict[str, Any]:
    """Run one stage into a fresh directory, write its manifest there, swap it in; its summary."""
    from ravla.store.artifacts import episodes_record, files_record, outputs_digest, stats_sha256

    live = store.stage_dir(stage.name)
    partial, old = live.with_name(f".{stage.name}.partial"), live.with_name(f".{stage.name}.old")
    shutil.rmtree(partial, ignore_errors=True)
    partial.mkdir(parents=True)
    ctx = StageContext(
        spec,
        store,
        stage.name,
        progress,
        force=forced,
        device=device,
        _embodiment=embodiment,
        out_dir=partial,
        resume_key=_resume_key(digest, _input_outputs(store, stage)),
    )
    try:
        summary = fn(ctx) or {}
        # a stage may name its outputs by path: name them where they will be
        summary = json.loads(json.dumps(summary, default=str).replace(str(partial), str(live)))
        files = files_record(partial)
        values = spec.section_values(*stage.sections)  # what the outputs were made from
        stats = store.manifest().get("normalization")
        manifest = {
            "stage": stage.name,
            "hash": digest,
            "inputs": inputs,
            "version": __version__,
            "sections": list(stage.sections),
            "section_hashes": {name: values_hash({name: values[name]}) for name in stage.sections},  # what changed
            "section_values": values,  # and which of their fields
            "seconds": round(time.perf_counter() - t0 + ctx.earlier_seconds, 3),  # every part of a resumed run
            "resumed_seconds": round(ctx.earlier_seconds, 3) or None,  # of them, the earlier processes'
            "world_size": world,
            "summary": summary,
            "input_outputs": _input_outputs(store, stage),
            "files": files,
            "outputs": outputs_digest(files),
            "episodes": episodes_record(store.episodes, sorted(ctx.episodes_read)),
            "normalization_sha256": stats_sha256(stats) if stats is not None else None,
        }
        _atomic_write(partial / "manifest.json", json.dumps(manifest, indent=2, default=str))
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
    # swap in: a crash between the two renames leaves .<stage>.old, put back by the next run
    shutil.rmtree(old, ignore_errors=True)
    if live.exists():
        live.rename(old)
    partial.rename(live)
    shutil.rmtree(old, ignore_errors=True)
    from ravla.train import resume

    resume.clear(store, stage.name)  # finished: nothing to resume
    return summary


def _resume_key(digest: str, input_outputs: dict[str, Any]) -> str:
    return hashlib.sha256(
        json.dumps({"hash": digest, "input_outputs": input_outputs}, sort_keys=True).encode()
    ).hexdigest()


def _recover(store: Store) -> None:
    """Put back a stage directory whose swap was interrupted (under the writer lock)."""
    root = store.stage_root()
    if root is None:
        return
    for name in STAGE_NAMES:
        live, old = Path(root) / name, Path(root) / f".{name}.old"
        if old.is_dir() and not (live / "manifest.json").is_file():
            shutil.rmtree(live, ignore_errors=True)
            old.rename(live)


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)
