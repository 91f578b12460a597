"""``load_policy(store, method)``: rebuild a trained method from its checkpoints and a buffer."""

from __future__ import annotations

from typing import Any

import numpy as np

from ravla.data.normalize import check_stats
from ravla.errors import RavlaError
from ravla.policy import checkpoint
from ravla.policy.context import ContextTable
from ravla.policy.head import ActionHead
from ravla.policy.normalize import Normalizer, read_stats
from ravla.policy.policy import Policy
from ravla.registry import registry
from ravla.policy.prompt import PromptEncoder
from ravla.spec import HeadSpec, MethodSpec
from ravla.store.base import Store
from ravla.train.fit_retriever import buffer_name


def load_policy(store: Store, method: str, *, buffer: str = "context", tasks: list[str] | None = None,
                index: dict[str, Any] | None = None, steps: int | None = None, seed: int = 0,
                threads: int | None = None, device: str | Any = "auto", precision: str = "fp32") -> Policy:
    """The policy of ``method``, retrieving from ``buffer`` (``context``: the held-out tasks' demos).

    buffer: split name (``context``/``train``; the method's retriever picks the stored buffer) or
    a stored buffer's exact name. tasks: keep only these tasks' segments. index: ``{kind, ...}``
    overriding the spec's index. steps: denoising steps (default: the head's, 4).
    device: where the models run (``auto``: CUDA when present, else the CPU; a torch.device or a
    name as the spec's ``device``); checkpoints load straight onto it. precision: the autocast
    dtype of inference (fp32, bf16, fp16). The store's normalisation statistics must equal the
    checkpoint's (else RavlaError).
    """
    import torch

    from ravla.store import open_store

    from ravla.device import check_precision, resolve

    dev = device if isinstance(device, torch.device) else resolve(str(device))
    check_precision(precision, dev)
    store = open_store(store)
    if threads:
        torch.set_num_threads(threads)
    path = store.stage_dir("fit-policy") / f"{method}.pt"
    if not path.is_file():
        have = sorted(p.stem for p in store.stage_dir("fit-policy").glob("*.pt"))
        raise RavlaError(f"no trained method '{method}'; trained: {', '.join(have) or 'none (run fit-policy)'}",
                         where="method")
    ckpt = checkpoint.load(path, map_location=dev)
    stats = read_stats(store.manifest())
    check_stats(ckpt["normalization"], stats, where=str(path))
    bb_payload = checkpoint.load(store.stage_dir("pretrain") / "backbone.pt", map_location=dev)
    check_stats(bb_payload["normalization"], stats, where="pretrain/backbone.pt")
    backbone = checkpoint.build_plugin(bb_payload, cameras=bb_payload["cameras"], image_size=tuple(bb_payload["image_size"]))
    backbone.to(dev).prepare()
    rid = ckpt["retriever_id"]
    r_payload = checkpoint.load(store.stage_dir("fit-retriever") / f"{rid}.pt", map_location=dev)
    retriever = checkpoint.build_plugin(r_payload, token_dim=r_payload["token_dim"], cameras=r_payload["cameras"])
    dims = ckpt["dims"]
    head = ActionHead(HeadSpec.model_validate(ckpt["head"]), feature_dim=dims["feature"], state_dim=dims["state"],
                      action_dim=dims["action"])
    head.load_state_dict(ckpt["state"])
    head.to(dev).eval()
    retriever.to(dev)
    reg = registry()
    grounding = reg.build("grounding", reg.options("grounding", ckpt["grounding"], where=f"{method}.grounding"))
    grounding.load_state(ckpt.get("grounding_state") or {})
    mspec = _method_spec(ckpt, method)
    table, rows, idx, name, table_attrs = None, None, None, None, {}
    if grounding.uses_context:
        # a split name picks the buffer keyed by this method's retriever; any other name is taken as is
        name = buffer_name(buffer, rid) if buffer in ("context", "train") else buffer
        data = store.read_buffer(name)
        table_attrs = data.attrs
        if data.attrs.get("retriever_id") not in (None, rid):
            raise RavlaError(f"buffer '{name}' was keyed by retriever '{data.attrs['retriever_id']}', "
                             f"the method uses '{rid}'", where="buffer")
        if data.attrs.get("normalization") is not None:
            check_stats(ckpt["normalization"], data.attrs["normalization"], where=f"buffer {name}")
        rows = np.arange(len(data), dtype=np.int64)
        n_full = len(data)
        if tasks is not None:
            known = set(data.task.astype(str).tolist())
            unknown = sorted(set(tasks) - known)
            if unknown:
                raise RavlaError(f"task(s) {', '.join(unknown)} not in buffer '{name}'; it has "
                                 f"{', '.join(sorted(known))}", where="tasks")
            rows = np.flatnonzero(np.isin(data.task.astype(str), list(tasks))).astype(np.int64)
            data = data.subset(rows)
        if grounding.conditions_backbone:
            tok, tmask = _buffer_tokens(store, name, n_full)
            if tasks is not None:
                tok, tmask = tok[rows], tmask[rows]
            data_tokens = (tok, tmask)
        idx_spec = reg.options("indexes", index or ckpt["index"], where="index")
        idx = reg.build("indexes", idx_spec, dim=int(data.keys.shape[1]))
        idx.add(np.asarray(data.keys, dtype=np.float32))
        table = ContextTable(data, Normalizer(stats["state"]), Normalizer(stats["action"]))
        if grounding.conditions_backbone:
            table.attach_tokens(*data_tokens)
    prompt = None
    if ckpt.get("prompt"):
        prompt = PromptEncoder(ckpt["prompt"]["token_dim"], head.state_dim, head.action_dim, head.horizon)
        prompt.load_state_dict(ckpt["prompt"]["state"])
        prompt.to(dev).eval()
    emb = ckpt["embodiment"]
    meta = {
        "method": method, "grounding": ckpt["grounding"], "k": grounding.k if grounding.uses_context else 0,
        "retriever": rid, "buffer": name, "buffer_segments": int(len(rows)) if rows is not None else 0,
        "horizon": head.horizon, "stride": int((table_attrs.get("segments") or {}).get("stride", 4)),
        "denoising_steps": steps or head.spec.denoising_steps, "prior": mspec.prior.model_dump(),
        "velocity_scale": mspec.velocity_scale, "grounding_state": grounding.state(),
        "action_dim": head.action_dim, "state_dim": head.state_dim, **emb,
        "normalization": ckpt["normalization"], "spec_hash": ckpt["spec_hash"],
    }
    return Policy(backbone=backbone, retriever=retriever, head=head, grounding=grounding, table=table, index=idx,
                  normalization=ckpt["normalization"], meta=meta, rows=rows, seed=seed, steps=steps,
                  prior=mspec.prior, velocity_scale=mspec.velocity_scale, prompt=prompt,
                  device=dev, precision=precision)


def _method_spec(ckpt: dict[str, Any], method: str) -> MethodSpec:
    """The method's options as trained (prior, velocity_scale), from its checkpoint."""
    raw = dict(ckpt.get("method") or {"name": method})
    raw["grounding"] = registry().options("grounding", ckpt["grounding"], where=f"{method}.grounding")
    raw.pop("retriever", None)  # not needed here, and a plugin section to resolve
    raw.pop("adherence", None)
    try:
        return MethodSpec.model_validate(raw)
    except Exception as exc:  # a checkpoint from before prior became a method option
        raise RavlaError(f"checkpoint of '{method}' predates per-method priors ({type(exc).__name__}); "
                         "re-run fit-policy", where="method") from None


def _buffer_tokens(store: Store, name: str, expect: int) -> tuple[np.ndarray, np.ndarray]:
    """The backbone input tokens of a split buffer's rows, from the encode stage's cache."""
    split = name.split("@", 1)[0]
    path = store.stage_dir("encode") / split
    if split not in ("train", "context") or not (path / "tokens.npy").is_file():
        raise RavlaError(f"buffer '{name}' has no cached input tokens (the encode stage keeps them for the "
                         "train and context splits); a method that prompts the backbone needs them", where="buffer")
    from ravla.train.encode import load_split

    arrays = load_split(path)
    tok, mask = np.asarray(arrays["tokens"]), np.asarray(arrays["token_mask"])
    if len(tok) != expect:
        raise RavlaError(f"encode/{split} has {len(tok)} segments, buffer '{name}' {expect}; re-run compose",
                         where="buffer")
    return tok, mask
