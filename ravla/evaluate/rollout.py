"""One closed-loop rollout: observe → (retrieve → act) once per chunk → execute → repeat.

The policy is asked for a chunk of h actions (16 in the paper); the first ``replan_every`` of them
are executed, then it is asked again from the new observation, until the task's success predicate
holds or its step budget is spent. Each policy call is timed (retrieval included): that is the
latency per chunk the report shows.

Steps whose observation nobody reads (inside a chunk, not a video frame) go through the env's
optional ``step_blind(action)`` when it has one: the same physics without rendering the cameras,
which on a CPU renderer is most of a LIBERO step.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np

from ravla.embodiment import Env, Observation
from ravla.errors import RavlaError
from ravla.evaluate.closed_loop import Retrieval
from ravla.evaluate.metrics import Trial
from ravla.evaluate.policy import Attachable, Policy, TrialSeeded

log = logging.getLogger(__name__)


@dataclass
class RolloutResult:
    trial: Trial
    latencies: list[float] = field(default_factory=list)  # seconds per policy call
    frames: np.ndarray | None = None  # uint8 (F, H, n_cams * W, 3): cameras side by side, every video_stride steps
    observations: list[Observation] = field(default_factory=list)  # kept for S_ctx
    retrieved: int = 0  # retrieved segments seen, over all chunks
    retrieved_same_task: int = 0  # of those, from the task being run
    weights: list[float] = field(default_factory=list)  # RICL's interpolation weight w per chunk
    retrievals: list[Retrieval] = field(default_factory=list)  # each chunk's top-1 retrieval (closed_loop)
    budget: int = 0  # the step budget the rollout ran under
    chunks: list[dict] = field(default_factory=list)  # what each policy call returned (:func:`chunk_record`)
    subgoal_step: int | None = None  # the first step after which the sub-goal held (None: never)
    keep_frames: bool = False  # frames kept whatever the outcome (the rollout viewer's), set by the worker


def _executed_deviation(deviation: object, replan_every: int) -> float:
    """The policy's per-step deviation from its top-1 retrieved chunk, averaged over the steps that
    are executed (the first ``replan_every``); NaN when the policy reports none."""
    if deviation is None:
        return float("nan")
    d = np.asarray(deviation, dtype=np.float64).reshape(-1)[:replan_every]
    d = d[np.isfinite(d)]
    return float(d.mean()) if d.size else float("nan")


def chunk_record(step: int, out: dict, executed: int) -> dict:
    """One policy call as the rollout viewer shows it: the step it was planned at, the chunk
    (h, A) in embodiment units and how many of its actions were executed, and, for a policy that
    retrieves, its top-K buffer rows (best first) with their scores and provenance, the distance,
    RICL's w and the per-step deviation from A'_1 (lists, so the record is plain JSON)."""

    def floats(x: object) -> list[float | None]:
        return [round(float(v), 6) if np.isfinite(v) else None for v in np.asarray(x, dtype=np.float64).reshape(-1)]

    actions = np.asarray(out["actions"], dtype=np.float64).round(5)  # (h, A)
    rec: dict = {"step": step, "executed": executed, "actions": actions.tolist()}
    if out.get("segment_ids") is not None and out.get("segment_tasks") is not None:
        rec["segments"] = [int(r) for r in np.asarray(out["segment_ids"]).reshape(-1)]
        rec["scores"] = floats(out.get("scores", []))
        rec["tasks"] = [str(t) for t in out["segment_tasks"]]
        for key in ("segment_episodes", "segment_t"):
            if out.get(key) is not None:
                rec[key[len("segment_") :]] = [int(v) for v in np.asarray(out[key]).reshape(-1)]
    for key in ("distance", "weight"):
        if out.get(key) is not None:
            rec[key] = floats(out[key])[0]
    if out.get("deviation") is not None:
        rec["deviation"] = floats(out["deviation"])[:executed]
    return rec


def frame(obs: Observation) -> np.ndarray | None:
    """The cameras of one observation side by side: uint8 (H, n_cams * W, 3), None without images."""
    images = obs.get("images") or {}
    if not images:
        return None
    ims = [np.asarray(images[c]) for c in sorted(images)]
    h = min(im.shape[0] for im in ims)
    return np.concatenate([im[:h] for im in ims], axis=1).astype(np.uint8)


def rollout(
    env: Env,
    policy: Policy,
    *,
    seed: int,
    replan_every: int,
    max_steps: int | None = None,
    record_video: bool = False,
    video_stride: int = 2,
    keep_observations: int = 0,
    record_chunks: bool = False,
) -> RolloutResult:
    """Run one episode of ``env`` under ``policy``; the env must be freshly made for ``seed``.
    ``record_chunks``: keep every policy call's :func:`chunk_record` (the viewer's rollouts only:
    a few kB per chunk)."""
    task = env.task
    budget = int(max_steps or task.max_steps)
    obs = env.reset()
    policy.reset()
    if isinstance(policy, Attachable):
        policy.attach(env)
    if isinstance(policy, TrialSeeded):
        policy.start_trial(task.id, seed)
    frames: list[np.ndarray] = []
    if record_video and (f := frame(obs)) is not None:
        frames.append(f)
    observations: list[Observation] = []
    # which policy calls keep their observation for S_ctx: spread over the expected number of chunks
    expected_chunks = max(1, -(-budget // replan_every))
    keep_at = (
        set(np.linspace(0, expected_chunks - 1, keep_observations).round().astype(int).tolist())
        if keep_observations > 0
        else set()
    )
    result = RolloutResult(Trial(task.id, seed, False, False, 0, 0), budget=budget)
    steps = chunks = 0
    success = subgoal = False
    blind = getattr(env, "step_blind", None)
    last_blind = False  # whether the last step was blind: then ``obs`` is from an earlier step
    while steps < budget and not success:
        if chunks in keep_at:
            observations.append(obs)
        t0 = time.perf_counter()
        out = policy.infer(obs)
        result.latencies.append(time.perf_counter() - t0)
        chunks += 1
        actions = np.asarray(out["actions"], dtype=np.float32)
        if actions.ndim != 2 or actions.shape[0] == 0:
            raise RavlaError(f"policy returned actions of shape {actions.shape}; expected (h, action_dim)")
        if out.get("segment_tasks") is not None:
            names = list(out["segment_tasks"])
            result.retrieved += len(names)
            result.retrieved_same_task += sum(n == task.id for n in names)
            if names and names[0]:
                seg_t = out.get("segment_t")
                result.retrievals.append(
                    Retrieval(
                        step=steps,
                        same_task=names[0] == task.id,
                        segment_t=int(np.asarray(seg_t).reshape(-1)[0]) if seg_t is not None else -1,
                        distance=float(out.get("distance", float("nan"))),
                        deviation=_executed_deviation(out.get("deviation"), replan_every),
                    )
                )
        w = out.get("weight")
        if w is not None and np.isfinite(w):
            result.weights.append(float(w))
        executed = actions[:replan_every]
        if record_chunks:
            result.chunks.append(chunk_record(steps, out, len(executed)))
        for i, a in enumerate(executed):
            needed = (
                blind is None
                or i == len(executed) - 1
                or steps + 1 >= budget
                or (record_video and (steps + 1) % video_stride == 0)
            )
            if needed or blind is None:
                obs = env.step(a)
            else:
                blind(a)
            last_blind = not needed
            steps += 1
            subgoal = subgoal or bool(env.subgoal())
            if subgoal and result.subgoal_step is None:
                result.subgoal_step = steps
            if record_video and steps % video_stride == 0 and (f := frame(obs)) is not None:
                frames.append(f)
            if env.success():
                success = True
                if record_chunks:
                    result.chunks[-1]["executed"] = i + 1  # the episode ended inside this chunk
                break
            if steps >= budget:
                if record_chunks:
                    result.chunks[-1]["executed"] = i + 1
                break
    if record_video and frames and not last_blind and (f := frame(obs)) is not None and steps % video_stride != 0:
        frames.append(f)  # the last frame, so a video ends where the episode did (not a stale one)
    result.trial = Trial(task.id, seed, success, subgoal or success, steps, chunks)
    result.frames = np.stack(frames) if frames else None
    result.observations = observations
    return result
