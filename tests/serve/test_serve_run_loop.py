"""The control loop: loopback UR controller ← rtde backend ← policy server, episodes recorded."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from nearest_policy import NearestPolicy

from ravla.embodiment import TaskInfo
from ravla.errors import RavlaError
from ravla.serve.client import PolicyClient
from ravla.serve.run_loop import run_episodes
from ravla.serve.server import PolicyServer

pytestmark = pytest.mark.timeout(90)

CAMS = ("agentview", "wrist")


def _events(path: Path) -> list[str]:
    return [json.loads(line)["event"] for line in path.read_text().splitlines()] if path.exists() else []


def test_run_loop_records_each_episode_through_the_server(loopback_controller):
    from ravla.store.memory import MemoryStore
    from ravla_ur5e.rtde.arm import ArmOptions
    from ravla_ur5e.rtde.env import connect_env

    host, events = loopback_controller
    policy = NearestPolicy(scale=0.005, cameras=CAMS, image_size=(16, 16))
    store = MemoryStore(MemoryStore.Options())
    task = TaskInfo(id="close-drawer", instruction="close the drawer", max_steps=12)
    env = connect_env(task, ArmOptions(host=host, rtde_hz=125.0), cameras=CAMS, image_size=16)
    try:
        with PolicyServer(policy, port=0) as server, PolicyClient(server.url) as client:
            results = run_episodes(env, client, store, episodes=2, replan_every=4, split="eval", source="rollout")
    finally:
        env.arm.close()
    assert [r["steps"] for r in results] == [12, 12] and [r["episode"] for r in results] == [0, 1]
    assert results[0]["infer_calls"] == 3  # 12 steps, a new chunk every 4
    ep = store.episodes.get(1)
    assert ep.data["action"].shape == (12, 7) and ep.data["state"].shape == (12, 13)
    assert ep.data["image.agentview"].shape == (12, 16, 16, 3) and ep.data["image.agentview"].dtype == np.uint8
    assert ep.meta.task == "close-drawer" and ep.meta.source == "rollout" and ep.meta.split == "eval"
    assert ep.meta.extra["policy"] == "nearest" and ep.meta.extra["interrupted"] is False
    # the recorded state is the arm's: the TCP moved between the first and the last step
    assert np.linalg.norm(ep.data["state"][-1, 6:9] - ep.data["state"][0, 6:9]) > 1e-3
    assert policy.resets == 2
    names = _events(events)
    assert names.count("moveJ") == 2  # reset() moved home before each episode
    assert names[-2:] == ["stopScript", "program_stopped"]


def _ravla_run_then_signal(loopback_controller, tmp_path, sig, *, sigint_ignored=False):
    """``ravla run`` on the loopback UR controller through a policy server, sent ``sig`` once a few
    chunks ran; (exit status, stderr, the controller's events, the store)."""
    import ravla_ur5e.embodiment  # noqa: F401

    host, events = loopback_controller
    spec = tmp_path / "run.yaml"
    spec.write_text(f"""
name: runtest
store: {{kind: zarr, root: {tmp_path}/stores}}
# call_timeout 5 s, action_deadline 10 s: on a loaded CI machine (once the 0.5 s watchdog stopped
# the arm mid-run when the policy server stalled, and the run ended before the Ctrl-C); the test
# is about Ctrl-C, not latency or the watchdog (tests of their own)
embodiment: {{kind: ur5e, image_size: 16, rtde: {{rtde_hz: 125.0, call_timeout: 5.0, action_deadline: 10.0}}}}
tasks: {{train: [open-drawer], held_out: [close-drawer]}}
source: {{kind: scripted}}
backbone: {{kind: tiny}}
retriever: {{kind: action-aware}}
index: {{kind: exact}}
""")

    def background_job() -> None:  # what a non-interactive shell does to `ravla run … &`
        signal.signal(signal.SIGINT, signal.SIG_IGN)

    policy = NearestPolicy(scale=0.005, cameras=CAMS, image_size=(16, 16))
    with PolicyServer(policy, port=0) as server:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "ravla.cli",
                "run",
                str(spec),
                "--robot",
                "ur5e-rtde",
                "--host",
                host,
                "--server",
                server.url,
                "--max-steps",
                "1000",
                "--no-ask",
            ],
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
            preexec_fn=background_job if sigint_ignored else None,
        )
        try:
            deadline = time.monotonic() + 40
            while policy.calls < 4 and time.monotonic() < deadline and proc.poll() is None:  # warm-up + 3 chunks
                time.sleep(0.05)
            assert proc.poll() is None, proc.stderr.read()
            proc.send_signal(sig)
            # the stop is bounded call by call (call_timeout each); on a loaded CI run once it took over 30 s
            _, stderr = proc.communicate(timeout=90)
        finally:  # never leave the client running after a timeout
            proc.kill()
            proc.wait()
    import ravla

    return proc.returncode, stderr, _events(events), ravla.open_store(ravla.load_spec(spec))


@pytest.mark.slow
@pytest.mark.parametrize(
    "sig, sigint_ignored, status",
    [(signal.SIGINT, False, 130), (signal.SIGTERM, False, 143), (signal.SIGINT, True, 130)],
    ids=["ctrl-c", "sigterm", "sigint-to-a-background-job"],
)
def test_ravla_run_stops_the_arm_cleanly_on_ctrl_c_and_sigterm(
    loopback_controller, tmp_path, sig, sigint_ignored, status
):
    """Before, SIGTERM ended the process with the arm still running its program, and SIGINT to a run
    started in the background (SIGINT ignored, as a non-interactive shell starts jobs) did nothing:
    the arm ran all its steps."""
    code, stderr, names, store = _ravla_run_then_signal(
        loopback_controller, tmp_path, sig, sigint_ignored=sigint_ignored
    )
    assert code == status, stderr
    assert f"interrupted ({signal.Signals(sig).name})" in stderr
    i = names.index("servoStop")
    assert names[i + 1] == "stopScript"
    assert len(store.episodes) == 1
    meta = store.episodes.meta(0)
    assert meta.extra["interrupted"] is True and meta.success is False
    assert len(store.episodes.get(0)) >= 8


def test_run_loop_in_process_on_the_twin():
    from ravla.registry import registry

    cls = registry().get("embodiments", "ur5e")  # the twin is part of the test install
    from ravla.store.memory import MemoryStore

    emb = cls(cls.Options(image_size=16))
    env = emb.make_env("close-drawer", 0)
    policy = NearestPolicy(scale=0.005, cameras=CAMS, image_size=(16, 16))
    store = MemoryStore(MemoryStore.Options())
    results = run_episodes(env, policy, store, max_steps=6, replan_every=4, split="other", source="rollout")
    assert results[0]["steps"] == 6 and results[0]["infer_calls"] == 2
    ep = store.episodes.get(0)
    assert ep.data["image.wrist"].shape == (6, 16, 16, 3) and ep.meta.split == "other"
    assert ep.meta.success == env.success()


class _SignalAt(NearestPolicy):
    """Sends this process ``sig`` from inside its third inference, as ``kill -TERM PID`` would."""

    def __init__(self, sig, **kw):
        super().__init__(**kw)
        self.sig = sig

    def infer(self, obs):
        out = super().infer(obs)
        if self.calls == 3:
            os.kill(os.getpid(), self.sig)
        return out


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_under_stop_on_signals_sigterm_and_an_ignored_sigint_stop_the_arm_as_ctrl_c_does(sig):
    """SIGINT is ignored here first (a background job's way): stop_on_signals installs its own handlers
    all the same, the loop calls on_stop, the partial episode is kept, and the handlers come back after."""
    from ravla.registry import registry
    from ravla.serve.run_loop import Stopped, stop_on_signals
    from ravla.store.memory import MemoryStore

    cls = registry().get("embodiments", "ur5e")
    env = cls(cls.Options(image_size=16)).make_env("close-drawer", 0)
    policy = _SignalAt(sig, scale=0.005, cameras=CAMS, image_size=(16, 16))
    store, stopped = MemoryStore(MemoryStore.Options()), []
    before = signal.signal(signal.SIGINT, signal.SIG_IGN), signal.getsignal(signal.SIGTERM)
    try:
        with pytest.raises(Stopped) as info, stop_on_signals():
            run_episodes(env, policy, store, max_steps=40, replan_every=4, split="other", on_stop=stopped.append)
        assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == (signal.SIG_IGN, before[1])
    finally:
        signal.signal(signal.SIGINT, before[0])
    assert info.value.signum == sig and stopped == [f"interrupted ({signal.Signals(sig).name})"]
    meta = store.episodes.meta(0)
    assert meta.extra["interrupted"] is True and meta.success is False and 8 <= len(store.episodes.get(0)) < 40


def test_a_non_finite_chunk_stops_the_loop_before_the_robot_gets_it_and_names_the_policy():
    from ravla.registry import registry
    from ravla.store.memory import MemoryStore

    cls = registry().get("embodiments", "ur5e")
    emb = cls(cls.Options(image_size=16))
    env = emb.make_env("close-drawer", 0)
    policy = NearestPolicy(scale=0.005, cameras=CAMS, image_size=(16, 16))
    policy.chunks[:] = np.nan  # what the real policy answered for a state of 3e38
    stopped = []
    store = MemoryStore(MemoryStore.Options())
    with pytest.raises(RavlaError, match=r"the policy returned a NaN action at step 0 \(28 of 28 values non-finite"):
        run_episodes(
            env, policy, store, max_steps=6, replan_every=4, split="other", source="rollout", on_stop=stopped.append
        )
    assert stopped and "NaN action" in stopped[0]  # the robot was stopped, blaming the policy
    # no step was taken and the twin has no hold action to record, so there is nothing to store, and no NaN
    assert len(store.episodes) == 0
