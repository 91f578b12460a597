"""Demonstrations through the sources: rendered frames, states and actions aligned, failures discarded."""

import numpy as np
import pytest

from ravla.data.episode import check_episode
from ravla.embodiment import SEED_BASE
from ravla.errors import RavlaError
from ravla.registry import registry
from ravla_libero.embodiment import Libero
from ravla_libero.source import LiberoScriptedSource


@pytest.mark.slow
def test_libero_scripted_yields_rendered_demos():
    emb = Libero(Libero.Options(image_size=32, keep_envs=1))
    reg = registry()
    spec = reg.options(
        "sources", {"kind": "libero-scripted", "demos_per_task": 1, "max_attempts_per_demo": 3}, where="source"
    )
    src = reg.build("sources", spec, embodiment=emb)
    task = "libero_goal.turn_on_the_stove"
    eps = list(src.episodes([task], split="context", per_task=1, seed_base=SEED_BASE["context"]))
    assert len(eps) == 1
    ep = eps[0]
    check_episode(ep, where="test")
    assert ep.meta.task == task and ep.meta.split == "context" and ep.meta.success
    assert ep.meta.seed >= SEED_BASE["context"] and ep.meta.instruction == "turn on the stove"
    T = len(ep)
    assert ep.data["action"].shape == (T, 7) and ep.data["state"].shape == (T, 8)
    assert ep.image("agentview").shape == (T, 32, 32, 3) and ep.image("wrist").shape == (T, 32, 32, 3)
    assert (
        ep.image("wrist")[0].std() > 5 and np.abs(ep.image("wrist")[-1].astype(int) - ep.image("wrist")[0]).mean() > 2
    )
    assert src.stats()[task]["kept"] == 1
    emb.close()


def test_libero_scripted_refuses_other_embodiments():
    with pytest.raises(RavlaError, match="needs the libero embodiment"):
        LiberoScriptedSource(embodiment=object())
