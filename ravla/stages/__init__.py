"""The stages of ``ravla compose``: one module each, a ``run(ctx: StageContext) -> dict`` (its summary).

| stage | module |
|---|---|
| ``collect`` | ``ravla.stages.collect`` |
| ``pretrain`` | ``ravla.stages.pretrain`` |
| ``encode`` | ``ravla.stages.encode`` |
| ``fit-retriever`` | ``ravla.stages.fit_retriever`` |
| ``fit-policy`` | ``ravla.stages.fit_policy`` |
| ``evaluate`` | ``ravla.stages.evaluate`` |
| ``report`` | ``ravla.stages.report`` |

``STAGES`` says, per stage, which spec sections its output depends on and which stages' outputs it
reads; the runner (``ravla.runner``) runs them in this order, and a stage reads only what earlier
ones wrote to the store. The shared machinery they call stays below them: the training loop,
metrics logs and resume checkpoints in ``ravla.train``, the rollouts and the report's rendering in
``ravla.evaluate`` (docs/architecture.md, *Packages and their layers*).
"""

from __future__ import annotations

from dataclasses import dataclass

from ravla.stages.context import StageContext

__all__ = ["DISTRIBUTED_STAGES", "PRECISION_STAGES", "STAGES", "STAGE_NAMES", "StageContext", "StageDef"]


@dataclass(frozen=True)
class StageDef:
    name: str
    target: str  # "module:function"
    sections: tuple[str, ...]  # spec sections the output depends on
    inputs: tuple[str, ...]  # stages whose outputs it reads
    # "module:function" (ctx -> episode ids) naming the episodes the stage reads. With it, a change
    # of the collect stage alone (another held-out task, another buffer size N) leaves the stage up
    # to date as long as the episodes it read, by content, and the normalisation are the same
    reads: str | None = None


STAGES: tuple[StageDef, ...] = (
    StageDef("collect", "ravla.stages.collect:run", ("seed", "embodiment", "tasks", "source", "context"), ()),
    StageDef(
        "pretrain",
        "ravla.stages.pretrain:run",
        ("seed", "embodiment", "segments", "backbone", "head", "pretrain"),
        ("collect",),
        reads="ravla.stages.pretrain:train_episodes",
    ),
    StageDef("encode", "ravla.stages.encode:run", ("segments", "backbone", "context"), ("collect", "pretrain")),
    StageDef(
        "fit-retriever",
        "ravla.stages.fit_retriever:run",
        ("seed", "segments", "retriever", "methods", "fit_retriever"),
        ("encode",),
    ),
    StageDef(
        "fit-policy",
        "ravla.stages.fit_policy:run",
        ("seed", "segments", "index", "methods", "head", "fit_policy"),
        ("encode", "fit-retriever", "pretrain"),
    ),
    StageDef(
        "evaluate",
        "ravla.stages.evaluate:run",
        ("seed", "embodiment", "context", "index", "methods", "evaluate"),
        ("collect", "fit-policy"),
    ),
    StageDef("report", "ravla.stages.report:run", ("evaluate",), ("evaluate",)),
)
STAGE_NAMES = tuple(s.name for s in STAGES)
# stages every torchrun process runs together (DDP); the others run on rank 0 alone
DISTRIBUTED_STAGES = ("pretrain", "fit-retriever", "fit-policy")
# stages whose numbers depend on the spec's precision (its hash enters theirs when it is not fp32)
PRECISION_STAGES = ("pretrain", "encode", "fit-retriever", "fit-policy", "evaluate")
