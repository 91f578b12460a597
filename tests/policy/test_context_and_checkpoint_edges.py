"""ContextTable.extend refuses segments of other shapes and leaves the table as it was; checkpoint.load
names a torn, foreign or pickled (old-format) file instead of loading it."""

from __future__ import annotations

import pickle

import numpy as np
import pytest
import torch

from ravla.errors import RavlaError
from ravla.policy import checkpoint
from ravla.policy.context import ContextTable
from ravla.store.base import BufferData

N, KEY, T, D, S, H, A = 5, 8, 3, 4, 6, 4, 7


def buffer(n: int = N, **shapes: tuple[int, ...]) -> BufferData:
    rng = np.random.default_rng(n)
    sh = {"keys": (n, KEY), "features": (n, T, D), "states": (n, S), "chunks": (n, H, A), **shapes}
    return BufferData(
        keys=rng.normal(size=sh["keys"]).astype(np.float32),
        features=rng.normal(size=sh["features"]).astype(np.float32),
        states=rng.normal(size=sh["states"]).astype(np.float32),
        chunks=rng.normal(size=sh["chunks"]).astype(np.float32),
        mask=np.ones((n, sh["chunks"][1]), bool),
        episode=np.arange(n),
        t=np.zeros(n, np.int64),
        task=np.array(["a"] * n, dtype=object),
    )


def same(x):
    return x


def test_extend_appends_segments_of_the_buffers_shapes():
    table = ContextTable(buffer(), same, same)
    table.extend(buffer(2), same, same)
    assert len(table) == N + 2 and table.features.shape == (N + 2, T, D) and len(table.task) == N + 2


@pytest.mark.parametrize(
    "name, shape",
    [("features", (2, T + 1, D)), ("keys", (2, KEY + 1)), ("states", (2, S - 1)), ("chunks", (2, H, A + 1))],
)
def test_extend_refuses_other_shapes_and_changes_nothing(name, shape):
    table = ContextTable(buffer(), same, same)
    before = {k: getattr(table, k).clone() for k in ("keys", "features", "states", "chunks", "mask")}
    with pytest.raises(ValueError, match=f"{name} .* differ from the buffer's"):
        table.extend(buffer(2, **{name: shape}), same, same)
    assert len(table) == N and len(table.episode) == N and len(table.task) == N
    for k, v in before.items():
        assert torch.equal(getattr(table, k), v), k


def test_checkpoint_load_names_a_torn_file(tmp_path):
    path = tmp_path / "ra-vla.safetensors"
    checkpoint.save(path, {"state": {"w": torch.arange(4096.0)}, "normalization": {}})
    assert checkpoint.load(path)["format"] == checkpoint.FORMAT
    data = path.read_bytes()
    for cut in (0, 10, len(data) // 2, len(data) - 1):
        path.write_bytes(data[:cut])
        with pytest.raises(RavlaError, match="unreadable checkpoint|does not match its hash"):
            checkpoint.load(path)


def test_checkpoint_round_trip_keeps_nested_tensors_and_json(tmp_path):
    path = tmp_path / "head.safetensors"
    state = {"w": torch.randn(3, 4), "b": torch.zeros(2, dtype=torch.bool)}
    checkpoint.save(
        path,
        {
            "state": state,
            "prompt": {"state": {"x": torch.arange(5)}},
            "dims": {"feature": 8},
            "image_size": (32, 32),
            "stat": np.float32(0.5),
        },
    )
    got = checkpoint.load(path)
    assert torch.equal(got["state"]["w"], state["w"]) and got["state"]["b"].dtype == torch.bool
    assert torch.equal(got["prompt"]["state"]["x"], torch.arange(5))
    assert got["dims"] == {"feature": 8} and got["image_size"] == [32, 32] and got["stat"] == 0.5
    assert not path.read_bytes().startswith((b"PK", b"\x80"))  # no zip, no pickle


@pytest.mark.parametrize("content", ["a torch tensor", "a torch dict", "a pickle"])
def test_checkpoint_load_refuses_a_pickled_file_and_names_the_stage(tmp_path, content):
    path = tmp_path / "pretrain" / "backbone.pt"
    path.parent.mkdir()
    if content == "a torch tensor":
        torch.save(torch.zeros(3), path)
    elif content == "a torch dict":
        torch.save({"format": "ravla-checkpoint/1", "state": {}}, path)
    else:
        path.write_bytes(pickle.dumps({"state": {}}))
    for target in (path, path.with_suffix(".safetensors")):  # the file itself, or the new name beside it
        with pytest.raises(RavlaError, match=r"old pickled format.*ravla compose --force pretrain SPEC"):
            checkpoint.load(target)


@pytest.mark.parametrize("content", ["another safetensors file", "text", "empty"])
def test_checkpoint_load_refuses_a_foreign_file(tmp_path, content):
    from safetensors.torch import save_file

    path = tmp_path / "backbone.safetensors"
    if content == "another safetensors file":
        save_file({"w": torch.zeros(3)}, str(path), metadata={"format": "lerobot/2"})
    elif content == "text":
        path.write_text("format: ravla-checkpoint/2\n")
    else:
        path.write_bytes(b"")
    with pytest.raises(RavlaError, match=rf"{path}: (not a {checkpoint.FORMAT} file|unreadable checkpoint)"):
        checkpoint.load(path)


def test_checkpoint_load_of_a_missing_file_says_what_to_run(tmp_path):
    with pytest.raises(RavlaError, match="checkpoint not found .*compose"):
        checkpoint.load(tmp_path / "nope.safetensors")


def test_a_checkpoint_whose_header_length_starts_with_a_pickle_byte_loads(tmp_path):
    """The first byte of a safetensors file is its header length's low byte: 0x80 there is no pickle."""
    path = tmp_path / "replay.safetensors"
    seen = 0
    for n in range(300):
        checkpoint.save(path, {"note": "x" * n, "state": {"w": torch.zeros(2)}})
        if path.read_bytes()[0] == 0x80:
            seen += 1
            assert checkpoint.load(path)["note"] == "x" * n
    assert seen > 0


def test_a_constant_dimension_keeps_unit_scale_after_float32_rounding():
    """collect stores std = max(std, 1e-6); float32 rounds that just under 1e-6: still constant."""
    import torch

    from ravla.policy.normalize import Normalizer

    norm = Normalizer({"mean": [0.5, 0.0], "std": [1e-6, 2.0]})
    out = norm(torch.tensor([[1.5, 4.0]]))
    assert out.tolist() == [[1.0, 2.0]]  # the constant dim moved by 1.0, not by 1e6
    assert torch.equal(norm.inverse(out), torch.tensor([[1.5, 4.0]]))


def test_the_same_checkpoint_has_the_same_bytes_in_every_process(tmp_path):
    """safetensors orders its metadata by hash map, per process: the file is canonicalised."""
    import subprocess
    import sys

    code = (
        "import hashlib, torch; from ravla.policy.checkpoint import encode, read\n"
        "b = encode({'w': torch.arange(6.0).reshape(2, 3), 'opt': {'lr': 1e-4, 'name': 'x', 'z': [1, 2]}})\n"
        "print(hashlib.sha256(b).hexdigest())\n"
    )
    digests = {
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={**__import__("os").environ, "PYTHONHASHSEED": str(seed)},
        ).stdout.strip()
        for seed in range(4)
    }
    assert len(digests) == 1


def test_a_canonical_checkpoint_reads_back_through_safetensors(tmp_path):
    import torch
    from safetensors.torch import load_file

    from ravla.policy.checkpoint import read, save

    path = tmp_path / "c.safetensors"
    save(path, {"w": torch.arange(6.0).reshape(2, 3), "b": torch.ones(5, dtype=torch.float16), "n": 3})
    tensors = load_file(path)  # safetensors' own reader takes the canonical header
    assert sorted(t.shape for t in tensors.values()) == [(2, 3), (5,)]
    assert read(path).payload["n"] == 3 and read(path).payload["b"].dtype == torch.float16
