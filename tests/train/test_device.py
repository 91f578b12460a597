"""The spec's ``device`` and ``precision``: resolution, one-line errors, bf16 autocast on the CPU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ravla.device import autocast, check_precision, grad_scaler, resolve
from ravla.errors import RavlaError


def test_auto_is_the_cpu_without_a_gpu_and_cuda_with_one(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve("auto") == torch.device("cpu")
    assert resolve("cpu") == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve("auto") == torch.device("cuda")
    assert resolve("cuda:1") == torch.device("cuda", 1)


def test_a_device_this_machine_lacks_is_one_line_naming_the_field(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    with pytest.raises(RavlaError) as e:
        resolve("cuda:3")
    assert str(e.value) == "device: cuda:3 requested, 1 CUDA device(s) present"
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(RavlaError, match=r"^device: cuda requested, 0 CUDA device\(s\) present$"):
        resolve("cuda")
    with pytest.raises(RavlaError, match=r"^device: unknown device 'gpu'; devices: auto, cpu, cuda, cuda:N, mps$"):
        resolve("gpu")


def test_the_spec_takes_device_and_precision_and_refuses_a_misspelt_device(tmp_path):
    from ravla.spec import load_spec

    p = tmp_path / "s.yaml"
    p.write_text("name: s\nembodiment: {kind: ur5e}\n")
    s = load_spec(p)
    assert (s.device, s.precision) == ("auto", "fp32")
    s = load_spec(p, ["device=cpu", "precision=bf16"])
    assert (s.device, s.precision) == ("cpu", "bf16")
    with pytest.raises(RavlaError, match="device.*unknown device 'cuda1'"):
        load_spec(p, ["device=cuda1"])
    with pytest.raises(RavlaError, match="precision"):
        load_spec(p, ["precision=fp8"])


def test_fp32_leaves_every_stage_hash_as_it_was_and_bf16_changes_the_training_stages(tmp_path):
    from ravla.runner import STAGES, _stage_hash
    from ravla.spec import load_spec

    p = tmp_path / "s.yaml"
    p.write_text("name: s\nembodiment: {kind: ur5e}\n")
    base, cpu, bf16 = load_spec(p), load_spec(p, ["device=cpu"]), load_spec(p, ["precision=bf16"])
    for st in STAGES:
        assert _stage_hash(base, st, {}) == _stage_hash(cpu, st, {})  # device: the same model's numbers
    changed = {st.name for st in STAGES if _stage_hash(base, st, {}) != _stage_hash(bf16, st, {})}
    assert changed == {"pretrain", "encode", "fit-retriever", "fit-policy", "evaluate"}


def test_fp16_needs_a_gpu_and_scales_the_loss_only_there():
    with pytest.raises(RavlaError, match="^precision: fp16 autocast needs a GPU"):
        check_precision("fp16", torch.device("cpu"))
    check_precision("bf16", torch.device("cpu"))
    assert grad_scaler(torch.device("cpu"), "bf16") is None
    assert grad_scaler(torch.device("cuda"), "fp32") is None


def _train_head(precision: str) -> list[float]:
    from ravla.grounding.none import NoGrounding
    from ravla.policy.head import DiTHead
    from ravla.policy.losses import Batch, head_loss
    from ravla.spec import FitPolicySpec, HeadSpec
    from ravla.train.loop import Step, train

    g = torch.Generator().manual_seed(3)
    n, T, D, S, A, h = 32, 6, 16, 3, 2, 8
    feats, states = torch.randn(n, T, D, generator=g), torch.randn(n, S, generator=g)
    chunks = torch.randn(n, h, A, generator=g)
    torch.manual_seed(0)
    head = DiTHead(HeadSpec(layers=2, hidden=32, heads=2, horizon=h), feature_dim=D, state_dim=S, action_dim=A)

    def step(ids, gen, shard):
        batch = Batch(
            feats[ids],
            torch.ones(len(ids), T, dtype=torch.bool),
            states[ids],
            chunks[ids],
            torch.ones(len(ids), h, dtype=torch.bool),
        )
        return head_loss(head, NoGrounding(), batch, None, generator=gen, shard=shard)

    out = train(
        Step(step, head=head),
        FitPolicySpec(steps=20, batch_size=16, lr=1e-3, log_every=1),
        n,
        seed=0,
        device=torch.device("cpu"),
        precision=precision,
    )
    assert all(p.dtype == torch.float32 for p in head.parameters())  # fp32 master weights
    return [p["loss"] for p in out["curve"]]


def test_bf16_autocast_on_the_cpu_gives_finite_losses_close_to_fp32():
    fp32, bf16 = _train_head("fp32"), _train_head("bf16")
    assert np.isfinite(bf16).all()
    np.testing.assert_allclose(bf16, fp32, rtol=0.05)
    assert bf16 != fp32  # autocast did run in bf16
    with autocast(torch.device("cpu"), "bf16"):
        assert (torch.ones(2, 2) @ torch.ones(2, 2)).dtype == torch.bfloat16


def test_serve_and_run_take_device_and_precision_as_overrides(tmp_path):
    from ravla.serve.cli import _device_of
    from ravla.spec import load_spec

    p = tmp_path / "s.yaml"
    p.write_text("name: s\nembodiment: {kind: ur5e}\ndevice: cuda\n")
    assert _device_of(load_spec(p, ["device=cpu"]), ["device=cpu"]) == {"device": "cpu", "precision": "fp32"}
    # a store directory has no spec: only these two overrides mean anything there
    assert _device_of(None, ["device=cpu", "precision=bf16"]) == {"device": "cpu", "precision": "bf16"}
    assert _device_of(None, []) == {"device": "auto", "precision": "fp32"}
    with pytest.raises(RavlaError, match="^-o: a store directory takes only -o device=… and -o precision=…"):
        _device_of(None, ["seed=3"])
