"""Offline diagnosis of a method on its held-out demonstrations: does retrieval find the right
behaviour, and does the head follow it?

Leave-one-demonstration-out over the context buffer: every segment of every held-out demonstration
is a query (its first frame, state and instruction, as a rollout would observe them); the method
retrieves its K segments from the buffer *without that demonstration*, as a fresh rollout would
(its own trajectory is not in the buffer), and predicts a chunk with its usual denoising. Against
the demonstration's own chunk (normalised action units, valid steps only, the first
``replan_every`` steps, the ones a rollout executes):

- ``policy``: mean squared error of the predicted chunk;
- ``retrieved``: of the top-1 retrieved chunk itself, i.e. of copying the retrieval (the informed
  prior's mean) — retrieval quality, independent of the head;
- ``same_task``: share of retrieved segments from the query's task;
- ``mean_action``: of predicting the training mean action (zero in normalised units), a reference;
- ``gain``: ``retrieved − policy``; positive where the head improves on its retrieval, negative
  where it moves away from a good retrieval.

A method that uses no context gets ``policy`` only. ``ravla report diagnose <store>`` runs it over
every trained method of a store and writes ``report/diagnosis.{json,md}``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ravla.errors import RavlaError
from ravla.evaluate.report import replace_text

# per-query values collected per task, then summarised per task and over all tasks
_ACC = (
    "policy",
    "retrieved",
    "same_task",
    "mean_action",
    "gain",
    "policy_dims",
    "retrieved_dims",
    "mean_action_dims",
    "fifth",
)
FIFTHS = 5  # errors are also given per fifth of the demonstration the query comes from (its phase)


def _query(store: Any, episode: int, t: int, cameras: list[str], cache: dict[int, Any]) -> dict[str, Any]:
    if episode not in cache:
        cache[episode] = store.episodes.get(episode, keys=["state", *(f"image.{c}" for c in cameras)])
    ep = cache[episode]
    return {
        "images": {c: np.asarray(ep.data[f"image.{c}"][t]) for c in cameras},
        "state": np.asarray(ep.data["state"][t], dtype=np.float32),
        "instruction": ep.meta.instruction,
    }


@torch.no_grad()
def diagnose_policy(
    policy: Any, store: Any, queries: Any, *, replan_every: int, seed: int = 0, max_queries_per_task: int | None = None
) -> dict[str, Any]:
    """Per-task and overall errors of one loaded ``ravla.policy.policy.Policy`` (see module doc).

    queries: the held-out demonstrations' segments (a ``BufferData``: episode, t, task, chunks in
    raw units, mask), normally the store's ``context`` buffer.
    """
    table = policy.table
    uses_context = bool(policy.k)
    cameras = list(policy.backbone.cameras)
    n_exec = min(replan_every, policy.head.horizon)
    truths = policy.norm_a(torch.as_tensor(np.asarray(queries.chunks, dtype=np.float32)))[:, :n_exec]
    masks = torch.as_tensor(np.asarray(queries.mask, dtype=bool))[:, :n_exec]
    q_task, q_ep = np.asarray(queries.task).astype(str), np.asarray(queries.episode, dtype=np.int64)
    cache: dict[int, Any] = {}
    per_task: dict[str, dict[str, list[float]]] = {}
    for task in sorted(set(q_task)):
        rows = np.flatnonzero(q_task == task)
        if len(np.unique(q_ep[rows])) < 2:
            continue  # leave-one-out needs another demonstration of the task
        if max_queries_per_task:
            rows = rows[np.linspace(0, len(rows) - 1, min(len(rows), max_queries_per_task)).round().astype(int)]
        cache.clear()  # queries come task by task: keep only this task's demonstrations in memory
        acc: dict[str, list[Any]] = {k: [] for k in _ACC}
        for q in rows:
            ep, t = int(q_ep[q]), int(queries.t[q])
            truth, valid = truths[q], masks[q]
            if not bool(valid.any()):
                continue
            obs = _query(store, ep, t, cameras, cache)
            context = None
            if uses_context:
                images = {c: torch.as_tensor(v)[None] for c, v in obs["images"].items()}
                tok, _, _ = policy.backbone(images, [obs["instruction"]])
                z = policy.retriever.embed(tok, images if policy.retriever.needs_images else None)  # (1, key_dim)
                sims = (z @ table.keys.T)[0].numpy()
                sims[table.episode == ep] = -np.inf  # the query's own demonstration is not in the buffer
                top = np.argsort(-sims)[: policy.k]
                top = top[np.isfinite(sims[top])]  # never the query's own demonstration, even if K exceeds the rest
                if len(top) == 0:
                    continue
                context = policy.rows[top]
                ret, both = table.chunks[top[0], :n_exec], valid & table.mask[top[0], :n_exec]
                acc["retrieved"].append(float(((ret - truth)[both] ** 2).mean()) if bool(both.any()) else float("nan"))
                if bool(both.any()):
                    acc["retrieved_dims"].append(((ret - truth)[both] ** 2).mean(0).numpy())
                acc["same_task"].append(float(np.mean([str(table.task[i]) == task for i in top])))
            acc["mean_action"].append(float((truth[valid] ** 2).mean()))  # predicting the training mean
            acc["mean_action_dims"].append((truth[valid] ** 2).mean(0).numpy())
            policy.seed = seed
            policy.reset()
            out = policy.infer(obs, context=context)
            pred = policy.norm_a(torch.as_tensor(out["actions"]))[:n_exec]
            acc["policy"].append(float(((pred - truth)[valid] ** 2).mean()))
            if uses_context:  # retrieved − policy on the same query (NaN where the retrieval had no common step)
                acc["gain"].append(acc["retrieved"][-1] - acc["policy"][-1])
            acc["policy_dims"].append(((pred - truth)[valid] ** 2).mean(0).numpy())
            length = len(cache[ep].data["state"])
            acc["fifth"].append(min(FIFTHS - 1, FIFTHS * t // max(length, 1)))
        per_task[task] = acc
    out = _summarise(per_task, uses_context)
    out["action_names"] = list(policy.metadata().get("action_names") or [])
    out["steps_compared"] = n_exec
    return out


def _summarise(per_task: dict[str, dict[str, list[Any]]], uses_context: bool) -> dict[str, Any]:
    def stats(acc: dict[str, list[Any]]) -> dict[str, Any]:
        out: dict[str, Any] = {
            "queries": len(acc["policy"]),
            "policy": _mean(acc["policy"]),
            "mean_action": _mean(acc["mean_action"]),
        }
        dims = {"policy": _dims(acc["policy_dims"]), "mean_action": _dims(acc["mean_action_dims"])}
        if uses_context:
            out["retrieved"] = _mean(acc["retrieved"])
            out["same_task"] = _mean(acc["same_task"])
            out["gain"] = _mean(acc["gain"])
            dims["retrieved"] = _dims(acc["retrieved_dims"])
        out["per_dim"] = dims
        fifth = np.asarray(acc["fifth"], dtype=int)
        out["by_fifth"] = {
            key: [_mean([x for x, f in zip(acc[key], fifth, strict=True) if f == k]) for k in range(FIFTHS)]
            for key in (("policy", "retrieved") if uses_context else ("policy",))
        }
        return out

    merged: dict[str, list[Any]] = {k: [] for k in _ACC}
    for acc in per_task.values():
        for k in merged:
            merged[k] += acc[k]
    return {"tasks": {t: stats(a) for t, a in per_task.items()}, "overall": stats(merged)}


def _steps(out: dict[str, Any]) -> int:
    return next((d["steps_compared"] for d in out["methods"].values() if "steps_compared" in d), out["replan_every"])


def _dims(rows: list[np.ndarray]) -> list[float] | None:
    return [float(x) for x in np.mean(np.stack(rows), axis=0)] if rows else None


def _mean(xs: list[float]) -> float | None:
    xs = [x for x in xs if np.isfinite(x)]
    return float(np.mean(xs)) if xs else None


def diagnose_store(
    store_path: Path,
    *,
    methods: list[str] | None = None,
    seed: int = 0,
    replan_every: int | None = None,
    max_queries_per_task: int | None = None,
    queries: str = "context",
) -> dict[str, Any]:
    """Every trained method of a store (or ``methods``), diagnosed; written to ``report/diagnosis.*``
    (``report/diagnosis-<queries>.*`` for another buffer than the context one).

    replan_every: default the evaluation's (``evaluate/evaluation.json``), else 8. queries: the
    buffer whose demonstrations are the queries: ``context`` (never trained on), or ``train`` (the
    demonstrations fit-policy trained on: how well the policy fits what it saw, against how well it
    does on unseen demonstrations of the same tasks).
    """
    from ravla.policy.load import load_policy
    from ravla.store import open_store

    store = open_store(store_path)
    if replan_every is None:
        ev = store.stage_dir("evaluate") / "evaluation.json"
        replan_every = int(json.loads(ev.read_text()).get("replan_every", 8)) if ev.is_file() else 8
    if queries not in store.buffers():
        raise RavlaError(
            f"the store has no '{queries}' buffer (buffers: {', '.join(store.buffers()) or 'none'}; "
            "run the stages up to fit-retriever)",
            where=str(store_path),
        )
    query_data = store.read_buffer(queries)
    trained = sorted(p.stem for p in store.stage_dir("fit-policy").glob("*.safetensors"))
    names = methods or trained
    unknown = [m for m in names if m not in trained]
    if unknown:
        raise RavlaError(
            f"no trained method(s) {', '.join(unknown)}; trained: {', '.join(trained) or 'none'}", where="--method"
        )
    out: dict[str, Any] = {
        "store": str(store_path),
        "queries": queries,
        "replan_every": replan_every,
        "seed": seed,
        "methods": {},
    }
    for name in names:
        policy = load_policy(store, name, seed=seed)
        out["methods"][name] = diagnose_policy(
            policy, store, query_data, replan_every=replan_every, seed=seed, max_queries_per_task=max_queries_per_task
        )
    report = store.stage_dir("report")
    report.mkdir(parents=True, exist_ok=True)
    write_diagnosis(report, "diagnosis" if queries == "context" else f"diagnosis-{queries}", out)
    store.publish_stage("report")
    return out


def render(out: dict[str, Any]) -> str:
    rows = [
        "| Method | queries | policy MSE | top-1 retrieved MSE | gain | retrieved from the same task "
        "| mean-action MSE |",
        "| --- | ---: | ---: | ---: | ---: | ---: | ---: |",
    ]

    def f(x: Any) -> str:
        return "–" if x is None else f"{x:.4f}"

    for name, d in out["methods"].items():
        o = d["overall"]
        rows.append(
            f"| {name} | {o['queries']} | {f(o['policy'])} | {f(o.get('retrieved'))} | {f(o.get('gain'))} "
            f"| {f(o.get('same_task'))} | {f(o.get('mean_action'))} |"
        )
    names = next((d.get("action_names") for d in out["methods"].values() if d.get("action_names")), None)
    dim_rows: list[str] = []
    first = next(iter(out["methods"].values()), None)
    n_dims = len((first or {}).get("overall", {}).get("per_dim", {}).get("policy") or [])
    if first is not None and n_dims:
        names = names if names and len(names) == n_dims else [str(i) for i in range(n_dims)]
        dim_rows = ["| | " + " | ".join(names) + " |", "| --- |" + " ---: |" * n_dims]
        ref = first["overall"]["per_dim"]["mean_action"]
        dim_rows.append("| mean action | " + " | ".join(f(x) for x in ref) + " |")
        for name, d in out["methods"].items():
            pd = d["overall"]["per_dim"]
            if pd.get("retrieved"):
                dim_rows.append(f"| {name}: top-1 retrieved | " + " | ".join(f(x) for x in pd["retrieved"]) + " |")
            if pd.get("policy"):
                dim_rows.append(f"| {name}: policy | " + " | ".join(f(x) for x in pd["policy"]) + " |")
    per_dim = ["", "Per action dimension (MSE, normalised units):", "", *dim_rows] if dim_rows else []
    tasks = list(dict.fromkeys(t for d in out["methods"].values() for t in d["tasks"]))
    per_task = ["", "Per task (policy MSE; top-1 retrieved MSE in brackets):", ""] if tasks else []
    if tasks:
        names_m = list(out["methods"])
        per_task += [
            "| task | mean action | " + " | ".join(names_m) + " |",
            "| --- | ---: |" + " ---: |" * len(names_m),
        ]
        for t in tasks:
            cells = []
            for d in out["methods"].values():
                ts = d["tasks"].get(t)
                cell = "–" if ts is None else f(ts["policy"])
                if ts is not None and ts.get("retrieved") is not None:
                    cell += f" [{f(ts['retrieved'])}]"
                cells.append(cell)
            ref = next((d["tasks"][t]["mean_action"] for d in out["methods"].values() if t in d["tasks"]), None)
            per_task.append(f"| {t} | {f(ref)} | " + " | ".join(cells) + " |")
    fifths = []
    for t in tasks:
        for name, d in out["methods"].items():
            bf = (d["tasks"].get(t) or {}).get("by_fifth")
            if bf:
                fifths.append(f"| {t} | {name} | " + " | ".join(f(x) for x in bf["policy"]) + " |")
    if fifths:
        fifths = [
            "",
            "Per fifth of the demonstration the query comes from (policy MSE; the first fifth is the approach):",
            "",
            "| task | method | " + " | ".join(f"{k + 1}/{FIFTHS}" for k in range(FIFTHS)) + " |",
            "| --- | --- |" + " ---: |" * FIFTHS,
            *fifths,
        ]
    source = out.get("queries", "context")
    where = (
        "the context buffer's demonstrations (never trained on)"
        if source == "context"
        else f"the {source} buffer's demonstrations"
        + (" (the ones the policy was trained on)" if source == "train" else "")
    )
    return "\n".join(
        [
            "## Offline diagnosis: leave one demonstration out",
            "",
            f"Queries: {where}. "
            f"Each demonstration's segments queried against the context buffer without that demonstration; "
            f"errors in normalised action units over the first {_steps(out)} steps of the chunk "
            "(what a rollout executes). *gain* = retrieved − policy: > 0 the head improves on copying its "
            "retrieval, < 0 it moves away from it. *mean-action*: predicting the training mean action (reference).",
            "",
            *rows,
            *per_task,
            *fifths,
            *per_dim,
            "",
        ]
    )


def write_diagnosis(report: Path, stem: str, out: dict[str, Any]) -> None:
    """``report/<stem>.json`` and ``.md``, each replaced (temporary file + rename), never rewritten in
    place: a copy of the store made with hard links (``cp -al``) keeps its own diagnosis."""
    replace_text(report / f"{stem}.json", json.dumps(out, indent=1))
    replace_text(report / f"{stem}.md", render(out))
