"""How a run on the real arm ends when it cannot go on, through the real ur_rtde client and the
loopback controller: a controller that answers the pre-flight probe and then goes silent, a
policy that answers NaN, a link lost mid-episode. Each ends within a bound, with one error
naming its real cause, and what the robot did is kept as a failed episode."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ravla.embodiment import TaskInfo
from ravla.errors import RavlaError
from ravla_ur5e.rtde.arm import ArmOptions, RtdeArm
from ravla_ur5e.rtde.env import connect_env

pytestmark = pytest.mark.timeout(120)

CAMS, SIZE, H = ("agentview", "wrist"), (16, 16), 4
TASK = TaskInfo(id="close-drawer", instruction="close the drawer", max_steps=40)
REPO = Path(__file__).resolve().parents[4]


class ChunkPolicy:
    """A numpy policy with the metadata of the twin: small upward motions; NaN from call ``nan_from`` on."""

    def __init__(self, nan_from: int | None = None):
        self.nan_from, self.calls = nan_from, 0
        self.stalled = threading.Event()  # set when the policy has answered ``stall_after`` calls
        self.stall_after: int | None = None

    def metadata(self) -> dict:
        return {
            "method": "chunks",
            "horizon": H,
            "action_dim": 7,
            "state_dim": 13,
            "cameras": list(CAMS),
            "image_size": list(SIZE),
            "control_hz": 10.0,
            "spec_hash": "test",
            "normalization": {
                "state": {"mean": [0.0] * 13, "std": [1.0] * 13},
                "action": {"mean": [0.0] * 7, "std": [1.0] * 7},
            },
        }

    def reset(self) -> None:
        pass

    def infer(self, obs: dict) -> dict:
        self.calls += 1
        chunk = np.tile(np.array([0.0, 0.0, 0.002, 0.0, 0.0, 0.0, 1.0], np.float32), (H, 1))
        if self.nan_from is not None and self.calls >= self.nan_from:
            chunk[1, 3] = np.nan
        if self.stall_after is not None and self.calls >= self.stall_after:
            self.stalled.set()
        return {"actions": chunk}


def options(host: str, **kw) -> ArmOptions:
    return ArmOptions(host=host, rtde_hz=125.0, **kw)


# -- a controller that answers the probe, then goes silent ------------------------------------------


def test_the_silent_after_probe_controller_really_hangs_ur_rtde_in_process(make_controller):
    """The reproduction holds: ur_rtde's constructor, called directly, does not return (and holds the
    GIL), which is why the backend runs it in a process of its own."""
    c = make_controller("--silent-after", "1")
    from ravla_ur5e.rtde.probe import probe

    assert probe(c.host, timeout=5.0)["controller"][0] == 5  # the probe is answered
    code = textwrap.dedent(f"""
        import threading, time, rtde_receive
        ticks = []
        def tick():
            while True:
                ticks.append(1)
                time.sleep(0.05)
        threading.Thread(target=tick, daemon=True).start()
        threading.Thread(target=rtde_receive.RTDEReceiveInterface, args=({c.host!r}, 125.0, ["timestamp"]),
                         daemon=True).start()
        time.sleep(0.5)
        n = len(ticks)
        time.sleep(1.0)
        print("other threads ran" if len(ticks) > n else "no thread ran", flush=True)
        """)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        out, _ = proc.communicate(timeout=6.0)
    except subprocess.TimeoutExpired:
        out = None  # still blocked: the main thread's sleep never returned, the GIL is held
    finally:
        proc.kill()
        proc.wait()
    assert out is None, f"ur_rtde's constructor returned or released the GIL: {out!r}"
    assert "silent_connection" in c.names()


@pytest.mark.parametrize(
    "silent, port, interface",
    [
        (("--silent-after", "1"), 30004, "RTDEReceiveInterface"),  # probe answered, ur_rtde's first handshake silent
        (("--silent-port", "30004", "--silent-after", "2"), 30004, "RTDEControlInterface"),  # the second one
        (("--silent-port", "30003", "--silent-after", "0"), 30003, "RTDEControlInterface"),  # the script never starts
    ],
)
def test_a_controller_silent_after_the_probe_is_abandoned_within_connect_timeout(
    make_controller, silent, port, interface
):
    c = make_controller(*silent)
    arm = RtdeArm(options(c.host, connect_timeout=2.0))
    t0 = time.monotonic()
    with pytest.raises(RavlaError) as err:
        arm.connect()
    took = time.monotonic() - t0
    msg = str(err.value)
    assert interface in msg and f"{c.host}:{port}" in msg and "connect_timeout of 2 s" in msg
    assert "\n" not in msg
    assert took < 2.0 + 8.0  # the bound plus a generous allowance for killing the child on a loaded machine
    assert arm.session.proc.poll() is not None  # the process holding ur_rtde is gone
    names = c.names()
    assert "silent_connection" in names and "stopScript" not in names  # the probe passed; ur_rtde met the silence


@pytest.mark.slow
def test_ravla_run_against_a_silent_after_probe_controller_is_one_line_within_the_bound(make_controller, tmp_path):
    c = make_controller("--silent-after", "1")
    spec = _spec(tmp_path, connect_timeout=2.0)
    from ravla.serve.server import PolicyServer

    with PolicyServer(ChunkPolicy(), port=0) as server:
        t0 = time.monotonic()
        proc = _ravla_run(spec, c.host, server.url, timeout=90)
        took = time.monotonic() - t0
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    assert lines[-1].startswith(
        "error: ur_rtde's RTDEReceiveInterface did not finish its handshake with "
        f"{c.host}:30004 (RTDE) within the connect_timeout of 2 s"
    ), proc.stderr
    assert took < 60.0  # the CLI's start-up (torch, the store) dominates; the connect itself is bounded by 2 s
    import ravla

    assert len(ravla.open_store(ravla.load_spec(spec)).episodes) == 0  # nothing ran, nothing recorded


# -- a NaN from the policy ------------------------------------------------------------------------


def test_a_nan_action_stops_the_arm_names_the_nan_and_keeps_the_partial_episode_failed(controller):
    from ravla.serve.run_loop import EpisodeFailed, run_episodes
    from ravla.store.memory import MemoryStore

    store = MemoryStore(MemoryStore.Options())
    policy = ChunkPolicy(nan_from=3)  # two good chunks of 4, then a chunk with a NaN in row 1
    env = connect_env(TASK, options(controller.host), cameras=CAMS, image_size=16, move_home=False)
    try:
        with pytest.raises(EpisodeFailed) as err:
            run_episodes(env, policy, store, replan_every=4, on_stop=env.arm.stop)
    finally:
        env.arm.close()
    msg = str(err.value)
    assert msg.startswith(
        "the policy returned a NaN action at step 8 (1 of 28 values non-finite: 1 NaN, 0 inf, "
        "first at chunk row 1, action dimension 3)"
    ), msg
    assert "kept as episode 0, marked failed" in msg and "store" not in msg.split(";")[0]
    assert err.value.cause == "non-finite action"
    ep = store.episodes.get(0)
    assert len(ep) == 9 and ep.meta.success is False  # 8 executed steps and the held one it failed on
    assert ep.meta.extra["failure"] == "non-finite action" and ep.meta.extra["held"] is True
    assert ep.meta.extra["failed_step"] == 8 and "NaN action" in ep.meta.extra["error"]
    assert np.isfinite(ep.data["action"]).all()
    np.testing.assert_array_equal(ep.data["action"][-1], [0, 0, 0, 0, 0, 0, 1.0])  # the hold: no motion, still closed
    np.testing.assert_allclose(ep.data["action"][:8, 2], 0.002)
    names = controller.names()  # the arm was stopped: servoStop, then stopScript
    assert names.index("servoStop") < names.index("stopScript")


@pytest.mark.slow
def test_ravla_run_with_a_nan_policy_names_the_nan_and_stores_the_failed_episode(controller, tmp_path):
    spec = _spec(tmp_path)
    from ravla.serve.server import PolicyServer

    with PolicyServer(ChunkPolicy(nan_from=4), port=0) as server:  # the warm-up is call 1
        proc = _ravla_run(spec, controller.host, server.url, timeout=90)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    # the server refuses the chunk; the client's error is the one shown, and where the episode went
    assert last.startswith(
        "error: the policy failed at step 8: policy server: the policy returned a non-finite "
        "action chunk (1 of 28 values NaN/inf)"
    ), last
    assert "kept as episode 0, marked failed" in last
    import ravla

    store = ravla.open_store(ravla.load_spec(spec))
    assert len(store.episodes) == 1
    meta = store.episodes.meta(0)
    assert meta.success is False and meta.extra["failure"] == "non-finite action" and meta.extra["held"] is True
    assert len(store.episodes.get(0)) == 9


# -- the link lost mid-episode --------------------------------------------------------------------


def test_a_link_lost_mid_episode_names_the_lost_link_and_keeps_the_partial_episode(make_controller):
    from ravla.serve.run_loop import EpisodeFailed, run_episodes
    from ravla.store.memory import MemoryStore

    c = make_controller()
    store = MemoryStore(MemoryStore.Options())
    policy = ChunkPolicy()
    policy.stall_after = 3
    env = connect_env(TASK, options(c.host, action_deadline=5.0), cameras=CAMS, image_size=16, move_home=False)
    killer = threading.Thread(target=lambda: policy.stalled.wait(30) and c.kill(), daemon=True)
    killer.start()
    t0 = time.monotonic()
    try:
        with pytest.raises(EpisodeFailed) as err:
            run_episodes(env, policy, store, replan_every=4, on_stop=env.arm.stop)
    finally:
        env.arm.close()
    took = time.monotonic() - t0
    msg = str(err.value)
    assert msg.startswith(f"lost the link to the UR controller {c.host}:30004 (RTDE)"), msg
    assert err.value.cause == "lost link"
    assert "\n" not in msg and "kept as episode 0, marked failed" in msg
    ep = store.episodes.get(0)
    assert ep.meta.success is False and ep.meta.extra["failure"] == "lost link"
    assert 8 <= len(ep) < TASK.max_steps  # the steps before the kill, and not a full episode
    assert np.isfinite(ep.data["action"]).all() and np.isfinite(ep.data["state"]).all()
    assert took < 60.0


@pytest.mark.slow
def test_ravla_run_that_loses_the_link_names_it_and_stores_the_failed_episode(make_controller, tmp_path):
    c = make_controller()
    spec = _spec(tmp_path, action_deadline=5.0)
    from ravla.serve.server import PolicyServer

    policy = ChunkPolicy()
    policy.stall_after = 4  # warm-up + 3 chunks
    with PolicyServer(policy, port=0) as server:
        killer = threading.Thread(target=lambda: policy.stalled.wait(60) and c.kill(), daemon=True)
        killer.start()
        proc = _ravla_run(spec, c.host, server.url, timeout=90)
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith(f"error: lost the link to the UR controller {c.host}:30004 (RTDE)"), last
    assert "marked failed" in last
    import ravla

    store = ravla.open_store(ravla.load_spec(spec))
    meta = store.episodes.meta(0)
    assert meta.success is False and meta.extra["failure"] == "lost link"
    assert len(store.episodes.get(0)) >= 8


# -- helpers ----------------------------------------------------------------------------------------


def _spec(tmp_path: Path, **rtde: float) -> Path:
    spec = tmp_path / "run.yaml"
    opts = ", ".join(f"{k}: {v}" for k, v in {"rtde_hz": 125.0, **rtde}.items())
    spec.write_text(
        textwrap.dedent(f"""
        name: stops
        store: {{kind: zarr, root: {tmp_path}/stores}}
        embodiment: {{kind: ur5e, image_size: 16, rtde: {{{opts}}}}}
        tasks: {{train: [open-drawer], held_out: [close-drawer]}}
        source: {{kind: scripted}}
        backbone: {{kind: tiny}}
        retriever: {{kind: action-aware}}
        index: {{kind: exact}}
        """)
    )
    return spec


def _ravla_run(spec: Path, host: str, url: str, *, timeout: float) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONUNBUFFERED="1", OMP_NUM_THREADS="1")
    return subprocess.run(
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
            url,
            "--max-steps",
            "40",
            "--no-ask",
        ],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        cwd=REPO,
    )


def test_calls_reach_the_session_process_as_plain_python_values():
    """A numpy scalar in a call would make the child import numpy to unpickle it: the first servoL of
    an episode then took 60-170 ms and the arm fell a step behind (test_servol_steps_reach_their_target)."""
    from ravla_ur5e.rtde.session import _plain

    got = _plain((np.arange(3.0), [np.float64(0.5), np.int64(2)], np.bool_(True), 0.1))
    assert got == [[0.0, 1.0, 2.0], [0.5, 2], True, 0.1]
    flat = [got[0][0], got[1][0], got[1][1], got[2]]
    assert [type(v) for v in flat] == [float, float, int, bool]


def test_the_session_process_dies_with_its_parent(make_controller):
    """A ``ravla run`` killed (SIGKILL) while ur_rtde hangs in its handshake leaves no process behind."""
    c = make_controller("--silent-after", "1")
    code = textwrap.dedent(f"""
        import threading, time
        from ravla_ur5e.rtde.arm import ArmOptions, RtdeArm
        arm = RtdeArm(ArmOptions(host={c.host!r}, rtde_hz=125.0, connect_timeout=120.0))
        def report():
            while getattr(getattr(arm, "session", None), "proc", None) is None:
                time.sleep(0.01)
            print(arm.session.proc.pid, flush=True)
        threading.Thread(target=report, daemon=True).start()
        arm.connect()
        """)
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 20
        while "silent_connection" not in c.names() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert "silent_connection" in c.names() and _alive(child)  # ur_rtde is in the silent handshake
    finally:
        parent.kill()
        parent.wait()
    deadline = time.monotonic() + 10
    while _alive(child) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert not _alive(child)


def _alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except (FileNotFoundError, ProcessLookupError):
        return False
    return state not in ("Z", "X")  # a zombie has exited
