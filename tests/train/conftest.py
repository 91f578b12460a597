import sys
import time
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).parent))

TRAIN = ["stack-cubes", "put-block-bin", "lift-block", "open-drawer", "push-to-mark", "press-button"]
HELD_OUT = ["close-drawer", "stack-box", "throw-trash"]


@pytest.fixture(scope="session")
def ur5e_run():
    """Every training stage, once, on real scripted UR5e-twin demonstrations (3 per train task,
    3 context demonstrations per held-out task), all five methods of table 1."""
    import toy_world
    import ur5e_demos

    import ravla.stages.encode as encode
    import ravla.stages.fit_policy as fit_policy
    import ravla.stages.fit_retriever as fit_retriever
    import ravla.stages.pretrain as pretrain
    import ravla_ur5e  # noqa: F401  (part of the test install: a missing plugin is an error, not a skip)
    from ravla.stages.context import StageContext

    torch.set_num_threads(1)
    t0 = time.perf_counter()
    emb = ur5e_demos.embodiment(48)
    store = ur5e_demos.make_store(emb, TRAIN, HELD_OUT, demos=3, context_demos=3)
    # unseen demonstrations of the train tasks, in no stage's input (split "other"): the retriever test's probe
    from ravla.embodiment import SEED_BASE

    probe = [
        i
        for t in TRAIN
        for s in range(2)
        if (ep := ur5e_demos.demo(emb, t, SEED_BASE["eval"] + s, "other")) is not None
        for i in [store.episodes.append(ep)]
    ]
    spec = toy_world.make_spec(TRAIN, HELD_OUT, steps=(30, 100, 30))
    summaries = {}
    for name, mod in (
        ("pretrain", pretrain),
        ("encode", encode),
        ("fit-retriever", fit_retriever),
        ("fit-policy", fit_policy),
    ):
        summaries[name] = mod.run(StageContext(spec, store, name, _embodiment=emb))
    return {
        "store": store,
        "spec": spec,
        "emb": emb,
        "summaries": summaries,
        "probe": probe,
        "seconds": time.perf_counter() - t0,
    }
