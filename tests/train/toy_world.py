"""Small structured demonstrations for the fast stage tests: no simulator, a store in well under a
second. The same stages run on the UR5e twin's real MuJoCo demonstrations in the slow tests
(``ur5e_demos.py``, tests/compose); this world is kept for the contracts that need many cheap runs.

A planar point robot with a gripper: state (x, y, grip), action (dx, dy, grip) at 10 Hz. Each task
visits its own waypoints, closing the gripper at one of them; every demonstration perturbs the
start and waypoints and moves at its own speed, so two demonstrations of one task differ in
appearance and timing and DTW has real warping to find. Two 32×32 cameras: ``front`` draws the
robot and the task's waypoints; ``wrist`` is a close-up whose colour follows the gripper and the
distance to the next waypoint.
"""

from __future__ import annotations

import numpy as np

from ravla.data.episode import Episode, EpisodeMeta
from ravla.embodiment import EmbodimentSpec, TaskInfo
from ravla.registry import Options, PluginSpec, registry
from ravla.spec import Spec

TASKS = {
    "reach-left": ("move to the left corner", [(-0.7, 0.6)], 0),
    "reach-right": ("move to the right corner", [(0.7, 0.6)], 0),
    "pick-center": ("pick the block in the center and lift it", [(0.0, 0.0), (0.0, 0.7)], 0),
    "push-down": ("push the block down to the edge", [(0.4, 0.2), (0.4, -0.7)], 1),
    "visit-two": ("touch the left bin then the right bin", [(-0.6, -0.5), (0.6, -0.5)], 0),
    "pick-left": ("pick the box on the left and put it on the right", [(-0.5, 0.1), (0.5, 0.1)], 0),
}
SIZE = 32


class ToyEmbodiment:
    class Options(Options):
        pass

    def __init__(self, options: ToyEmbodiment.Options | None = None, **_: object):
        self.options = options or ToyEmbodiment.Options()

    def spec(self) -> EmbodimentSpec:
        return EmbodimentSpec(("dx", "dy", "grip"), ("x", "y", "grip"), ("front", "wrist"), (SIZE, SIZE), 10.0)

    def tasks(self) -> dict[str, TaskInfo]:
        return {k: TaskInfo(k, v[0], 80) for k, v in TASKS.items()}

    def groups(self) -> dict[str, list[str]]:
        return {"all": list(TASKS)}

    def make_env(self, task: str, seed: int, *, render: bool = True):  # not needed by the training stages
        raise NotImplementedError

    def expert(self, env):
        raise NotImplementedError


def _draw(
    pos: np.ndarray, grip: float, goals: list[np.ndarray], nxt: int, task_i: int, scene: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    front = scene.copy()
    front[..., 2] = np.maximum(front[..., 2], 20 + 12 * task_i)
    for g in goals:
        gx, gy = ((g + 1) / 2 * (SIZE - 1)).astype(int)
        front[max(0, SIZE - 1 - gy - 1) : SIZE - gy + 1, max(0, gx - 1) : gx + 2, 1] = 200
    px, py = np.clip(((pos + 1) / 2 * (SIZE - 1)).astype(int), 0, SIZE - 1)
    front[max(0, SIZE - 1 - py - 2) : SIZE - py + 2, max(0, px - 2) : px + 3, 0] = 255
    d = float(np.linalg.norm(goals[min(nxt, len(goals) - 1)] - pos))
    wrist = scene[::-1].copy() // 2
    wrist[..., 0] = int(255 * grip)
    wrist[..., 1] = int(np.clip(255 * (1 - d), 0, 255))
    r = int(np.clip(14 * (1 - d), 1, 14))
    wrist[SIZE // 2 - r : SIZE // 2 + r, SIZE // 2 - r : SIZE // 2 + r, 2] = 180
    return front, wrist


def demo(task: str, seed: int, split: str = "train") -> Episode:
    rng = np.random.default_rng(seed)
    text, waypoints, _ = TASKS[task]
    task_i = list(TASKS).index(task)
    pos = np.array([0.0, -0.8]) + rng.normal(0, 0.08, 2)
    goals = [np.array(w) + rng.normal(0, 0.06, 2) for w in waypoints]
    speed = rng.uniform(0.035, 0.06)
    grip, nxt = 0.0, 0
    # per-demonstration nuisance: background tint and distractor blobs (appearance, not behaviour)
    scene = np.zeros((SIZE, SIZE, 3), np.uint8)
    scene[...] = rng.integers(0, 90, 3).astype(np.uint8)
    for _ in range(3):
        cx, cy = rng.integers(2, SIZE - 6, 2)
        scene[cy : cy + 5, cx : cx + 5] = rng.integers(60, 255, 3).astype(np.uint8)
    acts, states, fronts, wrists = [], [], [], []
    while nxt < len(goals) and len(acts) < 80:
        d = goals[nxt] - pos
        step = d if np.linalg.norm(d) < speed else d / np.linalg.norm(d) * speed
        if np.linalg.norm(d) < 0.05:
            nxt += 1
            grip = 1.0 if (nxt == 1 and len(goals) > 1) else grip
            step = np.zeros(2)
        f, w = _draw(pos, grip, goals, nxt, task_i, scene)
        states.append([pos[0], pos[1], grip])
        acts.append([step[0], step[1], grip])
        fronts.append(f)
        wrists.append(w)
        pos = pos + step
    data = {
        "action": np.asarray(acts, np.float32),
        "state": np.asarray(states, np.float32),
        "image.front": np.stack(fronts),
        "image.wrist": np.stack(wrists),
    }
    return Episode(data, EpisodeMeta(task=task, instruction=text, source="toy", split=split, seed=seed))


def make_store(train_tasks: list[str], held_out: list[str], demos: int = 4, context_demos: int = 2):
    from ravla.data.normalize import compute_stats
    from ravla.store.memory import MemoryStore

    store = MemoryStore(MemoryStore.Options())
    for t in train_tasks:
        for s in range(demos):
            store.episodes.append(demo(t, s))
    for t in held_out:
        for s in range(context_demos):
            store.episodes.append(demo(t, 10_000 + s, split="context"))
    idx = store.episodes.select(split="train")
    store.update_manifest(normalization=compute_stats(store.episodes, idx))
    return store


def make_spec(
    train_tasks: list[str],
    held_out: list[str],
    *,
    methods: list[dict] | None = None,
    steps: tuple[int, int, int] = (30, 30, 30),
    retriever: dict | None = None,
    head: dict | None = None,
    backbone: dict | None = None,
) -> Spec:
    reg = registry()
    toy = PluginSpec("toy", ToyEmbodiment.Options())
    raw_methods = (
        methods
        if methods is not None
        else [
            {"name": "vanilla", "grounding": {"kind": "none"}},
            {"name": "raea", "grounding": {"kind": "concat"}},
            {"name": "ricl-g", "grounding": {"kind": "ricl", "lambda_w": 1.0}},
            {"name": "ricl-r", "grounding": {"kind": "ricl", "lambda_w": 0.2}},
            {"name": "ra-vla", "grounding": {"kind": "pairwise", "k": 1}, "adherence": {"weight": 0.1, "margin": 0.01}},
        ]
    )
    ms = []
    for i, m in enumerate(raw_methods):
        m = dict(m)
        m["grounding"] = reg.options("grounding", m["grounding"], where=f"methods[{i}].grounding")
        if m.get("retriever"):
            m["retriever"] = reg.options("retrievers", m["retriever"], where=f"methods[{i}].retriever")
        ms.append(m)
    small_head = {"layers": 4, "hidden": 64, "heads": 4, **(head or {})}
    return Spec.model_validate(
        {
            "name": "toy",
            "seed": 0,
            "store": PluginSpec("memory", Options()),
            "embodiment": toy,
            "source": PluginSpec("toy", Options()),
            "tasks": {"train": train_tasks, "held_out": held_out},
            "backbone": reg.options(
                "backbones",
                {"kind": "tiny", "token_dim": 32, "dim": 32, "heads": 2, "grid": 2, "resize": 32, **(backbone or {})},
                where="backbone",
            ),
            "retriever": reg.options(
                "retrievers",
                retriever or {"kind": "action-aware", "hidden": 64, "heads": 4, "intermediate": 128},
                where="retriever",
            ),
            "index": reg.options("indexes", {"kind": "exact"}, where="index"),
            "methods": ms,
            "head": small_head,
            "pretrain": {"steps": steps[0], "batch_size": 32, "lr": 1e-3, "threads": 1},
            "fit_retriever": {"steps": steps[1], "batch_size": 64, "lr": 1e-3, "threads": 1},
            "fit_policy": {"steps": steps[2], "batch_size": 32, "lr": 1e-3, "threads": 1},
        }
    )
