"""Context policies for the S_ctx tests: one that copies the retrieved chunk, one that ignores it."""

from __future__ import annotations

import numpy as np

from ravla.data.segments import segment_starts, slice_chunks
from ravla.store.base import BufferData


def toy_buffer(embodiment, tasks, seeds, horizon=16, stride=4) -> BufferData:
    """A context buffer of real toy-expert demonstrations; keys are the segments' first states."""
    parts = []
    ep = 0
    for task in tasks:
        for seed in seeds:
            env = embodiment.make_env(task, seed)
            obs = env.reset()
            expert = embodiment.expert(env)
            states, actions = [], []
            for _ in range(env.task.max_steps):
                a = expert.act(obs)
                states.append(obs["state"])
                actions.append(a)
                obs = env.step(a)
                if env.success():
                    break
            actions, states = np.array(actions), np.array(states)
            starts = segment_starts(len(actions), horizon, stride)
            chunks, mask = slice_chunks(actions, starts, horizon)
            n = len(starts)
            parts.append(
                BufferData(
                    keys=states[starts].astype(np.float32),
                    features=np.zeros((n, 1, 4), np.float32),
                    states=states[starts].astype(np.float32),
                    chunks=chunks,
                    mask=mask,
                    episode=np.full(n, ep, np.int64),
                    t=starts,
                    task=np.array([task] * n, dtype=object),
                )
            )
            ep += 1
    return BufferData.concat(parts)


class CopyRetrieved:
    """Executes the chunk of the segment whose key is nearest to the current state (RICL with w = 1)."""

    def __init__(self, buffer: BufferData):
        self._buffer = buffer

    def reset(self):
        pass

    def keyed_segments(self):
        return self._buffer

    def buffer_size(self):
        return len(self._buffer)

    def retrieve(self, obs):
        d = np.linalg.norm(self._buffer.keys - obs["state"][None], axis=1)
        return np.argsort(d, kind="stable")[:1]

    def act_with(self, obs, segments, *, seed):
        return self._buffer.chunks[int(segments[0])]

    def infer(self, obs):
        ids = self.retrieve(obs)
        return {
            "actions": self.act_with(obs, ids, seed=0),
            "segments": ids,
            "segment_tasks": [str(self._buffer.task[i]) for i in ids],
            "segment_t": self._buffer.t[ids],
            "distance": float(np.linalg.norm(self._buffer.keys[ids[0]] - obs["state"])),
        }


class IgnoresContext(CopyRetrieved):
    """Retrieves like CopyRetrieved but acts from the state alone: its context changes nothing."""

    def act_with(self, obs, segments, *, seed):
        rng = np.random.default_rng(seed)  # its noise depends on the seed only, as a flow head's does
        a = np.tile(np.array([-obs["state"][0], -obs["state"][1], 1.0], np.float32), (16, 1))
        return a + rng.normal(0, 0.01, a.shape).astype(np.float32)
