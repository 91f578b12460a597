"""Indexes: exact top-K against numpy, padding, faiss flat/IVF/HNSW recall."""

import numpy as np
import pytest
from pydantic import ValidationError

from ravla.index.exact import ExactIndex
from ravla.index.faiss_index import FaissIndex


def unit(n, d, seed):
    x = np.random.default_rng(seed).standard_normal((n, d)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def test_exact_matches_numpy_and_appends():
    keys, q = unit(500, 32, 0), unit(7, 32, 1)
    idx = ExactIndex(dim=32)
    idx.add(keys[:200])
    idx.add(keys[200:])
    assert len(idx) == 500
    s, i = idx.search(q, 5)
    ref = np.argsort(-(q @ keys.T), axis=1)[:, :5]
    assert np.array_equal(i, ref)
    assert np.allclose(s, np.take_along_axis(q @ keys.T, ref, 1), atol=1e-5)
    assert s.dtype == np.float32 and i.dtype == np.int64


def test_fewer_keys_than_k_pads():
    idx = ExactIndex(dim=4)
    idx.add(unit(2, 4, 0))
    s, i = idx.search(unit(1, 4, 1), 4)
    assert list(i[0, 2:]) == [-1, -1] and np.isinf(s[0, 2:]).all()
    empty = ExactIndex(dim=4)
    assert (empty.search(unit(1, 4, 1), 2)[1] == -1).all()


def recall(found, truth):
    return np.mean([len(set(f) & set(t)) / len(t) for f, t in zip(found, truth, strict=True)])


@pytest.mark.parametrize("kind", ["flat", "ivf", "hnsw"])
def test_faiss_recall_against_exact(kind):
    # clustered keys, like a buffer of segments of a few demonstrations
    rng = np.random.default_rng(0)
    centers = unit(40, 32, 1)
    keys = centers[rng.integers(0, 40, 4000)] + 0.1 * rng.standard_normal((4000, 32)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)
    q = keys[rng.choice(4000, 50, replace=False)] + 0.01
    exact = ExactIndex(dim=32)
    exact.add(keys)
    _, truth = exact.search(q, 8)
    idx = FaissIndex(FaissIndex.Options(type=kind, nlist=64, nprobe=8), dim=32)
    idx.add(keys)
    _, found = idx.search(q, 8)
    assert found.shape == (50, 8)
    assert recall(found, truth) >= (1.0 if kind == "flat" else 0.9)


def test_faiss_ivf_small_buffers_shrink_nlist():
    idx = FaissIndex(FaissIndex.Options(type="ivf"), dim=8)
    idx.add(unit(50, 8, 0))
    s, i = idx.search(unit(2, 8, 1), 3)
    assert (i >= 0).all() and i.shape == (2, 3)


def test_faiss_on_cuda_falls_back_to_the_cpu_with_one_notice_where_faiss_has_no_gpu(caplog):
    keys = np.random.default_rng(0).standard_normal((200, 8)).astype(np.float32)
    results = []
    for device in ("cpu", "cuda"):
        idx = FaissIndex(FaissIndex.Options(type="flat", device=device), dim=8)
        idx.add(keys)
        results.append(idx.search(keys[:5], 3))
    notices = [r.getMessage() for r in caplog.records if "index.device" in r.getMessage()]
    assert len(notices) == 1 and notices[0].startswith("index.device: cuda requested, ")
    assert notices[0].endswith("; searching on the CPU")
    np.testing.assert_array_equal(results[0][1], results[1][1])


def test_faiss_on_cuda_moves_the_index_to_the_gpu_where_faiss_has_one(monkeypatch):
    import faiss

    moved = []
    monkeypatch.setattr(faiss, "StandardGpuResources", lambda: "res", raising=False)
    monkeypatch.setattr(faiss, "get_num_gpus", lambda: 2, raising=False)
    monkeypatch.setattr(faiss, "index_cpu_to_gpu", lambda res, i, index: moved.append((res, i)) or index, raising=False)
    keys = np.random.default_rng(1).standard_normal((400, 8)).astype(np.float32)
    keys /= np.linalg.norm(keys, axis=1, keepdims=True)  # unit keys: each its own nearest
    for kind in ("flat", "ivf"):
        idx = FaissIndex(FaissIndex.Options(type=kind, nlist=4, device="cuda:1"), dim=8)
        idx.add(keys)
        assert idx.search(keys[:2], 1)[1][:, 0].tolist() == [0, 1]
    assert moved == [("res", 1), ("res", 1)]
    with pytest.raises(ValidationError):
        FaissIndex.Options(device="gpu")
