"""The LIBERO embodiment: a Panda with OSC_POSE control at 20 Hz, the four suites of the benchmark.

``embodiment: {kind: libero, image_size: 128, cameras: [agentview, wrist]}``. Tasks are named
``<suite>.<task>``; groups are the suites (``libero_spatial``, ``libero_object``, ``libero_goal``,
``libero_10``, and ``libero_90`` when ``include_libero_90``). See docs/embodiments/libero.md.
"""

from __future__ import annotations

import logging
from collections import OrderedDict
from typing import Any, Literal

from pydantic import Field

from ravla.embodiment import EmbodimentSpec, Expert, TaskInfo
from ravla.errors import RavlaError
from ravla.registry import Options as BaseOptions
from ravla.registry import data_neutral
from ravla_libero.env import LiberoEnv, build_control_env, init_index
from ravla_libero.observation import ACTION_NAMES, STATE_NAMES
from ravla_libero.suites import OPTIONAL_SUITES, SUITES, LiberoTask, init_states, suite_tasks

log = logging.getLogger(__name__)

Camera = Literal["agentview", "wrist"]


class Libero:
    class Options(BaseOptions):
        image_size: int = Field(128, ge=16, le=512)  # LIBERO's own 128×128 renders
        cameras: list[Camera] = ["agentview", "wrist"]
        render: bool = True  # False: physics only, observations carry no images
        settle_steps: int = Field(10, ge=0)  # no-op steps after reset, not counted (openpi's LIBERO eval: 10)
        no_reflections: bool = True  # mat_reflectance = 0: faster renders in the kitchen scenes
        multisampling: bool = False  # robosuite's 4x MSAA offscreen buffer; off renders ~2x faster on CPU (docs)
        include_libero_90: bool = False  # also offer the 90 tasks of LIBERO-90 as a group
        # built envs kept for reuse (building one takes seconds); not in stage hashes: the data are the same
        keep_envs: int = data_neutral(2, ge=0)

    def __init__(self, options: Libero.Options | None = None, **_context: Any):
        self.options = options or Libero.Options()
        if len(set(self.options.cameras)) != len(self.options.cameras):
            raise RavlaError(f"cameras repeat: {self.options.cameras}", where="embodiment.cameras")
        self._pool: OrderedDict[tuple[str, bool], list[Any]] = OrderedDict()
        self._tasks: dict[str, LiberoTask] | None = None

    # -- the Embodiment protocol -------------------------------------------------------------
    def spec(self) -> EmbodimentSpec:
        o = self.options
        return EmbodimentSpec(
            action_names=ACTION_NAMES,
            state_names=STATE_NAMES,
            cameras=tuple(o.cameras),
            image_size=(o.image_size, o.image_size),
            control_hz=20.0,
            action_range=((-1.0, 1.0),) * len(ACTION_NAMES),  # OSC_POSE deltas, clipped to [-1, 1] by the env
            binary_actions=(ACTION_NAMES.index("gripper"),),
        )

    def _suites(self) -> tuple[str, ...]:
        return SUITES + (OPTIONAL_SUITES if self.options.include_libero_90 else ())

    def libero_tasks(self) -> dict[str, LiberoTask]:
        if self._tasks is None:
            self._tasks = {t.info.id: t for s in self._suites() for t in suite_tasks(s)}
        return self._tasks

    def tasks(self) -> dict[str, TaskInfo]:
        return {k: t.info for k, t in self.libero_tasks().items()}

    def groups(self) -> dict[str, list[str]]:
        return {s: [t.info.id for t in suite_tasks(s)] for s in self._suites()}

    def make_env(self, task: str, seed: int, *, render: bool = True) -> LiberoEnv:
        tasks = self.libero_tasks()
        if task not in tasks:
            raise RavlaError(f"unknown LIBERO task '{task}'; groups: {', '.join(self._suites())}", where="task")
        t = tasks[task]
        render = render and self.options.render and bool(self.options.cameras)
        idx = init_index(seed)
        init = init_states(t.init_states)[idx] if idx is not None else None
        control = self._take(t, render)
        return LiberoEnv(
            t,
            seed,
            control,
            cameras=tuple(self.options.cameras) if render else (),
            init_state=init,
            settle_steps=self.options.settle_steps,
            no_reflections=self.options.no_reflections,
            multisampling=self.options.multisampling,
            release=lambda c, key=(task, render): self._give(key, c),
        )

    def expert(self, env: LiberoEnv) -> Expert:
        from ravla_libero.expert import LiberoExpert

        return LiberoExpert(env)

    # -- reuse of built envs (a LIBERO env takes 2–8 s to build, a reset 0.7 s) ------------------
    def _take(self, t: LiberoTask, render: bool) -> Any:
        key = (t.info.id, render)
        free = self._pool.get(key)
        if free:
            control = free.pop()
            if not free:
                del self._pool[key]
            return control
        log.debug("building LIBERO env %s (render=%s)", t.info.id, render)
        return build_control_env(
            t, cameras=tuple(self.options.cameras), image_size=self.options.image_size, render=render
        )

    def _give(self, key: tuple[str, bool], control: Any) -> None:
        self._pool.setdefault(key, []).append(control)
        self._pool.move_to_end(key)
        while sum(len(v) for v in self._pool.values()) > self.options.keep_envs:
            old_key = next(iter(self._pool))
            old = self._pool[old_key].pop(0)
            if not self._pool[old_key]:
                del self._pool[old_key]
            old.close()

    def close(self) -> None:
        """Close every kept env."""
        for envs in self._pool.values():
            for c in envs:
                c.close()
        self._pool.clear()
