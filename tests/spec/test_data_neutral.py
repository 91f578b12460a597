"""An option marked data-neutral (``ravla.registry.data_neutral``: a pool size, a cache) is read at
its default by every stage hash and by collect's origin check: overriding it on an existing store
re-runs nothing and refuses nothing, while the run itself uses the value given."""

from __future__ import annotations

import pytest
import torch

from ravla.errors import RavlaError
from ravla.registry import data_neutral
from ravla.runner import compose
from ravla.store.memory import MemoryStore
from ravla.testing import ToyEmbodiment, as_kind, tiny_spec

torch.set_num_threads(1)


class PooledToy(ToyEmbodiment):
    """The toy reacher with one option that does not change its data and one that might."""

    class Options(ToyEmbodiment.Options):
        pool: int = data_neutral(2, ge=0)
        label: str = "a"


def _spec(**options):
    return tiny_spec(embodiment={"kind": "pooled-toy", **options})


def test_a_data_neutral_option_is_hashed_at_its_default_and_used_as_given():
    with as_kind("embodiments", PooledToy, "pooled-toy"):
        base, pooled, labelled = _spec(), _spec(pool=7), _spec(label="b")
    assert pooled.embodiment.options.pool == 7 and pooled.resolved()["embodiment"]["pool"] == 7
    for sections in (("embodiment",), ("seed", "embodiment", "segments", "backbone", "head", "pretrain")):
        assert pooled.section_hash(*sections) == base.section_hash(*sections)
        assert labelled.section_hash(*sections) != base.section_hash(*sections)


def test_overriding_it_on_an_existing_store_reruns_nothing():
    store = MemoryStore(name="conformance")
    with as_kind("embodiments", PooledToy, "pooled-toy"):
        first = compose(_spec(), until="pretrain", store=store, embodiment=PooledToy())
        again = compose(_spec(pool=0), until="pretrain", store=store, embodiment=PooledToy(PooledToy.Options(pool=0)))
        with pytest.raises(RavlaError, match="another embodiment"):  # an option that may change the data
            compose(_spec(label="b"), until="collect", store=store, embodiment=PooledToy())
    assert [r.status for r in first] == ["ran", "ran"]
    assert [r.status for r in again] == ["skipped", "skipped"], [(r.name, r.status) for r in again]
