"""The control loop on a robot: observation → policy (in-process or through the server) → robot,
recording every episode into the episode store.

    results = run_episodes(env, policy, store, episodes=3, replan_every=8)

``policy`` is anything with ``infer(obs) -> {"actions": (h, A)}``, ``reset()`` and
``metadata()``: a loaded ``ravla`` Policy or a ``PolicyClient``. Each episode is appended as
``Episode(action (T, A), state (T, S), image.<cam> (T, H, W, 3))`` with ``source`` and ``split``
as given, so real runs become demonstrations or evaluation data. Ctrl-C stops the robot, records
the partial episode (``success=False``, ``extra.interrupted``) and re-raises. Under
``stop_on_signals()`` (what ``ravla run`` runs in) SIGTERM and SIGINT do the same, also in a run
started in the background, where a non-interactive shell leaves SIGINT ignored.

Any other stop -- the policy answered a NaN/inf action or failed, the link to the robot was lost,
the watchdog stopped the arm -- stops the robot, keeps the partial episode marked failed
(``success=False``, ``extra.failure`` the cause, ``extra.error`` the message, ``extra.failed_step``)
and raises ``EpisodeFailed``, whose message is the cause's own with where the episode went. What
is kept is what the robot did: the steps it executed, each with the action sent, and, when the
policy failed, the observation it failed on with the action the robot got instead, the env's
``hold_action()`` (no motion, the gripper as last commanded; ``extra.held``) -- never the NaN.
A step whose recorded values are not finite (a broken sensor) ends the kept episode before it
(``extra.truncated``), so the partial episode always passes the store's validation; if storing it
fails all the same, the error still names the cause, and says the episode was not stored.
"""

from __future__ import annotations

import logging
import signal
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from ravla.data.episode import IMAGE_PREFIX, Episode, EpisodeMeta
from ravla.errors import RavlaError
from ravla_client import loop as robot_loop

log = logging.getLogger(__name__)


def check_compatible(metadata: dict[str, Any], action_dim: int, state_dim: int, cameras: tuple[str, ...]) -> None:
    """The policy's spec must be the robot's: a mismatch is an error, never a silent reshape."""
    for name, want, got in (
        ("action_dim", action_dim, metadata.get("action_dim")),
        ("state_dim", state_dim, metadata.get("state_dim")),
    ):
        if got is not None and int(got) != int(want):
            raise RavlaError(f"the policy's {name} is {got}, the robot's is {want}", where="--method")
    pc = metadata.get("cameras")
    if pc is not None and sorted(pc) != sorted(cameras):
        raise RavlaError(
            f"the policy sees cameras {list(pc)}, the robot has {list(cameras)}", where="embodiment.cameras"
        )


class Stopped(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: the loop stops the arm and keeps the partial episode, as on Ctrl-C."""

    def __init__(self, signum: int):
        super().__init__(signal.Signals(signum).name)
        self.signum = int(signum)


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


@contextmanager
def stop_on_signals() -> Iterator[None]:
    """SIGINT and SIGTERM raise :class:`Stopped` in the main thread while the block runs; the handlers
    before it come back after.

    Installed explicitly, whatever was there: a job started in the background by a non-interactive
    shell (``ravla run … &`` in a script, nohup, a systemd unit's shell) starts with SIGINT ignored,
    so Ctrl-C's KeyboardInterrupt never came and ``kill -INT`` did nothing; SIGTERM's default ends the
    process with no arm stop at all. Only the first signal raises: the ones after it, while the arm
    is being stopped and the episode stored, are logged and ignored, so the stop is not cut short.
    """
    if threading.current_thread() is not threading.main_thread():
        yield  # signal handlers can only be set from the main thread; a caller's own thread keeps its way
        return
    first: list[int] = []

    def handler(signum: int, frame: Any) -> None:
        if first:
            log.warning("%s while stopping: the arm stop goes on", signal.Signals(signum).name)
            return
        first.append(signum)
        raise Stopped(signum)

    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h if h is not None else signal.SIG_DFL)


class NonFiniteAction(RavlaError):
    """The policy answered an action chunk with NaN or inf in it; none of it reached the robot."""

    cause = "non-finite action"


class PolicyFailed(RavlaError):
    """The policy (or the server it runs on) did not answer a chunk."""

    cause = "policy error"


class EpisodeFailed(RavlaError):
    """An episode stopped on an error; ``cause``, and ``episode`` (its store index, or None)."""

    def __init__(self, message: str, *, cause: str, episode: int | None):
        super().__init__(message)
        self.cause, self.episode = cause, episode


def describe_non_finite(chunk: np.ndarray, step: int) -> str:
    """One line naming the bad values of an action chunk."""
    bad = ~np.isfinite(chunk)
    nan = int(np.isnan(chunk).sum())
    where = ""
    if chunk.ndim == 2:
        r, c = (int(v) for v in np.argwhere(bad)[0])
        where = f", first at chunk row {r}, action dimension {c}"
    kind = "NaN" if nan else "infinite"
    return (
        f"the policy returned a {kind} action at step {step} ({int(bad.sum())} of {chunk.size} values "
        f"non-finite: {nan} NaN, {int(bad.sum()) - nan} inf{where}); the robot was stopped and nothing of "
        "that chunk was sent"
    )


class _Screened:
    """The policy, with every chunk checked before the loop sees it. When it fails (a NaN/inf chunk,
    an error answer), the observation it failed on is recorded with the env's hold action -- what
    the robot did at that step -- and the error raised names the policy."""

    def __init__(
        self, policy: Any, env: Any, keep: Callable[[dict[str, Any], np.ndarray], None], record: dict[str, list]
    ):
        self.policy, self.env, self.keep, self.record = policy, env, keep, record
        self.held = False

    def metadata(self) -> dict[str, Any]:
        return self.policy.metadata()

    def reset(self) -> None:
        self.policy.reset()

    def infer(self, obs: dict[str, Any]) -> dict[str, Any]:
        step = len(self.record.get("action", []))
        try:
            out = self.policy.infer(obs)
        except RavlaError as exc:
            self._hold(obs)
            cls = NonFiniteAction if "non-finite action" in str(exc) else PolicyFailed
            raise cls(f"the policy failed at step {step}: {exc}; the robot was stopped") from None
        chunk = np.asarray(out["actions"], dtype=np.float32) if isinstance(out, dict) and "actions" in out else None
        if chunk is not None and chunk.size and not np.isfinite(chunk).all():
            self._hold(obs)
            raise NonFiniteAction(describe_non_finite(chunk, step))
        return out

    def _hold(self, obs: dict[str, Any]) -> None:
        hold = getattr(self.env, "hold_action", None)
        if hold is None:
            return  # no hold action known for this env: the episode ends with the last executed step
        try:
            action = np.asarray(hold(), dtype=np.float32)
        except Exception as exc:  # the link may be gone too: keep what was executed
            log.warning("no hold action to record for the failed step: %s", exc)
            return
        self.keep(obs, action)
        self.held = True


def run_episode(
    env: Any,
    policy: Any,
    record: dict[str, list],
    *,
    max_steps: int,
    replan_every: int,
    stop: Callable[[], bool] | None = None,
    screened: list | None = None,
) -> dict[str, Any]:
    """One episode, appending each step's action, state and images to ``record`` as it goes (so an
    interrupted episode keeps what it saw); returns stats. ``stop()`` true ends it early. The loop
    is ``ravla_client.run_episode``, the one a robot computer runs without ravla; the policy is
    screened (``_Screened``), and ``screened``, when given, receives the wrapper."""

    def keep(obs: dict[str, Any], action: np.ndarray) -> None:
        record.setdefault("state", []).append(np.asarray(obs["state"], dtype=np.float32))
        for cam, img in obs.get("images", {}).items():
            record.setdefault(IMAGE_PREFIX + cam, []).append(np.asarray(img, dtype=np.uint8))
        record.setdefault("action", []).append(action)

    checked = _Screened(policy, env, keep, record)
    if screened is not None:
        screened.append(checked)
    return robot_loop.run_episode(env, checked, max_steps=max_steps, replan_every=replan_every, on_step=keep, stop=stop)


def _stack(record: dict[str, list]) -> tuple[dict[str, np.ndarray] | None, int]:
    """The recorded arrays, ended before the first step with a non-finite value; and how many steps were dropped."""
    n = len(record.get("action", []))  # a step interrupted half-way has a state but no action
    if n == 0:
        return None, 0
    data = {k: np.stack(v[:n]) for k, v in record.items()}
    ok = n
    for a in data.values():
        if a.dtype.kind == "f":
            bad = ~np.isfinite(a.reshape(n, -1)).all(axis=1)
            if bad.any():
                ok = min(ok, int(np.argmax(bad)))
    if ok == 0:
        return None, n
    return {k: v[:ok] for k, v in data.items()}, n - ok


def run_episodes(
    env: Any,
    policy: Any,
    store: Any,
    *,
    episodes: int = 1,
    max_steps: int | None = None,
    replan_every: int = 8,
    split: str = "eval",
    source: str = "rollout",
    seed: int | None = None,
    judge: Callable[[Any], tuple[bool, bool]] | None = None,
    on_stop: Callable[[str], None] | None = None,
    extra: dict[str, Any] | None = None,
) -> list[dict[str, Any]]:
    """Run and record ``episodes`` episodes; returns one summary per episode.

    judge(env) -> (success, subgoal) replaces the env's own predicates (an operator on a real arm).
    on_stop(reason) stops the robot when the loop is interrupted (the rtde arm's servoStop+stopScript).
    """
    max_steps = max_steps or env.task.max_steps
    results = []
    meta_extra = {
        "policy": policy.metadata().get("method"),
        "spec_hash": policy.metadata().get("spec_hash"),
        **(extra or {}),
    }
    for i in range(episodes):
        record: dict[str, list] = {}
        stats: dict[str, Any] = {}
        interrupted, failure = False, None
        stopped_by: KeyboardInterrupt | None = None
        screened: list[_Screened] = []
        try:
            stats = run_episode(env, policy, record, max_steps=max_steps, replan_every=replan_every, screened=screened)
        except KeyboardInterrupt as exc:  # Ctrl-C, or SIGINT/SIGTERM under stop_on_signals (Stopped)
            interrupted, stopped_by = True, exc
            if on_stop is not None:
                on_stop(f"interrupted ({exc.args[0] if isinstance(exc, Stopped) else 'Ctrl-C'})")
            log.warning("episode %d interrupted after %d steps", i, len(record.get("action", [])))
        except Exception as exc:  # e.g. the watchdog stopped the arm: keep what was recorded, then raise
            interrupted, failure = True, exc
            if on_stop is not None:
                on_stop(f"error: {exc}")
        finally:
            try:
                env.close()
            except Exception as exc:
                log.warning("closing the environment failed: %s", exc)
        data, truncated = _stack(record)
        stats["steps"] = 0 if data is None else int(len(data["action"]))
        if judge is not None and not interrupted:
            success, subgoal = judge(env)
        else:
            success, subgoal = (False, False) if interrupted else (bool(env.success()), bool(env.subgoal()))
        cause = None if not interrupted else (getattr(failure, "cause", "error") if failure else "interrupted")
        held = bool(screened and screened[0].held) and not truncated
        index, not_stored = None, None
        if data is not None and stats["steps"] > 0:
            meta = EpisodeMeta(
                task=env.task.id,
                instruction=env.task.instruction,
                source=source,
                split=split,
                success=success,
                seed=seed,
                extra={
                    **meta_extra,
                    **stats,
                    "subgoal": subgoal,
                    "interrupted": interrupted,
                    "error": str(failure) if failure else None,
                    "failure": cause,
                    "failed_step": stats["steps"] - 1 if interrupted else None,
                    "held": held,
                    "truncated": truncated,
                },
            )
            try:
                with store.writer(wait=True, timeout=30):
                    index = store.episodes.append(Episode(data, meta))
            except Exception as exc:  # the cause of the stop stays the error shown
                if failure is None and not interrupted:
                    raise
                not_stored = f"{type(exc).__name__}: {exc}" if not isinstance(exc, RavlaError) else str(exc)
                log.error("the partial episode could not be stored: %s", not_stored)
        results.append(
            {
                "episode": index,
                "task": env.task.id,
                "success": success,
                "subgoal": subgoal,
                "interrupted": interrupted,
                **stats,
            }
        )
        if failure is not None:
            if not_stored is not None:
                where = f"the partial episode could not be stored ({not_stored})"
            elif index is None and truncated:
                where = "every recorded step had a non-finite value, so no episode was stored"
            elif index is None:
                where = "no step was recorded, so no episode was stored"
            else:
                where = f"the {stats['steps']} step(s) recorded are kept as episode {index}, marked failed"
            if not isinstance(failure, RavlaError):
                raise failure  # a bug keeps its traceback; the episode is stored all the same
            raise EpisodeFailed(f"{failure}; {where}", cause=cause or "error", episode=index) from None
        if interrupted:
            raise stopped_by or KeyboardInterrupt()
    return results
