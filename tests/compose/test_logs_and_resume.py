"""Logs you can read and runs that resume, through real ``ravla compose`` processes on a tiny UR5e-twin
store: per-step CSVs of every training stage, the evaluation's progress lines under ``-v``, the
report's per-step loss figure, the Python API's progress callback; a fit-policy SIGKILLed after
a resume checkpoint, re-run, ends with the bytes of an uninterrupted run; an evaluate stopped during
a method keeps the methods it finished."""

from __future__ import annotations

import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

import ravla
from ravla.policy import checkpoint
from ravla.store.artifacts import outputs_digest
from ravla.train.metrics import read_csv

SPEC = """
name: tiny
store: {{kind: zarr, root: {root}}}
embodiment: {{kind: ur5e, image_size: 32}}
tasks: {{train: [stack-box, press-button], held_out: [close-drawer]}}
source: {{kind: scripted, demos_per_task: 2}}
context: {{demos_per_task: 2}}
retriever: {{kind: action-aware, hidden: 32, heads: 2, layers: 1, intermediate: 64}}
methods:
  - {{name: vanilla, grounding: {{kind: none}}}}
  - {{name: ra-vla, grounding: {{kind: pairwise, k: 1}}, adherence: {{weight: 0.1, margin: 0.01}}}}
head: {{layers: 2, hidden: 32, heads: 2, horizon: 16, denoising_steps: 2}}
pretrain: {{steps: 20, batch_size: 8, threads: 1}}
fit_retriever: {{steps: 20, batch_size: 16, threads: 1}}
fit_policy: {{steps: {steps}, batch_size: 8, threads: 1, checkpoint_every: 20}}
evaluate: {{trials_per_task: 2, max_steps: 40, sctx_samples: 10, latency_runs: 0, videos: false}}
"""
STEPS = 300


def write_spec(d: Path, steps: int = STEPS) -> Path:
    p = d / "spec.yaml"
    p.write_text(SPEC.format(root=d / "stores", steps=steps))
    return p


@pytest.fixture(scope="module")
def prepared(tmp_path_factory):
    """A store through fit-retriever (collect, pretrain, encode, fit-retriever ran in-process)."""
    d = tmp_path_factory.mktemp("tiny")
    ravla.compose(ravla.load_spec(write_spec(d)), until="fit-retriever")
    return d


def copy_of(prepared: Path, tmp_path: Path) -> Path:
    shutil.copytree(prepared / "stores", tmp_path / "stores")
    return write_spec(tmp_path)


def ravla_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "ravla", *args]


ENV = {**os.environ, "OMP_NUM_THREADS": "1"}


def wait_for_checkpoint(proc: subprocess.Popen, store: Path, pattern: str) -> None:
    """Until fit-policy has written a resume checkpoint matching ``pattern`` (the compose still running)."""
    deadline = time.monotonic() + 300
    while not list((store / ".resume" / "fit-policy").glob(pattern)):
        assert proc.poll() is None, "compose ended before writing a resume checkpoint"
        assert time.monotonic() < deadline
        time.sleep(0.02)


def content_sha256(p: Path) -> str:
    """The checkpoint's own hash of its payload and tensors (``ravla.store.artifacts``)."""
    data = p.read_bytes()
    header = json.loads(data[8 : 8 + int.from_bytes(data[:8], "little")])
    return header["__metadata__"]["content_sha256"]


@pytest.mark.slow
def test_a_sigkilled_fit_policy_resumes_from_its_last_checkpoint_and_ends_as_an_uninterrupted_run(prepared, tmp_path):
    spec = copy_of(prepared, tmp_path)
    store = tmp_path / "stores" / "tiny"
    ravla.compose(ravla.load_spec(spec), until="fit-policy")  # uninterrupted
    whole = (store / "fit-policy" / "ra-vla.safetensors").read_bytes()
    (tmp_path / "whole.safetensors").write_bytes(whole)
    whole_log = read_csv(store / "fit-policy" / "logs" / "ra-vla.csv")
    whole_manifest = (store / "fit-policy" / "manifest.json").read_text()
    assert not (store / ".resume").exists()  # a finished stage leaves nothing to resume

    cmd = ravla_cmd("compose", str(spec), "--until", "fit-policy", "--force", "fit-policy", "-v")
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        wait_for_checkpoint(proc, store, "*/ra-vla-*.safetensors")
    finally:
        proc.kill()  # SIGKILL: no handler runs, the partial directory stays as it was
        proc.wait()
    assert proc.returncode == -9
    assert (store / "fit-policy" / "manifest.json").read_text() == whole_manifest  # the stage did not finish
    saved = checkpoint.load(next((store / ".resume" / "fit-policy").glob("*/ra-vla-*.safetensors")))
    assert 0 < saved["step"] < STEPS and saved["step"] % 20 == 0

    again = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    said = re.findall(r"resuming from step (\d+) of 300", again.stderr)
    assert said and int(said[0]) == saved["step"], again.stderr[-3000:]
    manifest = json.loads((store / "fit-policy" / "manifest.json").read_text())
    summary = manifest["summary"]["ra-vla"]
    assert summary["resumed_from"] == int(said[0])
    # the stage's wall time counts the killed process's training up to its checkpoint too
    assert json.loads(whole_manifest)["resumed_seconds"] is None
    assert 0 < manifest["resumed_seconds"] < manifest["seconds"]
    resumed = store / "fit-policy" / "ra-vla.safetensors"
    # weights, summary and all, bit for bit (safetensors orders the header's metadata differently from
    # one process to the next, so the content hash compares, not the file's bytes)
    assert content_sha256(resumed) == content_sha256(tmp_path / "whole.safetensors")
    a, b = checkpoint.load(resumed)["state"], checkpoint.load(tmp_path / "whole.safetensors")["state"]
    assert a.keys() == b.keys() and len(a) > 10 and all(torch.equal(a[k], b[k]) for k in a)
    log = read_csv(store / "fit-policy" / "logs" / "ra-vla.csv")
    assert list(log) == list(whole_log)  # the same columns in the same order
    assert log["step"] == whole_log["step"] and log["loss"] == whole_log["loss"] and log["irrel"] == whole_log["irrel"]
    assert summary["curve"] == json.loads(whole_manifest)["summary"]["ra-vla"]["curve"]
    assert not (store / ".resume").exists()


@pytest.mark.slow
# SIGINT: what Ctrl-C in the terminal sends; SIGTERM: what `kill PID` sends to a run in the background
# background: `kill -INT` to a job a non-interactive shell started with `&` (it inherits SIGINT ignored)
@pytest.mark.parametrize(
    "sig, background",
    [(signal.SIGINT, False), (signal.SIGTERM, False), (signal.SIGINT, True)],
    ids=["ctrl-c", "kill", "kill-int-background"],
)
def test_ctrl_c_or_kill_ends_compose_with_one_line_saying_what_the_same_command_keeps(
    prepared, tmp_path, sig, background
):
    spec = copy_of(prepared, tmp_path)
    store = tmp_path / "stores" / "tiny"
    cmd = ravla_cmd("compose", str(spec), "--until", "fit-policy")
    # a test run may itself have SIGINT ignored (started in the background): set what each case needs
    sigint = signal.SIG_IGN if background else signal.SIG_DFL
    proc = subprocess.Popen(
        cmd,
        env=ENV,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, sigint),
    )
    try:
        wait_for_checkpoint(proc, store, "*/*.safetensors")
        proc.send_signal(sig)
        _, stderr = proc.communicate(timeout=120)
    finally:
        proc.kill()
    assert proc.returncode == 128 + sig, stderr[-3000:]  # 130, 143: the shell's convention
    assert "Traceback" not in stderr and "asyncio" not in stderr and "never awaited" not in stderr, stderr[-3000:]
    last = stderr.strip().splitlines()[-1]
    assert last.startswith("interrupted: the same command goes on from where it stopped"), last
    assert last.endswith("pretrain, fit_retriever start over (no checkpoint_every: -o pretrain.checkpoint_every=N)")
    assert not (store / "fit-policy" / "manifest.json").exists()  # the stage did not finish
    again = subprocess.run([*cmd, "-v"], env=ENV, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    assert re.search(r"resuming from step \d+ of 300", again.stderr), again.stderr[-3000:]  # as it said
    assert (store / "fit-policy" / "manifest.json").exists()


@pytest.mark.slow
def test_compose_v_logs_progress_and_the_report_plots_every_stage_s_per_step_loss(prepared, tmp_path):
    spec = copy_of(prepared, tmp_path)
    store = tmp_path / "stores" / "tiny"
    r = subprocess.run(ravla_cmd("compose", str(spec), "-v"), env=ENV, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    for n in (1, 2):  # 2 trials: every 10 % is every trial
        assert f"INFO ravla.evaluate.workers: evaluate ra-vla: {n}/2 trials" in r.stderr, r.stderr[-3000:]
    assert re.search(r"INFO ravla.train.loop: fit-policy ra-vla step 270/300: loss [0-9.]+, rel", r.stderr)
    log = read_csv(store / "fit-policy" / "logs" / "ra-vla.csv")
    assert list(log) == ["step", "loss", "rel", "irrel", "adhere", "hinge", "lr", "grad_norm", "steps_per_s"]
    assert log["step"] == [float(i) for i in range(1, STEPS + 1)] and all(v > 0 for v in log["grad_norm"])
    assert set(log["lr"]) == {1e-4}  # fit-policy's own default (the spec gives no lr)
    for stage, run in (("pretrain", "pretrain"), ("fit-retriever", "default")):
        assert len(read_csv(store / stage / "logs" / f"{run}.csv")["loss"]) == 20
    assert not (store / "fit-policy" / "logs" / "vanilla.csv").exists()  # the pretrained head, not trained again
    report = store / "report"
    assert (report / "losses.png").stat().st_size > 10_000
    assert "![per-step training losses](losses.png)" in (report / "report.md").read_text()
    logs = json.loads((report / "results.json").read_text())["training_logs"]
    assert set(logs["fit-policy"]) == {"ra-vla"} and set(logs["pretrain"]) == {"pretrain"}
    # the logs are listed in the manifest but not in the outputs' digest the next stages compare
    m = json.loads((store / "fit-policy" / "manifest.json").read_text())
    assert "logs/ra-vla.csv" in m["files"]
    assert m["outputs"] == outputs_digest({k: v for k, v in m["files"].items() if not k.startswith("logs/")})


@pytest.mark.slow
def test_the_python_api_s_progress_callback_sees_every_training_loop_and_its_running_loss(prepared, tmp_path):
    spec = ravla.load_spec(copy_of(prepared, tmp_path), ["fit_policy.steps=30"])
    seen: dict[str, list[str]] = {}

    class Bar:
        def __init__(self, it, total=None, desc=""):
            self.it, self.desc = it, desc
            seen.setdefault(desc, [])

        def __iter__(self):
            return iter(self.it)

        def set_postfix(self, **kw):
            seen[self.desc].append(kw["loss"])

    ravla.compose(spec, until="fit-policy", force=["pretrain", "fit-retriever"], progress=Bar)
    assert len(seen["pretrain"]) == 20 and len(seen["fit-policy ra-vla"]) == 30
    assert "fit-retriever" in seen and all(float(x) > 0 for x in seen["fit-policy ra-vla"])
    # a change to another method's sampling option keeps ra-vla's head, and with it its log
    store = tmp_path / "stores" / "tiny"
    trained = read_csv(store / "fit-policy" / "logs" / "ra-vla.csv")
    retriever = read_csv(store / "fit-retriever" / "logs" / "default.csv")
    again = ravla.compose(
        ravla.load_spec(tmp_path / "spec.yaml", ["fit_policy.steps=30", "methods.vanilla.velocity_scale=0.5"]),
        until="fit-policy",
    )
    assert again[-1].status == "ran" and again[-1].summary["ra-vla"]["kept"] == "ra-vla"
    assert read_csv(store / "fit-policy" / "logs" / "ra-vla.csv") == trained
    assert again[-2].status == "ran" and again[-2].summary["default"]["reused"]  # methods changed: it re-ran, kept
    assert read_csv(store / "fit-retriever" / "logs" / "default.csv") == retriever


@pytest.mark.slow
def test_an_evaluate_stopped_during_a_method_goes_on_with_it_and_keeps_the_methods_it_finished(prepared, tmp_path):
    spec = ravla.load_spec(copy_of(prepared, tmp_path), ["fit_policy.steps=30"])
    store = tmp_path / "stores" / "tiny"
    ravla.compose(spec, until="fit-policy")
    started: list[str] = []

    def stop_at_ra_vla(it, total=None, desc=""):
        started.append(desc)
        if desc == "evaluate ra-vla":
            raise KeyboardInterrupt  # Ctrl-C while ra-vla rolls out
        return it

    with pytest.raises(KeyboardInterrupt):
        ravla.compose(spec, until="evaluate", progress=stop_at_ra_vla)
    assert started == ["evaluate vanilla", "evaluate ra-vla"] and not (store / "evaluate" / "manifest.json").exists()
    other = ravla.load_spec(tmp_path / "spec.yaml", ["fit_policy.steps=30", "evaluate.sctx_samples=5"])
    started.clear()
    with pytest.raises(KeyboardInterrupt):  # another evaluation (another stage hash): nothing of the first is taken
        ravla.compose(other, until="evaluate", progress=stop_at_ra_vla)
    assert started == ["evaluate vanilla", "evaluate ra-vla"]
    started.clear()
    again = ravla.compose(spec, until="evaluate", progress=lambda it, total=None, desc="": started.append(desc) or it)
    assert started == ["evaluate ra-vla"]  # the first command again: vanilla is kept
    assert again[-1].name == "evaluate" and again[-1].status == "ran"
    now = json.loads((store / "evaluate" / "evaluation.json").read_text())
    manifest = json.loads((store / "evaluate" / "manifest.json").read_text())
    assert not (store / ".resume").exists()  # finished: nothing left to resume
    kept = now["methods"]["vanilla"]["seconds"]  # what vanilla took in the stopped run
    assert manifest["resumed_seconds"] == pytest.approx(kept, abs=1e-3) and manifest["seconds"] > kept

    whole = ravla.compose(spec, until="evaluate", force=["evaluate"])  # uninterrupted
    assert whole[-1].status == "ran"
    ref = json.loads((store / "evaluate" / "evaluation.json").read_text())
    assert list(now["methods"]) == list(ref["methods"]) == ["vanilla", "ra-vla"]
    for m in now["methods"]:
        assert now["methods"][m]["trials"] == ref["methods"][m]["trials"], m
        assert now["methods"][m]["rates"] == ref["methods"][m]["rates"], m
    assert json.loads((store / "evaluate" / "manifest.json").read_text())["resumed_seconds"] is None
