"""``load_policy(store, method)``: rebuild a trained method from its checkpoints and a buffer, or from a
bundle (``load_policy(bundle_dir)``, ``ravla.policy.bundle``)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ravla.data.normalize import check_stats
from ravla.errors import RavlaError
from ravla.policy import checkpoint
from ravla.policy.context import ContextTable
from ravla.policy.head_base import build_head
from ravla.policy.normalize import Normalizer, read_stats
from ravla.policy.policy import Policy
from ravla.policy.prompt import PromptEncoder
from ravla.registry import registry
from ravla.spec import MethodSpec
from ravla.store import artifacts
from ravla.store.base import BufferData, Store
from ravla.store.cache import buffer_name


@dataclass
class Parts:
    """What a policy is built from, read and checked from a store or a bundle."""

    ckpt: dict[str, Any]  # the method's checkpoint (head, grounding, prompt encoder)
    backbone: dict[str, Any]
    retriever: dict[str, Any]
    stats: dict[str, Any]  # the normalisation statistics the parts must all agree with
    buffer: BufferData | None = None  # the context buffer (None: the method retrieves none)
    buffer_name: str | None = None
    tokens: tuple[np.ndarray, np.ndarray] | None = None  # the buffer rows' backbone input tokens, mask
    where: dict[str, str] = field(default_factory=dict)  # part -> file, for messages


def load_policy(
    store: Store | str | Path,
    method: str | None = None,
    *,
    buffer: str = "context",
    tasks: list[str] | None = None,
    index: dict[str, Any] | None = None,
    steps: int | None = None,
    seed: int = 0,
    threads: int | None = None,
    device: str | Any = "auto",
    precision: str = "fp32",
    demos_per_task: int | None = None,
) -> Policy:
    """The policy of ``method``, retrieving from ``buffer`` (``context``: the held-out tasks' demos).

    store: a store (or its directory), or a policy bundle written by ``ravla export`` (its method is the
    bundle's; ``method`` may name it), local or a Hugging Face Hub model id (``user/repo``, as ``ravla
    export --push-to-hub`` uploaded it; fetched through the Hub cache, ``ravla.data.hub``). buffer:
    split name (``context``/``train``; the method's retriever picks the stored buffer) or a stored
    buffer's exact name. tasks: keep only these tasks' segments. demos_per_task: keep only the segments
    of the first n demonstrations (lowest episode ids) of each task, a smaller buffer N. index: ``{kind,
    ...}`` overriding the spec's index. steps: denoising steps (default: the head's, 4). Every
    checkpoint is checked against its own hash, its stage's manifest and the files and buffer it was
    made from; the store's normalisation statistics must equal the checkpoints' (else RavlaError, naming
    the file). device: where the models run (``auto``: CUDA when present, else the CPU; a torch.device
    or a name as the spec's ``device``); checkpoints load straight onto it.
    precision: the autocast dtype of inference (fp32, bf16, fp16).
    """
    import torch

    from ravla.device import check_precision, resolve
    from ravla.policy import bundle
    from ravla.store import open_store

    dev = device if isinstance(device, torch.device) else resolve(str(device))
    check_precision(precision, dev)
    if threads:
        torch.set_num_threads(threads)
    from ravla.data.hub import is_cache_snapshot

    d = None  # the bundle's directory: a Hub id's cached snapshot, or a local bundle
    if not isinstance(store, Store):
        d = bundle.hub_snapshot(store) or (Path(store) if bundle.is_bundle(Path(store)) else None)
    if d is not None:
        parts = bundle.read_parts(d, method, buffer=buffer, map_location=dev, snapshot=is_cache_snapshot(d))
    else:
        st = open_store(store)
        if method is None:
            raise RavlaError(
                f"which method? load_policy(store, method); trained there: {', '.join(trained_methods(st)) or 'none'}",
                where="method",
            )
        parts = store_parts(st, method, buffer=buffer, map_location=dev)
    return assemble(
        parts,
        method or parts.ckpt["method"]["name"],
        tasks=tasks,
        index=index,
        steps=steps,
        seed=seed,
        device=dev,
        precision=precision,
        demos_per_task=demos_per_task,
    )


def trained_methods(store: Store) -> list[str]:
    """The methods fit-policy wrote a checkpoint for in ``store``, sorted."""
    fp = store.stage_dir("fit-policy")
    return sorted(p.name[: -len(checkpoint.EXT)] for p in fp.glob(f"*{checkpoint.EXT}"))


def store_parts(store: Store, method: str, *, buffer: str = "context", map_location: Any = "cpu") -> Parts:
    """A trained method's checkpoints and buffer from a store, each checked (see :func:`load_policy`)."""
    fp = store.stage_dir("fit-policy")
    path = checkpoint.path(fp, method)
    if not path.is_file():
        if (fp / f"{method}.pt").is_file():
            raise artifacts.old_format_error(fp / f"{method}.pt")
        have = trained_methods(store)
        raise RavlaError(
            f"no trained method '{method}'; trained: {', '.join(have) or 'none (run fit-policy)'}", where="method"
        )
    ckpt = checkpoint.read_checked(path, map_location, required=store.durable).payload
    made_from = ckpt.get("inputs") or {}
    stats = read_stats(store.manifest())
    check_stats(ckpt["normalization"], stats, where=str(path))
    parts: dict[str, dict[str, Any]] = {}
    rid = ckpt["retriever_id"]
    for part, f in (
        ("backbone", checkpoint.path(store.stage_dir("pretrain"), "backbone")),
        ("retriever", checkpoint.path(store.stage_dir("fit-retriever"), rid)),
    ):
        loaded = checkpoint.read_checked(f, map_location, required=store.durable)
        artifacts.check_input(path, made_from, checkpoint.input_key(f), loaded.sha256, f)
        parts[part] = loaded.payload
    check_stats(
        parts["backbone"]["normalization"], stats, where=str(checkpoint.path(store.stage_dir("pretrain"), "backbone"))
    )
    for part, payload in parts.items():  # the episodes they were made from are still the store's
        why = artifacts.episodes_problem(store.episodes, (payload.get("inputs") or {}).get("episodes"))
        if why:
            raise RavlaError(
                f"{part}: {why}; re-run ravla compose",
                where=str(store.stage_dir("pretrain" if part == "backbone" else "fit-retriever")),
            )
    out = Parts(ckpt, parts["backbone"], parts["retriever"], stats, where={"method": str(path)})
    grounding = _grounding(ckpt, method)
    if grounding.uses_context:
        # a split name picks the buffer keyed by this method's retriever; any other name is taken as is
        name = buffer_name(buffer, rid) if buffer in ("context", "train") else buffer
        data = store.read_buffer(name)
        made = parts["retriever"].get("outputs") or {}
        if f"buffer:{name}" in made and made[f"buffer:{name}"] != store.buffer_digest(name):
            raise RavlaError(
                f"buffer '{name}' is not the one fit-retriever keyed with this retriever (rewritten by a "
                "later run?); re-run ravla compose",
                where=str(checkpoint.path(store.stage_dir("fit-retriever"), rid)),
            )
        out.buffer, out.buffer_name = data, name
        if grounding.conditions_backbone:
            out.tokens = _buffer_tokens(store, name, len(data), parts["retriever"].get("inputs") or {})
    return out


def _grounding(ckpt: dict[str, Any], method: str) -> Any:
    reg = registry()
    grounding = reg.build("grounding", reg.options("grounding", ckpt["grounding"], where=f"{method}.grounding"))
    grounding.load_state(ckpt.get("grounding_state") or {})
    return grounding


def assemble(
    parts: Parts,
    method: str,
    *,
    tasks: list[str] | None = None,
    index: dict[str, Any] | None = None,
    steps: int | None = None,
    seed: int = 0,
    device: Any = "cpu",
    precision: str = "fp32",
    demos_per_task: int | None = None,
) -> Policy:
    """The policy from its checked parts, on ``device``."""
    import torch

    dev = torch.device(device)
    ckpt, stats = parts.ckpt, parts.stats
    bb_payload, r_payload = parts.backbone, parts.retriever
    backbone = checkpoint.build_plugin(
        bb_payload, cameras=bb_payload["cameras"], image_size=tuple(bb_payload["image_size"])
    )
    backbone.to(dev).prepare()
    rid = ckpt["retriever_id"]
    retriever = checkpoint.build_plugin(r_payload, token_dim=r_payload["token_dim"], cameras=r_payload["cameras"])
    dims = ckpt["dims"]
    # a checkpoint from before heads were a group names no kind: the built-in DiT
    head = build_head(
        ckpt.get("head_kind", "dit"),
        ckpt["head"],
        feature_dim=dims["feature"],
        state_dim=dims["state"],
        action_dim=dims["action"],
        where=f"{method}.head",
    )
    head.load_state_dict(ckpt["state"])
    head.to(dev).eval()
    retriever.to(dev)
    reg = registry()
    grounding = _grounding(ckpt, method)
    mspec = _method_spec(ckpt, method)
    table, rows, idx, name = None, None, None, None
    table_attrs: dict[str, Any] = {}
    if grounding.uses_context:
        data, name = parts.buffer, parts.buffer_name
        assert data is not None, "store_parts and the bundle reader load the buffer of a method that retrieves"
        table_attrs = data.attrs
        if data.attrs.get("retriever_id") not in (None, rid):
            raise RavlaError(
                f"buffer '{name}' was keyed by retriever '{data.attrs['retriever_id']}', the method uses '{rid}'",
                where="buffer",
            )
        if data.attrs.get("normalization") is not None:
            check_stats(ckpt["normalization"], data.attrs["normalization"], where=f"buffer {name}")
        rows = np.arange(len(data), dtype=np.int64)
        if tasks is not None:
            known = set(data.task.astype(str).tolist())
            unknown = sorted(set(tasks) - known)
            if unknown:
                raise RavlaError(
                    f"task(s) {', '.join(unknown)} not in buffer '{name}'; it has {', '.join(sorted(known))}",
                    where="tasks",
                )
            rows = np.flatnonzero(np.isin(data.task.astype(str), list(tasks))).astype(np.int64)
            data = data.subset(rows)
        if demos_per_task is not None:
            keep = first_demos(data.episode, data.task.astype(str), demos_per_task)
            rows, data = rows[keep], data.subset(keep)
        data_tokens = None
        if grounding.conditions_backbone:
            if parts.tokens is None:
                raise RavlaError(
                    f"buffer '{name}' has no cached input tokens; a method that prompts the backbone needs them",
                    where="buffer",
                )
            tok, tmask = parts.tokens
            data_tokens = (tok[rows], tmask[rows]) if len(rows) != len(tok) else (tok, tmask)
        idx_spec = reg.options("indexes", index or ckpt["index"], where="index")
        idx = reg.build("indexes", idx_spec, dim=int(data.keys.shape[1]))
        idx.add(np.asarray(data.keys, dtype=np.float32))
        table = ContextTable(data, Normalizer(stats["state"]), Normalizer(stats["action"]))
        if data_tokens is not None:
            table.attach_tokens(*data_tokens)
    prompt = None
    if ckpt.get("prompt"):
        prompt = PromptEncoder(ckpt["prompt"]["token_dim"], head.state_dim, head.action_dim, head.horizon)
        prompt.load_state_dict(ckpt["prompt"]["state"])
        prompt.to(dev).eval()
    emb = ckpt["embodiment"]
    meta = {
        "method": method,
        "grounding": ckpt["grounding"],
        "k": grounding.k if grounding.uses_context else 0,
        "retriever": rid,
        "buffer": name,
        "buffer_segments": int(len(rows)) if rows is not None else 0,
        "horizon": head.horizon,
        "stride": int((table_attrs.get("segments") or {}).get("stride", 4)),
        "denoising_steps": steps or head.default_steps,
        "prior": mspec.resolved_prior.model_dump(),
        "velocity_scale": mspec.velocity_scale,
        "grounding_state": grounding.state(),
        "action_dim": head.action_dim,
        "state_dim": head.state_dim,
        **emb,
        "normalization": ckpt["normalization"],
        "spec_hash": ckpt["spec_hash"],
    }
    return Policy(
        backbone=backbone,
        retriever=retriever,
        head=head,
        grounding=grounding,
        table=table,
        index=idx,
        normalization=ckpt["normalization"],
        meta=meta,
        rows=rows,
        seed=seed,
        steps=steps,
        prior=mspec.prior,
        velocity_scale=mspec.velocity_scale,
        prompt=prompt,
        device=dev,
        precision=precision,
    )


def _method_spec(ckpt: dict[str, Any], method: str) -> MethodSpec:
    """The method's options as trained (prior, velocity_scale), from its checkpoint."""
    raw = dict(ckpt.get("method") or {"name": method})
    raw["grounding"] = registry().options("grounding", ckpt["grounding"], where=f"{method}.grounding")
    raw.pop("retriever", None)  # not needed here, and a plugin section to resolve
    raw.pop("adherence", None)
    raw.pop("head", None)  # built from the checkpoint's head_kind and head
    try:
        return MethodSpec.model_validate(raw)
    except Exception as exc:  # a checkpoint from before prior became a method option
        raise RavlaError(
            f"checkpoint of '{method}' predates per-method priors ({type(exc).__name__}); re-run fit-policy",
            where="method",
        ) from None


def _buffer_tokens(store: Store, name: str, expect: int, made_from: dict[str, Any]) -> tuple[np.ndarray, np.ndarray]:
    """The backbone input tokens of a split buffer's rows, from the encode stage's cache (the files
    the buffer's retriever was made with, ``made_from``)."""
    split = name.split("@", 1)[0]
    path = store.stage_dir("encode") / split
    if split not in ("train", "context") or not (path / "tokens.npy").is_file():
        raise RavlaError(
            f"buffer '{name}' has no cached input tokens (the encode stage keeps them for the "
            "train and context splits); a method that prompts the backbone needs them",
            where="buffer",
        )
    from ravla.store.cache import load_split

    for f in ("tokens.npy", "token_mask.npy"):
        key = f"encode/{split}/{f}"
        if key in made_from and made_from[key] != checkpoint.file_sha256(path / f):
            raise RavlaError(
                f"is not the {key} the buffer '{name}' was keyed from (changed since fit-retriever); "
                "re-run ravla compose",
                where=str(path / f),
            )
    arrays = load_split(path)
    tok, mask = np.asarray(arrays["tokens"]), np.asarray(arrays["token_mask"])
    if len(tok) != expect:
        raise RavlaError(
            f"encode/{split} has {len(tok)} segments, buffer '{name}' {expect}; re-run compose", where="buffer"
        )
    return tok, mask


def first_demos(episode: np.ndarray, task: np.ndarray, n: int) -> np.ndarray:
    """Rows (ascending) of the segments that belong to the first ``n`` episodes (lowest ids) of
    each task."""
    keep = np.zeros(len(episode), dtype=bool)
    for t in np.unique(task):
        rows = task == t
        kept = np.unique(episode[rows])[:n]
        keep |= rows & np.isin(episode, kept)
    return np.flatnonzero(keep).astype(np.int64)
