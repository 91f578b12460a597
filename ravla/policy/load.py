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
from ravla.spec import HeadSpec
from ravla.store.base import Store
from ravla.train.fit_retriever import buffer_name


def load_policy(store: Store, method: str, *, buffer: str = "context", tasks: list[str] | None = None,
                index: dict[str, Any] | None = None, steps: int | None = None, seed: int = 0,
                threads: int | None = None) -> Policy:
    """The policy of ``method``, retrieving from ``buffer`` (``context``: the held-out tasks' demos).

    buffer: split name (``context``/``train``; the method's retriever picks the stored buffer) or
    a stored buffer's exact name. tasks: keep only these tasks' segments. index: ``{kind, ...}``
    overriding the spec's index. steps: denoising steps (default: the head's, 4).
    The store's normalisation statistics must equal the checkpoint's (else RavlaError).
    """
    import torch

    from ravla.store import open_store

    store = open_store(store)
    if threads:
        torch.set_num_threads(threads)
    path = store.stage_dir("fit-policy") / f"{method}.pt"
    if not path.is_file():
        have = sorted(p.stem for p in store.stage_dir("fit-policy").glob("*.pt"))
        raise RavlaError(f"no trained method '{method}'; trained: {', '.join(have) or 'none (run fit-policy)'}",
                         where="method")
    ckpt = checkpoint.load(path)
    stats = read_stats(store.manifest())
    check_stats(ckpt["normalization"], stats, where=str(path))
    bb_payload = checkpoint.load(store.stage_dir("pretrain") / "backbone.pt")
    check_stats(bb_payload["normalization"], stats, where="pretrain/backbone.pt")
    backbone = checkpoint.build_plugin(bb_payload, cameras=bb_payload["cameras"], image_size=tuple(bb_payload["image_size"]))
    backbone.prepare()
    rid = ckpt["retriever_id"]
    r_payload = checkpoint.load(store.stage_dir("fit-retriever") / f"{rid}.pt")
    retriever = checkpoint.build_plugin(r_payload, token_dim=r_payload["token_dim"], cameras=r_payload["cameras"])
    dims = ckpt["dims"]
    head = ActionHead(HeadSpec.model_validate(ckpt["head"]), feature_dim=dims["feature"], state_dim=dims["state"],
                      action_dim=dims["action"])
    head.load_state_dict(ckpt["state"])
    head.eval()
    reg = registry()
    grounding = reg.build("grounding", reg.options("grounding", ckpt["grounding"], where=f"{method}.grounding"))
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
        if tasks is not None:
            known = set(data.task.astype(str).tolist())
            unknown = sorted(set(tasks) - known)
            if unknown:
                raise RavlaError(f"task(s) {', '.join(unknown)} not in buffer '{name}'; it has "
                                 f"{', '.join(sorted(known))}", where="tasks")
            rows = np.flatnonzero(np.isin(data.task.astype(str), list(tasks))).astype(np.int64)
            data = data.subset(rows)
        idx_spec = reg.options("indexes", index or ckpt["index"], where="index")
        idx = reg.build("indexes", idx_spec, dim=int(data.keys.shape[1]))
        idx.add(np.asarray(data.keys, dtype=np.float32))
        table = ContextTable(data, Normalizer(stats["state"]), Normalizer(stats["action"]))
    emb = ckpt["embodiment"]
    meta = {
        "method": method, "grounding": ckpt["grounding"], "k": grounding.k if grounding.uses_context else 0,
        "retriever": rid, "buffer": name, "buffer_segments": int(len(rows)) if rows is not None else 0,
        "horizon": head.horizon, "stride": int((table_attrs.get("segments") or {}).get("stride", 4)),
        "denoising_steps": steps or head.spec.denoising_steps,
        "action_dim": head.action_dim, "state_dim": head.state_dim, **emb,
        "normalization": ckpt["normalization"], "spec_hash": ckpt["spec_hash"],
    }
    return Policy(backbone=backbone, retriever=retriever, head=head, grounding=grounding, table=table, index=idx,
                  normalization=ckpt["normalization"], meta=meta, rows=rows, seed=seed, steps=steps)
