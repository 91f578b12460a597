"""The plugin conformance kit: one reusable check per plugin group.

    from ravla.testing import check_retriever
    check_retriever(MyRetriever)            # AssertionError saying what MyRetriever got wrong, if anything

``check_store``, ``check_source``, ``check_embodiment``, ``check_backbone``, ``check_retriever``,
``check_index``, ``check_grounding`` and ``check_head`` run a plugin class through what the stages call (the model's
groups through a tiny real compose on the memory store, seconds: ``ravla.testing.compose``). A
class need not be installed to be checked. ravla's own kinds pass them (tests/testing/).
"""

from ravla.testing.checks import (
    check_backbone,
    check_embodiment,
    check_grounding,
    check_head,
    check_index,
    check_retriever,
    check_source,
    check_store,
)
from ravla.testing.compose import as_kind, tiny_compose, tiny_spec
from ravla.testing.toy import ToyEmbodiment

CHECKS = {
    "stores": check_store,
    "sources": check_source,
    "embodiments": check_embodiment,
    "backbones": check_backbone,
    "retrievers": check_retriever,
    "indexes": check_index,
    "grounding": check_grounding,
    "heads": check_head,
}

__all__ = [
    "CHECKS",
    "ToyEmbodiment",
    "as_kind",
    "check_backbone",
    "check_embodiment",
    "check_grounding",
    "check_head",
    "check_index",
    "check_retriever",
    "check_source",
    "check_store",
    "tiny_compose",
    "tiny_spec",
]
