"""Two gloo processes follow one process: same data and seed, the same losses step by step.

The loop wraps the stage's Step in DistributedDataParallel; each process takes its half of the
global batch, the random draws are the global batch's and the losses are summed over processes
(flow matching) or see every process's rows (InfoNCE), so the run is the single-process run up to
float rounding.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.multiprocessing as mp

from ravla.distributed import Shard

STEPS = 6


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(rank: int, world: int, port: int, out: str) -> None:
    """Train a small action head (flow matching, padded chunks) and a small embedder (InfoNCE)."""
    import torch.distributed as dist

    from ravla.grounding.none import NoGrounding
    from ravla.policy.head import DiTHead
    from ravla.policy.losses import Batch, head_loss
    from ravla.retrievers.alignment import info_nce
    from ravla.spec import FitPolicySpec, HeadSpec
    from ravla.train.loop import Step, train

    torch.set_num_threads(1)
    if world > 1:
        os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
        dist.init_process_group("gloo", rank=rank, world_size=world)
    g = torch.Generator().manual_seed(1)
    n, T, D, S, A, h = 48, 5, 8, 3, 2, 4
    feats, states = torch.randn(n, T, D, generator=g), torch.randn(n, S, generator=g)
    chunks = torch.randn(n, h, A, generator=g)
    mask = torch.ones(n, h, dtype=torch.bool)
    mask[::3, 2:] = False  # padded chunks, unevenly over the processes' halves
    torch.manual_seed(0)
    head = DiTHead(HeadSpec(layers=2, hidden=16, heads=2, horizon=h), feature_dim=D, state_dim=S, action_dim=A)
    grounding = NoGrounding()

    def flow_step(ids: np.ndarray, gen: torch.Generator, shard: Shard) -> dict[str, torch.Tensor]:
        own = shard.take(ids)
        batch = Batch(feats[own], torch.ones(len(own), T, dtype=torch.bool), states[own], chunks[own], mask[own])
        return head_loss(head, grounding, batch, None, generator=gen, shard=shard)

    spec = FitPolicySpec(steps=STEPS, batch_size=16, lr=1e-3, log_every=1)
    flow = train(Step(flow_step, head=head), spec, n, seed=0)

    embed = torch.nn.Linear(D, 6)

    def nce_step(ids: np.ndarray, gen: torch.Generator, shard: Shard) -> dict[str, torch.Tensor]:
        own = shard.take(ids)
        za = torch.nn.functional.normalize(embed(feats[own, 0]), dim=-1)
        zb = torch.nn.functional.normalize(embed(feats[own, 1]), dim=-1)
        return {"loss": info_nce(shard.gather(za), shard.gather(zb), 0.1)}

    nce = train(Step(nce_step, embed=embed), spec, n, seed=0)
    if rank == 0:
        params = [p.detach().flatten() for p in [*head.parameters(), *embed.parameters()]]
        Path(out).write_text(
            json.dumps(
                {
                    "flow": [p["loss"] for p in flow["curve"]],
                    "nce": [p["loss"] for p in nce["curve"]],
                    "world_size": flow.get("world_size", 1),
                    "params": torch.cat(params).tolist(),
                }
            )
        )
    if world > 1:
        dist.destroy_process_group()


@pytest.mark.slow  # about 50 s on 2 cores: three interpreters start and import torch
@pytest.mark.timeout(300)
def test_two_gloo_processes_follow_the_single_process_run(tmp_path):
    one = tmp_path / "one.json"
    _run(0, 1, 0, str(one))
    two = tmp_path / "two.json"
    mp.start_processes(_run, args=(2, _free_port(), str(two)), nprocs=2, join=True, start_method="spawn")
    a, b = json.loads(one.read_text()), json.loads(two.read_text())
    assert b["world_size"] == 2 and a["world_size"] == 1
    assert len(a["flow"]) == len(b["flow"]) == STEPS
    np.testing.assert_allclose(b["flow"], a["flow"], rtol=1e-4, atol=1e-6)
    np.testing.assert_allclose(b["nce"], a["nce"], rtol=1e-4, atol=1e-6)
    # the weights after the last step too: DDP's averaged gradient is the whole batch's (Adam's
    # g / sqrt(v) magnifies rounding in the few weights whose gradient is near zero, hence 1e-3)
    np.testing.assert_allclose(b["params"], a["params"], rtol=1e-2, atol=1e-3)


def test_a_shard_splits_a_batch_into_contiguous_rows():
    parts = [Shard.of(10, 3, r) for r in range(3)]
    assert [(s.lo, s.hi) for s in parts] == [(0, 3), (3, 7), (7, 10)]
    x = np.arange(10)
    assert np.concatenate([s.take(x) for s in parts]).tolist() == x.tolist()
    one = Shard(0, 10, 10)
    assert one.take(x) is x
    with pytest.raises(Exception, match="batch_size"):
        Shard.of(1, 2, 0)


def _compose(root: Path, name: str, *args: str, nproc: int = 1, until: str = "fit-policy") -> None:
    import subprocess
    import sys

    small = [
        "-o",
        f"name={name}",
        "-o",
        f"store.root={root}",
        "-o",
        "tasks.train=[open-drawer, press-button]",
        "-o",
        "source.demos_per_task=2",
        "-o",
        "context.demos_per_task=2",
        "-o",
        "pretrain.steps=6",
        "-o",
        "pretrain.batch_size=8",
        "-o",
        "fit_retriever.steps=4",
        "-o",
        "fit_policy.steps=6",
        "-o",
        "fit_policy.batch_size=8",
        "-o",
        "fit_policy.log_every=1",
        "-o",
        "head.layers=2",
        "-o",
        "head.hidden=32",
        "-o",
        "embodiment.image_size=64",
    ]
    cmd = [sys.executable, "-m", "ravla", "compose", "configs/quickstart.yaml", *small, *args, "--until", until]
    if nproc > 1:
        cmd = [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--standalone",
            f"--nproc-per-node={nproc}",
            "-m",
            "ravla",
            "compose",
            *cmd[4:],
        ]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = subprocess.run(cmd, cwd=Path(__file__).parents[2], env=env, capture_output=True, text=True, timeout=900)
    assert out.returncode == 0, out.stderr[-3000:]


@pytest.mark.slow  # a few minutes on 2 cores: collect on the UR5e twin, then the training stages twice
@pytest.mark.timeout(1200)
def test_torchrun_compose_with_two_gloo_processes_writes_one_set_of_outputs_that_follow_one_process(tmp_path):
    import shutil

    _compose(tmp_path, "one", until="collect")
    shutil.copytree(tmp_path / "one", tmp_path / "two")  # the same demonstrations for both runs
    _compose(tmp_path, "two", nproc=2)
    _compose(tmp_path, "one")
    for stage in ("pretrain", "fit-retriever", "fit-policy"):
        one = json.loads((tmp_path / "one" / stage / "manifest.json").read_text())
        two = json.loads((tmp_path / "two" / stage / "manifest.json").read_text())
        assert (one["world_size"], two["world_size"]) == (1, 2)
        assert one["hash"] == two["hash"]  # the same stage: world_size is not part of what it computes
        if stage == "pretrain":
            a, b = one["summary"]["curve"], two["summary"]["curve"]
            np.testing.assert_allclose([p["loss"] for p in b], [p["loss"] for p in a], rtol=1e-4)
        if stage == "fit-policy":
            for m in ("ricl-r", "ra-vla"):
                a, b = one["summary"][m]["curve"], two["summary"][m]["curve"]
                assert len(a) == 6
                # the first steps to float tolerance (later ones drift with the rounding Adam magnifies)
                np.testing.assert_allclose([p["loss"] for p in b[:3]], [p["loss"] for p in a[:3]], rtol=1e-3)
    two = tmp_path / "two"
    assert sorted(p.name for p in (two / "fit-policy").iterdir()) == sorted(
        p.name for p in (tmp_path / "one" / "fit-policy").iterdir()
    )
    assert not list(two.rglob("*.tmp"))
