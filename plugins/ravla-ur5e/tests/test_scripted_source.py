"""The scripted source rolls the twin's experts into episodes ravla can store."""

import numpy as np

from ravla.data.episode import check_episode
from ravla.data.scripted import ScriptedSource
from ravla.registry import registry


def test_scripted_source_yields_aligned_episodes(emb):
    src = ScriptedSource(ScriptedSource.Options(demos_per_task=2), embodiment=emb)
    eps = list(src.episodes(["press-button", "close-drawer"], split="train", per_task=2, seed_base=100))
    assert [e.meta.task for e in eps] == ["press-button"] * 2 + ["close-drawer"] * 2
    assert [e.meta.seed for e in eps[:2]] == [100, 101]
    for ep in eps:
        check_episode(ep, where="test")
        T = len(ep)
        assert ep.data["action"].shape == (T, 7) and ep.data["action"].dtype == np.float32
        assert ep.data["state"].shape == (T, 13)
        assert ep.data["image.agentview"].shape == (T, 64, 64, 3) and ep.data["image.wrist"].dtype == np.uint8
        assert ep.meta.source == "scripted" and ep.meta.split == "train" and ep.meta.success
        assert ep.meta.instruction == emb.tasks()[ep.meta.task].instruction
    # observation t comes before action t: the first state is the reset state
    env = emb.make_env("press-button", 100, render=False)
    np.testing.assert_array_equal(eps[0].data["state"][0], env.reset()["state"])
    env.close()
    assert src.stats() == {"press-button": {"kept": 2, "discarded": 0}, "close-drawer": {"kept": 2, "discarded": 0}}


def test_failed_rollouts_are_discarded_and_counted(emb):
    # one step per episode: no expert can finish, so every attempt is discarded
    class Impatient(type(emb)):
        def tasks(self):
            from dataclasses import replace

            return {k: replace(v, max_steps=1) for k, v in super().tasks().items()}

        def make_env(self, task, seed, *, render=True):
            env = super().make_env(task, seed, render=render)
            env.task = self.tasks()[task]
            return env

    src = ScriptedSource(
        ScriptedSource.Options(max_attempts_per_demo=2, render=False), embodiment=Impatient(emb.options)
    )
    assert list(src.episodes(["stack-box"], split="train", per_task=2, seed_base=0)) == []
    assert src.stats() == {"stack-box": {"kept": 0, "discarded": 4}}


def test_scripted_is_the_registered_source():
    assert registry().get("sources", "scripted") is ScriptedSource


class Counting:
    """Wraps an embodiment, recording the render flag of every env it builds."""

    def __init__(self, emb, max_steps=None):
        self.emb, self.max_steps, self.built = emb, max_steps, []

    def tasks(self):
        from dataclasses import replace

        tasks = self.emb.tasks()
        return {k: replace(v, max_steps=self.max_steps) for k, v in tasks.items()} if self.max_steps else tasks

    def make_env(self, task, seed, *, render=True):
        self.built.append(render)
        env = self.emb.make_env(task, seed, render=render)
        env.task = self.tasks()[task]
        return env

    def expert(self, env):
        return self.emb.expert(env)


def test_precheck_renders_only_seeds_whose_physics_only_rollout_succeeded(emb):
    failing = Counting(emb, max_steps=1)  # no expert finishes in one step
    src = ScriptedSource(ScriptedSource.Options(max_attempts_per_demo=2), embodiment=failing)
    assert list(src.episodes(["stack-box"], split="train", per_task=2, seed_base=0)) == []
    assert failing.built == [False] * 4  # four seeds tried, none rendered
    assert src.stats() == {"stack-box": {"kept": 0, "discarded": 4}}

    checked, plain = Counting(emb), Counting(emb)
    with_check = list(
        ScriptedSource(embodiment=checked).episodes(["press-button"], split="train", per_task=2, seed_base=7)
    )
    without = list(
        ScriptedSource(ScriptedSource.Options(precheck=False), embodiment=plain).episodes(
            ["press-button"], split="train", per_task=2, seed_base=7
        )
    )
    assert checked.built == [False, True, False, True] and plain.built == [True, True]
    assert [e.meta.seed for e in with_check] == [e.meta.seed for e in without] == [7, 8]
    for a, b in zip(with_check, without, strict=True):  # the rendered rollout after the check is the same episode
        assert a.data.keys() == b.data.keys()
        for k in a.data:
            np.testing.assert_array_equal(a.data[k], b.data[k])
