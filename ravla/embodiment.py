"""What a robot is to ravla: its observation/action spec, its tasks, and environments to run them.

An embodiment plugin (entry-point group ``ravla.embodiments``) is a class built as
``Embodiment(options)``. The same spec serves a simulator and a real arm: a policy trained on one
sends the same action to the other.

Observation, one dict per control step::

    {"images": {camera: uint8 (H, W, 3)}, "state": float32 (state_dim,), "instruction": str}

Action: float32 (action_dim,), in the embodiment's own units (e.g. end-effector delta + gripper).

An embodiment class may set ``data_version`` (a string): the version of what its demonstrations
and rollouts depend on beyond its options — its scripted experts, task layouts and episode
limits. Bumping it changes the hashes of the stages that read the embodiment (collect, pretrain,
evaluate), and a store collected under another version is refused by ``collect`` with the two
versions named, rather than mixed with new episodes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ravla.errors import RavlaError

Observation = dict[str, Any]

# Seeds of the three uses of a task never overlap, so context demonstrations are never the
# evaluation episodes and neither is a training demonstration.
SEED_BASE = {"train": 0, "context": 10_000, "eval": 100_000}


@dataclass(frozen=True)
class TaskInfo:
    id: str  # e.g. "stack-box"
    instruction: str  # natural language, as the policy sees it
    max_steps: int  # control steps before a rollout counts as failed
    subgoal: str | None = None  # name of the sub-goal predicate, e.g. "pick box"


@dataclass(frozen=True)
class EmbodimentSpec:
    action_names: tuple[str, ...]  # one per action dimension
    state_names: tuple[str, ...]  # one per state dimension
    cameras: tuple[str, ...]
    image_size: tuple[int, int]  # (H, W)
    control_hz: float
    # per action dimension, the (low, high) an action is taken in unclipped; None: not declared.
    # The ``random`` reference draws uniformly inside it (ravla.evaluate.scripted.RandomPolicy)
    action_range: tuple[tuple[float, float], ...] | None = None
    # action dimensions that are on/off commands (a gripper): the random reference draws low or high
    binary_actions: tuple[int, ...] = ()

    @property
    def action_dim(self) -> int:
        return len(self.action_names)

    @property
    def state_dim(self) -> int:
        return len(self.state_names)

    def dump(self) -> dict[str, Any]:
        return {
            "action_names": list(self.action_names),
            "state_names": list(self.state_names),
            "cameras": list(self.cameras),
            "image_size": list(self.image_size),
            "control_hz": self.control_hz,
        }

    def store_record(self, robot_type: str) -> dict[str, Any]:
        """What a store records of the robot that made its episodes (manifest ``embodiment``): a
        LeRobot export writes it back as fps, robot_type and feature names."""
        return {
            "robot_type": robot_type,
            "fps": self.control_hz,
            "state_names": list(self.state_names),
            "action_names": list(self.action_names),
            "cameras": list(self.cameras),
        }


@runtime_checkable
class Env(Protocol):
    """One task instance (task, seed). ``reset`` → observation; ``step(action)`` → observation.

    Optional: ``step_blind(action) -> None``, the same step without producing an observation (no
    rendering); the evaluation uses it for the steps inside a chunk whose observation it never reads.
    Optional: ``layout() -> float array (L,)``, privileged numbers that make this instance (object
    and goal poses); ``ravla bench env`` matches demonstrations by it for its replay reference.
    """

    task: TaskInfo

    def reset(self) -> Observation: ...

    def step(self, action: np.ndarray) -> Observation: ...

    def success(self) -> bool: ...

    def subgoal(self) -> bool: ...

    def close(self) -> None: ...


@runtime_checkable
class Expert(Protocol):
    """A scripted demonstrator with privileged access to its environment."""

    def act(self, obs: Observation) -> np.ndarray: ...


@runtime_checkable
class Embodiment(Protocol):
    def spec(self) -> EmbodimentSpec: ...

    def tasks(self) -> dict[str, TaskInfo]: ...

    def groups(self) -> dict[str, list[str]]: ...

    def make_env(self, task: str, seed: int, *, render: bool = True) -> Env: ...

    def expert(self, env: Env) -> Expert: ...


def resolve_tasks(embodiment: Embodiment, names: list[str], *, where: str) -> list[str]:
    """Expand group names into task ids, keeping order and dropping repeats."""
    tasks, groups = embodiment.tasks(), embodiment.groups()
    out: list[str] = []
    for i, name in enumerate(names):
        if name in groups:
            members = groups[name]
        elif name in tasks:
            members = [name]
        else:
            choices = ", ".join(sorted(groups)) + " | " + ", ".join(sorted(tasks))
            raise RavlaError(f"unknown task or group '{name}'; groups | tasks: {choices}", where=f"{where}[{i}]")
        out.extend(t for t in members if t not in out)
    return out


def data_version(kind: str) -> str | None:
    """The ``data_version`` of the installed embodiment ``kind`` (None when it sets none)."""
    from ravla.registry import registry

    version = getattr(registry().get("embodiments", kind, where="embodiment.kind"), "data_version", None)
    return None if version is None else str(version)
